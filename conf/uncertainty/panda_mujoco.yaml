# The panda's true plant is MuJoCo (ptsf_torch/sim/mujoco_plant.py), built from the same URDF as
# the nominal Pinocchio model (fingers locked, visuals/collisions stripped, gravity and joint
# order matched, MuJoCo's joint limits off) plus effects the nominal model lacks:
# - joint damping b [N m s/rad] (qfrc = -b dq) and friction loss [N m] (MuJoCo's dry friction);
# - armature [kg m^2] (rotor inertia on M's diagonal; diag M(q_d(0)) = 2.3, 3.6, 2.2, 1.7, 0.81,
#   0.74, 0.60: ~1% of it);
# - a 1 kg point payload 5 cm beyond the grasp target;
# - delay: control steps between command and applied torque (0 here).
# d(x) = qacc_MuJoCo(x, C + G) (the acceleration at the torque that holds the nominal model
# still); armature, payload and friction loss make the true d depend on u too: metrics.json
# plant.misspecification measures it. One d for every run: offset_width 0.
model:
  _target_: ptsf_torch.sim.mujoco_plant.MujocoUncertainty
  robot: ${robot}
  timestep: 0.001      # MuJoCo's own step [s]; sim.dt must be a multiple (0.004 / 0.001 = 4)
  integrator: RK4      # RK4 | Euler | implicit | implicitfast
  joint_limits: false  # true: MuJoCo's joint-limit constraints (the nominal model has none)
  effects:
    damping: [1.0, 1.0, 0.5, 0.5, 0.2, 0.2, 0.1]
    frictionloss: [0.3, 0.3, 0.2, 0.2, 0.1, 0.1, 0.05]
    armature: [0.02, 0.02, 0.02, 0.02, 0.005, 0.005, 0.005]
    payload_mass: 1.0
    payload_com: [0.0, 0.0, 0.05]
    payload_link: panda_grasptarget
    delay: 0
offset_width: 0.0
