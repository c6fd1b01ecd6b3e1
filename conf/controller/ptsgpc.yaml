# Filter with GP mean and uniform error bound (the paper's controller).
_target_: ptsf_torch.control.controllers.ControllerSpec
name: ptsgpc
filter: true
model: gp
