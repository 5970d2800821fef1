# Hammer C: claw hammer, long thin square handle.
name: C
urdf: hammer.urdf
split: train            # train | test
keypoints:              # in the URDF root link frame, metres
  face_center: {at: [0.000, 0.050, 0.135], radius: 0.013}     # radius: the region that counts as this point
  head_axis:   {from: [0.000, -0.040, 0.135], to: [0.000, 0.050, 0.135], radius: 0.012}
grasp:                  # where the gripper may hold the handle, in the root link frame
  from: [0.0, 0.0, -0.170]
  to:   [0.0, 0.0, -0.030]
  roll_deg: [-30, 30]
