# @package _global_
# Beyond the paper: a 7-DoF KUKA iiwa (robot/iiwa7.yaml, URDF from pybullet_data) with the
# URDF's joint limits shrunk by 0.25 rad plus task-space barriers (gravity along -z):
# - wrist (point 5) and flange (point 6) above a table plane z >= 0.3 m;
# - the flange outside a sphere of radius 0.25 m around (0.57, 0.32, 0.52).
# The reference q_d(t) = offset + A sin(t + phase) starts with the flange inside the sphere (all
# runs, after the initial spread) and stays inside it until ~1.4 s; the nominal PD is still
# inside at t = 1 (window 1 [0, 1): get out). Then it lowers the flange below the table
# (t > ~1.4 s) and drives q4 past its shrunk limit -1.84 (t > ~2.5 s) (window 2 [1, 4), checked
# up to the 3 s horizon: stay safe).
# Sizes for 100 runs on the 2-core machine: Pinocchio dynamics (robot/iiwa7.yaml),
# control period 4 ms (750 steps over the 3 s horizon), 200 GP points, 5 Adam steps of the
# marginal likelihood. Where the time goes, what was measured and the PTSf rates: README
# ("Real robots at scale").
defaults:
  - override /robot: iiwa7
  - override /uncertainty: iiwa7
  - override /barrier: null

experiment_name: iiwa7
robot:
  torque_limits: urdf  # the QP's input box: +-300 Nm per joint (the URDF's <limit effort>)
runs: 100            # Pinocchio dynamics (~0.4 ms per batched M, C, G at R = 100), 17 barrier rows

barrier:
  _target_: ptsf_torch.safety.StackedBarrier
  parts:
    - _target_: ptsf_torch.safety.joint_limit_barrier
      _partial_: true
      margin: 0.25
    - _target_: ptsf_torch.safety.TaskSpaceBarrier
      _partial_: true
      points: [5, 6]
      planes: [[0.0, 0.0, 1.0, -0.3]]
      circles: []
    - _target_: ptsf_torch.safety.TaskSpaceBarrier
      _partial_: true
      points: [6]
      planes: []
      circles: [[0.57, 0.32, 0.52, 0.25]]

sim:
  dt: 0.004          # 750 control steps; the QP (~36 ms per step at R = 100) dominates the
  horizon: 3.0       # rollouts, then the barrier chain (closed-form kinematics, ~10 ms)

initial_state:
  spread: 0.1

reference:           # q_d,j = offset_j + amplitude_j sin(t + phase_j)
  amplitude: [0.5, 0.35, 0.3, 0.45, 0.3, 0.4, 0.5]
  frequency: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
  phase: [1.5707963267948966, -1.5707963267948966, 0.0, 1.5707963267948966, 0.0, 1.5707963267948966, 0.0]
  offset: [0.0, 0.95, 0.0, -1.5, 0.0, 0.9, 0.0]

nominal:             # PD per joint (no gravity compensation): natural frequencies 18-32 rad/s,
  kp: [600.0, 1000.0, 150.0, 400.0, 10.0, 8.0, 1.0]     # damping ratios 0.7-0.9 with diag M
  kd: [50.0, 80.0, 12.0, 22.0, 0.6, 0.5, 0.05]

data:                # 7-D input: uniform samples (a grid would need k^7 points) around the task
  num_points: 200    # the fit grows with N (~4 s per Adam step at N = 200, R = 100); the bound's
  sampling: uniform  # L_d is one closed-form kernel pass over 1024 + N points per run
  box: [[-0.8, 0.8], [0.3, 1.6], [-0.6, 0.6], [-2.2, -0.8], [-0.6, 0.6], [0.2, 1.6], [-0.8, 0.8]]
  # per-joint measurement noise, ~0.2% of each joint's d (the wrist's d is ~1000x smaller than
  # the shoulder's; one noise level would bury it and the fitted signal std collapses to 0)
  noise_std: [0.01, 0.01, 0.005, 0.005, 0.0005, 0.0005, 0.0001]

kernel:
  lengthscale: 0.8   # initial value for the fit

gp:                  # per-output signal std and lengthscale from the marginal likelihood: the
  optimize: true     # outputs differ by three orders of magnitude (joint 2 vs joint 7)
  optimizer: adam    # lbfgs: up to 20 evaluations per step (10 steps took > 5 min at R = 100)
  lr: 0.1
  iterations: 5

bound:
  test_points: 500
  check_points: 4096 # uniform bound check (Sobol points for d_in = 7): 65536 took minutes at R = 100
