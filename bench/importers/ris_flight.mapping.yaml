# bench import folder ../shared/data/ris_flight/frames LOG --mocap ../shared/data/ris_flight/mocap_data.mat \
#     --mapping bench/importers/ris_flight.mapping.yaml --mocap-offset-s -0.084 --derive gyro,accel,range from mocap
# What the ris_flight recording (docs/real_flights.md) holds and how to read it. Nothing
# here is tuned: each entry restates the recording's README or file layout, or (marked)
# what `bench calibrate` found on a first import.
calib: ris_flight.camera.yaml   # the authors' focal length only; bench calibrate finds the rest
mocap_alignment: identity       # the mocap is z-up already (the robot rests at Z = 0.13 m)
platform: ris_flight
camera:
  stamps: clock_fit             # a line through (frame id, first mocap time of that id) ...
  stalls: true                  # ... with the steps a stalling capture loop adds
  frame_id: mocap.frame         # the camera frame id current at each mocap sample
  first_id: names               # test1800.png is frame id 1800
mocap:
  time: mocap.time
  position: [mocap.X, mocap.Y, mocap.Z]
  quaternion: [mocap.qx, mocap.qy, mocap.qz]   # qw not stored: unit norm implied
  # Conventions the recording does not state, found by `bench calibrate` on a first import
  # with qw > 0 and no attitude_frame (docs/real_flights.md): the attitude fits only
  # conjugated (qw < 0 here) and turned by 90 degrees about the vertical.
  quaternion_w_sign: negative
  attitude_frame: [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
  dropouts: [zero, repeat]      # an all-zero first row; 500 Hz rows holding the last pose
