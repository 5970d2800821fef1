# Hammer B: a mallet, short square handle, big block head.
name: B
urdf: hammer.urdf
split: train            # train | test
keypoints:              # in the URDF root link frame, metres
  face_center: {at: [0.000, 0.060, 0.125], radius: 0.02}     # radius: the region that counts as this point
  head_axis:   {from: [0.000, -0.060, 0.125], to: [0.000, 0.060, 0.125], radius: 0.012}
grasp:                  # where the gripper may hold the handle, in the root link frame
  from: [0.0, 0.0, -0.090]
  to:   [0.0, 0.0, 0.000]
  roll_deg: [-25, 25]
