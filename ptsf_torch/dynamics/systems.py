"""Control-affine systems in controllable canonical form (paper eq. 1).

Batching convention (used everywhere in ptsf_torch): tensors carry arbitrary leading batch
dimensions ``...`` and the quantity's own dimension last. A state of a system of order ``n`` with
``m``-dimensional blocks is ``x = [x_1, ..., x_n]`` of shape ``(..., m * n)``; inputs ``u`` and the
drift ``f(x)`` are ``(..., m)``; the input matrix ``g(x)`` is ``(..., m, m)``. Monte Carlo runs are
the leading batch dimension ``R``. Flattening happens only at the QP boundary.

    x_i' = x_{i+1}                 i = 1, ..., n - 1
    x_n' = f(x) + g(x) u + d(x)    (eq. 1)

``f`` and ``g`` are the known model (what controllers see); ``d`` is the unknown part, kept
separate so the simulator integrates the true plant while controllers only use ``f``, ``g`` and a
learned model of ``d``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.exceptions import ValueRangeError, expected

__all__ = ["ControlAffineSystem", "Plant", "plant_for", "IntegratorChain"]

Uncertainty = Callable[[torch.Tensor], torch.Tensor]


class ControlAffineSystem(ABC):
    """Known part (f, g) of a system in controllable canonical form of order ``n``, block size ``m``.

    Subclasses implement :meth:`f_and_g` (one factorisation for both is usually cheapest).
    """

    def __init__(self, order: int, block_dim: int) -> None:
        if not (isinstance(order, int) and order >= 1):
            raise ValueRangeError(expected("order", "an integer >= 1", order))
        if not (isinstance(block_dim, int) and block_dim >= 1):
            raise ValueRangeError(expected("block_dim", "an integer >= 1", block_dim))
        self.order = order
        self.block_dim = block_dim

    @property
    def state_dim(self) -> int:
        return self.order * self.block_dim

    def split(self, x: torch.Tensor) -> list[torch.Tensor]:
        """``x (..., m*n)`` -> ``[x_1, ..., x_n]``, each ``(..., m)``."""
        check_last_dim("x", x, self.state_dim)
        return list(x.split(self.block_dim, dim=-1))

    @abstractmethod
    def f_and_g(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Known drift ``f(x) (..., m)`` and input matrix ``g(x) (..., m, m)`` for ``x (..., m*n)``."""

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return self.f_and_g(x)[0]

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return self.f_and_g(x)[1]

    def dynamics(
        self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor | None = None
    ) -> torch.Tensor:
        """State derivative ``(..., m*n)`` of eq. 1 with known part only, or plus ``d (..., m)``."""
        f, g = self.f_and_g(x)
        acc = f + (g @ u.unsqueeze(-1)).squeeze(-1)
        if d is not None:
            acc = acc + d
        return torch.cat([x[..., self.block_dim :], acc], dim=-1)


class Plant:
    """The true system the simulator integrates: known model plus unknown ``d(x)``.

    ``uncertainty`` maps ``x (..., m*n)`` to ``d(x) (..., m)``; ``None`` means d = 0.
    """

    def __init__(self, system: ControlAffineSystem, uncertainty: Uncertainty | None = None):
        self.system = system
        self.uncertainty = uncertainty

    def d(self, x: torch.Tensor) -> torch.Tensor:
        if self.uncertainty is None:
            return torch.zeros(*x.shape[:-1], self.system.block_dim, dtype=x.dtype, device=x.device)
        return self.uncertainty(x)

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        d = None if self.uncertainty is None else self.uncertainty(x)
        return self.system.dynamics(x, u, d)


def plant_for(system: ControlAffineSystem, uncertainty, *, exact: bool = False) -> Callable:
    """The true plant of ``system`` with ``uncertainty`` for many gradient-free evaluations: a
    fused plant where the uncertainty or the system offers one (``uncertainty.fused_plant(system,
    exact=...)``, then ``system.fused_plant(uncertainty, exact=...)``; e.g. robots.payload's,
    equal to round-off, and robots.two_link_plant's, bit-identical with ``exact`` and with an
    RK4 step on state rows without), else :class:`Plant`.
    ``exact``: only a plant bit-identical to :class:`Plant` (the closed-loop rollouts). A
    plug-in hook, so that this module imports no robot code."""
    for owner, other in ((uncertainty, system), (system, uncertainty)):
        make = getattr(owner, "fused_plant", None)
        fused = make(other, exact=exact) if make is not None else None
        if fused is not None:
            return fused
    return Plant(system, uncertainty)


class IntegratorChain(ControlAffineSystem):
    """Chain of ``n`` integrators with block size ``m``: f = 0, g = gain * I (any order)."""

    def __init__(
        self,
        order: int,
        block_dim: int,
        input_gain: float = 1.0,
        dtype: torch.dtype | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        # dtype/device are accepted so the config pipeline (compose.build_setup) can build it like a
        # robot; f and g take both from the state.
        super().__init__(order, block_dim)
        self.input_gain = float(input_gain)

    def f_and_g(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_last_dim("x", x, self.state_dim)
        batch = x.shape[:-1]
        m = self.block_dim
        f = torch.zeros(*batch, m, dtype=x.dtype, device=x.device)
        g = self.input_gain * torch.eye(m, dtype=x.dtype, device=x.device).expand(*batch, m, m)
        return f, g
