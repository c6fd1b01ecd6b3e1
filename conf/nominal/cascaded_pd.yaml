# u_nom = Kp e + Kv (Kp e - dq), e = q_d - q: a velocity loop around the position loop, no dq_d
# feedforward (n = 2). Select with `nominal=cascaded_pd`.
_target_: ptsf_torch.control.nominal.CascadedPD
kp: [2.0, 2.0]
kv: [25.0, 25.0]
