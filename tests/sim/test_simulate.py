"""Batched fixed-step rollouts: batching, integrator accuracy, error reporting, initial states."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError, PTSFError, SimulationError
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import IntegratorChain, Plant
from ptsf_torch.sim.rollout import initial_states, integrator_step, rollout

F64 = torch.float64


class PDController:
    """u = G(q) + M(q) (-Kp (q - q_d(t)) - Kd dq) with a moving target q_d(t) = A sin(w t);
    records how often it was reset and per-run diagnostics."""

    def __init__(self, arm, kp=25.0, kd=8.0):
        self.arm, self.kp, self.kd = arm, kp, kd
        self.resets = []

    def reset(self, t0, x0):
        self.resets.append((t0, x0.clone()))

    def q_d(self, t):
        return torch.tensor([0.5 * math.sin(2 * t), -0.3 * math.cos(3 * t)], dtype=F64)

    def __call__(self, t, x):
        q, dq = self.arm.split(x)
        e = q - self.q_d(t)
        M = self.arm.mass_matrix(q)
        a = -self.kp * e - self.kd * dq
        u = self.arm.gravity(q) + (M @ a.unsqueeze(-1)).squeeze(-1)
        return u, {"err": e.norm(dim=-1), "a": a}


class ConstantController:
    def __init__(self, u):
        self.u = u

    def reset(self, t0, x0):
        pass

    def __call__(self, t, x):
        return self.u.expand(x.shape[0], -1).clone(), {}


def _x0_arm(runs=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    q = 2 * torch.rand(runs, 2, generator=gen, dtype=F64) - 1
    dq = torch.randn(runs, 2, generator=gen, dtype=F64)
    return torch.cat([q, dq], -1)


def test_batched_rollout_equals_runs_one_at_a_time():
    arm = TwoLinkArm()
    plant = Plant(arm, uncertainty=lambda x: 0.3 * torch.sin(x[..., :2]))
    x0 = _x0_arm(3, seed=1)
    dt, steps = 1e-3, 200
    ctrl = PDController(arm)
    batched = rollout(plant, ctrl, x0, horizon=steps * dt, dt=dt)
    assert batched.x.shape == (3, steps + 1, 4)
    assert batched.u.shape == (3, steps, 2)
    assert batched.t.shape == (steps + 1,)
    assert batched.info["err"].shape == (3, steps)
    assert batched.info["a"].shape == (3, steps, 2)
    assert batched.runs == 3
    # the controller moved the state (so equality is not trivially about constant trajectories)
    assert (batched.x[:, -1] - x0).abs().max() > 0.1
    for r in range(3):
        single = rollout(plant, PDController(arm), x0[r : r + 1], horizon=steps * dt, dt=dt)
        torch.testing.assert_close(single.x[0], batched.x[r], rtol=0, atol=1e-12)
        torch.testing.assert_close(single.u[0], batched.u[r], rtol=0, atol=1e-12)
        torch.testing.assert_close(
            single.info["err"][0], batched.info["err"][r], rtol=0, atol=1e-12
        )
    # reset once with (t0, x0); the first recorded state and input are those at t0
    assert len(ctrl.resets) == 1 and ctrl.resets[0][0] == 0.0
    torch.testing.assert_close(ctrl.resets[0][1], x0, rtol=0, atol=0)
    torch.testing.assert_close(batched.x[:, 0], x0, rtol=0, atol=0)
    u0, _ = PDController(arm)(0.0, x0)
    torch.testing.assert_close(batched.u[:, 0], u0, rtol=0, atol=0)


def test_time_grid_and_t0():
    chain = IntegratorChain(2, 1)
    x0 = torch.zeros(1, 2, dtype=F64)
    ctrl = ConstantController(torch.ones(1, dtype=F64))
    out = rollout(Plant(chain), ctrl, x0, horizon=0.5, dt=0.1, t0=2.0)
    torch.testing.assert_close(out.t, 2.0 + 0.1 * torch.arange(6, dtype=F64), rtol=0, atol=1e-15)
    assert out.x.shape == (1, 6, 2)
    arrays = out.to_numpy(prefix="p_")
    assert set(arrays) == {"p_t", "p_x", "p_u"}
    assert arrays["p_x"].shape == (1, 6, 2)


def test_rk4_integrator_chain_matches_closed_form():
    """RK4 is exact for x'' = u constant: x(t) = x0 + v0 t + u t^2 / 2, v(t) = v0 + u t."""
    chain = IntegratorChain(2, 1)
    x0 = torch.tensor([[0.3, -1.2], [-2.0, 0.5], [1.0, 0.0]], dtype=F64)
    u = torch.tensor([0.7], dtype=F64)
    dt, steps = 0.05, 100
    out = rollout(Plant(chain), ConstantController(u), x0, horizon=steps * dt, dt=dt)
    t = out.t - out.t[0]
    pos = x0[:, :1] + x0[:, 1:] * t + 0.5 * u * t**2
    vel = x0[:, 1:] + u * t
    torch.testing.assert_close(out.x[..., 0], pos, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.x[..., 1], vel, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.u, u.expand(3, steps, 1), rtol=0, atol=0)


def test_rk4_on_linear_system_is_the_fourth_order_taylor_polynomial_of_expm():
    """x' = A x, A non-nilpotent (damped oscillator, eigenvalues -0.2 +- 1.99i). One RK4 step is
    exactly P(hA) = I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24, so k steps give P(hA)^k x0, and
    expm(hA) - P(hA) = sum_{j >= 5} (hA)^j / j!. Weights other than (1, 2, 2, 1)/6 or other stage
    points change the h^2..h^4 terms (the constant-acceleration test cannot see them)."""
    A = torch.tensor([[0.0, 1.0], [-4.0, -0.4]], dtype=F64)
    x0 = torch.tensor([[1.0, 0.0], [-0.5, 2.0]], dtype=F64)

    def linear(x, u):
        return x @ A.T + 0 * u

    zero = ConstantController(torch.zeros(1, dtype=F64))
    final_error = []
    for dt in (0.1, 0.05):
        steps = int(round(3.0 / dt))
        out = rollout(linear, zero, x0, horizon=3.0, dt=dt)
        hA = dt * A
        P = torch.eye(2, dtype=F64)
        for j in range(1, 5):
            P = P + torch.linalg.matrix_power(hA, j) / math.factorial(j)
        x = x0.clone()
        for k in range(steps + 1):
            torch.testing.assert_close(out.x[:, k], x, rtol=0, atol=1e-13)
            x = x @ P.T
        exact = x0 @ torch.linalg.matrix_exp(3.0 * A).T
        final_error.append(float((out.x[:, -1] - exact).abs().max()))
    # global error O(h^4): halving dt divides it by 16 (measured 9.0e-5 -> 5.5e-6)
    assert abs(math.log2(final_error[0] / final_error[1]) - 4) < 0.1, final_error
    # one step: the error against expm is the tail of the exponential series from h^5 on
    dt = 0.1
    hA = dt * A
    one = integrator_step(linear, x0, torch.zeros(2, 1, dtype=F64), dt)
    tail = sum(torch.linalg.matrix_power(hA, j) / math.factorial(j) for j in range(5, 10))
    torch.testing.assert_close(
        x0 @ torch.linalg.matrix_exp(hA).T - one, x0 @ tail.T, rtol=0, atol=1e-12
    )


def test_euler_integrator_chain_matches_its_recursion():
    """Explicit Euler on x'' = u: p_k = p0 + k dt v0 + u dt^2 k (k - 1) / 2, v_k = v0 + k dt u."""
    chain = IntegratorChain(2, 1)
    x0 = torch.tensor([[0.3, -1.2], [-2.0, 0.5]], dtype=F64)
    u = torch.tensor([0.7], dtype=F64)
    dt, steps = 0.05, 100
    out = rollout(
        Plant(chain), ConstantController(u), x0, horizon=steps * dt, dt=dt, method="euler"
    )
    k = torch.arange(steps + 1, dtype=F64)
    pos = x0[:, :1] + k * dt * x0[:, 1:] + u * dt**2 * k * (k - 1) / 2
    vel = x0[:, 1:] + k * dt * u
    torch.testing.assert_close(out.x[..., 0], pos, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.x[..., 1], vel, rtol=0, atol=1e-12)
    # so it lags the exact solution by u dt t / 2 in position
    t = k * dt
    exact = x0[:, :1] + x0[:, 1:] * t + 0.5 * u * t**2
    torch.testing.assert_close(
        exact - out.x[..., 0], 0.5 * u * dt * t.expand(2, -1), rtol=0, atol=1e-12
    )


def test_euler_less_accurate_than_rk4_on_nonlinear_arm():
    arm = TwoLinkArm()
    plant = Plant(arm)
    x0 = _x0_arm(2, seed=2)
    zero = ConstantController(torch.zeros(2, dtype=F64))
    ref = rollout(plant, zero, x0, horizon=0.5, dt=1e-3).x[:, -1]
    rk4 = rollout(plant, zero, x0, horizon=0.5, dt=1e-2, method="rk4").x[:, -1]
    euler = rollout(plant, zero, x0, horizon=0.5, dt=1e-2, method="euler").x[:, -1]
    err_rk4 = (rk4 - ref).abs().max().item()
    err_euler = (euler - ref).abs().max().item()
    assert err_euler > 1e-2  # first order (measured 0.29)
    assert err_rk4 < 5e-6  # fourth order (measured 5.7e-7)
    assert err_euler > 1e3 * err_rk4


def test_integrator_step_orders():
    """Halving dt divides the one-step error by ~2^5 (RK4) and ~2^2 (Euler) on x' = x^2 - style
    dynamics (scalar, x(t) = x0 / (1 - x0 t))."""

    def dyn(x, u):
        return x**2 + 0 * u

    x0 = torch.tensor([[0.5]], dtype=F64)
    u = torch.zeros(1, 1, dtype=F64)
    exact = lambda h: 0.5 / (1 - 0.5 * h)  # noqa: E731
    for method, order in (("rk4", 5), ("euler", 2)):
        e1 = abs(integrator_step(dyn, x0, u, 0.02, method).item() - exact(0.02))
        e2 = abs(integrator_step(dyn, x0, u, 0.01, method).item() - exact(0.01))
        assert abs(math.log2(e1 / e2) - order) < 0.15, (method, math.log2(e1 / e2))


def test_unknown_method_rejected():
    chain = IntegratorChain(2, 1)
    x0 = torch.zeros(1, 2, dtype=F64)
    with pytest.raises(ConfigError, match=r"^method: expected one of \['euler', 'rk4'\]"):
        rollout(Plant(chain), ConstantController(torch.ones(1, dtype=F64)), x0, 0.1, 0.01, "rk2")


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(dt=0.0), "dt"),
        (dict(horizon=-1.0), "horizon"),
        (dict(horizon=1e-5), "horizon"),
    ],
)
def test_bad_horizon_or_dt_rejected(kwargs, name):
    chain = IntegratorChain(2, 1)
    x0 = torch.zeros(1, 2, dtype=F64)
    args = dict(horizon=0.1, dt=0.01) | kwargs
    with pytest.raises(PTSFError, match=name.replace(".", r"\.")):
        rollout(Plant(chain), ConstantController(torch.ones(1, dtype=F64)), x0, **args)


def test_x0_must_be_two_dimensional():
    chain = IntegratorChain(2, 1)
    with pytest.raises(ConfigError, match="x0"):
        rollout(
            Plant(chain),
            ConstantController(torch.ones(1, dtype=F64)),
            torch.zeros(2, dtype=F64),
            0.1,
            0.01,
        )


class NaNAtStep:
    """Returns NaN for run ``run`` from step ``step`` on."""

    def __init__(self, run, step, dt):
        self.run, self.step, self.dt = run, step, dt
        self.calls = 0

    def reset(self, t0, x0):
        pass

    def __call__(self, t, x):
        u = torch.zeros(x.shape[0], 2, dtype=x.dtype)
        if self.calls >= self.step:
            u[self.run] = float("nan")
        self.calls += 1
        return u, {}


def test_nan_input_raises_naming_run_and_time():
    arm = TwoLinkArm()
    ctrl = NaNAtStep(run=1, step=5, dt=0.01)
    with pytest.raises(SimulationError) as err:
        rollout(Plant(arm), ctrl, _x0_arm(3), horizon=0.2, dt=0.01)
    msg = str(err.value)
    assert "run 1 " in msg
    assert "t = 0.05 s" in msg
    assert "control input" in msg
    assert ctrl.calls == 6  # stopped right away


def test_nonfinite_state_raises_naming_run_and_time():
    """The plant blows up for run 2 once its position passes 1.05 (position = t for run 2): the
    RK4 stages of the step from t = 1.0 reach 1.1, so the state check names run 2 at t = 1.1."""
    chain = IntegratorChain(2, 1)
    x0 = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0]], dtype=F64)

    def plant(x, u):
        dx = Plant(chain)(x, u)
        bad = (x[:, 0] > 1.05).unsqueeze(-1)
        return torch.where(bad, torch.full_like(dx, float("inf")), dx)

    with pytest.raises(SimulationError) as err:
        rollout(plant, ConstantController(torch.zeros(1, dtype=F64)), x0, horizon=2.0, dt=0.1)
    msg = str(err.value)
    assert "run 2 at t = 1.1 s" in msg and "state" in msg
    assert "1 run(s) affected: [2]" in msg


def test_initial_states_range_and_zero_velocity():
    q_d0 = torch.tensor([0.4, -1.0, 2.0], dtype=F64)
    gen = torch.Generator().manual_seed(5)
    x0 = initial_states(q_d0, runs=200, order=2, spread=0.7, generator=gen)
    assert x0.shape == (200, 6) and x0.dtype == F64
    q, dq = x0[:, :3], x0[:, 3:]
    assert bool((q <= q_d0).all()) and bool((q >= q_d0 - 0.7).all())
    # actually spread over the interval (not all at one end)
    assert ((q_d0 - q).max(0).values > 0.6).all() and ((q_d0 - q).min(0).values < 0.1).all()
    assert bool((dq == 0).all())
    # seeded: same generator seed gives the same states
    again = initial_states(q_d0, 200, 2, 0.7, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(again, x0, rtol=0, atol=0)


def test_initial_states_higher_order_and_not_randomized():
    q_d0 = torch.tensor([0.4, -1.0], dtype=F64)
    x0 = initial_states(q_d0, runs=4, order=3, spread=1.0, randomize=False)
    assert x0.shape == (4, 6)
    torch.testing.assert_close(x0[:, :2], q_d0.expand(4, 2), rtol=0, atol=0)
    assert bool((x0[:, 2:] == 0).all())
    # the reference is not modified in place
    torch.testing.assert_close(q_d0, torch.tensor([0.4, -1.0], dtype=F64), rtol=0, atol=0)


def test_initial_states_negative_spread_rejected():
    with pytest.raises(ConfigError, match=r"^spread: expected"):
        initial_states(torch.zeros(2, dtype=F64), 3, 2, spread=-0.1)


def test_keep_graph_rollout_is_differentiable_and_equal():
    chain = IntegratorChain(2, 1)
    x0 = torch.tensor([[0.3, -1.2]], dtype=F64, requires_grad=True)
    u = torch.tensor([0.7], dtype=F64)
    out = rollout(Plant(chain), ConstantController(u), x0, horizon=1.0, dt=0.1, keep_graph=True)
    plain = rollout(Plant(chain), ConstantController(u), x0.detach(), horizon=1.0, dt=0.1)
    torch.testing.assert_close(out.x.detach(), plain.x, rtol=0, atol=0)
    (grad,) = torch.autograd.grad(out.x[0, -1, 0], x0)
    # p(T) = p0 + v0 T + ...: dp/dp0 = 1, dp/dv0 = T = 1
    torch.testing.assert_close(grad, torch.tensor([[1.0, 1.0]], dtype=F64), rtol=0, atol=1e-12)


def test_faster_control_rate_near_the_window_end_and_its_held_inputs():
    """PhiCap(substeps=k): once the nominal-rate cap is reached the controller updates k times
    per step; the k held inputs are recorded (info["u_sub"]) and re-simulating them reproduces
    the recorded states (simulate.between_samples)."""
    from ptsf_torch.control.controllers import SafetyFilterController, ZeroModel
    from ptsf_torch.dynamics.systems import IntegratorChain, Plant
    from ptsf_torch.safety import BarrierChain, GainPolicy, SafetyQP, WindowSchedule
    from ptsf_torch.safety.barriers import LinearBarrier
    from ptsf_torch.safety.blowup import PhiCap
    from ptsf_torch.sim.rollout import between_samples

    system, barrier = IntegratorChain(2, 1), LinearBarrier([[-1.0]], [1.0])
    x0 = torch.tensor([[0.0, 0.0], [0.9, 0.5]], dtype=torch.float64)

    def run(cap):
        chain = BarrierChain(
            barrier,
            order=2,
            dof=1,
            schedule=WindowSchedule([(0.0, 1.0)], 0.0),
            gains=GainPolicy(),
            dt=0.01,
            cap=cap,
        )
        ctrl = SafetyFilterController(
            system,
            nominal=lambda t, x: 3.0 + 0 * x[..., :1],
            chain=chain,
            qp=SafetyQP(num_inputs=1, num_constraints=1),
            model=ZeroModel(),
        )
        return rollout(Plant(system), ctrl, x0, 1.0, 0.01), chain

    plain, _ = run(None)
    same, _ = run(PhiCap("relative", substeps=1))
    assert torch.equal(plain.x, same.x) and "u_sub" not in same.info
    fast, chain = run(PhiCap("relative", substeps=5))
    u_sub = fast.info["u_sub"]
    assert u_sub.shape == (2, 100, 5, 1)
    k_fast = int(torch.ceil(chain.s_fast.min() / 0.01))  # first step at the faster rate
    assert 0 < k_fast < 100
    assert torch.equal(u_sub[:, : k_fast - 1], u_sub[:, : k_fast - 1, :1].expand(-1, -1, 5, -1))
    assert (u_sub[:, k_fast + 1 :].std(2) > 0).any()  # several distinct inputs per step later
    assert torch.equal(fast.u, u_sub[:, :, 0])
    _, end_error = between_samples(Plant(system), fast.x, u_sub, 0.01, substeps=10)
    assert float(end_error.max()) < 1e-12
    _, wrong = between_samples(Plant(system), fast.x, fast.u, 0.01, substeps=10)
    assert float(wrong.max()) > 1e-8  # the first input alone does not reproduce the states
    with pytest.raises(ConfigError, match="substeps: expected a multiple of the 5"):
        between_samples(Plant(system), fast.x, u_sub, 0.01, substeps=7)
