# The paper's nominal law: u_nom = Kp (q_d - q) + Kd (dq_d - dq) (n = 2), or with `gains` one
# list per state block for any order n: u_nom = sum_i K_i (q_d^(i-1) - x_i).
# reference, order, dtype and device come from the composed study (app/compose.py).
_target_: ptsf_torch.control.nominal.linear_feedback
kp: [50.0, 50.0]
kd: [25.0, 25.0]
gains: null        # or one list per state block [[K_1], ..., [K_n]] (overrides kp/kd)
