"""Contract every Manipulator must satisfy (run on the analytic arm and both shipped URDF arms, on
every dynamics backend installed: autograd and pinocchio).

M(q) ddq + C(q, dq) + G(q) = u with C the Coriolis/centrifugal *vector*; f = -M^-1 (C + G),
g = M^-1. The checks are physics identities, so they hold for any correct rigid-body model.
"""

from __future__ import annotations

import torch
from robot_helpers import F64, ZeroController, random_states, rel_err

from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout

FD_STEP = 1e-6


def _mdot(robot, q, dq, h=FD_STEP):
    """dM/dt = d/ds M(q + s dq) at s = 0 by central differences."""
    return (robot.mass_matrix(q + h * dq) - robot.mass_matrix(q - h * dq)) / (2 * h)


def _quad(v, A, w):
    return (v.unsqueeze(-2) @ A @ w.unsqueeze(-1)).squeeze(-1).squeeze(-1)


def test_mass_matrix_symmetric_positive_definite(robot):
    q, _ = random_states(robot.dof, batch=(16,), seed=1)
    M = robot.mass_matrix(q)
    assert M.shape == (16, robot.dof, robot.dof)
    assert M.dtype == F64
    assert rel_err(M, M.transpose(-1, -2)) < 1e-14
    eig = torch.linalg.eigvalsh(M)
    # A physical bound, not just > 0: the planar3 arm's smallest eigenvalue is ~1e-2.
    assert bool((eig > 1e-3).all()), eig.min()


def test_mass_matrix_independent_of_velocity(robot):
    q, dq = random_states(robot.dof, batch=(4,), seed=2)
    M_dq = robot.dynamics_terms(q, dq)[0]
    torch.testing.assert_close(M_dq, robot.mass_matrix(q), rtol=1e-14, atol=0)


def test_skew_symmetry_property(robot):
    """dq^T (dM/dt) dq = 2 dq^T C(q, dq) (energy balance; Murray, Li and Sastry lemma 4.2)."""
    q, dq = random_states(robot.dof, batch=(8,), seed=3)
    lhs = _quad(dq, _mdot(robot, q, dq), dq)
    rhs = 2 * (dq * robot.coriolis(q, dq)).sum(-1)
    scale = lhs.abs().max()
    assert scale > 1e-2  # the states really exercise the velocity terms
    assert float((lhs - rhs).abs().max() / scale) < 1e-6


def test_coriolis_matches_christoffel_form(robot):
    """C_i = sum_jk (dM_ij/dq_k - 1/2 dM_jk/dq_i) dq_j dq_k (stronger than the skew property:
    it also catches errors orthogonal to dq)."""
    q, dq = random_states(robot.dof, batch=(6,), seed=4)
    m, h = robot.dof, FD_STEP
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
    C = robot.coriolis(q, dq)
    assert rel_err(C, C_ref) < 1e-6


def test_coriolis_is_quadratic_in_velocity(robot):
    q, dq = random_states(robot.dof, batch=(4,), seed=5)
    C = robot.coriolis(q, dq)
    torch.testing.assert_close(robot.coriolis(q, 2.5 * dq), 6.25 * C, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(robot.coriolis(q, -dq), C, rtol=1e-12, atol=1e-13)
    assert robot.coriolis(q, torch.zeros_like(dq)).abs().max() < 1e-13


def test_gravity_is_gradient_of_potential(robot):
    q, _ = random_states(robot.dof, batch=(8,), seed=6)
    qg = q.clone().requires_grad_(True)
    V = robot.potential_energy(qg)
    assert V.shape == (8,)
    (dV,) = torch.autograd.grad(V.sum(), qg)
    G = robot.gravity(q)
    assert G.abs().max() > 1.0
    assert rel_err(G, dV) < 1e-12


def test_f_and_g_consistent_with_dynamics_terms(robot):
    q, dq = random_states(robot.dof, batch=(8,), seed=7)
    x = torch.cat([q, dq], -1)
    M, C, G = robot.dynamics_terms(q, dq)
    f, g = robot.f_and_g(x)
    assert f.shape == (8, robot.dof) and g.shape == (8, robot.dof, robot.dof)
    eye = torch.eye(robot.dof, dtype=F64).expand_as(M)
    torch.testing.assert_close(g @ M, eye, rtol=0, atol=1e-11)
    f_ref = -torch.linalg.solve(M, (C + G).unsqueeze(-1)).squeeze(-1)
    assert rel_err(f, f_ref) < 1e-12
    torch.testing.assert_close(robot.f(x), f, rtol=0, atol=0)
    torch.testing.assert_close(robot.g(x), g, rtol=0, atol=0)


def test_dynamics_and_inverse_dynamics_round_trip(robot):
    q, dq = random_states(robot.dof, batch=(8,), seed=8)
    x = torch.cat([q, dq], -1)
    gen = torch.Generator().manual_seed(80)
    u = 5 * torch.randn(8, robot.dof, generator=gen, dtype=F64)
    d = torch.randn(8, robot.dof, generator=gen, dtype=F64)
    f, g = robot.f_and_g(x)
    ddq = f + (g @ u.unsqueeze(-1)).squeeze(-1)
    tau = robot.inverse_dynamics(q, dq, ddq)
    assert rel_err(tau, u) < 1e-11
    dx = robot.dynamics(x, u)
    torch.testing.assert_close(dx[..., : robot.dof], dq, rtol=0, atol=0)
    assert rel_err(dx[..., robot.dof :], ddq) < 1e-14
    # d enters additively as an acceleration (eq. 1), not through g.
    dx_d = robot.dynamics(x, u, d)
    assert rel_err(dx_d[..., robot.dof :] - dx[..., robot.dof :], d) < 1e-12
    # the Plant integrates the known model plus its uncertainty
    plant = Plant(robot, uncertainty=lambda xx: d)
    torch.testing.assert_close(plant(x, u), dx_d, rtol=0, atol=0)


def test_power_balance(robot):
    """dE/dt = dq . u along x' = f + g u (passivity: the total energy is only changed by u)."""
    q, dq = random_states(robot.dof, batch=(6,), seed=9)
    x = torch.cat([q, dq], -1).requires_grad_(True)
    gen = torch.Generator().manual_seed(90)
    u = 3 * torch.randn(6, robot.dof, generator=gen, dtype=F64)
    (dE,) = torch.autograd.grad(robot.total_energy(x).sum(), x)
    with torch.no_grad():
        Edot = (dE * robot.dynamics(x, u)).sum(-1)
        power = (dq * u).sum(-1)
    assert float((Edot - power).abs().max() / power.abs().max()) < 1e-10


def test_kinetic_energy_is_half_dq_M_dq(robot):
    q, dq = random_states(robot.dof, batch=(5,), seed=10)
    T = robot.kinetic_energy(q, dq)
    assert bool((T > 0).all())
    ref = 0.5 * torch.einsum("bi,bij,bj->b", dq, robot.mass_matrix(q), dq)
    assert rel_err(T, ref) < 1e-14
    E = robot.total_energy(torch.cat([q, dq], -1))
    assert rel_err(E, T + robot.potential_energy(q)) < 1e-14


def test_batched_evaluation_matches_elementwise(robot):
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
    for i in range(3):
        for j in range(5):
            qi, dqi, xi = q[i, j], dq[i, j], x[i, j]
            Mi, Ci, Gi = robot.dynamics_terms(qi, dqi)
            fi, gi = robot.f_and_g(xi)
            tol = dict(rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(M[i, j], Mi, **tol)
            torch.testing.assert_close(C[i, j], Ci, **tol)
            torch.testing.assert_close(G[i, j], Gi, **tol)
            torch.testing.assert_close(f[i, j], fi, **tol)
            torch.testing.assert_close(g[i, j], gi, **tol)
            torch.testing.assert_close(V[i, j], robot.potential_energy(qi), **tol)
            torch.testing.assert_close(E[i, j], robot.total_energy(xi), **tol)
            torch.testing.assert_close(P[i, j], robot.frame_positions(qi), **tol)
            torch.testing.assert_close(tau[i, j], robot.inverse_dynamics(qi, dqi, ddq[i, j]), **tol)
            torch.testing.assert_close(dx[i, j], robot.dynamics(xi, u[i, j]), **tol)


def test_frame_positions_link_lengths_constant(robot):
    """Forward kinematics is rigid: distances between consecutive frames do not depend on q."""
    q, _ = random_states(robot.dof, batch=(6,), seed=12)
    P = robot.frame_positions(q)
    seg = (P[:, 1:] - P[:, :-1]).norm(dim=-1)
    P0 = robot.frame_positions(torch.zeros(robot.dof, dtype=F64))
    seg0 = (P0[1:] - P0[:-1]).norm(dim=-1)
    torch.testing.assert_close(seg, seg0.expand_as(seg), rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(P[:, 0], torch.zeros(6, 3, dtype=F64), rtol=0, atol=1e-15)
    # planar arms: everything stays in z = 0
    assert P[..., 2].abs().max() < 1e-15


# RK4 energy drift ~ dt^4. Measured max |E(t) - E(0)| / (T(0) + |V(0)|) at dt = 1e-3 (seed 13):
# 2.2e-8 for the analytic arm over 2 s, 1.9e-12 / 5.5e-10 for the two-link / planar3 URDF arms over
# 0.2 s. Perturbing the model breaks 1e-6 by far: C -> -C gives 2e-2..3.6, C -> 0.5 C 6e-3..1.5,
# G -> 1.01 G 2e-3..3e-2, even C -> 1.001 C gives 1.3e-5..1.4e-3.
ENERGY_RTOL = 1e-6
#: The URDF arms cost ~4 ms per dynamics evaluation (autograd C): 0.2 s at dt = 1e-3 is 800 calls.
#: The Pinocchio backend costs ~20-50 us per call: 1 s (measured drift ~1e-9).
ENERGY_HORIZON = {"TwoLinkArm": 2.0, "URDFArm": 0.2, "PinocchioArm": 1.0}


def test_energy_conserved_without_input(robot):
    m = robot.dof
    q, dq = random_states(m, batch=(3,), seed=13)
    x0 = torch.cat([q, dq], -1)
    horizon = ENERGY_HORIZON[type(robot).__name__]
    traj = rollout(Plant(robot), ZeroController(m), x0, horizon=horizon, dt=1e-3, method="rk4")
    assert traj.x.shape == (3, int(round(horizon / 1e-3)) + 1, 2 * m)
    E = robot.total_energy(traj.x)  # (R, T+1)
    scale = robot.kinetic_energy(q, dq) + robot.potential_energy(q).abs()
    drift = ((E - E[:, :1]).abs().max(dim=1).values / scale).max()
    # the motion is not trivial: the arm moves far, trading kinetic and potential energy
    moved = (traj.x[:, -1, :m] - q).abs().max()
    assert moved > 0.05
    assert float(drift) < ENERGY_RTOL, float(drift)
