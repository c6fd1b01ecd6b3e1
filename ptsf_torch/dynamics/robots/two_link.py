"""Analytic planar two-link arm in a vertical plane (Murray, Li and Sastry 1994, ch. 4).

Angles from the x-axis: q1 absolute, q2 relative to link 1; gravity along -y. With masses m_i,
lengths l_i, centre-of-mass distances r_i and link inertias I_i about the centre of mass:

    M11 = I1 + I2 + m1 r1^2 + m2 (l1^2 + r2^2 + 2 l1 r2 cos q2)
    M12 = M21 = I2 + m2 (r2^2 + l1 r2 cos q2),     M22 = I2 + m2 r2^2
    C = [-h (2 dq1 dq2 + dq2^2), h dq1^2],         h = m2 l1 r2 sin q2
    G = [(m1 r1 + m2 l1) g cos q1 + m2 r2 g cos(q1 + q2), m2 r2 g cos(q1 + q2)]

The paper's arm (section IV): unit masses and lengths, uniform rods (r = l/2, I = m l^2 / 12).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ptsf_torch.core.checks import as_vector, check_last_dim, check_positive
from ptsf_torch.core.exceptions import ValueRangeError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.dynamics.robots.base import Manipulator
from ptsf_torch.dynamics.robots.two_link_terms import f_and_g as closed_f_and_g
from ptsf_torch.dynamics.robots.two_link_terms import state_derivative

__all__ = ["TwoLinkArm"]


class TwoLinkArm(Manipulator):
    """Two-link arm; every parameter is a scalar (both links) or a pair."""

    def __init__(
        self,
        masses: float | Sequence[float] = 1.0,
        lengths: float | Sequence[float] = 1.0,
        com: float | Sequence[float] | None = None,
        inertias: float | Sequence[float] | None = None,
        gravity: float = 9.81,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(dof=2, dtype=dtype, device=device)
        kw = dict(dtype=dtype, device=self.device)
        self.masses = as_vector("masses", masses, 2, positive=True, **kw)
        self.lengths = as_vector("lengths", lengths, 2, positive=True, **kw)
        self.com = (
            0.5 * self.lengths if com is None else as_vector("com", com, 2, positive=True, **kw)
        )
        if (self.com > self.lengths).any():
            raise ValueRangeError(expected("com", "0 < com <= length", com))
        self.inertias = (
            self.masses * self.lengths**2 / 12.0
            if inertias is None
            else as_vector("inertias", inertias, 2, **kw)
        )
        if (self.inertias < 0).any():
            raise ValueRangeError(expected("inertias", "numbers >= 0", inertias))
        self.g0 = check_positive("gravity", gravity) if gravity != 0 else 0.0

    def _constants(self) -> tuple[float, ...]:
        """Lumped parameters as Python floats (the control loop evaluates the model thousands of
        times; scalar constants avoid a tensor op per parameter per call)."""
        if getattr(self, "_lumped", None) is None:
            m1, m2 = (float(v) for v in self.masses)
            l1 = float(self.lengths[0])
            r1, r2 = (float(v) for v in self.com)
            i1, i2 = (float(v) for v in self.inertias)
            self._lumped = (
                i1 + i2 + m1 * r1**2 + m2 * (l1**2 + r2**2),  # a1: M11 = a1 + 2 a2 cos q2
                m2 * l1 * r2,  # a2
                i2 + m2 * r2**2,  # a3: M12 = a3 + a2 cos q2, M22 = a3
                (m1 * r1 + m2 * l1) * self.g0,  # gravity coefficients
                m2 * r2 * self.g0,
            )
        return self._lumped

    def dynamics_terms(self, q, dq):
        check_last_dim("q", q, 2)
        check_last_dim("dq", dq, 2)
        a1, a2, a3, g1, g2 = self._constants()
        q1, q2 = q[..., 0], q[..., 1]
        dq1, dq2 = dq[..., 0], dq[..., 1]
        c2 = torch.cos(q2)
        m12 = a3 + a2 * c2
        M = torch.stack([a1 + 2 * a2 * c2, m12, m12, torch.full_like(c2, a3)], -1).unflatten(
            -1, (2, 2)
        )
        h = a2 * torch.sin(q2)
        C = torch.stack([-h * dq2 * (2 * dq1 + dq2), h * dq1 * dq1], -1)
        c12 = torch.cos(q1 + q2)
        G = torch.stack([g1 * torch.cos(q1) + g2 * c12, g2 * c12], -1)
        return M, C, G

    def f_and_g(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Analytic override: g = M^-1 by the 2 x 2 adjugate (no LAPACK call per control step;
        small batched factorisations dominate the step time otherwise), f = -g (C + G); the
        operations are robots.two_link_terms.f_and_g, shared with the exported controller."""
        check_last_dim("x", x, 4)
        return closed_f_and_g(x, list(self._constants()))

    def dynamics(
        self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor | None = None
    ) -> torch.Tensor:
        """State derivative ``(..., 4)`` of eq. 1, ``[dq, M^-1 (u - C - G) + d]``, in closed form:
        with v = u - C - G and det = M11 M22 - M12^2,

            ddq = [M22 v1 - M12 v2, M11 v2 - M12 v1] / det (+ d),

        the same function as ``f + g u + d`` of :meth:`f_and_g` in about half the tensor
        operations (the simulator evaluates it four times per RK4 step and 40 times per step in
        the between-samples re-check; equal to round-off, tests/dynamics). The operations are
        robots.two_link_terms.state_derivative, shared with the TorchScript plant."""
        check_last_dim("x", x, 4)
        check_last_dim("u", u, 2)
        return state_derivative(x, u, list(self._constants()), d)

    def fused_plant(self, uncertainty, *, exact: bool = False):
        """The TorchScript plant of this arm with a two-joint SinusoidalUncertainty
        (robots.two_link_plant: bit-identical to ``Plant(self, uncertainty)``; without
        ``exact`` its RK4 step on state rows, round-off as the BLAS gives it), or None: another
        d, or a subclass (it may change the dynamics) (``dynamics.systems.plant_for``)."""
        from ptsf_torch.dynamics.robots.two_link_plant import TwoLinkSinusoidalPlant
        from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty

        if type(self) is not TwoLinkArm or type(uncertainty) is not SinusoidalUncertainty:
            return None
        same = uncertainty.m == 2 and uncertainty.state_dim in (None, 4)  # else Plant's error
        return TwoLinkSinusoidalPlant(self, uncertainty, rows=not exact) if same else None

    def coriolis_matrix(self, q: torch.Tensor, dq: torch.Tensor) -> torch.Tensor:
        """Christoffel-form C_matrix ``(..., 2, 2)`` with C_matrix dq = C and dM/dt - 2 C_matrix
        skew-symmetric."""
        h = self.masses[1] * self.lengths[0] * self.com[1] * torch.sin(q[..., 1])
        dq1, dq2 = dq[..., 0], dq[..., 1]
        row1 = torch.stack([-h * dq2, -h * (dq1 + dq2)], -1)
        row2 = torch.stack([h * dq1, torch.zeros_like(h)], -1)
        return torch.stack([row1, row2], -2)

    def potential_energy(self, q):
        m1, m2 = self.masses.to(q)
        l1, _ = self.lengths.to(q)
        r1, r2 = self.com.to(q)
        s1, s12 = torch.sin(q[..., 0]), torch.sin(q[..., 0] + q[..., 1])
        return self.g0 * (m1 * r1 * s1 + m2 * (l1 * s1 + r2 * s12))

    def frame_positions(self, q):
        l1, l2 = self.lengths.to(q)
        q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
        zero = torch.zeros_like(q1)
        elbow = torch.stack([l1 * torch.cos(q1), l1 * torch.sin(q1), zero], -1)
        tip = elbow + torch.stack([l2 * torch.cos(q12), l2 * torch.sin(q12), zero], -1)
        base = torch.zeros_like(elbow)
        return torch.stack([base, elbow, tip], -2)
