"""The QP safety filter (paper eq. 13) as a cvxpylayers layer, with slack and exact polishing.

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

Shapes: ``A (..., k, m)``, ``b (..., k)``, ``u_nom (..., m)``; batch dims are flattened only here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cvxpy as cp
import torch
from cvxpylayers.torch import CvxpyLayer

from ..exceptions import ConfigError, ShapeError, expected
from ..settings import QP_ACTIVE_TOL, QP_FEASIBILITY_TOL, QP_MULTIPLIER_TOL, QP_SLACK_WEIGHT

__all__ = ["SafetyQP", "QPResult"]

# MOREAU ipm: fast, correct gradients (its active-set default can fail in backward). DIFFCP with
# tight SCS is the slow reference (its Clarabel path was not accurate enough to identify the active set).
_SOLVERS = {
    "MOREAU": {"solver": "ipm"},
    "DIFFCP": {"solve_method": "SCS", "eps": 1e-10, "max_iters": 100_000},
}


@dataclass
class QPResult:
    """``u (..., m)``; ``slack (..., k)`` (zero unless infeasible); ``infeasible (...)`` bool;
    ``active (..., k)`` bool (barrier rows active at the solution); ``polished (...)`` bool."""

    u: torch.Tensor
    slack: torch.Tensor
    infeasible: torch.Tensor
    active: torch.Tensor
    polished: torch.Tensor


class SafetyQP:
    """Batched QP filter with ``num_inputs`` m and ``num_constraints`` k barrier rows."""

    def __init__(
        self,
        num_inputs: int,
        num_constraints: int,
        u_min: float | Sequence[float] | None = None,
        u_max: float | Sequence[float] | None = None,
        solver: str = "MOREAU",
        slack_weight: float = QP_SLACK_WEIGHT,
        polish: bool = True,
        gradient: str = "polish",
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        if solver not in _SOLVERS:
            raise ConfigError(expected("qp.solver", f"one of {sorted(_SOLVERS)}", solver))
        if gradient not in ("polish", "layer"):
            raise ConfigError(expected("qp.gradient", "'polish' or 'layer'", gradient))
        if gradient == "polish" and not polish:
            raise ConfigError(expected("qp.gradient", "'layer' when qp.polish is false", gradient))
        if not slack_weight > 0:
            raise ConfigError(expected("qp.slack_weight", "a number > 0", slack_weight))
        m, k = int(num_inputs), int(num_constraints)
        self.m, self.k = m, k
        self.solver, self.polish, self.gradient = solver, polish, gradient
        self.dtype, self.device = dtype, torch.device(device)

        def bound(name, value, sign):
            if value is None:
                return None
            t = torch.as_tensor(value, dtype=dtype).expand(m).clone()
            return t

        self.u_min = bound("qp.u_min", u_min, -1)
        self.u_max = bound("qp.u_max", u_max, 1)
        if (
            self.u_min is not None
            and self.u_max is not None
            and not (self.u_max > self.u_min).all()
        ):
            raise ConfigError(expected("qp.u_min/u_max", "u_min < u_max", (u_min, u_max)))
        # A fresh cvxpy problem per layer (re-using one Problem across MOREAU layers gave wrong answers).
        u, s = cp.Variable(m), cp.Variable(k)
        A, b, u_nom = cp.Parameter((k, m)), cp.Parameter(k), cp.Parameter(m)
        cons = [A @ u + s >= b]
        if self.u_min is not None:
            cons.append(u >= self.u_min.numpy())
        if self.u_max is not None:
            cons.append(u <= self.u_max.numpy())
        prob = cp.Problem(
            cp.Minimize(cp.sum_squares(u - u_nom) + slack_weight * cp.sum_squares(s)), cons
        )
        self.layer = CvxpyLayer(
            prob,
            parameters=[A, b, u_nom],
            variables=[u, s],
            solver=solver,
            solver_args=_SOLVERS[solver],
        )
        G_rows, h_rows = [], []
        if self.u_min is not None:
            G_rows.append(torch.eye(m, dtype=dtype))
            h_rows.append(self.u_min)
        if self.u_max is not None:
            G_rows.append(-torch.eye(m, dtype=dtype))
            h_rows.append(-self.u_max)
        self._G_box = torch.cat(G_rows).to(self.device) if G_rows else None
        self._h_box = torch.cat(h_rows).to(self.device) if h_rows else None

    def __call__(self, A: torch.Tensor, b: torch.Tensor, u_nom: torch.Tensor) -> QPResult:
        m, k = self.m, self.k
        if A.shape[-2:] != (k, m) or b.shape[-1] != k or u_nom.shape[-1] != m:
            raise ShapeError(
                expected(
                    "qp inputs",
                    f"A (..., {k}, {m}), b (..., {k}), u_nom (..., {m})",
                    (tuple(A.shape), tuple(b.shape), tuple(u_nom.shape)),
                )
            )
        batch = torch.broadcast_shapes(A.shape[:-2], b.shape[:-1], u_nom.shape[:-1])
        A = A.expand(*batch, k, m).reshape(-1, k, m)
        b = b.expand(*batch, k).reshape(-1, k)
        u_nom = u_nom.expand(*batch, m).reshape(-1, m)
        scale = A.norm(dim=-1).clamp_min(1e-12)
        An, bn = A / scale.unsqueeze(-1), b / scale
        if self.gradient == "layer":
            u_s, s = self.layer(An, bn, u_nom)
        else:
            with torch.no_grad():
                u_s, s = self.layer(An.detach(), bn.detach(), u_nom.detach())
        u_s = u_s.to(A.dtype)
        violation = (bn - (An @ u_s.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
        if self.polish:
            u, ok, active = self._polish(An, bn, u_nom, u_s)
        else:
            ok = violation.amax(-1) <= QP_FEASIBILITY_TOL
            u, active = u_s, (violation > -QP_ACTIVE_TOL)
        u = torch.where(ok.unsqueeze(-1), u, u_s)
        slack = torch.where(ok.unsqueeze(-1), torch.zeros_like(violation), violation * scale)
        infeasible = ~ok
        shape = tuple(batch)
        return QPResult(
            u=u.reshape(*shape, m),
            slack=slack.reshape(*shape, k),
            infeasible=infeasible.reshape(shape),
            active=active[..., :k].reshape(*shape, k),
            polished=ok.reshape(shape),
        )

    def _polish(self, An, bn, u_nom, u_s):
        """Exact KKT solve on the active set of the relaxed solution ``u_s (B, m)``; returns
        (u, ok (B,), active (B, k + box rows))."""
        B = An.shape[0]
        if self._G_box is not None:
            G = torch.cat([An, self._G_box.to(An).expand(B, *self._G_box.shape)], dim=1)
            h = torch.cat([bn, self._h_box.to(An).expand(B, -1)], dim=1)
        else:
            G, h = An, bn
        with torch.no_grad():
            resid = (G @ u_s.unsqueeze(-1)).squeeze(-1) - h
            active = resid <= QP_ACTIVE_TOL * (1 + h.abs())
        mask = active.to(G.dtype)
        Gm = G * mask.unsqueeze(-1)
        rhs = mask * (h - (G @ u_nom.unsqueeze(-1)).squeeze(-1))
        eye = torch.eye(G.shape[1], dtype=G.dtype, device=G.device)
        K = Gm @ Gm.transpose(-1, -2) + torch.diag_embed(1 - mask) * eye
        lam = (torch.linalg.pinv(K, hermitian=True) @ rhs.unsqueeze(-1)).squeeze(-1) * mask
        u = u_nom + (Gm.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            resid_p = (G @ u.unsqueeze(-1)).squeeze(-1) - h
            ok = (resid_p >= -QP_FEASIBILITY_TOL * (1 + h.abs())).all(-1) & (
                lam >= -QP_MULTIPLIER_TOL * (1 + lam.abs().amax(-1, keepdim=True))
            ).all(-1)
        return u, ok, active
