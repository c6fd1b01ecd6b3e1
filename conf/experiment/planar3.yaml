# @package _global_
# Beyond the paper: the three-link planar arm (robots/assets/planar3.urdf, URDFArm) with
# task-space barriers from forward kinematics (barrier/planar3_task.yaml). Only what differs from
# config.yaml is set here.
#
# The reference sweeps the tip through the obstacle disc during [0, 1.6] s (it starts inside it)
# and below the floor line after t ~ 2.1 s; x(0) = [q_d(0) - U[0, 0.1]^3, 0] starts with the tip
# inside the disc in ~80% of the runs (0.1 rad per joint already moves the tip by up to ~0.4 m). Window 1 [0, 1): bring the arm out of the obstacle; window 2 [1, 4) (checked
# up to the 3 s horizon): keep it out of the obstacle and above the floor while the reference
# goes through both.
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
  spread: 0.1

reference:
  amplitude: [0.6, 0.6, 0.8]
  frequency: [1.0, 1.0, 1.0]
  phase: [1.5707963267948966, 0.0, -1.5707963267948966]
  offset: [0.0, 0.3, 0.3]

nominal:             # PD per joint, scaled with the joint inertias (no gravity compensation)
  kp: [120.0, 60.0, 15.0]
  kd: [25.0, 12.0, 2.0]

data:
  num_points: 729    # 9 x 9 x 9 grid, spacing 0.4 rad (the paper: 0.43 rad for lengthscale 0.4)
  box: [[-1.6, 1.6], [-1.2, 2.0], [-1.2, 2.0]]

bound:
  test_points: 1000
