# Three-link planar arm (links 1.0, 0.8, 0.6 m; masses 1.0, 0.8, 0.6 kg) from a URDF.
_target_: ptsf_torch.dynamics.robots.urdf_robot
urdf: planar3.urdf
backend: autograd        # autograd (the reference) | pinocchio (the [robots] extra)
gravity: [0.0, -9.81, 0.0]
tip_link: null
locked_joints: null
torque_limits: null      # null: qp.u_min/u_max | urdf: +-<limit effort> (200 Nm)
