# Filter without learning (mu = 0, eta = 0): Abel et al. 2024.
_target_: ptsf_torch.control.controllers.ControllerSpec
name: ptsc
filter: true
model: none
