# @package _global_
# Beyond the paper: the three-link planar arm (robots/assets/planar3.urdf, URDFArm) with
# task-space barriers from forward kinematics (barrier/planar3_task.yaml). Only what differs from
# config.yaml is set here.
#
# The reference q_d(t) = offset + A cos(t) (zero velocity at t = 0) swings the arm from a pose
# with the tip inside the obstacle disc (for t < ~1.2 s) down to a pose below the floor line
# (tip from t ~ 2.1 s, elbow and wrist later). x(0) = [q_d(0) - U[0, 0.2]^3, 0] starts with the tip
# inside the disc in ~98% of the runs. Window 1 [0, 1): bring the arm out of the obstacle (the
# nominal PD is inside it at t = 1); window 2 [1, 4) (checked up to the 3 s horizon): keep it out
# of the obstacle and above the floor while the reference goes below the floor.
# Measured (seed 0, 20 runs, ~4-5 min on 2 shared cores): PTSf w1 / w2 = 0.00 / 0.00 nominal,
# 1.00 / 0.30 ptsc (the unmodelled d pushes the tip back into the disc), 1.00 / 1.00 ptsgpc and
# oracle; QP infeasible (slack) in the first ~15 steps, where the tip starts near the disc centre
# (the gradient of ||p - c||^2 - r^2 vanishes there), and for ptsgpc at the window-2 start.
defaults:
  - override /robot: planar3
  - override /uncertainty: planar3
  - override /barrier: planar3_task

experiment_name: planar3
runs: 20             # URDFArm is slow (~5 ms per f_and_g call): see sim.dt

sim:
  dt: 0.002          # control period [s]; 1500 steps over the horizon
  horizon: 3.0

initial_state:
  spread: 0.2

reference:           # q_d = [0.6 cos t, 0.5 + 0.1 cos t, -0.1 - 0.3 cos t]
  amplitude: [0.6, 0.1, 0.3]
  frequency: [1.0, 1.0, 1.0]
  phase: [1.5707963267948966, 1.5707963267948966, -1.5707963267948966]
  offset: [0.0, 0.5, -0.1]

nominal:             # PD per joint, scaled with the joint inertias (no gravity compensation)
  kp: [300.0, 150.0, 30.0]
  kd: [40.0, 18.0, 2.5]

data:
  num_points: 729    # 9 x 9 x 9 grid, spacing 0.4 rad (the paper: 0.43 rad for lengthscale 0.4)
  box: [[-1.6, 1.6], [-1.2, 2.0], [-1.2, 2.0]]

bound:
  test_points: 1000
