# @package _global_
# experiment/iiwa7 with MuJoCo as the true plant (uncertainty/iiwa7_mujoco) and the GP learned
# from MuJoCo's logs (`python -m ptsf_torch.collect +experiment=iiwa7_mujoco` first). The
# MuJoCo d depends on dq (damping, friction): the GP input is the 14-D state.
defaults:
  - iiwa7
  - override /uncertainty: iiwa7_mujoco
  - _self_

experiment_name: iiwa7_mujoco
# runs: 100 (from the base experiment): 169 s on the 2-core machine with figures; the runs share
# one data set, so one GP is fitted and checked for all (docs/guides/mujoco.md)

metrics:
  fine_substeps: 4

data:
  noise_std: null             # estimated from the logs (dq noise x the filter's gain)
  acceleration:
    window: 11                 # 44 ms at 250 Hz: the bias of a longer window (fast wrist
                               # motions, ZOH torque steps) exceeds its noise (docs/guides/mujoco.md)
  input: state
  box: [[-0.8, 0.8], [0.3, 1.6], [-0.6, 0.6], [-2.2, -0.8], [-0.6, 0.6], [0.2, 1.6], [-0.8, 0.8],
        [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]
  source: logs
  path: logs/iiwa7_mujoco

uncertainty:
  offset_width: 0.0          # one robot, one logged d (data.source=logs requires it)

health:
  # the logs-learned GP fails the uniform check against d(x) (docs/guides/mujoco.md: the payload
  # doubles the wrist's inertia, so d depends on u); the study runs and marks the failed checks
  on_failure: warn
