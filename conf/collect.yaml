# `python -m ptsf_torch.collect +experiment=panda_mujoco`: excitation logs from an experiment's
# MuJoCo plant (ptsf_torch/app/collect.py: multisine around the reference, a gravity-compensated
# PD tracker with torques clipped to the URDF effort limits, one .npz per trajectory). The same
# composition as ptsf_torch.train (config.yaml plus +experiment=...) with this section on top.
defaults:
  - config
  - _self_

collect:
  output_dir: logs/${experiment_name}   # relative to the directory the command is started in
  name: traj               # files <name>_<j>.npz, j = 0 .. trajectories - 1
  trajectories: 8          # excitation trajectories (MuJoCo runs them as one batch)
  duration: 3.0            # [s] per trajectory
  dt: null                 # control (and log) period [s]; null: sim.dt
  frequencies: [0.2, 0.45, 0.9, 1.7]   # multisine frequencies [Hz]
  amplitude: 0.3           # [rad] per joint (a number or one per joint), split over the sines
  limit_margin: 0.1        # [rad] the excitation stays this far inside the URDF joint limits
  kp: null                 # PD gains of the tracker; null: the experiment's nominal.kp / kd
  kd: null
  noise_std:               # Gaussian measurement noise on the logged states (not on the loop's)
    q: 1.0e-4              # [rad]
    dq: 1.0e-3             # [rad/s]
