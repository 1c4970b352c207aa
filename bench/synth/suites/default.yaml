# The embedded default suite: the thesis's four trajectories (section 3.3) at one
# commanded speed in normal light, one evaluation scene each. Sized so that generating
# it takes about a minute and `bench run --methods all` a few minutes on 2 cores:
# 640x400 binned mode, 30 Hz, 10 s per flight -> 4 x 295 = 1180 frames.
name: default
description: 4 trajectories x 0.5 m/s, normal light, eval scenes, 640x400 @ 30 Hz, 10 s each
defaults:
  imu_profile: in_flight  # the fitted in-flight IMU (docs/synthetic.md, "The in-flight IMU")
  lighting: normal
  phenomena: [shadow, flicker]
  flicker_depth: 0.05
  motion: {speed_mps: 0.5, duration_s: 10.0, altitude_m: 1.0}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
matrix:
  motion.kind: [line1d, line2d, circle, spiral]
by:
  motion.kind:
    line1d: {scene: gravel}
    line2d: {scene: brick}
    circle: {scene: grass}
    spiral: {scene: mat_eval}
name: "{motion.kind}_{motion.speed_mps}mps_{lighting}"
