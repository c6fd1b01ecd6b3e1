"""Exact small QPs by active-set enumeration, in pure tensor ops (no solver; one host check per
call decides whether any problem needs the relaxation, none with ``branch_free=True``).

The hard filter QP (paper eq. 13) on row-normalised barrier rows plus the input-bound rows,

    min_u ||u - u0||^2   s.t.  G u >= h,     G (r, m) = [A_n; I; -I],  h = [b_n; u_min; -u_max],

is strictly convex, so its KKT point is unique. By Caratheodory's theorem for cones the optimal
multiplier can be carried by a *linearly independent* set S of active rows, |S| <= m. For every
such candidate S (all subsets of size 0..m, e.g. 1 + 8 + 28 = 37 for m = 2 and 8 rows) the KKT
system is solved in closed form, batched,

    (G_S G_S^T) lambda_S = h_S - G_S u0,     u_S = u0 + G_S^T lambda_S,

and the candidate is *certified* when it is primal feasible and dual feasible within the
tolerances of the reference path (safety.filter): ``G u_S - h >= -QP_FEASIBILITY_TOL (1 + |h|)``
and ``lambda_S >= -QP_MULTIPLIER_TOL (1 + max |lambda_S|)``. Candidates with a singular Gram
matrix (``sin^2`` of the angle between a row and the span of the others below
``QP_ENUMERATE_SINGULAR_TOL``) are skipped. Among the candidates the one with the smallest KKT
violation (in units of those tolerances) is chosen, ties to the first in the order
(smallest sets first, then lexicographic): an exact KKT point scores 0, so the unique optimum is
picked even where a near-optimal candidate also passes the tolerances, and the choice is
deterministic. The problem is *infeasible* when no candidate is certified.

Infeasible problems get the exact solution of the relaxation the reference path returns

    min ||u - u0||^2 + rho ||s||^2   s.t.  A_n u + s >= b_n,   u_min <= u <= u_max,

also by enumeration: with s = max(0, b_n - A_n u) it is min ||u - u0||^2 + rho sum_{i in P}
(b_i - a_i u)^2 over the penalised rows P, so each candidate (P, box state of every coordinate:
free, at u_min or at u_max) is one m x m SPD system

    (I + rho A_P^T A_P)_FF u_F = (u0 + rho A_P^T b_P - (I + rho A_P^T A_P) v)_F,   u_X = v_X,

certified when the rows in P are violated (s_i >= 0), the others satisfied, free coordinates lie
in the box and the bound multipliers (the objective's gradient on fixed coordinates) have the
right sign. 2^k x 3^m candidates (144 for k = 4, m = 2 with both bounds; 16 without bounds).

Gradients: every step is a differentiable closed form (safe denominators where a candidate is
skipped), so autograd through the chosen candidate is the implicit-function derivative of the
QP for the identified active set, the same formula as the reference path's polish.

Shapes: ``G (B, r, m)``, ``h (B, r)``, ``u0 (B, m)``; ``A (B, k, m)``, ``b (B, k)``.
:class:`EnumeratedQP` (a ``torch.nn.Module``, ``torch.jit.script``-able) wraps normalisation,
sanitising and both solves; ``safety.filter.SafetyQP`` uses it as its default fast path.
"""

from __future__ import annotations

import itertools
import math

import torch

from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import (
    QP_ACTIVE_TOL,
    QP_ENUMERATE_MAX_SETS,
    QP_ENUMERATE_SINGULAR_TOL,
    QP_FEASIBILITY_TOL,
    QP_MULTIPLIER_TOL,
    QP_SLACK_WEIGHT,
)

__all__ = [
    "EnumeratedQP",
    "hard_sets",
    "hard_tables",
    "relaxed_sets",
    "solve_hard",
    "solve_relaxed",
    "enumeration_size",
    "normalise",
]


def hard_sets(rows: int, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate active sets of size 0..min(m, rows), smallest first: ``index (C, m)`` (padded
    with 0) and ``used (C, m)`` bool."""
    index, used = [], []
    for size in range(min(m, rows) + 1):
        for comb in itertools.combinations(range(rows), size):
            index.append(list(comb) + [0] * (m - size))
            used.append([True] * size + [False] * (m - size))
    return torch.tensor(index, dtype=torch.long), torch.tensor(used, dtype=torch.bool)


def relaxed_sets(
    k: int, m: int, has_min: bool, has_max: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Candidates of the relaxation: ``penalised (C, k)`` bool, ``at_min (C, m)`` and
    ``at_max (C, m)`` bool (a coordinate is free, at its lower or at its upper bound)."""
    states = [0] + ([1] if has_min else []) + ([2] if has_max else [])
    pen, lo, hi = [], [], []
    for p in itertools.product([False, True], repeat=k):
        for box in itertools.product(states, repeat=m):
            pen.append(list(p))
            lo.append([s == 1 for s in box])
            hi.append([s == 2 for s in box])
    return (
        torch.tensor(pen, dtype=torch.bool).reshape(-1, k),
        torch.tensor(lo, dtype=torch.bool).reshape(-1, m),
        torch.tensor(hi, dtype=torch.bool).reshape(-1, m),
    )


def enumeration_size(k: int, m: int, has_min: bool, has_max: bool) -> int:
    """Candidates of both enumerations (hard and relaxed) for k barrier rows and m inputs."""
    rows = k + m * (int(has_min) + int(has_max))
    hard = sum(math.comb(rows, s) for s in range(min(m, rows) + 1))
    return hard + 2**k * (1 + int(has_min) + int(has_max)) ** m


def _spd_solve(
    K: torch.Tensor, rhs: torch.Tensor, singular_tol: float = QP_ENUMERATE_SINGULAR_TOL
) -> tuple[torch.Tensor, torch.Tensor]:
    """x with K x = rhs for symmetric ``K (..., s, s)``, ``rhs (..., s)``, and ``valid (...)``:
    every pivot ratio (Schur complement over the diagonal entry, ``sin^2`` of the angle of a
    row to the span of the previous ones) >= ``singular_tol``. Closed form for s <= 2,
    Cholesky otherwise; where invalid, x is finite garbage (safe denominators)."""
    s = K.shape[-1]
    if s == 1:
        k00 = K[..., 0, 0]
        valid = k00 > 0
        den = torch.where(valid, k00, torch.ones_like(k00))
        return rhs / den.unsqueeze(-1), valid
    if s == 2:
        k00, k01, k11 = K[..., 0, 0], K[..., 0, 1], K[..., 1, 1]
        det = k00 * k11 - k01 * k01
        valid = det > singular_tol * k00 * k11
        den = torch.where(valid, det, torch.ones_like(det))
        r0, r1 = rhs[..., 0], rhs[..., 1]
        x = torch.stack([(k11 * r0 - k01 * r1) / den, (k00 * r1 - k01 * r0) / den], dim=-1)
        return x, valid
    diag = torch.diagonal(K, dim1=-2, dim2=-1)
    eye = torch.eye(s, dtype=K.dtype, device=K.device)
    L, info = torch.linalg.cholesky_ex(K)
    pivots = torch.diagonal(L, dim1=-2, dim2=-1) ** 2
    valid = (info == 0) & (pivots >= singular_tol * diag).all(-1)
    L = torch.where(valid[..., None, None], L, eye)
    return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1), valid


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sum_j a[..., j] b[..., j] (broadcast), unrolled over the tiny last axis (m = 2 inputs):
    a matmul over it costs ~10x an elementwise op in dispatch at one problem, a ``.sum(-1)``
    over a size-2 axis is slow for large batches."""
    out = a[..., 0] * b[..., 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., j] * b[..., j]
    return out


def _select(score: torch.Tensor, cand: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index ``(B,)`` of the lowest score per problem (ties: first) and ``cand (B, C, d)`` at it
    ``(B, d)``."""
    best = score.argmin(-1)
    pick = best.view(-1, 1, 1).expand(-1, 1, cand.shape[-1])
    return best, cand.gather(1, pick).squeeze(1)


def hard_tables(
    rows: int, m: int, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Constant tables of :func:`solve_hard` for the candidates of :func:`hard_sets`:
    ``index (C, m)``, ``usedf (C, m)`` (1.0 for a used slot), ``pad (C, m, m)`` (identity on the
    unused slots, so that a padded Gram matrix stays invertible) and ``members (C, rows)`` bool."""
    index, used = hard_sets(rows, m)
    usedf = used.to(dtype)
    pad = torch.diag_embed(1.0 - usedf)
    members = torch.zeros(index.shape[0], rows, dtype=torch.bool)
    for c in range(index.shape[0]):
        for j in range(m):
            if bool(used[c, j]):
                members[c, int(index[c, j])] = True
    return index, usedf, pad, members


def solve_hard(
    G: torch.Tensor,
    h: torch.Tensor,
    u0: torch.Tensor,
    index: torch.Tensor,
    usedf: torch.Tensor,
    pad: torch.Tensor,
    members: torch.Tensor,
    feas_tol: float = QP_FEASIBILITY_TOL,
    mult_tol: float = QP_MULTIPLIER_TOL,
    singular_tol: float = QP_ENUMERATE_SINGULAR_TOL,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The hard QP min ||u - u0||^2 s.t. ``G (B, r, m) u >= h (B, r)`` by enumeration of the
    candidate sets (:func:`hard_tables`). Returns ``u (B, m)``, ``certified (B,)`` (u is the
    exact optimum; False: no candidate passed, the problem is infeasible) and ``active (B, r)``
    (the chosen set)."""
    d = h - _dot(G, u0.unsqueeze(1))  # (B, r): h - G u0
    GS = G[:, index] * usedf.unsqueeze(-1)  # (B, C, m, m): the set's rows (0 on unused slots)
    KS = _dot(GS.unsqueeze(-2), GS.unsqueeze(-3)) + pad  # Gram matrices G_S G_S^T
    lam, valid = _spd_solve(KS, d[:, index] * usedf, singular_tol)
    u = u0.unsqueeze(1)  # (B, C, m): u0 + G_S^T lambda
    for j in range(GS.shape[-2]):
        u = u + lam[..., j : j + 1] * GS[..., j, :]
    with torch.no_grad():
        # KKT violation in units of the tolerances: primal G u >= h, dual lambda >= 0
        resid = _dot(u.unsqueeze(-2), G.unsqueeze(1)) - h.unsqueeze(1)  # (B, C, r)
        primal = (resid / (-feas_tol * (1.0 + h.abs())).unsqueeze(1)).amax(-1)
        dual = (lam / (-mult_tol * (1.0 + lam.abs().amax(-1, keepdim=True)))).amax(-1)
        score = torch.maximum(primal, dual).clamp_min(0.0)
        score = torch.where(valid & (score == score), score, torch.full_like(score, math.inf))
        best = score.argmin(-1)  # ties: the first (smallest set)
        certified = score.gather(1, best.unsqueeze(-1)).squeeze(-1) <= 1.0
    u_best = u.gather(1, best.view(-1, 1, 1).expand(-1, 1, u.shape[-1])).squeeze(1)
    return u_best, certified, members[best]


def solve_relaxed(
    A: torch.Tensor,
    b: torch.Tensor,
    u0: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    penalised: torch.Tensor,
    at_min: torch.Tensor,
    at_max: torch.Tensor,
    rho: float,
    feas_tol: float = QP_FEASIBILITY_TOL,
    mult_tol: float = QP_MULTIPLIER_TOL,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The relaxation min ||u - u0||^2 + rho ||s||^2 s.t. ``A (B, k, m) u + s >= b (B, k)``,
    ``lo <= u <= hi`` (``(m,)``; +-inf where unbounded) by enumeration of ``penalised (C, k)``,
    ``at_min``, ``at_max (C, m)`` (:func:`relaxed_sets`). Returns ``u (B, m)`` and
    ``certified (B,)`` (False only if round-off rejected every candidate)."""
    m = A.shape[-1]
    pen = penalised.to(A.dtype)  # (C, k)
    fixed = at_min | at_max
    free = (~fixed).to(A.dtype)  # (C, m)
    lo_f = torch.where(torch.isfinite(lo), lo, torch.zeros_like(lo))
    hi_f = torch.where(torch.isfinite(hi), hi, torch.zeros_like(hi))
    v = torch.where(at_min, lo_f, torch.zeros_like(free)) + torch.where(
        at_max, hi_f, torch.zeros_like(free)
    )  # (C, m)
    outer = (A.unsqueeze(-1) * A.unsqueeze(-2)).flatten(-2)  # (B, k, m*m)
    eye = torch.eye(m, dtype=A.dtype, device=A.device)
    M = eye + rho * (pen @ outer).unflatten(-1, (m, m))  # (B, C, m, m)
    rhs = u0.unsqueeze(1) + rho * (pen @ (A * b.unsqueeze(-1)))  # (B, C, m)
    Mf = M * free.unsqueeze(-1) * free.unsqueeze(-2) + eye * (1.0 - free).unsqueeze(-1)
    rf = (rhs - (M @ v.unsqueeze(-1)).squeeze(-1)) * free + v
    u, _ = _spd_solve(Mf, rf)  # SPD: always solvable
    s = b.unsqueeze(1) - u @ A.transpose(-1, -2)  # (B, C, k): b - A u
    with torch.no_grad():
        tol_f = feas_tol * (1.0 + b.abs()).unsqueeze(1)
        # rows in P violated (s >= 0), the others satisfied (s <= 0)
        row_viol = torch.where(penalised, (-s).clamp_min(0.0), s.clamp_min(0.0)) / tol_f
        pull = 2.0 * (u - u0.unsqueeze(1))
        push = 2.0 * rho * ((s * pen) @ A)  # (B, C, m): 2 rho A_P^T s_P
        grad = pull - push
        g_tol = mult_tol * (
            1.0 + pull.abs().amax(-1, keepdim=True) + push.abs().amax(-1, keepdim=True)
        )
        bound_viol = torch.where(at_min, (-grad).clamp_min(0.0), torch.zeros_like(grad))
        bound_viol = bound_viol + torch.where(at_max, grad.clamp_min(0.0), torch.zeros_like(grad))
        box_tol = feas_tol * (1.0 + lo_f.abs() + hi_f.abs())
        out_box = ((lo - u).clamp_min(0.0) + (u - hi).clamp_min(0.0)) * free
        score = torch.maximum(
            row_viol.amax(-1),
            torch.maximum((bound_viol / g_tol).amax(-1), (out_box / box_tol).amax(-1)),
        )
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, math.inf))
    best, u_best = _select(score, u)
    certified = score.gather(1, best.unsqueeze(-1)).squeeze(-1) <= 1.0
    return u_best, certified


def normalise(
    A: torch.Tensor, b: torch.Tensor, u_nom: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Row-normalise ``A (B, k, m)``, ``b (B, k)`` (unit-norm rows, same feasible set) and flag
    problems with a non-finite ``A``, ``b`` or ``u_nom (B, m)``: ``(A_n, b_n, scale (B, k),
    bad (B,))``. Every operation of the enumeration is per problem, so a non-finite problem
    (marked failed) cannot affect the others and needs no substitute."""
    finite = torch.isfinite(torch.cat([A.flatten(1), b, u_nom], dim=1)).all(-1)
    scale = torch.linalg.vector_norm(A, dim=-1).clamp_min(1e-12)
    return A / scale.unsqueeze(-1), b / scale, scale, ~finite


class EnumeratedQP(torch.nn.Module):
    """The filter QP (safety.filter's eq. 13 with the relaxation for infeasible problems) solved
    exactly by enumeration for ``num_inputs`` m, ``num_constraints`` k and optional input bounds
    ``u_min``, ``u_max`` (``(m,)`` tensors or None). ``torch.jit.script``-able.

    ``forward(A (B, k, m), b (B, k), u_nom (B, m))`` returns ``u (B, m)``, ``slack (B, k)``
    (``max(0, b - A u)`` in the rows' own units where infeasible, else 0), ``infeasible (B,)``,
    ``active (B, k)`` (barrier rows of the chosen active set; for an infeasible problem the rows
    with ``A_n u <= b_n + QP_ACTIVE_TOL``) and ``failed (B,)`` (non-finite
    input, or no certified relaxed candidate: u and slack NaN). ``branch_free=True`` always
    solves the relaxation for every problem (no branch on tensor values, e.g. for
    ``torch.compile``); the default solves it only for the infeasible problems (one host check).
    """

    def __init__(
        self,
        *,
        num_inputs: int,
        num_constraints: int,
        u_min: torch.Tensor | None = None,
        u_max: torch.Tensor | None = None,
        slack_weight: float = QP_SLACK_WEIGHT,
        max_sets: int = QP_ENUMERATE_MAX_SETS,
        branch_free: bool = False,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        m, k = int(num_inputs), int(num_constraints)
        size = enumeration_size(k, m, u_min is not None, u_max is not None)
        if size > max_sets:
            raise ConfigError(
                expected(
                    "num_constraints, num_inputs",
                    f"at most {max_sets} enumeration candidates (method='enumerate')",
                    size,
                )
            )
        self.m, self.k = m, k
        self.rho = float(slack_weight)
        self.branch_free = bool(branch_free)
        self.feas_tol, self.mult_tol = float(QP_FEASIBILITY_TOL), float(QP_MULTIPLIER_TOL)
        self.singular_tol, self.active_tol = float(QP_ENUMERATE_SINGULAR_TOL), float(QP_ACTIVE_TOL)
        G_box, h_box = [], []
        inf = torch.full((m,), math.inf, dtype=dtype)
        lo, hi = -inf, inf
        if u_min is not None:
            lo = u_min.to(dtype).expand(m).clone()
            G_box.append(torch.eye(m, dtype=dtype))
            h_box.append(lo)
        if u_max is not None:
            hi = u_max.to(dtype).expand(m).clone()
            G_box.append(-torch.eye(m, dtype=dtype))
            h_box.append(-hi)
        self.register_buffer("lo", lo)
        self.register_buffer("hi", hi)
        self.register_buffer("G_box", torch.cat(G_box) if G_box else torch.zeros(0, m, dtype=dtype))
        self.register_buffer("h_box", torch.cat(h_box) if h_box else torch.zeros(0, dtype=dtype))
        index, usedf, pad, members = hard_tables(k + self.G_box.shape[0], m, dtype)
        self.register_buffer("index", index)
        self.register_buffer("usedf", usedf)
        self.register_buffer("pad", pad)
        self.register_buffer("members", members)
        pen, at_min, at_max = relaxed_sets(k, m, u_min is not None, u_max is not None)
        self.register_buffer("penalised", pen)
        self.register_buffer("at_min", at_min)
        self.register_buffer("at_max", at_max)

    def _relaxed(
        self, An: torch.Tensor, bn: torch.Tensor, u_nom: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`solve_relaxed` with this QP's bounds, candidates and weight."""
        return solve_relaxed(
            An,
            bn,
            u_nom,
            self.lo,
            self.hi,
            self.penalised,
            self.at_min,
            self.at_max,
            self.rho,
            self.feas_tol,
            self.mult_tol,
        )

    def forward(
        self, A: torch.Tensor, b: torch.Tensor, u_nom: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(u, slack, infeasible, active, failed)`` for ``A (B, k, m)``, ``b (B, k)``,
        ``u_nom (B, m)`` (see the class docstring). For an infeasible problem ``active`` marks
        the barrier rows that are violated or tight at the relaxed solution."""
        An, bn, scale, bad = normalise(A, b, u_nom)
        B = A.shape[0]
        G, h = An, bn
        if self.G_box.shape[0] > 0:
            G = torch.cat([An, self.G_box.unsqueeze(0).expand(B, -1, -1)], dim=1)
            h = torch.cat([bn, self.h_box.unsqueeze(0).expand(B, -1)], dim=1)
        u, ok, active_all = solve_hard(
            G,
            h,
            u_nom,
            self.index,
            self.usedf,
            self.pad,
            self.members,
            self.feas_tol,
            self.mult_tol,
            self.singular_tol,
        )
        failed = bad
        if self.branch_free:
            u_r, ok_r = self._relaxed(An, bn, u_nom)
            u = torch.where(ok.unsqueeze(-1), u, u_r)
            failed = failed | (~ok & ~ok_r)
        elif bool((ok & ~bad).all()):  # the usual step: every problem certified, finite
            zero = torch.zeros_like(ok)
            return u, torch.zeros_like(bn), zero, active_all[:, : self.k], zero
        else:  # infeasible (or non-finite) problems only
            todo = (~ok).nonzero().squeeze(-1)
            u_r, ok_r = self._relaxed(An[todo], bn[todo], u_nom[todo])
            u = u.index_copy(0, todo, u_r)
            failed = failed.index_copy(0, todo, failed[todo] | ~ok_r)
        ok = ok & ~bad
        u = torch.where(failed.unsqueeze(-1), torch.full_like(u, math.nan), u)
        residual = bn - _dot(An, u.unsqueeze(1))  # b_n - A_n u
        okc = ok.unsqueeze(-1)
        slack = torch.where(okc, torch.zeros_like(residual), residual.clamp_min(0.0) * scale)
        active = torch.where(okc, active_all[:, : self.k], residual > -self.active_tol)
        active = active & ~failed.unsqueeze(-1)
        return u, slack, ~ok, active, failed
