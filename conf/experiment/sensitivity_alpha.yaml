# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_alpha
# alpha of the blow-up function phi(t) = (T/(T-s))^2 + alpha s^2 (alpha = 0: the pure blow-up).
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_alpha

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      safety.alpha: 0,100,400,1600

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
