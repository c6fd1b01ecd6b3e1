# @package _global_
# Beyond the paper: a 7-DoF Franka Emika Panda (robot/panda.yaml: pybullet_data's URDF, fingers
# locked, Pinocchio dynamics) with its URDF torque limits in the QP (87 Nm joints 1-4, 12 Nm
# joints 5-7: robot.torque_limits=urdf) and an unmodelled 1 kg payload plus joint friction
# (uncertainty/panda.yaml; d depends on q and dq, so the GP input is the 14-D state). Barriers:
# - the URDF's joint limits shrunk by 0.2 rad;
# - link-6 frame (point 5) and grasp target (point 7) above a table plane z >= 0.2 m;
# - the grasp target outside a sphere of radius 0.18 m around (0.6, 0.36, 0.62).
# The reference q_d(t) = offset + A sin(t + phase) starts with the grasp target inside the sphere
# and stays inside it until ~1.2 s (window 1 [0, 1): get out); it then lowers the grasp target
# below the table (t > ~1.8 s) (window 2 [1, 4), checked up to the 3 s horizon: stay safe).
defaults:
  - override /robot: panda
  - override /uncertainty: panda
  - override /barrier: null

experiment_name: panda
runs: 100

barrier:
  _target_: ptsf_torch.safety.StackedBarrier
  parts:
    - _target_: ptsf_torch.safety.joint_limit_barrier
      _partial_: true
      margin: 0.2
    - _target_: ptsf_torch.safety.TaskSpaceBarrier
      _partial_: true
      points: [5, 7]
      planes: [[0.0, 0.0, 1.0, -0.2]]
      circles: []
    - _target_: ptsf_torch.safety.TaskSpaceBarrier
      _partial_: true
      points: [7]
      planes: []
      circles: [[0.6, 0.36, 0.62, 0.18]]

sim:
  dt: 0.004          # 750 control steps (as iiwa7: the time budget of 100 runs, README)
  horizon: 3.0

initial_state:
  spread: 0.1

reference:           # q_d,j = offset_j + amplitude_j sin(t + phase_j)
  amplitude: [0.5, 0.35, 0.3, 0.45, 0.3, 0.4, 0.5]
  frequency: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
  phase: [1.5707963267948966, -1.5707963267948966, 0.0, 1.5707963267948966, 0.0, 1.5707963267948966, 0.0]
  offset: [0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.8]

nominal:             # PD per joint (no gravity compensation): ~17-20 rad/s with diag M(q_d(0)),
  kp: [600.0, 600.0, 500.0, 500.0, 150.0, 150.0, 100.0]   # damping ratio ~0.8
  kd: [55.0, 60.0, 48.0, 46.0, 18.0, 17.0, 12.0]

data:                # 14-D input (q, dq): uniform samples around the task
  input: state
  num_points: 200
  sampling: uniform
  box: [[-0.7, 0.7], [-0.3, 0.9], [-0.5, 0.5], [-2.6, -1.3], [-0.5, 0.5], [1.7, 2.9], [0.1, 1.5],
        [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]
  noise_std: 0.01

kernel:
  lengthscale: 1.0   # initial value for the fit

gp:                  # per-output signal std and lengthscale from the marginal likelihood
  optimize: true
  optimizer: adam
  lr: 0.1
  iterations: 5

bound:
  test_points: 500
  check_points: 4096
