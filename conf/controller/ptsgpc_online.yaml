# Beyond the paper: PTSGPC whose GP also learns online during the rollout (learning/online.py):
# every `every` steps the acceleration residual at the step midpoint is a candidate point, added
# where the posterior std exceeds `min_std`, at most `budget` points per run (block-Cholesky
# appends, no refit). Add it with `+controller@controllers.ptsgpc_online=ptsgpc_online`.
_target_: ptsf_torch.control.controllers.ControllerSpec
name: ptsgpc_online
filter: true
model: gp
online:
  budget: 200
  every: 5
  min_std: 0.02
  target: residual   # residual (measured acceleration residual) | exact (simulator's d + noise)
