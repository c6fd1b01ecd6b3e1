# The same arm from a URDF (pytorch-kinematics + Lagrangian dynamics, or Pinocchio).
_target_: ptsf_torch.dynamics.robots.urdf_robot
urdf: two_link.urdf
backend: autograd        # autograd | pinocchio (the [robots] extra)
gravity: [0.0, -9.81, 0.0]
tip_link: null
locked_joints: null
torque_limits: null      # null: qp.u_min/u_max | urdf: +-<limit effort> (100 Nm)
