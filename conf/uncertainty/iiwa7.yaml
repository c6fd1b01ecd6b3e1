# Unknown torques of the iiwa, the same kind as the paper's: d(x) = S sin(q) + C cos(q) + c + offset.
# Scaled per joint with the arm's inertia (diag M ~ 1.8, 2.6, 0.5, 0.5, 0.013, 0.009, 0.001 kg m^2
# at the reference's start): a few rad/s^2 of unmodelled acceleration, a constant push on the
# shoulder (joint 2) and elbow (joint 4) like the paper's constant on its joint 2. The offset
# width is one number for all joints, so it is small (0.01 Nm is ~10 rad/s^2 on the wrist).
model:
  _target_: ptsf_torch.dynamics.uncertainty.SinusoidalUncertainty
  sin_coeffs:
    - [4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [0.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 1.2, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.04, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.03, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.003]
  cos_coeffs:
    - [0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0]
    - [0.0, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.002, 0.0]
  constant: [0.0, 6.0, 0.0, 2.0, 0.0, 0.05, 0.0]
offset_width: 0.01
