# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=sensitivity_eta_scale
# The cost of the bound's conservatism: the same filter with eta scaled down towards the measured
# worst |d - mu|/eta over the box (gp.worst_ratio.upper = 0.35 for the default experiment at
# 20 runs, dt = 0.01; 0.35 x eta still bounds |d - mu| on the whole box for this d family, with
# no probability statement) and to 0.05 (below the worst ratio: the bound fails where it is
# tight). Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: sensitivity_eta_scale

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      bound.eta_scale: 1.0,0.35,0.05

# a sensitivity study reports where the bound fails instead of stopping there (ptsf_torch/learning/health.py)
health:
  on_failure: warn
