"""The true plant of the two-link arm with a sinusoidal d as TorchScript (issue 19: the rollouts'
RK4 step and the between-samples re-check evaluate it 4 and 40 times per control step).

    x' = [dq, M^-1 (u - C - G) + d(x)],   d(x) = sin(q) S^T + cos(q) C^T + c + offset

with the operations of ``dynamics.systems.Plant(TwoLinkArm, SinusoidalUncertainty)`` in the same
order (``TwoLinkArm.dynamics``, ``SinusoidalUncertainty.__call__``, ``sim.rollout.rk4_step``), so
its states are bit-identical (tests/dynamics/robots/test_two_link_plant.py); one scripted call
per RK4 step instead of four eager evaluations (measured at R = 100: RK4 step 483 -> 287-317 us;
one evaluation on (10, 3000, 4) states 7.1 -> 5.7 ms). Built by
``TwoLinkArm.fused_plant`` for ``dynamics.systems.plant_for`` (studies with ``sim.fused_step``).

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


class TwoLinkSinusoidalPlant:
    """``plant(x, u)`` = ``Plant(robot, d)(x, u)`` and ``plant.rk4_step(x, u, dt)`` (used by
    ``sim.rollout.integrator_step`` for ``method="rk4"``) for a ``TwoLinkArm`` ``robot`` (its
    lumped constants) and a two-joint :class:`SinusoidalUncertainty` ``d`` (module docstring)."""

    def __init__(self, robot, d: SinusoidalUncertainty) -> None:
        self.system, self.uncertainty = robot, d
        self._args = (d.S, d.C, d.c, d.offset, [float(v) for v in robot._constants()])

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        check_last_dim("x", x, 4)
        check_last_dim("u", u, 2)
        return _derivative(x, u, *self._args)

    def rk4_step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        check_last_dim("x", x, 4)
        check_last_dim("u", u, 2)
        return _rk4(x, u, float(dt), *self._args)
