# The camera as far as the recording states it: 320x240, focal 0.5/235.5 rad per pixel
# (471 px, the authors' calibration). Principal point at the image centre and zero
# distortion are placeholders, as is the mounting (the suite's default): all are
# estimated from the log by `bench calibrate LOG --write` (docs/real_flights.md).
camera:
  width: 320
  height: 240
  fx: 471.0
  fy: 471.0
  cx: 160.0
  cy: 120.0
