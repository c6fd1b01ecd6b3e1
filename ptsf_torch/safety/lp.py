"""Small linear programs solved exactly by the simplex method, in TorchScript.

The gain LP of the ``feasible`` policy (safety.feasibility) has d_h + 2 m variables and about
d_h + 2 m rows per run: a dense two-phase tableau simplex with Bland's rule solves it in a few
pivots, in float64, to a vertex (exact up to round-off, no solver tolerance beyond the pivot
threshold). The same scripted functions run in the library (``feasible_gains``) and inside the
exported controller (control.export), so both choose the same gains from the same data.

:func:`simplex` solves

    min_x  cost^T x   s.t.  G x <= h,  x >= 0

and returns ``(x, status)`` with status 0 (optimal), 1 (infeasible), 2 (unbounded) or 3
(iteration limit). Every row of ``[G | h]`` is scaled to unit max-norm first (the same set), so
``tol`` (the pivot, reduced-cost and phase-1 feasibility threshold, default 1e-11) is relative
to the row's largest coefficient.

Bland's rule (the entering column is the first with a negative reduced cost, the leaving row the
first of the minimal ratios by basic-variable index) cannot cycle, so the iteration limit is a
guard only.
"""

from __future__ import annotations

import torch

__all__ = ["simplex"]


@torch.jit.script
def _pivot(T: torch.Tensor, row: int, col: int) -> torch.Tensor:
    """The tableau ``T`` after pivoting on ``(row, col)`` (row ``row`` scaled to 1 in ``col``)."""
    T = T.clone()
    T[row] = T[row] / T[row, col]
    factor = T[:, col].clone()
    factor[row] = 0.0
    return T - factor.unsqueeze(1) * T[row].unsqueeze(0)


@torch.jit.script
def _iterate(
    T: torch.Tensor, basis: list[int], cost: torch.Tensor, allowed: int, tol: float, max_iter: int
) -> tuple[torch.Tensor, list[int], int]:
    """Minimise ``cost`` (over the first ``allowed`` columns) from the feasible basis ``basis``
    of the tableau ``T`` ``(k, cols + 1)`` (last column: the basic values). Status 0 optimal,
    2 unbounded, 3 iteration limit."""
    k = T.shape[0]
    for _ in range(max_iter):
        cb = cost[torch.tensor(basis, dtype=torch.long)]
        reduced = cost[:allowed] - cb @ T[:, :allowed]
        entering = -1
        for j in range(allowed):
            if float(reduced[j]) < -tol:
                entering = j
                break
        if entering < 0:
            return T, basis, 0
        leave = -1
        best = 0.0
        for i in range(k):
            a = float(T[i, entering])
            if a > tol:
                ratio = float(T[i, -1]) / a
                if leave < 0 or ratio < best or (ratio == best and basis[i] < basis[leave]):
                    leave, best = i, ratio
        if leave < 0:
            return T, basis, 2
        T = _pivot(T, leave, entering)
        basis[leave] = entering
    return T, basis, 3


@torch.jit.script
def simplex(
    cost: torch.Tensor, G: torch.Tensor, h: torch.Tensor, tol: float = 1e-11, max_iter: int = 500
) -> tuple[torch.Tensor, int]:
    """``(x (n,), status)`` of min cost^T x s.t. G x <= h, x >= 0, for ``cost (n,)``, ``G (k, n)``,
    ``h (k,)`` float64 (module docstring). x is zero unless status is 0."""
    k, n = G.shape[0], G.shape[1]
    scale = torch.cat([G, h.unsqueeze(1)], 1).abs().amax(1).clamp_min(1e-300)
    G, h = G / scale.unsqueeze(1), h / scale
    sign = torch.where(h < 0, -torch.ones_like(h), torch.ones_like(h))
    needs: list[int] = []
    for i in range(k):
        if float(h[i]) < 0:
            needs.append(i)
    # columns: x (n), slacks (k), artificials (one per row with h < 0); then the values
    T = torch.zeros(k, n + k + len(needs) + 1, dtype=G.dtype)
    T[:, :n] = G * sign.unsqueeze(1)
    T[:, n : n + k] = torch.diag(sign)
    T[:, -1] = h * sign
    basis = [n + i for i in range(k)]
    for a, i in enumerate(needs):
        T[i, n + k + a] = 1.0
        basis[i] = n + k + a
    total = n + k + len(needs)
    if len(needs) > 0:
        phase1 = torch.zeros(total, dtype=G.dtype)
        phase1[n + k :] = 1.0
        T, basis, status = _iterate(T, basis, phase1, total, tol, max_iter)
        if status != 0 or float(T[:, -1][torch.tensor(basis) >= n + k].sum()) > tol:
            return torch.zeros(n, dtype=G.dtype), 1 if status == 0 else status
        for i in range(k):  # basic artificials at 0: pivot them out where a column allows
            if basis[i] >= n + k:
                for j in range(n + k):
                    if abs(float(T[i, j])) > tol:
                        T = _pivot(T, i, j)
                        basis[i] = j
                        break
    full = torch.zeros(total, dtype=G.dtype)
    full[:n] = cost
    T, basis, status = _iterate(T, basis, full, n + k, tol, max_iter)
    x = torch.zeros(total, dtype=G.dtype)
    if status != 0:
        return x[:n], status
    for i in range(k):
        x[basis[i]] = T[i, -1]
    return x[:n], 0
