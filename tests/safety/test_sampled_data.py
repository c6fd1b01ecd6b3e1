"""The sampled-data margin (safety.sampled_data) on a discrete-time double integrator."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.control.controllers import SafetyFilterController, ZeroModel
from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.dynamics.systems import IntegratorChain, Plant
from ptsf_torch.safety import BarrierChain, GainPolicy, SafetyQP, WindowSchedule
from ptsf_torch.safety.barriers import LinearBarrier
from ptsf_torch.safety.sampled_data import SampledDataMargin, margin_bound
from ptsf_torch.sim.rollout import rollout

D = torch.float64
DT = 0.01


def _run(margin: SampledDataMargin | None):
    """q'' = u on the half-plane h = 1 - q >= 0, integrated as the discrete-time double
    integrator q+ = q + dt dq, dq+ = dq + dt u (explicit Euler), nominal input tracking a
    reference outside the set; three initial states inside the set."""
    system = IntegratorChain(2, 1)
    barrier = LinearBarrier([[-1.0]], [1.0])
    chain = BarrierChain(
        barrier,
        order=2,
        dof=1,
        schedule=WindowSchedule([(0.0, 1.0)], 400.0),
        gains=GainPolicy(),
        dt=DT,
    )

    def nominal(t, x):
        return 20 * (1.5 + math.sin(3 * t) - x[..., :1]) - 5 * x[..., 1:2]

    ctrl = SafetyFilterController(
        system,
        nominal=nominal,
        chain=chain,
        qp=SafetyQP(num_inputs=1, num_constraints=1),
        model=ZeroModel(),
        margin=margin,
    )
    x0 = torch.tensor([[0.0, 0.0], [0.5, 1.0], [0.9, 0.5]], dtype=D)
    ro = rollout(Plant(system), ctrl, x0, 2.0, DT, "euler")
    return barrier(ro.x[..., :1]).squeeze(-1), ro


def test_margin_keeps_h_nonnegative_at_every_sample_where_the_plain_filter_dips():
    h_plain, ro_plain = _run(None)
    assert float(h_plain.min()) < -1e-4  # the unmargined filter leaves the set (measured -1.4e-3)
    assert not bool(ro_plain.info["infeasible"].any())  # ... although every QP was feasible
    h_margin, ro_margin = _run(SampledDataMargin(constant=0.1, drift_factor=1.0))
    assert float(h_margin.min()) >= 0.0
    assert not bool(ro_margin.info["infeasible"].any())
    # the price: the margin keeps the state strictly inside, by about nu / (c1 c2 phi^2)
    assert float(h_margin[:, -1].min()) > 0


def test_a_constant_margin_alone_does_not_cover_the_discretisation_here():
    # the fall of the last link over a hold interval is state dependent: the drift term measures
    # it; a constant 0.1 is below it in this example (measured min h -1.2e-3)
    h, _ = _run(SampledDataMargin(constant=0.1))
    assert float(h.min()) < 0


def test_margin_values_against_hand_computation():
    margin = SampledDataMargin(constant=0.5, drift_factor=2.0)
    A0 = torch.tensor([[[1.0], [2.0]]], dtype=D)
    b0 = torch.tensor([[0.0, 1.0]], dtype=D)
    assert torch.equal(margin.margin(A0, b0, window=0), torch.full((1, 2), 0.5, dtype=D))
    u0 = torch.tensor([[3.0]], dtype=D)
    margin.update(A0, b0, u0)  # psi then = A0 u0 - b0 = (3, 5)
    A1 = torch.tensor([[[1.0], [1.0]]], dtype=D)
    b1 = torch.tensor([[1.0, 0.0]], dtype=D)  # psi now with u0 = (2, 3): falls by (1, 2)
    nu = margin.margin(A1, b1, window=0)
    assert nu.tolist() == [[0.5 + 2.0 * 1.0, 0.5 + 2.0 * 2.0]]
    # a new window: gains and phi reset, the last interval does not compare
    margin.update(A1, b1, u0)
    assert margin.margin(A0, b0, window=1).tolist() == [[0.5, 0.5]]
    # a rise of psi gives no margin beyond the constant
    margin.update(A0, b0, u0)
    assert margin.margin(A0, b0 - 1.0, window=1).tolist() == [[0.5, 0.5]]


@pytest.mark.parametrize(
    "kwargs, name", [({"constant": -0.1}, "constant"), ({"drift_factor": -1}, "drift_factor")]
)
def test_negative_margins_are_refused(kwargs, name):
    with pytest.raises(ValueRangeError, match=rf"^{name}: expected a number >= 0"):
        SampledDataMargin(**kwargs)


def test_without_margin_the_filter_is_unchanged():
    assert not SampledDataMargin().active
    system = IntegratorChain(2, 1)
    barrier = LinearBarrier([[-1.0]], [1.0])
    chain = BarrierChain(
        barrier,
        order=2,
        dof=1,
        schedule=WindowSchedule([(0.0, 1.0)], 0.0),
        gains=GainPolicy(),
        dt=DT,
    )
    ctrl = SafetyFilterController(
        system,
        nominal=lambda t, x: torch.ones_like(x[..., :1]),
        chain=chain,
        qp=SafetyQP(num_inputs=1, num_constraints=1),
        model=ZeroModel(),
        margin=SampledDataMargin(),
    )
    assert ctrl.margin is None


class _RecordingQP(SafetyQP):
    """SafetyQP that records the right-hand side it is given (b + nu)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.b_given: list[torch.Tensor] = []

    def __call__(self, A, b, u_nom):
        self.b_given.append(b.clone())
        return super().__call__(A, b, u_nom)


def _stepped_controller(constant, drift_factor):
    """The _run example with two windows [0, 0.05) and [0.05, 1.05) and a drift margin; the
    chain's unmargined constraints are recorded with the QP's right-hand sides."""
    system = IntegratorChain(2, 1)
    chain = BarrierChain(
        LinearBarrier([[-1.0]], [1.0]),
        order=2,
        dof=1,
        schedule=WindowSchedule([(0.0, 0.05), (0.05, 1.0)], 400.0),
        gains=GainPolicy(),
        dt=DT,
    )
    qp = _RecordingQP(num_inputs=1, num_constraints=1)
    ctrl = SafetyFilterController(
        system,
        nominal=lambda t, x: 20 * (1.5 + math.sin(3 * t) - x[..., :1]) - 5 * x[..., 1:2],
        chain=chain,
        qp=qp,
        model=ZeroModel(),
        margin=SampledDataMargin(constant=constant, drift_factor=drift_factor),
    )
    constraints = []
    plain = chain.constraint

    def recorded(*args, **kwargs):
        out = plain(*args, **kwargs)
        constraints.append((out[0].clone(), out[1].clone()))
        return out

    chain.constraint = recorded
    return ctrl, qp, constraints, system


def _steps(ctrl, system, x, steps):
    """``steps`` control steps from x (explicit Euler): the windows and inputs of each."""
    ctrl.reset(0.0, x)
    windows, inputs = [], []
    for j in range(steps):
        t = j * DT
        u, _ = ctrl(t, x)
        windows.append(ctrl.chain.window)
        inputs.append(u.clone())
        f, g = system.f_and_g(x)
        x = x + DT * (f + (g @ u.unsqueeze(-1)).squeeze(-1))
    return windows, inputs


def test_the_drift_margin_history_restarts_at_a_window_start_and_a_rollout_start():
    """In the controller: nu = constant + kappa_d max(0, psi(t_{k-1}, x_{k-1}, u_{k-1}) -
    psi(t_k, x_k, u_{k-1})) from the previous sample of the same window, recomputed here from
    the chain's recorded constraints; at the first sample of a window (gains and phi reset,
    safety.sampled_data) and of a rollout (reset) nu is the constant alone, although the fall
    across the window start (or from the last rollout) would be positive."""
    c0, kd = 0.05, 1.0
    ctrl, qp, constraints, system = _stepped_controller(c0, kd)
    x0 = torch.tensor([[0.0, 0.0], [0.5, 1.0], [0.9, 0.5]], dtype=D)
    windows, inputs = _steps(ctrl, system, x0, 9)
    assert windows == [0] * 5 + [1] * 4
    nus = [b_given - b for b_given, (_, b) in zip(qp.b_given, constraints)]
    carried = []
    for j in range(len(nus)):
        if j == 0:
            expected = torch.full_like(nus[0], c0)
        else:
            (A0, b0), (A1, b1) = constraints[j - 1], constraints[j]
            u = inputs[j - 1].unsqueeze(-1)
            fall = ((A0 @ u).squeeze(-1) - b0) - ((A1 @ u).squeeze(-1) - b1)
            drift = c0 + kd * fall.clamp_min(0.0)
            same_window = windows[j] == windows[j - 1]
            expected = drift if same_window else torch.full_like(nus[j], c0)
            carried.append(drift)
        torch.testing.assert_close(nus[j], expected, rtol=1e-12, atol=1e-12)
    assert (carried[4] > c0 + 1e-3).sum() >= 2  # the window start would get a drift term
    assert any((d > c0 + 1e-6).any() for d in carried[:4])  # drift terms inside window 0
    # a new rollout starts a fresh history: after 3 samples of window 0, a restart in window 0
    # gets the constant alone, although the last sample's history would give a drift term
    qp.b_given.clear()
    constraints.clear()
    _, inputs = _steps(ctrl, system, x0, 3)
    (A0, b0), u = constraints[-1], inputs[-1].unsqueeze(-1)
    qp.b_given.clear()
    constraints.clear()
    _steps(ctrl, system, x0, 1)
    (A1, b1) = constraints[0]
    fall = ((A0 @ u).squeeze(-1) - b0) - ((A1 @ u).squeeze(-1) - b1)
    assert (fall > 1e-3).any()
    torch.testing.assert_close(qp.b_given[0] - b1, torch.full_like(b1, c0), rtol=0, atol=1e-12)


# ------------------------------------------------------------------ the bound on the fall
def _bound_case(d_true, *, V=(2.0, 3.0), U=(5.0, 4.0), kappa=0.5, dt=1e-3):
    system = IntegratorChain(2, 2)
    barrier = LinearBarrier([[1.0, 0.0], [1.0, 1.0]], [0.5, 0.2])
    box = torch.tensor([[-1.0, 1.0], [-2.0, 2.0]], dtype=D)
    out = margin_bound(
        barrier=barrier,
        system=system,
        model=None,
        d_true=d_true,
        position_box=box,
        velocity_bound=list(V),
        input_bound=list(U),
        dt=dt,
        kappa=kappa,
        runs=1,
        safety_factor=2.0,
    )
    return system, barrier, box, out


def test_margin_bound_against_hand_computation():
    """q'' = u + c (f = 0, g = I, d constant): L_F = 0, d bound 2|c|, S_i = 2 |a_i|^T U +
    |a_i|^T 2|c|, nu_i = dt (K^2 |a_i|^T V + 2 K S_i) and h units nu / K^2."""
    c = torch.tensor([0.3, -0.7], dtype=D)
    _, _, _, out = _bound_case(lambda x: c.expand(*x.shape[:-1], 2))
    K, dt = 0.5 / 1e-3, 1e-3
    a = torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=D)
    V, U = torch.tensor([2.0, 3.0], dtype=D), torch.tensor([5.0, 4.0], dtype=D)
    S = 2 * (a.abs() @ U) + a.abs() @ (2 * c.abs())
    ref = dt * (K**2 * (a.abs() @ V) + 2 * K * S)
    torch.testing.assert_close(torch.tensor(out["per_row"], dtype=D), ref, rtol=1e-9, atol=0)
    assert out["value"] == pytest.approx(float(ref.max()))
    assert out["h_units"] == pytest.approx(float(ref.max()) / K**2)


def test_margin_bound_covers_the_fall_over_a_hold_interval():
    """Soundness: from random states of the box with random held inputs |u_j| <= U_j, the
    last link psi_i = K^2 h_i + 2 K a_i^T dq + a_i^T (f + g u) (c_1 phi = c_2 phi = K, phi
    frozen) falls by at most nu_i over one hold interval of the true flow q'' = u + d(q)."""
    amp = torch.tensor([3.0, 2.0], dtype=D)

    def d_true(x):
        return amp * torch.sin(2.0 * x[..., :2])

    system, barrier, box, out = _bound_case(d_true)
    K, dt = 0.5 / 1e-3, 1e-3
    a = barrier.normals.to(D)
    g = torch.Generator().manual_seed(3)
    n = 20000
    V, U = torch.tensor([2.0, 3.0], dtype=D), torch.tensor([5.0, 4.0], dtype=D)
    q = box[:, 0] + torch.rand(n, 2, generator=g, dtype=D) * (box[:, 1] - box[:, 0])
    dq = (2 * torch.rand(n, 2, generator=g, dtype=D) - 1) * V
    u = (2 * torch.rand(n, 2, generator=g, dtype=D) - 1) * U

    def psi(q, dq):
        h = q @ a.T + barrier.offsets.to(D)
        return K**2 * h + 2 * K * dq @ a.T + u @ a.T  # f = 0, g = I, no model

    x = torch.cat([q, dq], -1)
    plant = Plant(system, d_true)
    start = psi(q, dq)
    for _ in range(10):  # RK4 substeps of the hold interval
        h = dt / 10
        k1 = plant(x, u)
        k2 = plant(x + h / 2 * k1, u)
        k3 = plant(x + h / 2 * k2, u)
        k4 = plant(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    fall = (start - psi(x[:, :2], x[:, 2:])).abs().amax(0)
    nu = torch.tensor(out["per_row"], dtype=D)
    assert (fall <= nu).all(), (fall, nu)
    assert (fall >= 0.2 * nu).all()  # not vacuous: the velocity term dominates and is attained


def test_margin_bound_refuses_a_nonlinear_barrier_and_missing_boxes():
    class Curved(LinearBarrier):
        def curvature(self, x1, v):
            return (v * v).sum(-1, keepdim=True).expand(*x1.shape[:-1], self.dim)

    with pytest.raises(ConfigError, match="^kind: .*not linear"):
        margin_bound(
            barrier=Curved([[1.0, 0.0]], [0.0]),
            system=IntegratorChain(2, 2),
            model=None,
            d_true=lambda x: torch.zeros(*x.shape[:-1], 2, dtype=D),
            position_box=torch.tensor([[-1.0, 1.0], [-1.0, 1.0]], dtype=D),
            velocity_bound=1.0,
            input_bound=1.0,
            dt=1e-3,
            kappa=0.5,
            runs=1,
        )
    with pytest.raises(ValueRangeError, match="^velocity_bound"):
        _bound_case(lambda x: x[..., :2] * 0, V=(1.0, -1.0))
