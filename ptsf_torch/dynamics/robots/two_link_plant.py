"""The true plant of the two-link arm with a sinusoidal d as TorchScript (the rollouts'
RK4 step and the between-samples re-check evaluate it 4 and 40 times per control step).

    x' = [dq, M^-1 (u - C - G) + d(x)],   d(x) = sin(q) S^T + cos(q) C^T + c + offset

with the operations of ``dynamics.systems.Plant(TwoLinkArm, SinusoidalUncertainty)`` in the same
order (``TwoLinkArm.dynamics``, ``SinusoidalUncertainty.__call__``, ``sim.rollout.rk4_step``), so
its states are bit-identical (tests/dynamics/robots/test_two_link_plant.py); one scripted call
per RK4 step instead of four eager evaluations (measured at R = 100: RK4 step 483 -> 287-317 us;
one evaluation on (10, 3000, 4) states 7.1 -> 5.7 ms). Built by
``TwoLinkArm.fused_plant`` for ``dynamics.systems.plant_for`` (studies with ``sim.fused_step``);
for the between-samples re-check (``exact=False``) with its RK4 step on contiguous state rows
(:func:`_rk4_rows`: one RK4 step of 30,000 states 17.0 -> 5.4 ms, measured; bit-identical where
the BLAS computes the 2 x 2 products of d as a multiply and a fused multiply-add, as here).

Shapes: ``x (..., 4)``, ``u (..., 2)``; a per-run offset ``(R, 2)`` needs the runs leading.
"""

from __future__ import annotations

import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.dynamics.robots.two_link_terms import state_derivative
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty

__all__ = ["TwoLinkSinusoidalPlant"]


@torch.jit.script
def _derivative(
    x: torch.Tensor,
    u: torch.Tensor,
    S: torch.Tensor,
    C: torch.Tensor,
    c: torch.Tensor,
    offset: torch.Tensor | None,
    k: list[float],
) -> torch.Tensor:
    """x' ``(..., 4)``; ``k`` = TwoLinkArm._constants() (a1, a2, a3, g1, g2)."""
    q = x[..., :2]  # SinusoidalUncertainty.__call__
    d = torch.sin(q) @ S.to(q).T + torch.cos(q) @ C.to(q).T + c.to(q)
    if offset is not None:
        off = offset.to(q)
        if off.dim() == 2 and d.dim() > 2:
            shape = [off.shape[0]] + [1] * (d.dim() - 2) + [off.shape[1]]
            off = off.reshape(shape)
        d = d + off
    return state_derivative(x, u, k, d)  # TwoLinkArm.dynamics (compiled with this function)


@torch.jit.script
def _rk4(
    x: torch.Tensor,
    u: torch.Tensor,
    dt: float,
    S: torch.Tensor,
    C: torch.Tensor,
    c: torch.Tensor,
    offset: torch.Tensor | None,
    k: list[float],
) -> torch.Tensor:
    """sim.rollout.rk4_step of :func:`_derivative`, operation for operation."""
    k1 = _derivative(x, u, S, C, c, offset, k)
    k2 = _derivative(x + 0.5 * dt * k1, u, S, C, c, offset, k)
    k3 = _derivative(x + 0.5 * dt * k2, u, S, C, c, offset, k)
    k4 = _derivative(x + dt * k3, u, S, C, c, offset, k)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@torch.jit.script
def _acceleration_rows(
    q1: torch.Tensor,
    q2: torch.Tensor,
    dq1: torch.Tensor,
    dq2: torch.Tensor,
    u1: torch.Tensor,
    u2: torch.Tensor,
    S: torch.Tensor,
    C: torch.Tensor,
    c: torch.Tensor,
    o1: torch.Tensor | None,
    o2: torch.Tensor | None,
    k: list[float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The accelerations of :func:`_derivative` on contiguous state rows ``(N,)`` (each
    elementwise operation vectorised: 3.1x faster on 30,000 states, measured). The same
    operations in the same order; the 2 x 2 products of d are written as a * b then a fused
    multiply-add (``addcmul``), which is what the BLAS product of :func:`_derivative` computes
    on this machine (bit-identical, tested), but a BLAS may differ elsewhere: used where
    round-off may differ from Plant (``exact=False``, the between-samples re-check)."""
    a1, a2, a3, g1, g2 = k[0], k[1], k[2], k[3], k[4]
    s1, s2, co1, co2 = torch.sin(q1), torch.sin(q2), torch.cos(q1), torch.cos(q2)
    d1 = torch.addcmul(s1 * S[0, 0], s2, S[0, 1]) + torch.addcmul(co1 * C[0, 0], co2, C[0, 1])
    d2 = torch.addcmul(s1 * S[1, 0], s2, S[1, 1]) + torch.addcmul(co1 * C[1, 0], co2, C[1, 1])
    d1, d2 = d1 + c[0], d2 + c[1]
    if o1 is not None and o2 is not None:
        d1, d2 = d1 + o1, d2 + o2
    m11, m12 = a1 + 2 * a2 * co2, a3 + a2 * co2
    h = a2 * s2
    gc12 = g2 * torch.cos(q1 + q2)
    v1 = u1 + h * dq2 * (2 * dq1 + dq2) - g1 * co1 - gc12
    v2 = u2 - h * dq1 * dq1 - gc12
    det = m11 * a3 - m12 * m12
    return (a3 * v1 - m12 * v2) / det + d1, (m11 * v2 - m12 * v1) / det + d2


@torch.jit.script
def _rk4_rows(
    x: torch.Tensor,
    u: torch.Tensor,
    dt: float,
    S: torch.Tensor,
    C: torch.Tensor,
    c: torch.Tensor,
    offset: torch.Tensor | None,
    k: list[float],
) -> torch.Tensor:
    """:func:`_rk4` with the state held as contiguous rows (q1, q2, dq1, dq2) of all ``x
    (..., 4)`` at once (:func:`_acceleration_rows`); ``x (..., 4)`` in and out."""
    shape = x.shape
    X = x.reshape(-1, 4).T.contiguous()
    U = u.expand(shape[:-1] + [2]).reshape(-1, 2).T.contiguous()
    o1: torch.Tensor | None = None
    o2: torch.Tensor | None = None
    if offset is not None:
        off = offset.to(x)
        if off.dim() == 2 and x.dim() > 2:
            off = off.reshape([off.shape[0]] + [1] * (x.dim() - 2) + [2])
        O = off.expand(shape[:-1] + [2]).reshape(-1, 2).T.contiguous()
        o1, o2 = O[0], O[1]
    S, C, c = S.to(x), C.to(x), c.to(x)
    q1, q2, w1, w2 = X[0], X[1], X[2], X[3]
    u1, u2 = U[0], U[1]
    h, t = 0.5 * dt, dt / 6.0
    a1, a2 = _acceleration_rows(q1, q2, w1, w2, u1, u2, S, C, c, o1, o2, k)
    p1, p2, r1, r2 = q1 + h * w1, q2 + h * w2, w1 + h * a1, w2 + h * a2
    b1, b2 = _acceleration_rows(p1, p2, r1, r2, u1, u2, S, C, c, o1, o2, k)
    p1, p2, s1, s2 = q1 + h * r1, q2 + h * r2, w1 + h * b1, w2 + h * b2
    c1, c2 = _acceleration_rows(p1, p2, s1, s2, u1, u2, S, C, c, o1, o2, k)
    p1, p2, v1, v2 = q1 + dt * s1, q2 + dt * s2, w1 + dt * c1, w2 + dt * c2
    d1, d2 = _acceleration_rows(p1, p2, v1, v2, u1, u2, S, C, c, o1, o2, k)
    out = torch.stack(
        [
            q1 + t * (w1 + 2.0 * r1 + 2.0 * s1 + v1),
            q2 + t * (w2 + 2.0 * r2 + 2.0 * s2 + v2),
            w1 + t * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
            w2 + t * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
        ],
        -1,
    )
    return out.reshape(shape)


class TwoLinkSinusoidalPlant:
    """``plant(x, u)`` = ``Plant(robot, d)(x, u)`` and ``plant.rk4_step(x, u, dt)`` (used by
    ``sim.rollout.integrator_step`` for ``method="rk4"``) for a ``TwoLinkArm`` ``robot`` (its
    lumped constants) and a two-joint :class:`SinusoidalUncertainty` ``d`` (module docstring).
    ``rows``: the RK4 step on contiguous state rows (:func:`_rk4_rows`; 3.1x faster for the
    between-samples re-check's ~30,000 states per call, round-off as the BLAS gives it)."""

    def __init__(self, robot, d: SinusoidalUncertainty, *, rows: bool = False) -> None:
        self.system, self.uncertainty = robot, d
        self.rows = bool(rows)
        self._args = (d.S, d.C, d.c, d.offset, [float(v) for v in robot._constants()])

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        check_last_dim("x", x, 4)
        check_last_dim("u", u, 2)
        return _derivative(x, u, *self._args)

    def rk4_step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        check_last_dim("x", x, 4)
        check_last_dim("u", u, 2)
        return (_rk4_rows if self.rows else _rk4)(x, u, float(dt), *self._args)
