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

so "the tightened QP is feasible" is linear in (u, c). Per run, with rho_i = rho ||a_i|| + nu
(rho: ``feasibility_margin``, input units per normalised row; nu: the sampled-data constant the
QP adds), :func:`feasible_gains` keeps c = c_low (Theorem 1's gains, GainPolicy) **exactly**
where the QP at c_low already has a solution u with a_i u + k0_i + c_low,i k1_i >= rho_i (a
phase-1 LP), and only where it has not (infeasible, or feasible with less than that margin)
solves

    min_{u, c}  sum_i c_i / c_low,i
    s.t.        a_i u + k1_i c_i >= -k0_i + rho_i     (every barrier row)
                c_low <= c <= c_high,  u_min <= u <= u_max

so any solution keeps the theorem's condition (c >= c_low), raises a gain only where needed
(typically the barrier opposite the one the state sits on: its link is relaxed by a larger c,
since k1 > 0 far inside its set), and leaves the margin rho so that the QP stays feasible over
the first steps while phi and the state move. What it gives is feasibility **at the window
start (t0, x(t0))** with that margin, not for all x and t in the window, which Theorem 1
assumes: the study's certified rate checks feasibility along the run. With the default rho =
1 N m the rule's gains of the two-link experiment lack the margin at every window start
(measured: every run raised, at both starts), so the policy raises c_1 there. Without such
gains the rule's gains are kept and the Farkas certificate of the tightened QP at those gains
is returned.

The LPs (d_h + 2 m variables) are solved exactly by the simplex of safety.lp (TorchScript, two
phases, Bland's rule), in :func:`raise_gains`, which the exported controller (control.export)
calls too: the study's and the artefact's gains are one computation. The Farkas certificate
(a diagnostic for infeasible runs and the feasibility tool) uses SciPy's HiGHS.
"""

from __future__ import annotations

import numpy as np
import torch

from ptsf_torch.core.settings import FARKAS_TOL
from ptsf_torch.safety.lp import simplex

__all__ = ["farkas_certificate", "feasible_gains", "raise_gains", "stack_bounds"]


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


@torch.jit.script
def _gain_lp(
    a: torch.Tensor,
    rhs: torch.Tensor,
    k1: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    u_min: torch.Tensor | None,
    u_max: torch.Tensor | None,
    raise_gains: bool,
) -> tuple[torch.Tensor, int]:
    """One run's LP in z = (p, q, d) >= 0, u = p - q, c = lo + d (module docstring):
    -a_i u - k1_i d_i <= rhs_i, d <= hi - lo, the input bounds; min sum d_i / lo_i. Without
    ``raise_gains`` d is absent (the feasibility of the QP at c = lo). ``(d (d_h,), status)``."""
    dh, m = a.shape[0], a.shape[1]
    nd = dh if raise_gains else 0
    rows = [torch.cat([-a, a, -torch.diag(k1)[:, :nd]], 1)]
    rhs_all = [rhs]
    if raise_gains:
        rows.append(
            torch.cat([torch.zeros(dh, 2 * m, dtype=a.dtype), torch.eye(dh, dtype=a.dtype)], 1)
        )
        rhs_all.append(hi - lo)
    eye = torch.eye(m, dtype=a.dtype)
    box = torch.cat([eye, -eye, torch.zeros(m, nd, dtype=a.dtype)], 1)
    if u_max is not None:
        rows.append(box)
        rhs_all.append(u_max)
    if u_min is not None:
        rows.append(-box)
        rhs_all.append(-u_min)
    cost = torch.cat([torch.zeros(2 * m, dtype=a.dtype), 1.0 / lo.clamp_min(1e-12)[:nd]])
    z, status = simplex(cost, torch.cat(rows, 0), torch.cat(rhs_all, 0), 1e-11, 500)
    return z[2 * m :], status


@torch.jit.script
def raise_gains(
    A: torch.Tensor,
    k0: torch.Tensor,
    k1: torch.Tensor,
    c_low: torch.Tensor,
    c_high: float,
    margin: float,
    link_margin: float,
    u_min: torch.Tensor | None,
    u_max: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``feasible`` policy's gains ``c (R, d_h)`` and ``feasible (R,)`` (module docstring)
    for ``A (R, d_h, m)``, ``k0, k1, c_low (R, d_h)``: per run, c = c_low exactly where the
    QP at c_low has a solution with every row's margin rho_i = ``margin`` ||a_i|| +
    ``link_margin``; else the LP's minimal raise; c = c_low
    and feasible False where no gains in [c_low, max(c_high, c_low)] give one, or where an
    input is not finite. The library (:func:`feasible_gains`) and the exported controller
    both call this function."""
    rho = margin * torch.linalg.vector_norm(A, 2.0, [-1]) + link_margin
    c = c_low.clone()
    feasible = torch.ones(A.shape[0], dtype=torch.bool)
    finite = torch.isfinite(A).flatten(1).all(1) & torch.isfinite(
        torch.cat([k0, k1, c_low, rho], 1)
    ).all(1)
    for r in range(A.shape[0]):
        if not bool(finite[r]):
            feasible[r] = False
            continue
        lo = c_low[r]
        hi = lo.clamp_min(c_high)
        rhs = k0[r] + k1[r] * lo - rho[r]
        _, status = _gain_lp(A[r], rhs, k1[r], lo, hi, u_min, u_max, False)
        if status == 0:
            continue
        d, status = _gain_lp(A[r], rhs, k1[r], lo, hi, u_min, u_max, True)
        if status == 0:
            c[r] = torch.minimum(lo + d.clamp_min(0.0), hi)
        else:
            feasible[r] = False
    return c, feasible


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
    ``A (R, d_h, m)``, ``k0, k1, c_low (R, d_h)``: c = c_low where c_low already does (no gain
    is raised), else the least raise (:func:`raise_gains`, exact simplex). Returns (c, feasible
    ``(R,)``, certificate ``(R, d_h + k_box)``): where no such gains exist, c = c_low and the
    certificate is the Farkas vector of the QP at c_low (zero elsewhere, and for a run with
    non-finite data: c = c_low, feasible False)."""
    R, dh, m = A.shape
    cpu = torch.device("cpu")
    bounds = [None if v is None else v.detach().to(cpu, torch.float64) for v in (u_min, u_max)]
    c, feasible = raise_gains(
        *(v.detach().to(cpu, torch.float64) for v in (A, k0, k1, c_low)),
        float(c_high),
        float(margin),
        float(link_margin),
        *bounds,
    )
    feasible = feasible.to(A.device)
    cert = torch.zeros(R, dh + (0 if u_min is None else m) + (0 if u_max is None else m)).to(k0)
    data = torch.cat([A.flatten(1), k0, k1, c_low], 1)
    bad = ~feasible & torch.isfinite(data).all(1)  # a certificate needs finite data
    if bad.any():
        idx = torch.nonzero(bad).squeeze(1)
        rhs = link_margin - (k0[idx] + c_low[idx] * k1[idx])
        Ab, bb = stack_bounds(A[idx], rhs, u_min, u_max)
        _, y = farkas_certificate(Ab, bb)
        cert[idx] = y
    return c.to(c_low), feasible, cert
