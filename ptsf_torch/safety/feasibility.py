"""Feasibility of the tightened QP (eq. 13) and gains that keep it feasible at window starts.

**Farkas certificate.** A u >= b (rows a_i, with input bounds stacked as rows) has no solution
iff there is y >= 0 with A^T y = 0 and b^T y > 0 (Farkas' lemma). :func:`farkas_certificate`
solves the LP

    max_y  b^T y   s.t.  A^T y = 0,  1^T y = 1,  y >= 0

per run: the constraints are infeasible iff the optimum is > 0, and the maximiser y is the
certificate (for an opposite pair a u >= b_1, -a u >= b_2 it is y = (1/2, 1/2): b_1 + b_2 > 0).

**Feasibility-aware gains** (n = 2, every manipulator). At a window start t0 (phi = 1,
phi' = dphi(0)) the last chain link of barrier i is affine in its first gain c_i := c_{1,i} for a
fixed c_2 (safety.chain):

    h*_{3,i}(u) = k0_i + c_i k1_i + a_i u,   k1_i = (phi' + c_2 phi^2) h_i + phi dh_i/dt

so "the tightened QP is feasible" is linear in (u, c). :func:`feasible_gains` solves the LP

    min_{u, c}  sum_i c_i / c_low,i
    s.t.        a_i u + k1_i c_i >= -k0_i + rho ||a_i||     (every barrier row)
                c_low <= c <= c_high,  u_min <= u <= u_max

per run: c_low is Theorem 1's gain (c_i > max{0, -dh_i/h_i}, GainPolicy), so any solution keeps
the theorem's condition, raises only the gains that must rise (typically the barrier opposite the
one the state sits on: its link is relaxed by a larger c, since k1 > 0 far inside its set), and
leaves a margin rho (input units, per normalised row) so that the QP stays feasible over the first
steps while phi and the state move. Without such gains the rule's gains are kept and the Farkas
certificate of the tightened QP at those gains is returned.

The LPs run on the CPU with SciPy's HiGHS (only at window starts: two LPs of ~d_h + m variables
per run and window).
"""

from __future__ import annotations

import numpy as np
import torch

from ptsf_torch.core.settings import FARKAS_TOL

__all__ = ["farkas_certificate", "feasible_gains", "stack_bounds"]


def stack_bounds(
    A: torch.Tensor,
    b: torch.Tensor,
    u_min: torch.Tensor | None = None,
    u_max: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``A (R, k, m)``, ``b (R, k)`` with the input bounds appended as rows (u >= u_min, -u >=
    -u_max): ``(R, k + k_box, m)``, ``(R, k + k_box)``."""
    R, _, m = A.shape
    rows, rhs = [A], [b]
    eye = torch.eye(m, dtype=A.dtype, device=A.device).expand(R, m, m)
    if u_min is not None:
        rows.append(eye)
        rhs.append(u_min.to(b).expand(R, m))
    if u_max is not None:
        rows.append(-eye)
        rhs.append(-u_max.to(b).expand(R, m))
    return torch.cat(rows, 1), torch.cat(rhs, 1)


def farkas_certificate(A: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(feasible ``(R,)``, y ``(R, k)``) for the systems A u >= b with ``A (R, k, m)``,
    ``b (R, k)`` (module docstring). y is zero for feasible runs; for an infeasible run y >= 0,
    sum y = 1, A^T y = 0 and b^T y > 0 (up to the LP's accuracy). Rows are scaled to unit norm
    first (the same set), so the certificate refers to the normalised rows."""
    scale = A.norm(dim=-1).clamp_min(1e-300)
    An, bn = (A / scale.unsqueeze(-1)).detach().cpu().numpy(), (b / scale).detach().cpu().numpy()
    R, k, m = An.shape
    feasible = np.ones(R, dtype=bool)
    y = np.zeros((R, k))
    for r in range(R):
        A_eq = np.vstack([An[r].T, np.ones((1, k))])
        b_eq = np.concatenate([np.zeros(m), [1.0]])
        from scipy.optimize import linprog  # on first use: importing the package stays light

        res = linprog(-bn[r], A_eq=A_eq, b_eq=b_eq, bounds=[(0, None)] * k, method="highs")
        if res.status == 0 and -res.fun > FARKAS_TOL:
            feasible[r] = False
            y[r] = res.x
    return torch.as_tensor(feasible, device=A.device), torch.as_tensor(y).to(b)


def feasible_gains(
    A: torch.Tensor,
    k0: torch.Tensor,
    k1: torch.Tensor,
    c_low: torch.Tensor,
    c_high: float,
    *,
    margin: float = 0.0,
    link_margin: float = 0.0,
    u_min: torch.Tensor | None = None,
    u_max: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gains ``c (R, d_h)`` in [c_low, c_high] for which a_i u + k0_i + c_i k1_i >= rho ||a_i|| +
    nu has a solution u within the input bounds (module docstring; ``margin`` = rho,
    ``link_margin`` = nu, the sampled-data margin the QP adds, safety.sampled_data), with
    ``A (R, d_h, m)``,
    ``k0, k1, c_low (R, d_h)``. Returns (c, feasible ``(R,)``, certificate ``(R, d_h + k_box)``):
    where no such gains exist, c = c_low and the certificate is the Farkas vector of the QP at
    c_low (zero elsewhere)."""
    R, dh, m = A.shape
    norms = A.norm(dim=-1)
    An = A.detach().cpu().numpy()
    K0, K1 = k0.detach().cpu().numpy(), k1.detach().cpu().numpy()
    lo = c_low.detach().cpu().numpy()
    rho = margin * norms.detach().cpu().numpy() + link_margin
    ub = [
        (None if u_min is None else float(u_min[i]), None if u_max is None else float(u_max[i]))
        for i in range(m)
    ]
    c = lo.copy()
    feasible = np.ones(R, dtype=bool)
    for r in range(R):
        # variables z = (u, c); constraints -a_i u - k1_i c_i <= k0_i - rho_i
        A_ub = np.hstack([-An[r], -np.diag(K1[r])])
        b_ub = K0[r] - rho[r]
        cost = np.concatenate([np.zeros(m), 1.0 / np.maximum(lo[r], 1e-12)])
        bounds = ub + [(float(lo[r, i]), max(float(c_high), float(lo[r, i]))) for i in range(dh)]
        from scipy.optimize import linprog

        res = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
        if res.status == 0:
            c[r] = np.maximum(res.x[m:], lo[r])
        else:
            feasible[r] = False
    c_t = torch.as_tensor(c).to(c_low)
    cert = torch.zeros(R, dh + (0 if u_min is None else m) + (0 if u_max is None else m)).to(k0)
    bad = ~feasible
    if bad.any():
        idx = torch.as_tensor(np.nonzero(bad)[0], device=A.device)
        rhs = link_margin - (k0[idx] + c_low[idx] * k1[idx])
        Ab, bb = stack_bounds(A[idx], rhs, u_min, u_max)
        _, y = farkas_certificate(Ab, bb)
        cert[idx] = y
    return c_t, torch.as_tensor(feasible, device=A.device), cert
