# @package _global_
# Sweep: python -m ptsf_torch.train -m +experiment=ablation_controllers
# The four controllers (nominal, PTSC, PTSGPC, oracle; every run has all four) in the paper's
# setting, at seeds 0, 1, 2.
# Only what differs from the paper's setting (conf/config.yaml); see experiments/README.md.
experiment_name: ablation_controllers

hydra:
  sweep:
    dir: multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      seed: 0,1,2
