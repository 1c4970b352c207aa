# Flights where feature selection can matter (issue 13, section 3): aggressive generated
# paths at 1.0 and 1.5 m/s rms (peaks about 1.6x, tilt up to 45 deg, body rates up to
# 4-5 rad/s) over evaluation scenes only, with the phenomena of a real lab at realistic
# strengths. The speed x camera-rate matrix (30 / 60 / 120 Hz) shares one seed, path and
# scene, so error against speed and frame rate is a clean curve; three more flights cover
# low light, repetitive / low-texture floors and the small boxes on other eval scenes.
# 640x400, 4 s each (0.3 s hover, 0.7 s ramp, 3 s at speed):
# 2 x (115 + 228 + 457) + 115 + 228 + 115 = 2058 frames. Fast flight is expensive to
# render: up to ~20 sub-frames per exposure (motion blur), about 0.25 s of CPU per frame.
name: hard
description: aggressive 1.0/1.5 m/s x 30/60/120 Hz over eval scenes with clutter, person shadow, moving object, AE jumps, 4 s each
defaults:
  imu_profile: datasheet  # or in_flight (docs/synthetic.md, "The in-flight IMU")
  scene: gravel
  lighting: normal
  seed: 1301  # one seed for the matrix: same boxes, person, robot, AE jumps and noise draws
  phenomena: [shadow, flicker, specular, clutter, person_shadow, moving_object, autoexposure]
  flicker_depth: 0.05
  motion: {kind: aggressive, duration_s: 4.0, altitude_m: 1.0, hover_s: 0.3, ramp_s: 0.7,
           amplitude_m: 0.6, seed: 13}
  camera: {width: 640, height: 400, fx: 525.0, fy: 525.0, cx: 320.0, cy: 200.0, rate_hz: 30.0}
matrix:
  motion.speed_mps: [1.0, 1.5]
  camera.rate_hz: [30.0, 60.0, 120.0]
name: "lab_{motion.speed_mps}mps_{camera.rate_hz}hz"
logs:
  - name: lowlight_grass_1.0mps_30.0hz
    scene: grass
    lighting: low
    seed: 1302
    phenomena: [shadow, flicker, person_shadow, autoexposure]
    motion: {speed_mps: 1.0, seed: 14}
  - name: repetitive_mat_eval_1.5mps_60.0hz
    scene: mat_eval
    seed: 1303
    phenomena: [shadow, flicker, repetitive, lowtexture]
    motion: {speed_mps: 1.5, seed: 15}
    camera: {rate_hz: 60.0}
  - name: objects_brick_1.0mps_30.0hz
    scene: brick
    seed: 1304
    phenomena: [shadow, flicker, specular, objects, clutter, moving_object]
    motion: {speed_mps: 1.0, seed: 16}
