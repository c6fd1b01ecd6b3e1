# The iiwa's true plant is MuJoCo (ptsf_torch/sim/mujoco_plant.py; as uncertainty/panda_mujoco:
# the same URDF as the nominal Pinocchio model). The URDF's <dynamics damping="0.5"> (which
# Pinocchio ignores) is replaced by effects.damping. Effects scaled per joint with the arm's
# inertia (diag M ~ 1.8, 2.6, 0.5, 0.5, 0.013, 0.009, 0.001 kg m^2 at the reference's start),
# so that each joint's unmodelled acceleration is a few rad/s^2:
model:
  _target_: ptsf_torch.sim.mujoco_plant.MujocoUncertainty
  robot: ${robot}
  timestep: 0.001      # sim.dt = 0.004: 4 MuJoCo RK4 steps per control period
  integrator: RK4
  joint_limits: false
  effects:
    damping: [0.5, 0.5, 0.1, 0.1, 0.003, 0.002, 0.0003]
    frictionloss: [0.3, 0.3, 0.1, 0.1, 0.003, 0.002, 0.0003]
    armature: [0.02, 0.02, 0.005, 0.005, 0.0001, 0.0001, 0.00001]
    payload_mass: 1.0
    payload_com: [0.0, 0.0, 0.05]
    payload_link: null  # null: the last moving link (lbr_iiwa_link_7, the flange)
    delay: 0
offset_width: 0.0
