# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_tpre
# Prescribed time of the first window, T_pre = 0.5, 1.0 (paper), 1.5, 2.0 s; the second window
# starts where the first ends and keeps the paper's T_pre = 3 s.
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_tpre

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      safety.windows: "[[0.0,0.5],[0.5,3.0]],[[0.0,1.0],[1.0,3.0]],[[0.0,1.5],[1.5,3.0]],[[0.0,2.0],[2.0,3.0]]"

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
