# A nail standing in a wooden block. Root link frame: the block's bottom centre, z up.
name: nail
urdf: nail.urdf
keypoints:              # in the URDF root link frame, metres
  top:  {at: [0.0, 0.0, 0.095], radius: 0.008}
  axis: {from: [0.0, 0.0, 0.05], to: [0.0, 0.0, 0.095], radius: 0.004}
place:                  # where the scene puts the block on the table (world frame)
  xyz: [0.65, 0.0, 0.0]
  yaw_deg: 0.0
