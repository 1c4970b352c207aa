# Training flights: one per training scene (never an eval texture), trajectories,
# speeds (0.3-1.5 m/s), lighting, camera rate and phenomena varied round-robin (cycle
# lengths 5, 7, 3, 4, 11, 13: no two locked together). Every phenomenon of the eval suites,
# `hard` included, appears here; the last phenomena entry is the `hard` suite's lab mix.
# 640x400, 6 s each, 14 flights at 30 Hz and 4 at 60 Hz: 14 x 175 + 4 x 348 = 3842 frames.
name: train
description: 18 flights over the training scenes, mixed motion (0.3-1.5 m/s), light, rate and phenomena, 6 s each
defaults:
  imu_profile: datasheet  # or in_flight (docs/synthetic.md, "The in-flight IMU")
  motion: {duration_s: 6.0, altitude_m: 1.0, hover_s: 0.3, ramp_s: 1.0}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
matrix:
  scene: [moon, coffee, coins, camera, page, text, rocket, retina, horse, hubble_deep_field,
          astronaut, chelsea, motorcycle_left, ihc, microaneurysms,
          mat_train0, mat_train1, mat_train2]
cycle:
  motion.kind: [line1d, line2d, circle, spiral, aggressive]
  motion.speed_mps: [0.3, 0.5, 0.7, 1.0, 1.5, 0.5, 1.2]
  lighting: [normal, normal, low]
  camera.rate_hz: [30.0, 30.0, 60.0, 30.0]
  motion.seed: [101, 102, 103, 104, 105, 106, 107, 108, 109, 110, 111]  # eval uses 13-16
  phenomena: [[], [shadow], [specular], [lowtexture], [repetitive], [objects], [flicker],
              [shadow, flicker], [clutter], [person_shadow], [moving_object], [autoexposure],
              [shadow, flicker, specular, clutter, person_shadow, moving_object, autoexposure]]
name: "{scene}_{motion.kind}_{motion.speed_mps}mps_{lighting}"
