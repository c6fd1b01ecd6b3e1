"""The QP safety filter (paper eq. 13): exact enumeration for small problems (default), or a
cvxpylayers layer with slack and exact polishing (the reference and differentiable-layer path).

For small problems (``method="auto"``/``"enumerate"``, e.g. 2 inputs, 4 rows) SafetyQP solves
both the hard problem and the relaxation below exactly by active-set enumeration in tensor ops
(safety.qp_enumerate): no solver call and no cvxpy import. The rest of this docstring describes
the solver path (``method="active_set"``, the reference).

    u_safe = argmin_u ||u - u_nom||^2   s.t.  A u >= b,  u_min <= u <= u_max        (13)

Rows of A u >= b are scaled to unit norm first (same feasible set, better conditioned). The
layer solves the always-feasible relaxation

    min ||u - u_nom||^2 + rho ||s||^2   s.t.  A u + s >= b,  u_min <= u <= u_max

(a quadratic slack penalty: the MOREAU backend returned wrong solutions for an L1 slack with
s >= 0, measured against Clarabel). Its answer identifies the active set S, on which the hard
problem's KKT system is solved exactly ("polish"):

    u = u_nom + G_S^T lambda_S,   (G_S G_S^T) lambda_S = h_S - G_S u_nom

(G, h stack the barrier rows and the active input bounds). If the polished point satisfies every
constraint and lambda_S >= 0, it is the exact solution of (13) and the slack is zero. Otherwise the
hard problem is infeasible (or the active set was not identified): the relaxed solution is
returned and the step is flagged ``infeasible`` with its slack, never silently replaced by u = 0.
Gradients (``gradient="polish"``, default) flow through the polish formula, which is the
implicit-function derivative of (13) for the identified active set; ``gradient="layer"`` uses the
cvxpylayers backward of the relaxed problem instead.

**Warm start** (default): consecutive control steps have the same active set almost always. The
previous step's active set is tried first (plus two active-set corrections); problems that pass
the KKT check are solved exactly without calling the solver (the KKT conditions are sufficient
for this convex QP, so this changes no answer); the rest go through the layer as above. Call
:meth:`reset` between independent batches (controllers do so at every rollout start).

**Failures never crash the batch.** A problem with non-finite ``A``, ``b`` or ``u_nom`` is not
passed to the solver (a dummy takes its place). When the solver raises for a batch, its problems
are solved one at a time; a problem whose solve still raises or returns non-finite values falls
back to the active-set iteration from an empty set, which solves it exactly if it passes the KKT
check. A problem left without a certified or relaxed answer is returned with ``u = NaN``,
``slack = NaN``, ``infeasible = True`` and ``failed = True``: there is no trustworthy filtered
input, and a NaN makes the rollout report the run (``on_fault="raise"``) or freeze it
(``"isolate"``) instead of silently applying an unfiltered input.

Shapes: ``A (..., k, m)``, ``b (..., k)``, ``u_nom (..., m)``; batch dims are flattened only here.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ptsf_torch.core.exceptions import ConfigError, ShapeError, expected
from ptsf_torch.core.settings import (
    FLOAT64_ONLY,
    QP_ACTIVE_TOL,
    QP_ENUMERATE_MAX_SETS,
    QP_FEASIBILITY_TOL,
    QP_MULTIPLIER_TOL,
    QP_SLACK_WEIGHT,
)
from ptsf_torch.safety.qp_enumerate import EnumeratedQP, enumeration_size

__all__ = ["SafetyQP", "QPResult"]

# MOREAU ipm: fast, correct gradients (its active-set default can fail in backward). DIFFCP with
# tight SCS is the slow reference (its Clarabel path was not accurate enough to identify the active set).
_SOLVERS = {
    "MOREAU": {"solver": "ipm"},
    "DIFFCP": {"solve_method": "SCS", "eps": 1e-10, "max_iters": 100_000},
}
METHODS = ("auto", "enumerate", "active_set", "layer")


@dataclass
class QPResult:
    """``u (..., m)``; ``slack (..., k)`` (zero unless infeasible); ``infeasible (...)`` bool;
    ``active (..., k)`` bool (barrier rows active at the solution);
    ``failed (...)`` bool: no answer (non-finite inputs, or the solver failed and the fallback
    found no solution; ``u`` is NaN there, see the module docstring)."""

    u: torch.Tensor
    slack: torch.Tensor
    infeasible: torch.Tensor
    active: torch.Tensor
    failed: torch.Tensor | None = None


class SafetyQP:
    """Batched QP filter with ``num_inputs`` m and ``num_constraints`` k barrier rows.

    ``method``: ``"enumerate"`` solves the hard QP and, where it is infeasible, the relaxation
    exactly by active-set enumeration in tensor ops (safety.qp_enumerate; no solver call, no
    cvxpy import); ``"active_set"`` is the warm-started active-set / cvxpylayers path of the
    module docstring (the reference); ``"layer"`` returns the layer's relaxed answer (with
    ``gradient="layer"``: the cvxpylayers backward). ``"auto"`` (default) picks ``"enumerate"``
    where it is exact and small (polished answers, polish gradients, at most
    ``QP_ENUMERATE_MAX_SETS`` candidates), else ``"active_set"``, or ``"layer"`` for
    ``gradient="layer"``. The answers of ``"enumerate"`` and ``"active_set"`` agree to round-off
    on feasible problems; on infeasible ones the enumeration is the exact relaxed optimum, the
    reference the interior-point one (agreement ~1e-6)."""

    def __init__(
        self,
        *,
        num_inputs: int,
        num_constraints: int,
        u_min: float | Sequence[float] | None = None,
        u_max: float | Sequence[float] | None = None,
        solver: str = "MOREAU",
        slack_weight: float = QP_SLACK_WEIGHT,
        polish: bool = True,
        gradient: str = "polish",
        warm_start: bool = True,
        method: str = "auto",
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        _check_options(solver, gradient, polish, slack_weight, dtype, method)
        m, k = int(num_inputs), int(num_constraints)
        self.m, self.k = m, k
        self.solver, self.polish, self.gradient = solver, polish, gradient
        self.slack_weight = float(slack_weight)
        self.warm_start = bool(warm_start) and polish
        self._last_mask: torch.Tensor | None = None
        self.dtype, self.device = dtype, torch.device(device)
        self.u_min = _bound("u_min", u_min, m, dtype)
        self.u_max = _bound("u_max", u_max, m, dtype)
        if (
            self.u_min is not None
            and self.u_max is not None
            and not (self.u_max > self.u_min).all()
        ):
            raise ConfigError(expected("u_min, u_max", "u_min < u_max", (u_min, u_max)))
        G_rows, h_rows = [], []
        if self.u_min is not None:
            G_rows.append(torch.eye(m, dtype=dtype))
            h_rows.append(self.u_min)
        if self.u_max is not None:
            G_rows.append(-torch.eye(m, dtype=dtype))
            h_rows.append(-self.u_max)
        self._G_box = torch.cat(G_rows).to(self.device) if G_rows else None
        self._h_box = torch.cat(h_rows).to(self.device) if h_rows else None
        self.method = self._resolve_method(method)
        self.enumerated: EnumeratedQP | None = None
        if self.method == "enumerate":
            self.enumerated = EnumeratedQP(
                num_inputs=m,
                num_constraints=k,
                u_min=self.u_min,
                u_max=self.u_max,
                slack_weight=self.slack_weight,
                dtype=dtype,
            ).to(self.device)
        self._layer = None

    def _resolve_method(self, method: str) -> str:
        """The solve path for ``method`` (see the class docstring)."""
        size = enumeration_size(self.k, self.m, self.u_min is not None, self.u_max is not None)
        exact = self.polish and self.gradient == "polish"
        if method == "auto":
            if self.gradient == "layer":
                return "layer"
            return "enumerate" if exact and size <= QP_ENUMERATE_MAX_SETS else "active_set"
        if method == "enumerate" and not exact:
            raise ConfigError(
                expected("method", "not 'enumerate' with polish=False or gradient='layer'", method)
            )
        if method == "enumerate" and size > QP_ENUMERATE_MAX_SETS:
            raise ConfigError(
                expected(
                    "method",
                    f"not 'enumerate' for {size} > {QP_ENUMERATE_MAX_SETS} candidate sets",
                    method,
                )
            )
        if method == "layer" and self.gradient == "polish" and self.polish:
            raise ConfigError(expected("method", "'layer' only with gradient='layer'", method))
        if method != "layer" and self.gradient == "layer":
            raise ConfigError(expected("method", "'layer' or 'auto' with gradient='layer'", method))
        return method

    @property
    def layer(self):
        """The cvxpylayers layer of the relaxation, built on first use (cvxpy loads then)."""
        if self._layer is None:
            self._layer = _build_layer(
                self.m, self.k, self.u_min, self.u_max, self.slack_weight, self.solver
            )
        return self._layer

    @layer.setter
    def layer(self, value) -> None:
        self._layer = value

    def __call__(self, A: torch.Tensor, b: torch.Tensor, u_nom: torch.Tensor) -> QPResult:
        """Solve the batch ``A (..., k, m)``, ``b (..., k)``, ``u_nom (..., m)``: flatten ->
        (enumerate | sanitise -> normalise -> solve) -> result with the batch shape."""
        A, b, u_nom, batch = self._flatten(A, b, u_nom)
        if self.method == "enumerate":
            assert self.enumerated is not None
            u, slack, infeasible, active, failed = self.enumerated(A, b, u_nom)
            return _result(batch, self.m, self.k, u, slack, infeasible, active, failed)
        A, b, u_nom, bad = _sanitise(A, b, u_nom)
        scale = A.norm(dim=-1).clamp_min(1e-12)
        An, bn = A / scale.unsqueeze(-1), b / scale
        if self.method == "layer":
            u, ok, failed, active = self._solve_layer(An, bn, u_nom)
        else:
            u, ok, failed, active = self._solve_active_set(An, bn, u_nom, bad)
        ok, failed = ok & ~bad, failed | bad
        if bool(failed.any()):
            u = torch.where(failed.unsqueeze(-1), torch.full_like(u, math.nan), u)
            active = active & ~failed.unsqueeze(-1)
        violation = (bn - (An @ u.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
        slack = torch.where(ok.unsqueeze(-1), torch.zeros_like(violation), violation * scale)
        return _result(batch, self.m, self.k, u, slack, ~ok, active[..., : self.k], failed)

    def _flatten(self, A, b, u_nom):
        """Check shapes and flatten the batch dims: ``A (B, k, m)``, ``b (B, k)``,
        ``u_nom (B, m)`` and the batch shape."""
        m, k = self.m, self.k
        if A.shape[-2:] != (k, m) or b.shape[-1] != k or u_nom.shape[-1] != m:
            raise ShapeError(
                expected(
                    "A, b, u_nom",
                    f"A (..., {k}, {m}), b (..., {k}), u_nom (..., {m})",
                    (tuple(A.shape), tuple(b.shape), tuple(u_nom.shape)),
                )
            )
        batch = torch.broadcast_shapes(A.shape[:-2], b.shape[:-1], u_nom.shape[:-1])
        A = A.expand(*batch, k, m).reshape(-1, k, m)
        b = b.expand(*batch, k).reshape(-1, k)
        u_nom = u_nom.expand(*batch, m).reshape(-1, m)
        return A, b, u_nom, tuple(batch)

    def _solve_layer(self, An, bn, u_nom):
        """The layer's relaxed answer clipped to the box; ``(u, ok, failed, active)``."""
        u_s, failed = self._solve(An, bn, u_nom)
        u_s = self._clip(u_s)
        violation = (bn - (An @ u_s.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
        ok = violation.amax(-1) <= QP_FEASIBILITY_TOL * (1 + bn.abs().amax(-1))
        return u_s, ok & ~failed, failed, violation > -QP_ACTIVE_TOL

    def _solve_active_set(self, An, bn, u_nom, bad):
        """Warm-started active set, then the layer and the polish for the rest (module
        docstring); ``(u, ok, failed, active)``. Under autograd the final active set's
        projection carries the gradients (polish)."""
        G, h = self._stack(An, bn)
        with torch.no_grad():
            mask, ok, u_act, u_s, failed = self._certify(
                G.detach(), h.detach(), u_nom.detach(), An.detach(), bn.detach(), bad
            )
        if not self.polish:
            return u_s, ok, failed, mask
        needs_grad = torch.is_grad_enabled() and (
            G.requires_grad or h.requires_grad or u_nom.requires_grad
        )
        u_p = self._project(G, h, u_nom, mask)[0] if needs_grad else u_act
        return torch.where(ok.unsqueeze(-1), u_p, u_s), ok, failed, mask

    def _certify(self, G, h, u_nom, An, bn, bad):
        """The no-grad part of :meth:`_solve_active_set`: ``(mask, ok, u_act, u_s, failed)``."""
        B, rows = G.shape[0], G.shape[1]
        ok = torch.zeros(B, dtype=torch.bool, device=G.device)
        mask = torch.zeros(B, rows, dtype=torch.bool, device=G.device)
        if self.warm_start and self._last_mask is not None and self._last_mask.shape == (B, rows):
            # previous step's active set, certified by the KKT check (sufficient for a convex QP)
            mask, ok, u_act = self._active_set(G, h, u_nom, self._last_mask.clone(), iterations=2)
        else:
            u_act = u_nom.clone()
        todo = (~ok).nonzero().flatten()
        if self.warm_start and todo.numel():
            # cold primal active-set method from the unconstrained point: exact for feasible
            # problems once the KKT check passes; only the rest needs the solver
            empty = torch.zeros(todo.numel(), rows, dtype=torch.bool, device=G.device)
            m_c, ok_c, u_c = self._active_set(
                G[todo], h[todo], u_nom[todo], empty, iterations=rows + 2
            )
            mask[todo], ok[todo], u_act[todo] = m_c, ok_c, u_c
            todo = (~ok).nonzero().flatten()
        u_s = torch.zeros_like(u_nom)
        failed = torch.zeros(B, dtype=torch.bool, device=G.device)
        if todo.numel():
            sol, failed_t = self._solve(An[todo], bn[todo], u_nom[todo])
            sol = self._clip(sol)
            u_s[todo], failed[todo] = sol, failed_t
            if self.polish:
                start = ((G[todo] @ sol.unsqueeze(-1)).squeeze(-1) - h[todo]) <= QP_ACTIVE_TOL * (
                    1 + h[todo].abs()
                )
                m_t, ok_t, u_t = self._active_set(
                    G[todo], h[todo], u_nom[todo], start, iterations=rows + 1
                )
                mask[todo], ok[todo], u_act[todo] = m_t, ok_t, u_t
            else:
                viol = (bn[todo] - (An[todo] @ sol.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
                ok[todo] = viol.amax(-1) <= QP_FEASIBILITY_TOL * (1 + bn[todo].abs().amax(-1))
                mask[todo] = viol > -QP_ACTIVE_TOL
        ok &= ~bad
        # a solver failure that the active-set fallback solved exactly is no failure
        failed &= ~ok
        self._last_mask = torch.where(ok.unsqueeze(-1), mask, torch.zeros_like(mask))
        return mask, ok, u_act, u_s, failed

    def _solve(self, A, b, u_nom) -> tuple[torch.Tensor, torch.Tensor]:
        """The layer's relaxed solutions ``(B, m)`` and ``failed (B,)``. Never raises for a
        solver error: if the batched call raises, the problems are solved one at a time; a
        problem whose solve raises or returns non-finite values gets NaN and ``failed``."""
        try:
            sol = self.layer(A, b, u_nom)[0].to(A.dtype)
        except Exception as err:  # noqa: BLE001 - any solver error is isolated per problem
            warnings.warn(
                f"QP solver failed on a batch of {A.shape[0]} problem(s) ({type(err).__name__}: "
                f"{err}); solving them one at a time",
                RuntimeWarning,
                stacklevel=3,
            )
            sols = []
            for i in range(A.shape[0]):
                try:
                    sols.append(self.layer(A[i : i + 1], b[i : i + 1], u_nom[i : i + 1])[0])
                except Exception:  # noqa: BLE001
                    sols.append(torch.full((1, self.m), math.nan, dtype=A.dtype, device=A.device))
            sol = torch.cat([s.to(A.dtype) for s in sols])
        return sol, ~torch.isfinite(sol).all(-1)

    def reset(self) -> None:
        """Forget the warm-start active set (call at the start of a rollout)."""
        self._last_mask = None

    def _clip(self, u: torch.Tensor) -> torch.Tensor:
        """The interior-point answer may overshoot a hard bound by ~1e-7: clip to the box."""
        if self.u_min is not None:
            u = torch.maximum(u, self.u_min.to(u))
        if self.u_max is not None:
            u = torch.minimum(u, self.u_max.to(u))
        return u

    def _stack(self, An: torch.Tensor, bn: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """G (B, k + box rows, m), h: barrier rows followed by the input-bound rows."""
        if self._G_box is None:
            return An, bn
        B = An.shape[0]
        G = torch.cat([An, self._G_box.to(An).expand(B, *self._G_box.shape)], dim=1)
        h = torch.cat([bn, self._h_box.to(An).expand(B, -1)], dim=1)
        return G, h

    @staticmethod
    def _project(G, h, u_nom, mask):
        """u = u_nom + G_S^T lambda_S with (G_S G_S^T) lambda_S = h_S - G_S u_nom on ``mask``."""
        maskf = mask.to(G.dtype)
        Gm = G * maskf.unsqueeze(-1)
        rhs = maskf * (h - (G @ u_nom.unsqueeze(-1)).squeeze(-1))
        K = Gm @ Gm.transpose(-1, -2) + torch.diag_embed(1 - maskf)
        lam = (torch.linalg.pinv(K, hermitian=True) @ rhs.unsqueeze(-1)).squeeze(-1) * maskf
        u = u_nom + (Gm.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1)
        return u, lam

    def _active_set(self, G, h, u_nom, mask, iterations: int):
        """Primal active-set refinement from ``mask (B, rows)``: solve the KKT system on the
        mask; where a multiplier is negative drop the most negative row, else add the most
        violated row; stop when every problem passes the KKT check (then its projection is the
        exact optimum). Returns (mask, ok (B,), u (B, m)); u is the exact optimum where ok."""
        rows = G.shape[1]
        tol_f = QP_FEASIBILITY_TOL * (1 + h.abs())
        ok = torch.zeros(G.shape[0], dtype=torch.bool, device=G.device)
        for _ in range(iterations):
            u, lam = self._project(G, h, u_nom, mask)
            resid = (G @ u.unsqueeze(-1)).squeeze(-1) - h
            lam_tol = QP_MULTIPLIER_TOL * (1 + lam.abs().amax(-1, keepdim=True))
            neg = mask & (lam < -lam_tol)
            # primal feasibility of *every* row: an inconsistent (rank-deficient) active set
            # leaves active rows violated and must not pass
            violated = resid < -tol_f
            viol = ~mask & violated
            ok = ~neg.any(-1) & ~violated.any(-1)
            if bool(ok.all()):
                break
            drop = torch.nn.functional.one_hot(
                torch.where(neg, lam, torch.inf).argmin(-1), rows
            ).bool()
            add = torch.nn.functional.one_hot(
                torch.where(viol, resid, torch.inf).argmin(-1), rows
            ).bool() & viol.any(-1, keepdim=True)
            change = torch.where(neg.any(-1, keepdim=True), drop, add) & ~ok.unsqueeze(-1)
            mask = mask ^ change
        return mask, ok, u


def _check_options(solver, gradient, polish, slack_weight, dtype, method) -> None:
    """Validate SafetyQP's scalar options (errors name its own arguments)."""
    if solver not in _SOLVERS:
        raise ConfigError(expected("solver", f"one of {sorted(_SOLVERS)}", solver))
    if gradient not in ("polish", "layer"):
        raise ConfigError(expected("gradient", "'polish' or 'layer'", gradient))
    if gradient == "polish" and not polish:
        raise ConfigError(expected("gradient", "'layer' when polish is false", gradient))
    if not slack_weight > 0:
        raise ConfigError(expected("slack_weight", "a number > 0", slack_weight))
    if dtype != torch.float64:
        raise ConfigError(expected("dtype", FLOAT64_ONLY, dtype))
    if method not in METHODS:
        raise ConfigError(expected("method", f"one of {list(METHODS)}", method))


def _bound(name: str, value, m: int, dtype: torch.dtype) -> torch.Tensor | None:
    """An input bound as an ``(m,)`` tensor (a number broadcasts), or None."""
    if value is None:
        return None
    t = torch.as_tensor(value, dtype=dtype)
    if t.ndim > 1 or (t.ndim == 1 and t.numel() != m) or not torch.isfinite(t).all():
        raise ConfigError(expected(name, f"a number or {m} finite numbers", value))
    return t.expand(m).clone()


def _build_layer(m, k, u_min, u_max, slack_weight, solver):
    """The cvxpylayers layer of the relaxation (module docstring); cvxpy loads here."""
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    # A fresh cvxpy problem per layer (re-using one Problem across MOREAU layers gave wrong answers).
    u, s = cp.Variable(m), cp.Variable(k)
    A, b, u_nom = cp.Parameter((k, m)), cp.Parameter(k), cp.Parameter(m)
    cons = [A @ u + s >= b]
    if u_min is not None:
        cons.append(u >= u_min.numpy())
    if u_max is not None:
        cons.append(u <= u_max.numpy())
    prob = cp.Problem(
        cp.Minimize(cp.sum_squares(u - u_nom) + slack_weight * cp.sum_squares(s)), cons
    )
    return CvxpyLayer(
        prob,
        parameters=[A, b, u_nom],
        variables=[u, s],
        solver=solver,
        solver_args=_SOLVERS[solver],
    )


def _sanitise(A, b, u_nom):
    """Never hand NaN/inf to a solver: a trivial dummy problem replaces a non-finite one.
    Returns ``(A, b, u_nom, bad (B,))``."""
    bad = ~(
        torch.isfinite(A.detach()).all(-1).all(-1)
        & torch.isfinite(b.detach()).all(-1)
        & torch.isfinite(u_nom.detach()).all(-1)
    )
    if bool(bad.any()):
        dummy = torch.zeros_like(A)
        dummy[..., 0] = 1.0
        A = torch.where(bad[:, None, None], dummy, A)
        b = torch.where(bad[:, None], torch.full_like(b, -1.0), b)
        u_nom = torch.where(bad[:, None], torch.zeros_like(u_nom), u_nom)
    return A, b, u_nom, bad


def _result(batch, m, k, u, slack, infeasible, active, failed) -> QPResult:
    """QPResult with the batch shape restored."""
    return QPResult(
        u=u.reshape(*batch, m),
        slack=slack.reshape(*batch, k),
        infeasible=infeasible.reshape(batch),
        active=active.reshape(*batch, k),
        failed=failed.reshape(batch),
    )
