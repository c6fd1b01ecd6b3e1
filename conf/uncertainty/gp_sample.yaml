# d drawn per Monte Carlo run from the GP prior the GP regression uses: d_j = c_j + f_j,
# f_j ~ GP(0, k) independent per output and run, k the kernel group's rbf kernel with its fixed
# hyperparameters (signal_std, lengthscale). This is Lemma 1's hypothesis (with gp.optimize=false
# and the prior mean fixed at c: experiment/two_link_gp_sample.yaml), so Monte Carlo coverage of
# the bound estimates Lemma 1's probability. Realised exactly on a grid of 4 nodes per
# lengthscale (values and slopes drawn jointly) and by cubic Hermite interpolation in between:
# covariance within ~1e-4 s^2 of k (dynamics/uncertainty.py GPSampleUncertainty).
model:
  _target_: ptsf_torch.dynamics.uncertainty.GPSampleUncertainty
  constant: [0.0, 30.0]
  kernel: ${kernel.kernel}
  lengthscale: ${kernel.lengthscale}
  signal_std: ${kernel.signal_std}
  box: [[-7.0, 7.0], [-7.0, 7.0]]   # covers the data box [-2 pi, 2 pi]^2; q is clamped outside
  points_per_lengthscale: 4.0
offset_width: 0.0   # a per-run offset U[-w, w] would move the mean away from c: keep 0
