# Ablation: the exact d, no bound.
_target_: ptsf_torch.control.controllers.ControllerSpec
name: oracle
filter: true
model: oracle
