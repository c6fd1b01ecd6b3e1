"""Rigid-body manipulators as second-order control-affine systems.

    M(q) ddq + C(q, dq) + G(q) = u + (unknown torques)
    x = [q, dq],  f(x) = M^-1(q) (-C(q, dq) - G(q)),  g(x) = M^-1(q)      (paper section IV)

``C(q, dq)`` is the Coriolis/centrifugal *vector* (C_matrix(q, dq) dq in Murray, Li and Sastry's
notation). Shapes: ``q, dq (..., m)``; ``M (..., m, m)``; ``C, G (..., m)``.
"""

from __future__ import annotations

from abc import abstractmethod

import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.dynamics.systems import ControlAffineSystem

__all__ = ["Manipulator"]


class Manipulator(ControlAffineSystem):
    """Base class: subclasses give M, C, G (and potential energy); f and g are derived."""

    def __init__(
        self, dof: int, dtype: torch.dtype = DEFAULT_DTYPE, device: str | torch.device = "cpu"
    ) -> None:
        super().__init__(order=2, block_dim=dof)
        self.dtype = dtype
        self.device = torch.device(device)

    @property
    def dof(self) -> int:
        return self.block_dim

    @property
    def joint_units(self) -> tuple[str, ...]:
        """The unit of each joint coordinate q_i, ``(m,)``: ``"rad"`` (revolute, the default)
        or ``"m"`` (prismatic); figure labels use it."""
        return ("rad",) * self.dof

    @abstractmethod
    def dynamics_terms(
        self, q: torch.Tensor, dq: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(M (..., m, m), C (..., m), G (..., m))`` at ``q, dq (..., m)``."""

    @abstractmethod
    def potential_energy(self, q: torch.Tensor) -> torch.Tensor:
        """Gravitational potential energy ``(...)``."""

    @abstractmethod
    def frame_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Cartesian positions ``(..., m + 1, 3)`` of the joint origins (first joint first) and
        the tip (forward kinematics); used by task-space barriers and plots."""

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        return self.dynamics_terms(q, torch.zeros_like(q))[0]

    def coriolis(self, q: torch.Tensor, dq: torch.Tensor) -> torch.Tensor:
        return self.dynamics_terms(q, dq)[1]

    def gravity(self, q: torch.Tensor) -> torch.Tensor:
        return self.dynamics_terms(q, torch.zeros_like(q))[2]

    def kinetic_energy(self, q: torch.Tensor, dq: torch.Tensor) -> torch.Tensor:
        M = self.mass_matrix(q)
        return 0.5 * (dq.unsqueeze(-2) @ M @ dq.unsqueeze(-1)).squeeze(-1).squeeze(-1)

    def total_energy(self, x: torch.Tensor) -> torch.Tensor:
        q, dq = self.split(x)
        return self.kinetic_energy(q, dq) + self.potential_energy(q)

    def f_and_g(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f = M^-1 (-C - G) ``(..., m)`` and g = M^-1 ``(..., m, m)`` from one Cholesky of M.

        Where M is singular or not positive definite (a degenerate model or state), f and g are
        NaN for that batch entry only: one bad run never raises for the whole batch (the rollout
        reports or isolates the run, see sim.rollout.rollout ``on_fault``)."""
        check_last_dim("x", x, self.state_dim)
        q, dq = self.split(x)
        M, C, G = self.dynamics_terms(q, dq)
        L, info = torch.linalg.cholesky_ex(M)
        eye = torch.eye(self.dof, dtype=x.dtype, device=x.device).expand_as(M)
        g = torch.cholesky_solve(eye, L)
        if bool((info != 0).any()):
            g = torch.where((info != 0)[..., None, None], torch.full_like(g, float("nan")), g)
        g = 0.5 * (g + g.transpose(-1, -2))
        f = -(g @ (C + G).unsqueeze(-1)).squeeze(-1)
        return f, g

    def inverse_dynamics(
        self, q: torch.Tensor, dq: torch.Tensor, ddq: torch.Tensor
    ) -> torch.Tensor:
        """Joint torques ``(..., m)`` that produce ``ddq``: M ddq + C + G."""
        M, C, G = self.dynamics_terms(q, dq)
        return (M @ ddq.unsqueeze(-1)).squeeze(-1) + C + G
