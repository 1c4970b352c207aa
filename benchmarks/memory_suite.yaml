# Peak RSS against log length (scripts/peak_rss.py): the default suite's circle flight
# (grass, 0.5 m/s, normal light, 640x400 @ 30 Hz) at 10 s and at 60 s, nothing else changed.
name: memory
description: the default circle flight at 10 s and 60 s (peak RSS vs log length)
defaults:
  lighting: normal
  phenomena: [shadow, flicker]
  flicker_depth: 0.05
  scene: grass
  motion: {kind: circle, speed_mps: 0.5, altitude_m: 1.0}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
matrix:
  motion.duration_s: [10.0, 60.0]
name: "circle_0.5mps_{motion.duration_s}s"
