# @package _global_
# experiment/panda (barriers, reference, nominal PD, windows) with MuJoCo as the true plant
# (uncertainty/panda_mujoco: damping, friction loss, armature, a 1 kg payload) and the GP learned
# from logs MuJoCo wrote: first `python -m ptsf_torch.collect +experiment=panda_mujoco` (writes
# logs/panda_mujoco/*.npz), then `python -m ptsf_torch.train +experiment=panda_mujoco`.
# The between-samples re-check uses MuJoCo's own substep states (metrics.fine_substeps = sim.dt /
# timestep = 4).
defaults:
  - panda
  - override /uncertainty: panda_mujoco
  - _self_

experiment_name: panda_mujoco
# runs: 100 (from the base experiment): 170 s on the 2-core machine with figures; the runs share
# one data set, so one GP is fitted and checked for all (docs/guides/mujoco.md)

metrics:
  fine_substeps: 4

data:
  noise_std: null             # estimated from the logs (dq noise x the filter's gain)
  acceleration:
    window: 11                 # 44 ms at 250 Hz: the bias of a longer window (fast wrist
                               # motions, ZOH torque steps) exceeds its noise (docs/guides/mujoco.md)
  source: logs                 # learning/logs.py: (x, d) pairs from the collected logs
  path: logs/panda_mujoco      # collect.output_dir of the collect command

uncertainty:
  offset_width: 0.0          # one robot, one logged d (data.source=logs requires it)
