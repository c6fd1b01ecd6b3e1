"""The barrier chain at order n = 3 (generic nested-autograd path): every link against a finite
difference along a simulated trajectory, and a closed-loop rollout that stays safe with the
exact model of d (the oracle)."""

from __future__ import annotations

import torch

from ptsf_torch.control.controllers import OracleModel, SafetyFilterController
from ptsf_torch.control.reference import LinearFeedbackController, SinusoidalReference
from ptsf_torch.dynamics.systems import IntegratorChain, Plant
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.safety import BarrierChain, GainPolicy, LinearBarrier, SafetyQP, WindowSchedule
from ptsf_torch.safety.barriers import Barrier
from ptsf_torch.sim.rollout import integrator_step, rollout

D = torch.float64


class _Nonlinear(Barrier):
    def __init__(self):
        super().__init__(2, ["ellipse", "coupled"])

    def __call__(self, q):
        return torch.stack(
            [1 - q[..., 0] ** 2 - 0.5 * q[..., 1] ** 2, torch.sin(q[..., 0]) * q[..., 1] + 0.3], -1
        )


def _d():
    return SinusoidalUncertainty([[1.0, 0.0], [0.0, 0.5]], [[0.0, 0.4], [0.3, 0.0]], [0.0, 2.0])


def test_order3_links_match_finite_differences_along_a_trajectory():
    """h_{i+1} = dh_i/dt + c_i phi h_i along the true flow (x1' = x2, x2' = x3, x3' = u + d),
    dh_i/dt by a central difference of h_i over an RK4-simulated trajectory; the last link is
    the QP row A u - b of eq. (14) with mu = d (eta = 0)."""
    sys3 = IntegratorChain(3, 2)
    d = _d()
    plant = Plant(sys3, d)
    bar = _Nonlinear()
    R = 3
    gen = torch.Generator().manual_seed(11)
    x = 0.4 * torch.randn(R, 6, generator=gen, dtype=D)
    u = torch.randn(R, 2, generator=gen, dtype=D)
    chain = BarrierChain(
        bar,
        order=3,
        dof=2,
        schedule=WindowSchedule([(0.0, 1.0)], 400.0),
        gains=GainPolicy(),
        dt=1e-3,
    )
    chain.window = 0
    chain.gains = [0.5 + torch.rand(R, 2, generator=gen, dtype=D) for _ in range(3)]
    chain.s_cap = None
    t, e = 0.3, 1e-4
    x_plus = integrator_step(plant, x, u, e, "rk4")
    x_minus = integrator_step(plant, x, u, -e, "rk4")
    with torch.no_grad():
        h = chain.values(t, x)
        hp, hm = chain.values(t + e, x_plus), chain.values(t - e, x_minus)
        tt = torch.full((R, 1), t, dtype=D)
        phi_t = chain._phi(tt)
        f, g = sys3.f_and_g(x)
        A, b, h1 = chain.constraint(t, x, f, g, mu=d(x))
    h4 = (A @ u.unsqueeze(-1)).squeeze(-1) - b
    torch.testing.assert_close(h1, bar(x[:, :2]))
    for i in range(3):
        dh = (hp[i] - hm[i]) / (2 * e)
        nxt = dh + chain.gains[i] * phi_t * h[i]
        ref = h[i + 1] if i < 2 else h4
        scale = float(ref.abs().max())
        assert float((nxt - ref).abs().max()) < 1e-6 * max(scale, 1.0), (i, nxt, ref)


def test_order3_closed_loop_stays_safe_with_the_oracle():
    """A triple integrator per axis, x1 in a wedge (two independent half-planes, so the QP is
    always feasible), a reference that leaves it; the filter with the exact d keeps h >= 0."""
    sys3 = IntegratorChain(3, 2)
    d = _d()
    bar = LinearBarrier([[-1.0, 0.0], [-1.0, -1.0]], [1.0, 1.2])  # x <= 1, x + y <= 1.2
    ref = SinusoidalReference([1.0, 0.8], [2.0, 2.0], [0.0, 0.5], [0.5, 0.3])
    nominal = LinearFeedbackController(ref, [[125.0, 125.0], [75.0, 75.0], [15.0, 15.0]])
    dt = 2e-3
    chain = BarrierChain(
        bar, order=3, dof=2, schedule=WindowSchedule([(0.0, 2.0)], 400.0), gains=GainPolicy(), dt=dt
    )
    qp = SafetyQP(num_inputs=2, num_constraints=bar.dim)
    ctrl = SafetyFilterController(sys3, nominal=nominal, chain=chain, qp=qp, model=OracleModel(d))
    x0 = torch.zeros(3, 6, dtype=D)
    x0[:, :2] = torch.tensor([[0.2, 0.1], [0.5, 0.3], [0.0, -0.4]], dtype=D)
    assert bool((bar(x0[:, :2]) > 0).all())
    ro = rollout(Plant(sys3, d), ctrl, x0, 0.6, dt)  # 300 steps
    h = bar(ro.x[..., :2])
    h_nominal = bar(ref.derivative(ro.t))
    assert float(h_nominal.min()) < -0.3  # the reference does leave the safe set
    assert float(h.min()) >= -1e-3, float(h.min())
    assert not bool(ro.info["infeasible"].any())
    # the third-order chain is active: some steps modify u_nom
    assert float((ro.u - ro.info["u_nom"]).abs().max()) > 1.0
