# Hammer A: round wooden handle, round steel head.
name: A
urdf: hammer.urdf
split: train            # train | test
keypoints:              # in the URDF root link frame, metres
  face_center: {at: [0.000, 0.045, 0.130], radius: 0.016}     # radius: the region that counts as this point
  head_axis:   {from: [0.000, -0.050, 0.130], to: [0.000, 0.045, 0.130], radius: 0.012}
grasp:                  # where the gripper may hold the handle, in the root link frame
  from: [0.0, 0.0, -0.130]
  to:   [0.0, 0.0, -0.020]
  roll_deg: [-30, 30]
