# Three-link planar arm (links 1.0, 0.8, 0.6 m; masses 1.0, 0.8, 0.6 kg) from a URDF.
_target_: ptsf_torch.robots.URDFArm
urdf: planar3.urdf
gravity: [0.0, -9.81, 0.0]
