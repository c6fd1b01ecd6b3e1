"""The autograd barrier chain against hand-derived closed forms and finite differences."""

import math

import pytest
import torch

from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import IntegratorChain
from ptsf_torch.safety import (
    BarrierChain,
    GainPolicy,
    LinearBarrier,
    WindowSchedule,
    cap_time,
    dphi,
    paper_joint_barrier,
    phi,
)
from ptsf_torch.safety.barriers import Barrier
from ptsf_torch.safety.blowup import PhiCap

D = torch.float64
ALPHA, T = 400.0, 1.0


def _chain(barrier, order, m, gains):
    chain = BarrierChain(
        barrier,
        order=order,
        dof=m,
        schedule=WindowSchedule([(0.0, T)], ALPHA),
        gains=GainPolicy(),
        dt=1e-3,
    )
    chain.window = 0
    chain.gains = gains
    chain.s_cap = None
    return chain


def test_linear_barriers_second_order_closed_form():
    """h3 = ddh1 + (c1 dphi + c1 c2 phi^2) h1 + (c1 + c2) phi dh1, tightened by |a| eta."""
    gen = torch.Generator().manual_seed(0)
    robot = TwoLinkArm()
    bar = paper_joint_barrier()
    R = 5
    x = torch.randn(R, 4, generator=gen, dtype=D)
    c1 = 0.5 + torch.rand(R, 4, generator=gen, dtype=D) * 3
    c2 = 0.5 + torch.rand(R, 4, generator=gen, dtype=D)
    chain = _chain(bar, 2, 2, [c1, c2])
    t = 0.37
    f, g = robot.f_and_g(x)
    mu = torch.randn(R, 2, generator=gen, dtype=D)
    eta = torch.rand(R, 2, generator=gen, dtype=D)
    A, b, h1 = chain.constraint(t, x, f, g, mu, eta)
    a = bar.normals  # (4, 2)
    q, dq = x[:, :2], x[:, 2:]
    s = torch.tensor(t, dtype=D)
    p, dp = phi(s, T, ALPHA), dphi(s, T, ALPHA)
    H1 = q @ a.T + bar.offsets
    dH1 = dq @ a.T
    A_ref = a @ g  # (R, 4, 2)
    known = (f + mu) @ a.T - eta @ a.abs().T + (c1 * dp + c1 * c2 * p**2) * H1 + (c1 + c2) * p * dH1
    assert torch.allclose(A, A_ref, atol=1e-12)
    assert torch.allclose(b, -known, atol=1e-10)
    assert torch.allclose(h1, H1)


def test_third_order_chain_on_triple_integrator_closed_form():
    """n = 3, h = a x1 + b0 on x1''' = u (+ mu): closed form with phi, dphi, ddphi."""
    gen = torch.Generator().manual_seed(1)
    sys3 = IntegratorChain(3, 1)
    a, b0 = -1.3, 0.8
    bar = LinearBarrier([[a]], [b0])
    R = 4
    x = torch.randn(R, 3, generator=gen, dtype=D)
    c1, c2, c3 = (0.5 + torch.rand(R, 1, generator=gen, dtype=D) for _ in range(3))
    chain = _chain(bar, 3, 1, [c1, c2, c3])
    t = 0.41
    f, g = sys3.f_and_g(x)
    mu = torch.randn(R, 1, generator=gen, dtype=D)
    eta = torch.rand(R, 1, generator=gen, dtype=D)
    A, b, _ = chain.constraint(t, x, f, g, mu, eta)
    s = t
    p = (T / (T - s)) ** 2 + ALPHA * s**2
    dp = 2 * T**2 / (T - s) ** 3 + 2 * ALPHA * s
    ddp = 6 * T**2 / (T - s) ** 4 + 2 * ALPHA
    x1, x2, x3 = x[:, :1], x[:, 1:2], x[:, 2:3]
    h1 = a * x1 + b0
    h2 = a * x2 + c1 * p * h1
    h3 = a * x3 + c1 * dp * h1 + c1 * p * a * x2 + c2 * p * h2
    # dh3/dt without the x3' term, then h4 = dh3 + c3 phi h3
    dh3_known = (
        c1 * ddp * h1
        + 2 * c1 * dp * a * x2
        + c1 * p * a * x3
        + c2 * dp * h2
        + c2 * p * (a * x3 + c1 * dp * h1 + c1 * p * a * x2)
    )
    known = dh3_known + c3 * p * h3 + a * mu - abs(a) * eta
    assert torch.allclose(A, torch.full_like(A, a), atol=1e-12)
    assert torch.allclose(b, -known, rtol=1e-10, atol=1e-8)
    # the chain values agree too
    vals = chain.values(t, x)
    assert torch.allclose(vals[1], h2) and torch.allclose(vals[2], h3, rtol=1e-10)


class _Nonlinear(Barrier):
    def __init__(self):
        super().__init__(2, ["ellipse", "coupled"])

    def __call__(self, q):
        return torch.stack(
            [1 - q[..., 0] ** 2 - 0.5 * q[..., 1] ** 2, torch.sin(q[..., 0]) * q[..., 1] + 0.3], -1
        )


def test_nonlinear_barrier_matches_finite_differences():
    """A u - b equals h*_3(t, x, u) computed by nested central differences along the flow."""
    gen = torch.Generator().manual_seed(2)
    robot = TwoLinkArm()
    bar = _Nonlinear()
    R = 3
    x = 0.5 * torch.randn(R, 4, generator=gen, dtype=D)
    c1 = torch.tensor([[1.5, 2.0]], dtype=D).expand(R, 2)
    c2 = torch.tensor([[0.7, 1.1]], dtype=D).expand(R, 2)
    chain = _chain(bar, 2, 2, [c1, c2])
    t = 0.3
    f, g = robot.f_and_g(x)
    mu = torch.randn(R, 2, generator=gen, dtype=D)
    eta = torch.rand(R, 2, generator=gen, dtype=D)
    A, b, _ = chain.constraint(t, x, f, g, mu, eta)

    def ph(tt):
        return (T / (T - tt)) ** 2 + ALPHA * tt**2

    def h2(tt, xx, e=1e-6):
        q, dq = xx[:, :2], xx[:, 2:]
        return (bar(q + e * dq) - bar(q - e * dq)) / (2 * e) + c1 * ph(tt) * bar(q)

    J = bar.jacobian(x[:, :2])
    for u in (torch.zeros(R, 2, dtype=D), torch.randn(R, 2, generator=gen, dtype=D) * 10):
        acc = f + (g @ u.unsqueeze(-1)).squeeze(-1) + mu
        xdot = torch.cat([x[:, 2:], acc], -1)
        e = 1e-4
        dh2 = (h2(t + e, x + e * xdot) - h2(t - e, x - e * xdot)) / (2 * e)
        h3 = dh2 + c2 * ph(t) * h2(t, x) - (J.abs() @ eta.unsqueeze(-1)).squeeze(-1)
        lhs = (A @ u.unsqueeze(-1)).squeeze(-1) - b
        assert torch.allclose(lhs, h3, rtol=1e-5, atol=1e-4), (lhs, h3)


def test_jacobian_autograd_default_matches_finite_differences():
    bar = _Nonlinear()
    q = torch.randn(4, 2, dtype=D)
    J = bar.jacobian(q)
    e = 1e-6
    fd = torch.stack(
        [(bar(q + e * ei) - bar(q - e * ei)) / (2 * e) for ei in torch.eye(2, dtype=D)], -1
    )
    assert torch.allclose(J, fd, atol=1e-8)


def test_constraint_is_affine_in_u_and_adding_a_constant_shifts_b_as_predicted():
    """Adding delta to a linear barrier's offset adds delta to h1 and
    (c1 dphi + c1 c2 phi^2) delta to -b (the derivative terms are unchanged)."""
    robot = TwoLinkArm()
    x = torch.randn(3, 4, dtype=D)
    c1 = torch.full((3, 4), 2.0, dtype=D)
    c2 = torch.full((3, 4), 1.0, dtype=D)
    base = paper_joint_barrier()
    delta = 0.25
    shifted = LinearBarrier(base.normals, base.offsets + delta)
    f, g = robot.f_and_g(x)
    t = 0.2
    A0, b0, _ = _chain(base, 2, 2, [c1, c2]).constraint(t, x, f, g)
    A1, b1, _ = _chain(shifted, 2, 2, [c1, c2]).constraint(t, x, f, g)
    s = torch.tensor(t, dtype=D)
    expected = (c1 * dphi(s, T, ALPHA) + c1 * c2 * phi(s, T, ALPHA) ** 2) * delta
    assert torch.allclose(A0, A1)
    assert torch.allclose(b0 - b1, expected, rtol=1e-10)


def test_start_window_gains_satisfy_theorem1():
    bar = paper_joint_barrier()
    chain = BarrierChain(
        bar,
        order=2,
        dof=2,
        schedule=WindowSchedule([(0.0, 1.0), (1.0, 3.0)], 400),
        gains=GainPolicy(),
        dt=1e-3,
    )
    gen = torch.Generator().manual_seed(3)
    x = torch.cat(
        [torch.rand(6, 2, generator=gen, dtype=D), torch.randn(6, 2, generator=gen, dtype=D)], -1
    )
    chain.start_window(1, 1.0, x)
    c1, c2 = chain.gains
    h = bar(x[:, :2])
    dh = x[:, 2:] @ bar.normals.T
    # Theorem 1 by hand (h != 0 here): bound = max{0, -dh/h}; the documented rule with the
    # default margin 0.1, floor 1 and ceiling kappa / dt = 0.5 / 1e-3 = 500, independent of the
    # code's gain_violated flag (which is itself checked against the hand-computed ceiling hits)
    assert (h.abs() > 1e-3).all()
    bound = (-dh / h).clamp_min(0)
    rule = 1.1 * bound + 0.1
    assert (rule > 1.0).sum() >= 6  # enough entries above the floor for the margin to matter
    capped = rule > 500.0
    expected = rule.clamp(1.0, 500.0)
    torch.testing.assert_close(c1, expected, rtol=1e-12, atol=0)
    assert torch.equal(chain.gain_violated, capped)
    ok = ~capped
    assert (c1[ok] - bound[ok] >= 0.1 * (1 + bound[ok]) - 1e-12).all()
    assert torch.allclose(c2, torch.ones_like(c2))
    # at t0 the capped phi is 1 and h2(t0) = dh1 + c1 h1
    vals = chain.values(1.0, x)
    assert torch.allclose(vals[1], dh + c1 * h)
    assert chain.s_cap.shape == (6, 4) and (chain.s_cap > 0).all()


def test_order_two_window_start_with_the_closed_form_rate_equals_the_jvp_bit_for_bit():
    """A linear barrier's Barrier.rate replaces torch.func.jvp at order-2 window starts (no
    torch._dynamo import): the same gains, violations and phi cap as the jvp path."""
    gen = torch.Generator().manual_seed(4)
    x = torch.cat(
        [torch.rand(50, 2, generator=gen, dtype=D), torch.randn(50, 2, generator=gen, dtype=D)],
        -1,
    )
    out = []
    for closed in (True, False):
        chain = BarrierChain(
            paper_joint_barrier(),
            order=2,
            dof=2,
            schedule=WindowSchedule([(0.0, 1.0), (1.0, 3.0)], 400),
            gains=GainPolicy(),
            dt=1e-3,
        )
        assert chain._closed_rate
        chain._closed_rate = closed
        chain.start_window(1, 1.0, x)
        out.append((*chain.gains, chain.gain_violated, chain.s_cap))
    for a, b in zip(*out):
        assert torch.equal(a, b)


def test_barrier_dimension_mismatch_is_rejected():
    from ptsf_torch.core.exceptions import ConfigError

    with pytest.raises(ConfigError, match="barrier"):
        BarrierChain(
            paper_joint_barrier(),
            order=2,
            dof=3,
            schedule=WindowSchedule([(0.0, 1.0)]),
            gains=GainPolicy(),
            dt=1e-3,
        )
    with pytest.raises(ConfigError, match="barrier"):
        LinearBarrier([[1.0, 0.0, 0.0]], [0.0], robot=TwoLinkArm())
    _ = math


@pytest.mark.parametrize("kind", ["linear", "nonlinear", "task_space"])
@pytest.mark.parametrize("capped", [False, True])
def test_second_order_fast_path_equals_generic_autograd_chain(kind, capped):
    from ptsf_torch.safety import TaskSpaceBarrier

    robot = TwoLinkArm()
    bar = {
        "linear": paper_joint_barrier(),
        "nonlinear": _Nonlinear(),
        "task_space": TaskSpaceBarrier(robot),
    }[kind]
    gen = torch.Generator().manual_seed(7)
    R = 4
    x = torch.randn(R, 4, generator=gen, dtype=D)
    c1 = 0.5 + torch.rand(R, bar.dim, generator=gen, dtype=D) * 3
    c2 = 0.5 + torch.rand(R, bar.dim, generator=gen, dtype=D)
    f, g = robot.f_and_g(x)
    mu, eta = torch.randn(R, 2, generator=gen, dtype=D), torch.rand(R, 2, generator=gen, dtype=D)
    out = []
    for fast in (True, False):
        chain = _chain(bar, 2, 2, [c1, c2])
        chain.fast = fast
        if capped:  # half of the entries frozen before t, half after
            chain.s_cap = torch.where(
                torch.rand(R, bar.dim, generator=torch.Generator().manual_seed(1)) > 0.5, 0.2, 0.6
            ).to(D)
        out.append(chain.constraint(0.4, x, f, g, mu, eta))
    for a, b in zip(*out):
        assert torch.allclose(a, b, rtol=1e-11, atol=1e-9)


def test_phi_cap_uses_the_largest_gain_not_c1():
    """The cap freezes phi where the *largest* gain reaches the rate limit: c_max phi = kappa/dt
    or c_max dphi = (kappa/dt)^2 (safety.blowup.cap_time). With c_1 = 2 and c_2 = (1, 5, 1.5, 3)
    per row c_max = (2, 5, 2, 3): rows 2 and 4 are capped by c_2 (earlier than by c_1), rows 1
    and 3 by c_1. Checked by the two limits themselves at s_cap and just after it."""
    dt, kappa = 1e-3, 0.5
    bar = paper_joint_barrier()
    chain = BarrierChain(
        bar,
        order=2,
        dof=2,
        schedule=WindowSchedule([(0.0, T)], ALPHA),
        gains=GainPolicy(fixed=[2.0], c_last=[1.0, 5.0, 1.5, 3.0]),
        dt=dt,
        kappa=kappa,
    )
    x = torch.tensor([[0.3, 0.2, 0.1, -0.4], [0.5, 0.4, -0.2, 0.3]], dtype=D)
    chain.start_window(0, 0.0, x)
    c1, c2 = chain.gains
    assert torch.equal(c1, torch.full((2, 4), 2.0, dtype=D))
    assert torch.equal(c2, torch.tensor([[1.0, 5.0, 1.5, 3.0]] * 2, dtype=D))
    c_max = torch.tensor([[2.0, 5.0, 2.0, 3.0]] * 2, dtype=D)
    rate = kappa / dt
    s = chain.s_cap

    def over(s):
        return (c_max * phi(s, T, ALPHA) >= rate) | (c_max * dphi(s, T, ALPHA) >= rate**2)

    assert s.shape == (2, 4) and (s > 0).all() and (s < T).all()
    assert not over(s).any() and over(s + 1e-9).all()
    # a larger gain reaches the limit earlier: c_2 = 5 caps row 2 before c_1 = 2 caps row 1
    assert (s[:, 1] < s[:, 3]).all() and (s[:, 3] < s[:, 0]).all()
    torch.testing.assert_close(s[:, 0], s[:, 2], rtol=0, atol=0)


def test_the_cap_is_frozen_from_s_cap_on_inclusive():
    """At elapsed time exactly s_cap the blow-up is already frozen: dphi = 0 (the fast path's
    explicit phi), cap_active is True and the constraint equals the one a step later (phi
    constant, its derivative zero); just before s_cap it is not frozen. With substeps the
    control rate rises from s_fast on, inclusive. s_cap and s_fast are set to exactly
    representable times here (the bisection's values are not sample times in general)."""
    chain = BarrierChain(
        LinearBarrier([[-1.0]], [1.0]),
        order=2,
        dof=1,
        schedule=WindowSchedule([(0.5, T)], ALPHA),
        gains=GainPolicy(),
        dt=1e-3,
        cap=PhiCap(substeps=4),
    )
    x = torch.tensor([[0.2, 0.3]], dtype=D)
    chain.start_window(0, 0.5, x)
    chain.s_cap = torch.full((1, 1), 0.25, dtype=D)
    chain.s_fast = torch.full((1, 1), 0.125, dtype=D)
    f, g = torch.zeros(1, 1, dtype=D), torch.ones(1, 1, 1, dtype=D)
    p, dp = chain._phi_explicit(0.75)
    assert float(dp) == 0.0 and float(p) == float(phi(torch.tensor(0.25, dtype=D), T, ALPHA))
    assert float(chain._phi_explicit(0.75 - 1e-9)[1]) > 0
    assert chain.cap_active(0.75).tolist() == [[True]]
    assert chain.cap_active(0.75 - 1e-9).tolist() == [[False]]
    _, b_at, _ = chain.constraint(0.75, x, f, g)
    _, b_after, _ = chain.constraint(0.8, x, f, g)
    assert torch.equal(b_at, b_after)
    assert chain.control_substeps(0.625) == 4 and chain.control_substeps(0.625 - 1e-9) == 1


def test_substeps_cap_phi_at_the_fine_period_and_switch_at_the_nominal_one():
    """With PhiCap(substeps=10) the window's cap s_cap is the rate limit at the fine control
    period dt / 10 and s_fast (where the control rate rises) the limit at the nominal dt."""
    dt = 1e-3
    chain = BarrierChain(
        paper_joint_barrier(),
        order=2,
        dof=2,
        schedule=WindowSchedule([(0.0, T)], ALPHA),
        gains=GainPolicy(),
        dt=dt,
        cap=PhiCap(substeps=10),
    )
    x = torch.tensor([[0.3, 0.2, 0.1, -0.4]], dtype=D)
    chain.start_window(0, 0.0, x)
    c_max = torch.stack(chain.gains).amax(0)
    torch.testing.assert_close(chain.s_cap, cap_time(T, ALPHA, c_max, dt / 10), rtol=0, atol=0)
    torch.testing.assert_close(chain.s_fast, cap_time(T, ALPHA, c_max, dt), rtol=0, atol=0)
    assert (chain.s_fast < chain.s_cap).all()
