_target_: ptsf_torch.control.controllers.ControllerSpec
name: nominal
filter: false
model: none
