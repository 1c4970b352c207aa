# Training flights: one per training scene (never an eval texture), trajectories,
# speeds, lighting and phenomena varied round-robin. 640x400 @ 30 Hz, 7 s each:
# 18 x 205 = 3690 frames.
name: train
description: 18 flights over the training scenes, mixed motion, light and phenomena, 7 s each
defaults:
  motion: {duration_s: 7.0, altitude_m: 1.0, hover_s: 0.3, ramp_s: 1.0}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
matrix:
  scene: [moon, coffee, coins, camera, page, text, rocket, retina, horse, hubble_deep_field,
          astronaut, chelsea, motorcycle_left, ihc, microaneurysms,
          mat_train0, mat_train1, mat_train2]
cycle:
  motion.kind: [line1d, line2d, circle, spiral]
  motion.speed_mps: [0.3, 0.5, 0.7]
  lighting: [normal, normal, low]
  phenomena: [[], [shadow], [specular], [lowtexture], [repetitive], [objects], [flicker],
              [shadow, flicker]]
name: "{scene}_{motion.kind}_{motion.speed_mps}mps_{lighting}"
