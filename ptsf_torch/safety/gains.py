"""Gains of the barrier chain (paper Theorem 1).

For i < n the gains must satisfy c_i > max{0, -dh_i(t0) / h_i(t0)} at each window start t0; they
are chosen from the current state, per run and per barrier, as

    c_i = min(ceiling, max(floor, (1 + margin) * max{0, -dh_i(t0)/h_i(t0)} + margin))

(h_i(t0) -> 0 with dh_i(t0) < 0 needs an unbounded gain: the ceiling, by default kappa / dt, the
largest rate the sampled loop supports, is used and the entry is flagged ``gain_violated``).
c_n > 0 is a constant from the configuration.

Two policies (``kind``, ``GAIN_POLICIES``):

- ``theorem1``: the rule above, per barrier, from the state alone (the paper);
- ``feasible``: the rule's gains (or the ``fixed`` ones) as lower bounds, kept exactly where the
  tightened QP at the window start has a solution with the margin ``feasibility_margin`` and
  raised by the least amount where it has not (infeasible, or closer than that margin), so
  that it has one (an LP per run, solved exactly, safety.feasibility; order n = 2). This gives
  feasibility at the window start only, not for all x and t in the window. Where no such
  gains exist the rule's gains are kept and the Farkas certificate of the infeasible
  constraint set is recorded (``BarrierChain.infeasibility_certificate``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ptsf_torch.core.exceptions import ValueRangeError, expected
from ptsf_torch.core.settings import GAIN_CEILING, GAIN_FEASIBILITY_MARGIN, GAIN_FLOOR, GAIN_MARGIN

__all__ = ["GainPolicy", "GAIN_POLICIES", "theorem1_gains"]

#: gain policies (``GainPolicy.kind``)
GAIN_POLICIES = ("theorem1", "feasible")


def _positive_numbers(value, *, scalar: bool = False) -> bool:
    """Finite numbers > 0: one number, or (unless ``scalar``) any nested list of them; no bools
    or strings."""
    if isinstance(value, bool) or (scalar and not isinstance(value, int | float)):
        return False
    try:
        t = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        return False
    return t.numel() > 0 and bool(torch.isfinite(t).all() and (t > 0).all())


def theorem1_gains(
    h: torch.Tensor, dh: torch.Tensor, margin: float, floor: float, ceiling: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rule's gains c ``(R, d_h)`` and Theorem 1's bound max{0, -dh/h} ``(R, d_h)`` from
    h_i(t0), dh_i(t0) (module docstring; h = 0 with dh < 0 gives an infinite bound).
    TorchScript-compatible: the exported controller calls it too."""
    safe_h = torch.where(h != 0, h, torch.ones_like(h))
    blow = torch.where(dh < 0, torch.full_like(h, math.inf), torch.zeros_like(h))
    bound = torch.where(h != 0, -dh / safe_h, blow).clamp_min(0.0)
    c = torch.clamp((1 + margin) * bound + margin, min=floor, max=max(ceiling, floor))
    return c, bound


@dataclass
class GainPolicy:
    """How chain gains are chosen. ``c_last``: c_n (scalar or one per barrier). ``fixed``: if
    given, c_1..c_{n-1} are these constants instead of the Theorem 1 rule (the theorem's
    condition is then only checked and reported)."""

    c_last: float | Sequence[float] = 1.0
    floor: float = GAIN_FLOOR
    margin: float = GAIN_MARGIN
    ceiling: float | None = GAIN_CEILING
    fixed: Sequence[float] | None = None
    #: ``theorem1`` | ``feasible`` (module docstring)
    kind: str = "theorem1"
    #: margin rho of the ``feasible`` policy (input units per normalised QP row)
    feasibility_margin: float = GAIN_FEASIBILITY_MARGIN

    def __post_init__(self) -> None:
        if self.kind not in GAIN_POLICIES:
            raise ValueRangeError(expected("kind", f"one of {list(GAIN_POLICIES)}", self.kind))
        if not (isinstance(self.feasibility_margin, int | float) and self.feasibility_margin >= 0):
            raise ValueRangeError(
                expected("feasibility_margin", "a number >= 0", self.feasibility_margin)
            )
        if not _positive_numbers(self.c_last):
            raise ValueRangeError(expected("c_last", "finite numbers > 0", self.c_last))
        if not _positive_numbers(self.floor, scalar=True):
            raise ValueRangeError(expected("floor", "a finite number > 0", self.floor))
        if not _positive_numbers(self.margin, scalar=True):
            raise ValueRangeError(
                expected("margin", "a finite number > 0 (strict inequality)", self.margin)
            )
        if self.ceiling is not None and not (
            _positive_numbers(self.ceiling, scalar=True) and self.ceiling >= self.floor
        ):
            raise ValueRangeError(
                expected("ceiling", f"a number >= floor = {self.floor} (finite)", self.ceiling)
            )
        if self.fixed is not None and not _positive_numbers(self.fixed):
            raise ValueRangeError(expected("fixed", "finite numbers > 0", self.fixed))

    def choose(
        self, i: int, h: torch.Tensor, dh: torch.Tensor, default_ceiling: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Gain c_{i+1} ``(R, d_h)`` from h_i(t0), dh_i(t0) ``(R, d_h)``, and whether the
        theorem's condition is violated (capped) for each entry. ``default_ceiling`` applies when
        ``ceiling`` is None (the chain passes kappa / dt)."""
        ceiling = default_ceiling if self.ceiling is None else self.ceiling
        c, bound = theorem1_gains(h, dh, float(self.margin), float(self.floor), float(ceiling))
        if self.fixed is not None:
            c = torch.as_tensor(self.fixed, dtype=h.dtype, device=h.device)
            c = (c[i] if c.ndim else c).expand_as(h).clone()
        violated = ~(c > bound)
        return c, violated

    def last(self, like: torch.Tensor) -> torch.Tensor:
        return (
            torch.as_tensor(self.c_last, dtype=like.dtype, device=like.device)
            .expand_as(like)
            .clone()
        )
