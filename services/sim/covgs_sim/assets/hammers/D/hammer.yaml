# Hammer D (test only): head of A, handle of C, texture of B.
name: D
urdf: hammer.urdf
split: test            # train | test
keypoints:              # in the URDF root link frame, metres
  face_center: {at: [0.000, 0.045, 0.130], radius: 0.016}     # radius: the region that counts as this point
  head_axis:   {from: [0.000, -0.050, 0.130], to: [0.000, 0.045, 0.130], radius: 0.012}
grasp:                  # where the gripper may hold the handle, in the root link frame
  from: [0.0, 0.0, -0.170]
  to:   [0.0, 0.0, -0.030]
  roll_deg: [-30, 30]
