# @package _global_
# Beyond the paper: the barrier chain at order n = 3. The paper's experiment (safe set, reference,
# uncertainty family, GP data, windows) on a chain of three integrators with two-dimensional
# blocks, x = [x_1, x_2, x_3] in R^6, x_1''' = u + d(x_1) (d: the paper's, now acting on the jerk).
# The chain h_1 .. h_4 is built by nested autograd (safety/chain.py, generic path): gains c_1, c_2
# are chosen per window from Theorem 1, c_3 = safety.gains.c_last.
#
# Safe set: the paper's two upper half-planes q1 <= pi/2, q1 + q2 <= pi/2 (barrier/paper_upper.yaml;
# x(0) violates q1 <= pi/2, the reference leaves the set during window 2). With the paper's four
# rows (barrier=paper_joint) the rows come in opposite pairs, and at the start of window 2 the
# order-3 constraint pairs A u >= b, -A u >= b' (per-barrier gains from Theorem 1, phi(t0) = 1)
# have b + b' > 0: the QP is infeasible for every model, the oracle included (measured, 20 runs:
# PTSf window 2 = 0.05 ptsc, 0.00 ptsgpc, 0.00 oracle, every run infeasible from t = 1 s on). That
# is a limitation of the method with opposite constraints at n = 3, not of the learning.
# Measured with this file (100 runs, ~2 min): PTSf 1.00 / 1.00 for ptsc, ptsgpc and oracle, 0 / 0
# nominal; the order-3 blow-up makes the jerk input large (max |u| ~4e5 near the phi cap).
defaults:
  - override /robot: null
  - override /barrier: paper_upper

experiment_name: integrator3
safety:
  gains:
    kind: theorem1   # the feasibility-aware policy is for order n = 2 (safety/feasibility.py)

robot:
  _target_: ptsf_torch.dynamics.systems.IntegratorChain
  order: 3
  block_dim: 2

nominal:             # u_nom = K_1 (q_d - x_1) + K_2 (q_d' - x_2) + K_3 (q_d'' - x_3)
  gains:             # characteristic polynomial (s + 5)^3 per axis
    - [125.0, 125.0]
    - [75.0, 75.0]
    - [15.0, 15.0]
