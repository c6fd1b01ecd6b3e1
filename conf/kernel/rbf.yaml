# One GP per output of d; the paper uses rbf with signal_std 1 and lengthscale 0.4.
_target_: ptsf_torch.learning.MultiOutputGP
_partial_: true
kernel: rbf
lengthscale: 0.4
signal_std: 1.0
ard: false
rq_alpha: 1.0
