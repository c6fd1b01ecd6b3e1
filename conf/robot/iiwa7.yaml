# KUKA LBR iiwa 7 (7 revolute joints) from the URDF shipped in pybullet's data package
# (pybullet_data/kuka_iiwa/model.urdf; nothing is downloaded). M, C, G agree with pybullet to
# ~1e-14 (tests/robots/test_iiwa.py). Frame points: 0..6 = the frames of links 1..7 (6: flange).
_target_: ptsf_torch.robots.URDFArm
urdf: pybullet_data:kuka_iiwa/model.urdf
gravity: [0.0, 0.0, -9.81]
