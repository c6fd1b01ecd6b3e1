"""The contract every :class:`~ptsf_torch.dynamics.robots.Manipulator` must satisfy, as a pytest
base class.

    M(q) ddq + C(q, dq) + G(q) = u,   f = -M^-1 (C + G),   g = M^-1

with C the Coriolis/centrifugal *vector*. The checks are physics identities, so they hold for any
correct rigid-body model whatever its parameters; each is written against an independent
reference (finite differences of M, autograd of the potential, a linear solve, a rollout of the
plant with zero input).

Subclass :class:`RobotContract` in a test file, override :meth:`RobotContract.make_robot` and set
the tolerance attributes your model needs (the defaults are those the shipped arms pass)::

    from ptsf_torch.testing import RobotContract

    class TestMyArm(RobotContract):
        planar = True            # every frame stays in z = 0
        energy_horizon = 1.0     # [s] of the zero-input energy check

        def make_robot(self):
            return MyArm(link_lengths=(0.8, 0.6))

pytest then collects every ``test_...`` method below for ``TestMyArm``.
"""

from __future__ import annotations

import torch

from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout

__all__ = ["RobotContract", "ZeroInput", "random_states", "rel_err"]

F64 = torch.float64


def random_states(m: int, batch=(4,), seed: int = 0, q_range: float = 3.0, dq_scale: float = 1.5):
    """Seeded ``q ~ U[-q_range, q_range]``, ``dq ~ N(0, dq_scale^2)``, each ``(*batch, m)``."""
    gen = torch.Generator().manual_seed(seed)
    q = (2 * torch.rand(*batch, m, generator=gen, dtype=F64) - 1) * q_range
    dq = dq_scale * torch.randn(*batch, m, generator=gen, dtype=F64)
    return q, dq


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (max-norm relative error)."""
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


def _quad(v, A, w):
    return (v.unsqueeze(-2) @ A @ w.unsqueeze(-1)).squeeze(-1).squeeze(-1)


class ZeroInput:
    """A controller with u = 0 for every run (simulate.Controller protocol)."""

    def __init__(self, m: int):
        self.m = m

    def reset(self, t0, x0):
        pass

    def __call__(self, t, x):
        return torch.zeros(x.shape[0], self.m, dtype=x.dtype, device=x.device), {}


class RobotContract:
    """Pytest checks of a manipulator model (module docstring); override :meth:`make_robot`
    and, where your model needs them, the tolerance attributes below::

        class TestMyArm(RobotContract):
            def make_robot(self):
                return MyArm(...)
    """

    #: central-difference step for dM/dq
    fd_step: float = 1e-6
    #: the smallest admissible eigenvalue of M(q) (a physical bound, not just > 0)
    min_mass_eigenvalue: float = 1e-3
    #: relative error of re-evaluations of the same quantity (M symmetric, M(q) vs M(q, dq), T)
    rtol_exact: float = 1e-14
    #: relative error of closed-form identities (G = dV/dq, f = -M^-1 (C + G), d additive)
    rtol_identity: float = 1e-12
    #: absolute error of C's homogeneity in dq (and |C(q, 0)|)
    atol_identity: float = 1e-13
    #: relative error of the finite-difference identities (skew symmetry, Christoffel form)
    rtol_fd: float = 1e-6
    #: inverse dynamics round trip and g M = I
    tol_inverse: float = 1e-11
    #: power balance dE/dt = dq . u
    rtol_power: float = 1e-10
    #: batched evaluation against element by element
    tol_batch: float = 1e-13
    #: rigid forward kinematics: constant distances between consecutive frames
    tol_frames: float = 1e-13
    #: the first frame (first joint) lies at the origin within this
    atol_origin: float = 1e-15
    #: a planar arm: every frame has z = 0 (within ``atol_origin``)
    planar: bool = False
    #: the test states must exercise the velocity terms (|dq^T Mdot dq| above this)
    min_velocity_scale: float = 1e-2
    #: |G| at the test states exceeds this (0 for a robot without gravity)
    min_gravity: float = 1.0
    #: zero-input rollout: horizon [s], step [s] (RK4), allowed relative energy drift, and how
    #: far [rad] the arm must move (the motion is not trivial)
    energy_horizon: float = 0.2
    energy_dt: float = 1e-3
    energy_rtol: float = 1e-6
    energy_min_motion: float = 0.05

    def make_robot(self):
        """The manipulator under test (called once per test; cache it if it is expensive)."""
        raise NotImplementedError("override make_robot() to return the robot under test")

    # ------------------------------------------------------------------------------ helpers
    def _mdot(self, robot, q, dq):
        """dM/dt = d/ds M(q + s dq) at s = 0 by central differences."""
        h = self.fd_step
        return (robot.mass_matrix(q + h * dq) - robot.mass_matrix(q - h * dq)) / (2 * h)

    # -------------------------------------------------------------------------------- checks
    def test_mass_matrix_symmetric_positive_definite(self):
        robot = self.make_robot()
        q, _ = random_states(robot.dof, batch=(16,), seed=1)
        M = robot.mass_matrix(q)
        assert M.shape == (16, robot.dof, robot.dof)
        assert M.dtype == F64
        assert rel_err(M, M.transpose(-1, -2)) < self.rtol_exact
        eig = torch.linalg.eigvalsh(M)
        assert bool((eig > self.min_mass_eigenvalue).all()), eig.min()

    def test_mass_matrix_independent_of_velocity(self):
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(4,), seed=2)
        M_dq = robot.dynamics_terms(q, dq)[0]
        torch.testing.assert_close(M_dq, robot.mass_matrix(q), rtol=self.rtol_exact, atol=0)

    def test_skew_symmetry_property(self):
        """dq^T (dM/dt) dq = 2 dq^T C(q, dq) (energy balance; Murray, Li and Sastry lemma 4.2)."""
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(8,), seed=3)
        lhs = _quad(dq, self._mdot(robot, q, dq), dq)
        rhs = 2 * (dq * robot.coriolis(q, dq)).sum(-1)
        scale = lhs.abs().max()
        assert scale > self.min_velocity_scale  # the states really exercise the velocity terms
        assert float((lhs - rhs).abs().max() / scale) < self.rtol_fd

    def test_coriolis_matches_christoffel_form(self):
        """C_i = sum_jk (dM_ij/dq_k - 1/2 dM_jk/dq_i) dq_j dq_k (stronger than the skew
        property: it also catches errors orthogonal to dq)."""
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(6,), seed=4)
        m, h = robot.dof, self.fd_step
        eye = torch.eye(m, dtype=F64)
        # dM[..., k, i, j] = dM_ij / dq_k
        dM = torch.stack(
            [
                (robot.mass_matrix(q + h * eye[k]) - robot.mass_matrix(q - h * eye[k])) / (2 * h)
                for k in range(m)
            ],
            dim=-3,
        )
        C_ref = torch.einsum("...kij,...j,...k->...i", dM, dq, dq) - 0.5 * torch.einsum(
            "...ijk,...j,...k->...i", dM, dq, dq
        )
        assert rel_err(robot.coriolis(q, dq), C_ref) < self.rtol_fd

    def test_coriolis_is_quadratic_in_velocity(self):
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(4,), seed=5)
        C = robot.coriolis(q, dq)
        tol = dict(rtol=self.rtol_identity, atol=self.atol_identity)
        torch.testing.assert_close(robot.coriolis(q, 2.5 * dq), 6.25 * C, **tol)
        torch.testing.assert_close(robot.coriolis(q, -dq), C, **tol)
        assert robot.coriolis(q, torch.zeros_like(dq)).abs().max() < self.atol_identity

    def test_gravity_is_gradient_of_potential(self):
        robot = self.make_robot()
        q, _ = random_states(robot.dof, batch=(8,), seed=6)
        qg = q.clone().requires_grad_(True)
        V = robot.potential_energy(qg)
        assert V.shape == (8,)
        (dV,) = torch.autograd.grad(V.sum(), qg)
        G = robot.gravity(q)
        assert G.abs().max() > self.min_gravity
        assert rel_err(G, dV) < self.rtol_identity

    def test_f_and_g_consistent_with_dynamics_terms(self):
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(8,), seed=7)
        x = torch.cat([q, dq], -1)
        M, C, G = robot.dynamics_terms(q, dq)
        f, g = robot.f_and_g(x)
        assert f.shape == (8, robot.dof) and g.shape == (8, robot.dof, robot.dof)
        eye = torch.eye(robot.dof, dtype=F64).expand_as(M)
        torch.testing.assert_close(g @ M, eye, rtol=0, atol=self.tol_inverse)
        f_ref = -torch.linalg.solve(M, (C + G).unsqueeze(-1)).squeeze(-1)
        assert rel_err(f, f_ref) < self.rtol_identity
        torch.testing.assert_close(robot.f(x), f, rtol=0, atol=0)
        torch.testing.assert_close(robot.g(x), g, rtol=0, atol=0)

    def test_dynamics_and_inverse_dynamics_round_trip(self):
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(8,), seed=8)
        x = torch.cat([q, dq], -1)
        gen = torch.Generator().manual_seed(80)
        u = 5 * torch.randn(8, robot.dof, generator=gen, dtype=F64)
        d = torch.randn(8, robot.dof, generator=gen, dtype=F64)
        f, g = robot.f_and_g(x)
        ddq = f + (g @ u.unsqueeze(-1)).squeeze(-1)
        tau = robot.inverse_dynamics(q, dq, ddq)
        assert rel_err(tau, u) < self.tol_inverse
        dx = robot.dynamics(x, u)
        torch.testing.assert_close(dx[..., : robot.dof], dq, rtol=0, atol=0)
        assert rel_err(dx[..., robot.dof :], ddq) < self.rtol_exact
        # d enters additively as an acceleration (eq. 1), not through g.
        dx_d = robot.dynamics(x, u, d)
        assert rel_err(dx_d[..., robot.dof :] - dx[..., robot.dof :], d) < self.rtol_identity
        # the Plant integrates the known model plus its uncertainty
        plant = Plant(robot, uncertainty=lambda xx: d)
        torch.testing.assert_close(plant(x, u), dx_d, rtol=0, atol=0)

    def test_power_balance(self):
        """dE/dt = dq . u along x' = f + g u (passivity: the total energy is only changed by u)."""
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(6,), seed=9)
        x = torch.cat([q, dq], -1).requires_grad_(True)
        gen = torch.Generator().manual_seed(90)
        u = 3 * torch.randn(6, robot.dof, generator=gen, dtype=F64)
        (dE,) = torch.autograd.grad(robot.total_energy(x).sum(), x)
        with torch.no_grad():
            Edot = (dE * robot.dynamics(x, u)).sum(-1)
            power = (dq * u).sum(-1)
        assert float((Edot - power).abs().max() / power.abs().max()) < self.rtol_power

    def test_kinetic_energy_is_half_dq_M_dq(self):
        robot = self.make_robot()
        q, dq = random_states(robot.dof, batch=(5,), seed=10)
        T = robot.kinetic_energy(q, dq)
        assert bool((T > 0).all())
        ref = 0.5 * torch.einsum("bi,bij,bj->b", dq, robot.mass_matrix(q), dq)
        assert rel_err(T, ref) < self.rtol_exact
        E = robot.total_energy(torch.cat([q, dq], -1))
        assert rel_err(E, T + robot.potential_energy(q)) < self.rtol_exact

    def test_batched_evaluation_matches_elementwise(self):
        robot = self.make_robot()
        m = robot.dof
        q, dq = random_states(m, batch=(3, 5), seed=11)
        gen = torch.Generator().manual_seed(110)
        ddq = torch.randn(3, 5, m, generator=gen, dtype=F64)
        u = torch.randn(3, 5, m, generator=gen, dtype=F64)
        x = torch.cat([q, dq], -1)
        M, C, G = robot.dynamics_terms(q, dq)
        f, g = robot.f_and_g(x)
        V = robot.potential_energy(q)
        E = robot.total_energy(x)
        P = robot.frame_positions(q)
        tau = robot.inverse_dynamics(q, dq, ddq)
        dx = robot.dynamics(x, u)
        assert M.shape == (3, 5, m, m) and C.shape == G.shape == f.shape == tau.shape == (3, 5, m)
        assert g.shape == (3, 5, m, m) and V.shape == E.shape == (3, 5)
        assert P.shape == (3, 5, m + 1, 3) and dx.shape == (3, 5, 2 * m)
        tol = dict(rtol=self.tol_batch, atol=self.tol_batch)
        for i in range(3):
            for j in range(5):
                qi, dqi, xi = q[i, j], dq[i, j], x[i, j]
                Mi, Ci, Gi = robot.dynamics_terms(qi, dqi)
                fi, gi = robot.f_and_g(xi)
                torch.testing.assert_close(M[i, j], Mi, **tol)
                torch.testing.assert_close(C[i, j], Ci, **tol)
                torch.testing.assert_close(G[i, j], Gi, **tol)
                torch.testing.assert_close(f[i, j], fi, **tol)
                torch.testing.assert_close(g[i, j], gi, **tol)
                torch.testing.assert_close(V[i, j], robot.potential_energy(qi), **tol)
                torch.testing.assert_close(E[i, j], robot.total_energy(xi), **tol)
                torch.testing.assert_close(P[i, j], robot.frame_positions(qi), **tol)
                torch.testing.assert_close(
                    tau[i, j], robot.inverse_dynamics(qi, dqi, ddq[i, j]), **tol
                )
                torch.testing.assert_close(dx[i, j], robot.dynamics(xi, u[i, j]), **tol)

    def test_joint_units_name_every_joint(self):
        """``joint_units``: one of "rad" (revolute) or "m" (prismatic) per joint (figure labels)."""
        units = tuple(self.make_robot().joint_units)
        assert len(units) == self.make_robot().dof and set(units) <= {"rad", "m"}, units

    def test_frame_positions_link_lengths_constant(self):
        """Forward kinematics is rigid: distances between consecutive frames do not depend on q."""
        robot = self.make_robot()
        q, _ = random_states(robot.dof, batch=(6,), seed=12)
        P = robot.frame_positions(q)
        seg = (P[:, 1:] - P[:, :-1]).norm(dim=-1)
        P0 = robot.frame_positions(torch.zeros(robot.dof, dtype=F64))
        seg0 = (P0[1:] - P0[:-1]).norm(dim=-1)
        tol = dict(rtol=self.tol_frames, atol=self.tol_frames)
        torch.testing.assert_close(seg, seg0.expand_as(seg), **tol)
        origin = torch.zeros(6, 3, dtype=F64)
        torch.testing.assert_close(P[:, 0], origin, rtol=0, atol=self.atol_origin)
        if self.planar:  # everything stays in z = 0
            assert P[..., 2].abs().max() < self.atol_origin

    def test_energy_conserved_without_input(self):
        """RK4 energy drift ~ dt^4 with u = 0: the model conserves E = T + V (a perturbed C or G
        breaks the default 1e-6 by orders of magnitude)."""
        robot = self.make_robot()
        m, dt, horizon = robot.dof, self.energy_dt, self.energy_horizon
        q, dq = random_states(m, batch=(3,), seed=13)
        x0 = torch.cat([q, dq], -1)
        traj = rollout(Plant(robot), ZeroInput(m), x0, horizon=horizon, dt=dt, method="rk4")
        assert traj.x.shape == (3, int(round(horizon / dt)) + 1, 2 * m)
        E = robot.total_energy(traj.x)  # (R, T+1)
        scale = robot.kinetic_energy(q, dq) + robot.potential_energy(q).abs()
        drift = ((E - E[:, :1]).abs().max(dim=1).values / scale).max()
        # the motion is not trivial: the arm moves far, trading kinetic and potential energy
        moved = (traj.x[:, -1, :m] - q).abs().max()
        assert moved > self.energy_min_motion
        assert float(drift) < self.energy_rtol, float(drift)
