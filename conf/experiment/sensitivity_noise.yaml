# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_noise
# Measurement noise std of the training data (the GP noise follows it: gp.noise_std is null).
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_noise

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      data.noise_std: 0.001,0.01,0.1

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
