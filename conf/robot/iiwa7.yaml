# KUKA LBR iiwa 7 (7 revolute joints) from the URDF shipped in pybullet's data package
# (pybullet_data/kuka_iiwa/model.urdf; nothing is downloaded). M, C, G agree with pybullet to
# ~1e-14 on both backends (tests/dynamics/robots/test_iiwa.py, test_pinocchio.py). Frame points:
# 0..6 = the frames of links 1..7 (6: flange).
_target_: ptsf_torch.dynamics.robots.urdf_robot
urdf: pybullet_data:kuka_iiwa/model.urdf
backend: pinocchio       # pinocchio (CRBA/RNEA, the [robots] extra) | autograd (the reference)
gravity: [0.0, 0.0, -9.81]
tip_link: null
locked_joints: null
torque_limits: null      # null: qp.u_min/u_max | urdf: +-<limit effort> (300 Nm on every joint)
