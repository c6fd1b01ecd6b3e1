# d(x) = [5 sin q1 + 3 cos q2, 3 cos q1 + 5 sin q2 + 30] + offset, offset ~ U[-w, w] per run.
model:
  _target_: ptsf_torch.dynamics.uncertainty.SinusoidalUncertainty
  sin_coeffs: [[5.0, 0.0], [0.0, 5.0]]
  cos_coeffs: [[0.0, 3.0], [3.0, 0.0]]
  constant: [0.0, 30.0]
offset_width: 15.0
