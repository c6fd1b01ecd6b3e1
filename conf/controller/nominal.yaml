_target_: ptsf_torch.controllers.ControllerSpec
name: nominal
filter: false
model: none
