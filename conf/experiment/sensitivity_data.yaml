# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_data
# Training set size; the grid sampling needs perfect squares (10x10 ... 50x50).
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_data

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      data.num_points: 100,400,900,2500

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
