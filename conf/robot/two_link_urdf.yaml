# The same arm from a URDF (pytorch-kinematics + Lagrangian dynamics).
_target_: ptsf_torch.robots.URDFArm
urdf: two_link.urdf
gravity: [0.0, -9.81, 0.0]
