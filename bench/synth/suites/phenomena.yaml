# Robustness: the same flight (2-D back-and-forth at 0.5 m/s over gravel, normal light)
# with each phenomenon switched on alone, plus the clean reference.
# 640x400 @ 30 Hz, 8 s each: 11 x 235 = 2585 frames.
name: phenomena
description: line2d 0.5 m/s over gravel, clean and with each phenomenon alone, 8 s each
defaults:
  imu_profile: datasheet  # or in_flight (docs/synthetic.md, "The in-flight IMU")
  scene: gravel
  lighting: normal
  flicker_depth: 0.15
  seed: 42  # one seed: same motion, jitter and noise draws; only the phenomenon differs
  motion: {kind: line2d, speed_mps: 0.5, duration_s: 8.0, altitude_m: 1.0}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
logs:
  - {name: clean, phenomena: []}
  - {name: shadow, phenomena: [shadow]}
  - {name: specular, phenomena: [specular]}
  - {name: lowtexture, phenomena: [lowtexture]}
  - {name: repetitive, phenomena: [repetitive]}
  - {name: objects, phenomena: [objects]}
  - {name: flicker, phenomena: [flicker]}
  - {name: clutter, phenomena: [clutter]}
  - {name: person_shadow, phenomena: [person_shadow]}
  - {name: moving_object, phenomena: [moving_object]}
  - {name: autoexposure, phenomena: [autoexposure]}
