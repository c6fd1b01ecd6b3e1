# Unknown dynamics of the panda (robots/payload.py): an unmodelled 1 kg payload 5 cm beyond the
# grasp target and joint friction, as the acceleration they cause through the nominal inertia,
#   d(x) = M(q)^-1 [ -G_p(q) - F_v dq - F_c tanh(dq / v_c) ] + offset,  offset ~ U[-w, w]^7 per run.
# The payload's gravity torque reaches ~8 Nm on joints 2 and 4 (~4 rad/s^2); viscous friction
# on the big joints 1-4 (0.5-1 Nm s/rad) and Coulomb friction (0.2-0.5 Nm, smoothed over 0.05 rad/s)
# on all joints. d depends on q and dq: the GP input is the full state (data.input: state, 14-D).
model:
  _target_: ptsf_torch.dynamics.robots.payload.PayloadFrictionUncertainty
  robot: ${robot}
  payload_mass: 1.0
  payload_link: panda_grasptarget
  payload_com: [0.0, 0.0, 0.05]
  viscous: [1.0, 1.0, 0.5, 0.5, 0.0, 0.0, 0.0]
  coulomb: [0.5, 0.5, 0.3, 0.3, 0.2, 0.2, 0.2]
  coulomb_velocity: 0.05
offset_width: 0.1
