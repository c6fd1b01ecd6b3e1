# Unknown torques of the three-link arm, the same kind as the paper's (uncertainty/paper.yaml):
#   d(x) = S sin(q) + C cos(q) + c + offset,   offset ~ U[-w, w]^3 per Monte Carlo run.
# Scaled per joint roughly like the arm's inertia (diag M(0) = 4.6, 0.91, 0.072 kg m^2): about
# 5-15 rad/s^2 of unmodelled acceleration per joint, with a constant push on joints 2 and 3 as the
# paper's constant 30 on joint 2.
model:
  _target_: ptsf_torch.dynamics.uncertainty.SinusoidalUncertainty
  sin_coeffs: [[6.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 0.4]]
  cos_coeffs: [[0.0, 2.0, 0.0], [2.0, 0.0, 0.5], [0.0, 0.3, 0.0]]
  constant: [0.0, 8.0, 1.0]
offset_width: 1.0
