# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_delta
# Confidence level of the GP error bound; delta must lie in (0, 1/m) = (0, 0.5) for the two-link arm.
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_delta

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      bound.delta: 0.001,0.01,0.1,0.4

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
