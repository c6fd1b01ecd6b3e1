"""Reference trajectories and nominal controllers.

The paper's reference (section IV): q_d(t) = [pi cos(t - pi/4) + pi/2, pi sin(t - pi/4)], i.e. the
member A = (pi, pi), w = (1, 1), phase = (pi/4, -pi/4), offset = (pi/2, 0) of

    q_d,j(t) = A_j sin(w_j t + phase_j) + offset_j

(pi cos(t - pi/4) = pi sin(t + pi/4)). Its k-th derivative is A_j w_j^k sin(w_j t + phase_j + k pi/2).

Nominal control (paper: PD with Kp = diag(50, 50), Kd = diag(25, 25)), for order n:

    u_nom = sum_{i=1..n} K_i (q_d^(i-1)(t) - x_i)       (n = 2: Kp (q_d - q) + Kd (dq_d - dq))
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ptsf_torch.core.checks import as_vector, check_last_dim
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE

__all__ = ["SinusoidalReference", "LinearFeedbackController"]


class SinusoidalReference:
    """q_d(t) ``(m,)`` and its time derivatives; ``t`` a float or a tensor ``(...)``."""

    def __init__(
        self,
        amplitude: Sequence[float],
        frequency: Sequence[float],
        phase: Sequence[float],
        offset: Sequence[float],
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        m = len(amplitude)
        kw = dict(dtype=dtype, device=device)
        self.amplitude = as_vector("reference.amplitude", amplitude, m, **kw)
        self.frequency = as_vector("reference.frequency", frequency, m, **kw)
        self.phase = as_vector("reference.phase", phase, m, **kw)
        self.offset = as_vector("reference.offset", offset, m, **kw)
        self.dim = m

    def derivative(self, t: float | torch.Tensor, order: int = 0) -> torch.Tensor:
        """``d^order q_d / dt^order`` of shape ``(..., m)`` for ``t (...)``."""
        t = torch.as_tensor(t, dtype=self.amplitude.dtype, device=self.amplitude.device)
        arg = t.unsqueeze(-1) * self.frequency + self.phase + order * math.pi / 2
        out = self.amplitude * self.frequency**order * torch.sin(arg)
        return out + self.offset if order == 0 else out

    def __call__(self, t: float | torch.Tensor, orders: int = 1) -> torch.Tensor:
        """Stacked ``[q_d, dq_d, ..., q_d^(orders-1)]`` of shape ``(..., orders * m)``."""
        return torch.cat([self.derivative(t, k) for k in range(orders)], dim=-1)


class LinearFeedbackController:
    """u_nom = sum_i K_i (q_d^(i-1) - x_i); ``gains`` is one diagonal (list of m) per order.

    Shapes: ``t`` float, ``x (..., m*n)`` -> ``u (..., m)``.
    """

    def __init__(
        self,
        reference: SinusoidalReference,
        gains: Sequence[Sequence[float]],
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        m = reference.dim
        if len(gains) < 1:
            raise ConfigError(expected("gains", "one list of gains per state block", gains))
        self.reference = reference
        self.order = len(gains)
        self.m = m
        self.gains = torch.stack(
            [
                as_vector(f"gains[{i}]", k, m, dtype=dtype, device=device)
                for i, k in enumerate(gains)
            ]
        )

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        check_last_dim("x", x, self.order * self.m)
        target = self.reference(t, self.order).to(x)
        err = (target - x).reshape(*x.shape[:-1], self.order, self.m)
        return (err * self.gains.to(x)).sum(-2)


def pd_controller(
    reference: SinusoidalReference,
    kp: Sequence[float],
    kd: Sequence[float],
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: str | torch.device = "cpu",
) -> LinearFeedbackController:
    """PD nominal controller (n = 2): u = Kp (q_d - q) + Kd (dq_d - dq)."""
    return LinearFeedbackController(reference, [kp, kd], dtype=dtype, device=device)


__all__.append("pd_controller")
