"""Property-based tests (hypothesis): the QP filter against an independent active-set
enumeration, the barrier chain's affinity in u and offset shift, phi, and the GP variance."""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.learning import MultiOutputGP, TrainingData
from ptsf_torch.learning.kernels import KERNELS
from ptsf_torch.safety import (
    BarrierChain,
    GainPolicy,
    LinearBarrier,
    SafetyQP,
    WindowSchedule,
    dphi,
    paper_joint_barrier,
    phi,
)

D = torch.float64
SETTINGS = settings(
    max_examples=40,
    deadline=None,
    database=None,  # no .hypothesis/ folder in the checkout
    suppress_health_check=[HealthCheck.filter_too_much],
)
num = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


# ------------------------------------------------------------------------------------ QP filter
_QPS: dict[int, SafetyQP] = {}


def _qp(k: int) -> SafetyQP:
    if k not in _QPS:
        _QPS[k] = SafetyQP(num_inputs=2, num_constraints=k)
    qp = _QPS[k]
    qp.reset()
    return qp


def _enumerate(A: np.ndarray, b: np.ndarray, u_nom: np.ndarray):
    """Projection of u_nom onto {A u >= b} by enumerating active sets (|S| <= m = 2): the
    optimum is the projection onto the affine hull of its active rows, so the closest feasible
    candidate is it. Returns (u or None, the smallest max-violation over all candidates)."""
    G = A / np.linalg.norm(A, axis=1, keepdims=True)
    h = b / np.linalg.norm(A, axis=1)
    best, best_dist, least_violation = None, math.inf, math.inf
    for size in range(0, 3):
        for S in itertools.combinations(range(len(h)), size):
            S = list(S)
            if S:
                GS = G[S]
                lam = np.linalg.solve(GS @ GS.T, h[S] - GS @ u_nom)
                u = u_nom + GS.T @ lam
            else:
                u = u_nom.copy()
            violation = float(np.max(h - G @ u))
            least_violation = min(least_violation, violation)
            if violation <= 1e-10:
                dist = float(np.linalg.norm(u - u_nom))
                if dist < best_dist:
                    best, best_dist = u, dist
    return best, least_violation


@st.composite
def qp_problems(draw):
    if draw(st.booleans()):  # random rows
        k = draw(st.integers(1, 3))
        A = np.array([[draw(num), draw(num)] for _ in range(k)])
    else:  # three normals 120 degrees apart: sum_i A_i u / |A_i| = 0, so the problem is
        # infeasible iff sum_i b_i / |A_i| > 0 (both cases are drawn)
        k, rot = 3, draw(st.floats(0.0, 2 * math.pi))
        angles = rot + np.array([0.0, 2 * math.pi / 3, 4 * math.pi / 3])
        scales = np.array([draw(st.floats(0.2, 5.0)) for _ in range(3)])
        A = scales[:, None] * np.stack([np.cos(angles), np.sin(angles)], -1)
    b = np.array([draw(num) for _ in range(k)])
    u_nom = np.array([2 * draw(num), 2 * draw(num)])
    norms = np.linalg.norm(A, axis=1)
    assume((norms > 0.1).all())
    G = A / norms[:, None]
    for i, j in itertools.combinations(range(k), 2):  # no near-parallel rows (ill-posed vertices)
        assume(abs(np.linalg.det(G[[i, j]])) > 0.05)
    return A, b, u_nom


@SETTINGS
@given(qp_problems())
def test_qp_is_the_closest_feasible_point_and_slack_only_when_infeasible(problem):
    A, b, u_nom = problem
    ref, least_violation = _enumerate(A, b, u_nom)
    assume(ref is not None or least_violation > 1e-5)  # clearly feasible or clearly infeasible
    event("feasible" if ref is not None else "infeasible")
    res = _qp(len(b))(torch.tensor(A), torch.tensor(b), torch.tensor(u_nom))
    u = res.u.numpy()
    assert np.isfinite(u).all() and not bool(res.failed)
    if ref is not None:
        assert not bool(res.infeasible)
        assert (A @ u >= b - 1e-6 * (1 + np.abs(b))).all()  # satisfies the constraints
        assert np.allclose(u, ref, rtol=1e-6, atol=1e-6)  # and is the closest such point
        assert (res.slack == 0).all()
    else:
        assert bool(res.infeasible)
        # the reported slack is the violation b - A u in each row's own (unnormalised) units
        slack = np.maximum(b - A @ u, 0.0)
        assert np.allclose(res.slack.numpy(), slack, rtol=1e-9, atol=1e-9)
        assert (res.slack > 0).any()


# -------------------------------------------------------------------------------- barrier chain
ALPHA, T_PRE = 400.0, 1.0


def _chain(barrier, c1, c2):
    chain = BarrierChain(
        barrier,
        order=2,
        dof=2,
        schedule=WindowSchedule([(0.0, T_PRE)], ALPHA),
        gains=GainPolicy(),
        dt=1e-3,
    )
    chain.window, chain.gains, chain.s_cap = 0, [c1, c2], None
    return chain


@st.composite
def chain_states(draw):
    R = 3
    vals = lambda n, lo=-2.0, hi=2.0: torch.tensor(  # noqa: E731
        [draw(st.floats(lo, hi)) for _ in range(n)], dtype=D
    )
    x = vals(4 * R).reshape(R, 4)
    t = draw(st.floats(0.0, 0.9))
    c1 = vals(4 * R, 0.5, 3.0).reshape(R, 4)
    c2 = vals(4 * R, 0.5, 3.0).reshape(R, 4)
    mu = vals(2 * R, -5.0, 5.0).reshape(R, 2)
    eta = vals(2 * R, 0.0, 2.0).reshape(R, 2)
    u1 = vals(2 * R, -50.0, 50.0).reshape(R, 2)
    u2 = vals(2 * R, -50.0, 50.0).reshape(R, 2)
    theta = draw(st.floats(0.0, 1.0))
    return x, t, c1, c2, mu, eta, u1, u2, theta


@SETTINGS
@given(chain_states())
def test_chain_constraint_is_the_next_barrier_link_affine_in_u(case):
    """A u - b equals h_3 = dh_2/dt (along x' = [dq, f + g u + mu]) + c_2 phi h_2 - |J| eta,
    evaluated independently by forward-mode AD of the generic link h_2, at u1, u2 and their
    convex combination (so it is affine in u with the same A, b)."""
    x, t, c1, c2, mu, eta, u1, u2, theta = case
    robot, bar = TwoLinkArm(), paper_joint_barrier()
    chain = _chain(bar, c1, c2)
    f, g = robot.f_and_g(x)
    A, b, _ = chain.constraint(t, x, f, g, mu, eta)
    h2 = chain.links(2)[1]
    tt = torch.full((x.shape[0], 1), t, dtype=D)
    J = bar.jacobian(x[:, :2])
    p = phi(torch.tensor(t, dtype=D), T_PRE, ALPHA)

    def h3(u):
        ddq = f + (g @ u.unsqueeze(-1)).squeeze(-1) + mu
        value, rate = torch.func.jvp(
            h2, (tt, x), (torch.ones_like(tt), torch.cat([x[:, 2:], ddq], -1))
        )
        return rate + c2 * p * value - (J.abs() @ eta.unsqueeze(-1)).squeeze(-1)

    u3 = theta * u1 + (1 - theta) * u2
    for u in (u1, u2, u3):
        lhs = (A @ u.unsqueeze(-1)).squeeze(-1) - b
        ref = h3(u)
        assert torch.allclose(lhs, ref, rtol=1e-9, atol=1e-8 * (1 + float(ref.abs().max())))
    lin = theta * ((A @ u1.unsqueeze(-1)).squeeze(-1) - b) + (1 - theta) * (
        (A @ u2.unsqueeze(-1)).squeeze(-1) - b
    )
    assert torch.allclose((A @ u3.unsqueeze(-1)).squeeze(-1) - b, lin, rtol=1e-10, atol=1e-8)


@SETTINGS
@given(chain_states(), st.floats(-3.0, 3.0))
def test_linear_barrier_offset_shift(case, delta):
    """h = N x1 + o  ->  h = N x1 + o + delta: A unchanged, b shifted by
    -c_1 (dphi + c_2 phi^2) delta (tests/safety/test_chain.py's closed form)."""
    x, t, c1, c2, mu, eta, *_ = case
    robot, base = TwoLinkArm(), paper_joint_barrier()
    shifted = LinearBarrier(base.normals, base.offsets + delta)
    f, g = robot.f_and_g(x)
    A0, b0, h0 = _chain(base, c1, c2).constraint(t, x, f, g, mu, eta)
    A1, b1, h1 = _chain(shifted, c1, c2).constraint(t, x, f, g, mu, eta)
    s = torch.tensor(t, dtype=D)
    p, dp = phi(s, T_PRE, ALPHA), dphi(s, T_PRE, ALPHA)
    assert torch.equal(A0, A1)
    assert torch.allclose(h1 - h0, torch.full_like(h0, delta), atol=1e-12)
    expect = -c1 * (dp + c2 * p**2) * delta
    assert torch.allclose(b1 - b0, expect, rtol=1e-9, atol=1e-9 * (1 + float(b0.abs().max())))


# ------------------------------------------------------------------------------------------ phi
@SETTINGS
@given(
    st.floats(0.05, 10.0),
    st.floats(0.0, 1000.0),
    st.floats(0.0, 0.99),
    st.floats(0.0, 0.99),
    st.floats(0.0, 0.99),
)
def test_phi_is_monotone_and_at_least_one(T, alpha, a, b, cap):
    s1, s2 = sorted((a * T, b * T))
    p1, p2 = (phi(torch.tensor(s, dtype=D), T, alpha) for s in (s1, s2))
    assert p1 >= 1.0 and p2 >= p1
    assert phi(torch.tensor(0.0, dtype=D), T, alpha) == 1.0
    assert dphi(torch.tensor(s1, dtype=D), T, alpha) >= 0
    sched = WindowSchedule([(0.0, T)], alpha)  # the capped blow-up: monotone, >= 1 as well
    s_cap = torch.tensor(cap * T, dtype=D)
    q1, q2 = (sched.phi(0, torch.tensor(s, dtype=D), s_cap) for s in (s1, s2))
    assert q1 >= 1.0 and q2 >= q1


# ------------------------------------------------------------------------------- GP posterior
@SETTINGS
@given(
    st.sampled_from(list(KERNELS)),
    st.integers(1, 25),
    st.floats(0.1, 3.0),
    st.floats(0.1, 3.0),
    st.floats(1e-3, 1.0),
    st.integers(0, 2**31 - 1),
    st.sampled_from(["exact", "cached"]),
)
def test_gp_posterior_variance_between_zero_and_prior(
    kernel, N, lengthscale, signal_std, noise_std, seed, variance_mode
):
    gen = torch.Generator().manual_seed(seed)
    R, m = 2, 2
    inputs = 4 * torch.rand(R, N, 2, generator=gen, dtype=D) - 2
    targets = torch.randn(R, N, m, generator=gen, dtype=D)
    box = torch.tensor([[-2.0, 2.0], [-2.0, 2.0]], dtype=D)
    data = TrainingData(inputs, targets, torch.full((m,), noise_std, dtype=D), box)
    gp = MultiOutputGP(
        data,
        kernel=kernel,
        lengthscale=lengthscale,
        signal_std=signal_std,
        variance_mode=variance_mode,
    )
    x = 6 * torch.rand(R, 16, 2, generator=gen, dtype=D) - 3  # inside and outside the data
    x[:, :2] = inputs[:, :1]  # at a training input: the variance shrinks towards the noise
    with torch.no_grad():
        mean, var = gp.posterior(x)
    prior = signal_std**2
    assert torch.isfinite(mean).all()
    # eq. (4) recomputed independently, with the variance *before* any clamp at zero
    ref = torch.stack(
        [
            _closed_form_variance(kernel, inputs[r], x[r], lengthscale, prior, noise_std**2)
            for r in range(R)
        ]
    )
    assert (ref >= -1e-9 * prior).all()  # the closed form itself is non-negative up to round-off
    torch.testing.assert_close(var, ref.unsqueeze(-1).expand_as(var), rtol=0, atol=1e-9 * prior)
    assert (var <= prior * (1 + 1e-9)).all()


def _closed_form_variance(name, X, xq, ls, signal_var, noise_var):
    """sigma^2 - k*^T (K + (sigma_n^2 + jitter) I)^-1 k* for one GP, textbook kernel formulas
    (rq with alpha = 1, the default)."""
    from ptsf_torch.core.settings import GP_JITTER

    def k(a, b):
        r2 = ((a[:, None, :] - b[None, :, :]) / ls).pow(2).sum(-1)
        r = torch.sqrt(r2 + 1e-300)
        return (
            signal_var
            * {
                "rbf": lambda: torch.exp(-0.5 * r2),
                "rq": lambda: 1.0 / (1.0 + r2 / 2.0),
                "matern32": lambda: (1 + math.sqrt(3) * r) * torch.exp(-math.sqrt(3) * r),
                "matern52": lambda: (
                    (1 + math.sqrt(5) * r + 5 * r2 / 3) * torch.exp(-math.sqrt(5) * r)
                ),
            }[name]()
        )

    K = k(X, X) + (noise_var + GP_JITTER) * torch.eye(X.shape[0], dtype=X.dtype)
    ks = k(X, xq)
    return signal_var - (ks * torch.linalg.solve(K, ks)).sum(0)
