# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_kernel
# GP kernel (each with the paper's hyperparameters: lengthscale 0.4, signal std 1).
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_kernel

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      kernel: rbf,matern32,matern52,rq

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
