"""Nominal laws u_nom(t, x): the config group ``nominal`` (``_target_`` + its keyword arguments).

Every factory here takes the reference, the system's ``order`` n and dof m (from the composed
robot) and ``dtype``/``device``, plus its own keys; it returns a callable ``u_nom = law(t, x)``
with ``x (..., m*n)`` -> ``u (..., m)``. A law of your own is one function or class with the
same keyword arguments, named by ``nominal._target_`` in a config (README, "Bring your own").

- :func:`linear_feedback` (default, the paper's PD for n = 2):
  u = sum_i K_i (q_d^(i-1) - x_i) = Kp (q_d - q) + Kd (dq_d - dq)
- :class:`CascadedPD` (n = 2, no velocity feedforward): u = Kp e + Kv (Kp e - dq), e = q_d - q
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ptsf_torch.control.reference import LinearFeedbackController, SinusoidalReference
from ptsf_torch.core.checks import as_vector, check_last_dim
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE

__all__ = ["CascadedPD", "linear_feedback"]


def linear_feedback(
    reference: SinusoidalReference,
    *,
    order: int,
    kp: Sequence[float] | None = None,
    kd: Sequence[float] | None = None,
    gains: Sequence[Sequence[float]] | None = None,
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: str | torch.device = "cpu",
) -> LinearFeedbackController:
    """u = sum_i K_i (q_d^(i-1) - x_i): ``gains`` (one list per state block, any order n) or,
    for n = 2, ``kp`` and ``kd`` (``gains`` takes precedence)."""
    chosen = [kp, kd] if gains is None else [list(k) for k in gains]
    if len(chosen) != order or any(k is None for k in chosen):
        raise ConfigError(
            expected("gains", f"{order} gain lists (one per state block, order n = {order})", gains)
        )
    return LinearFeedbackController(reference, chosen, dtype=dtype, device=device)


class CascadedPD:
    """u = Kp e + Kv (Kp e - dq) with e = q_d - q (n = 2): a velocity loop around the position
    loop, without the dq_d feedforward of the PD law. ``kp``, ``kv``: m gains each (or one)."""

    def __init__(
        self,
        reference: SinusoidalReference,
        *,
        order: int,
        kp: float | Sequence[float],
        kv: float | Sequence[float],
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        if order != 2:
            raise ConfigError(expected("order", "2 (position and velocity blocks)", order))
        self.reference, self.m = reference, reference.dim
        self.kp = as_vector("kp", kp, self.m, dtype=dtype, device=device)
        self.kv = as_vector("kv", kv, self.m, dtype=dtype, device=device)

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        check_last_dim("x", x, 2 * self.m)
        q_d = self.reference(t, 1).to(x)
        e = q_d - x[..., : self.m]
        v = self.kp.to(x) * e
        return v + self.kv.to(x) * (v - x[..., self.m :])
