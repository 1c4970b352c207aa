# The thesis's experiment matrix (section 3.3): 4 trajectories x 3 commanded speeds x
# 2 lighting levels, one evaluation scene per trajectory. 640x400 @ 30 Hz, 15 s each:
# 24 x 445 = 10680 frames.
name: thesis
description: 4 trajectories x 3 speeds (0.3/0.5/0.7 m/s) x 2 lighting (normal/low), 15 s each
defaults:
  imu_profile: datasheet  # or in_flight (docs/synthetic.md, "The in-flight IMU")
  phenomena: [shadow, flicker]
  flicker_depth: 0.05
  motion: {duration_s: 15.0, altitude_m: 1.0}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
matrix:
  motion.kind: [line1d, line2d, circle, spiral]
  motion.speed_mps: [0.3, 0.5, 0.7]
  lighting: [normal, low]
by:
  motion.kind:
    line1d: {scene: gravel}
    line2d: {scene: brick}
    circle: {scene: grass}
    spiral: {scene: mat_eval}
name: "{motion.kind}_{motion.speed_mps}mps_{lighting}"
