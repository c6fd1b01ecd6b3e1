"""The zero-order hold of simulate.rollout: the controller is called once per control period, at
t_k with the sampled state x(t_k), and its input is held over [t_k, t_k + dt) (issue 18).

Scalar plant x' = -a u under the sampled feedback u = x(t_k): with u held, x' is constant over
the step, so every integrator is exact and x_{k+1} = (1 - a dt) x_k, x_k = (1 - a dt)^k x_0. A
continuous feedback u = x(t) would give exp(-a t) instead (for a dt = 0.5: 0.5^k against
0.61^k).
"""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.sim.rollout import between_samples, rollout

F64 = torch.float64
GAIN, DT, STEPS = 5.0, 0.1, 12


def plant(x, u):
    """x' = -a u (the true dynamics do not see x at all)."""
    return -GAIN * u


class SampledFeedback:
    """u = x at the sample; records every call's time and state."""

    def __init__(self, substeps: int = 1):
        self.calls: list[tuple[float, torch.Tensor]] = []
        if substeps > 1:  # a controller asking for `substeps` updates per step (PhiCap.substeps)
            self.max_substeps = substeps

    def reset(self, t0, x0):
        self.calls.clear()

    def control_substeps(self, t):
        return getattr(self, "max_substeps", 1)

    def __call__(self, t, x):
        self.calls.append((t, x.clone()))
        return x.clone(), {}


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_one_controller_call_per_step_at_the_sample(method):
    ctrl = SampledFeedback()
    x0 = torch.tensor([[1.0], [-2.0]], dtype=F64)
    out = rollout(plant, ctrl, x0, horizon=STEPS * DT, dt=DT, t0=0.3, method=method)
    assert len(ctrl.calls) == STEPS  # not 4 per step (RK4 stages) and not STEPS + 1
    for k, (t, x) in enumerate(ctrl.calls):
        assert t == pytest.approx(0.3 + k * DT, abs=1e-12)
        torch.testing.assert_close(x, out.x[:, k], rtol=0, atol=0)  # the sampled state
    torch.testing.assert_close(out.u, out.x[:, :-1], rtol=0, atol=0)  # u_k = x_k recorded


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_held_input_gives_the_sampled_data_closed_form(method):
    x0 = torch.tensor([[1.0], [-2.0]], dtype=F64)
    out = rollout(plant, SampledFeedback(), x0, horizon=STEPS * DT, dt=DT, method=method)
    k = torch.arange(STEPS + 1, dtype=F64)
    expected = x0 * (1 - GAIN * DT) ** k  # (2, STEPS + 1): 0.5^k x0
    torch.testing.assert_close(out.x[..., 0], expected, rtol=1e-14, atol=1e-15)
    continuous = x0 * torch.exp(-GAIN * DT * k)
    assert (out.x[:, -1, 0] - continuous[:, -1]).abs().min() > 1e-3 * x0.abs().min()
    # between the samples the held input makes x linear in time on each interval
    x_mid, end_error = between_samples(plant, out.x, out.u, DT, substeps=5)
    j = torch.arange(1, 5, dtype=F64)
    lin = out.x[:, :-1, None, :] * (1 - GAIN * DT * j / 5)[None, None, :, None]
    torch.testing.assert_close(x_mid, lin, rtol=1e-13, atol=1e-15)
    assert float(end_error.max()) < 1e-15


def test_time_varying_input_is_held_not_integrated():
    """u(t_k) = cos(t_k) on x' = u: x_{k+1} = x_k + dt cos(t_k) (left Riemann sum), not sin(t)."""

    class Cosine:
        def reset(self, t0, x0):
            pass

        def __call__(self, t, x):
            return torch.full_like(x, math.cos(t)), {}

    x0 = torch.zeros(1, 1, dtype=F64)
    out = rollout(lambda x, u: u, Cosine(), x0, horizon=STEPS * DT, dt=DT)
    t = DT * torch.arange(STEPS, dtype=F64)
    riemann = torch.cat([torch.zeros(1, dtype=F64), torch.cumsum(DT * torch.cos(t), 0)])
    torch.testing.assert_close(out.x[0, :, 0], riemann, rtol=0, atol=1e-14)
    assert abs(float(out.x[0, -1, 0]) - math.sin(STEPS * DT)) > 1e-2


def test_substeps_hold_each_input_over_its_part_of_the_step():
    """A controller asking for 4 updates per step is called at t_k + j dt / 4 and each input is
    held over dt / 4: x_{k+1} = (1 - a dt / 4)^4 x_k."""
    ctrl = SampledFeedback(substeps=4)
    x0 = torch.tensor([[1.0]], dtype=F64)
    out = rollout(plant, ctrl, x0, horizon=STEPS * DT, dt=DT)
    assert len(ctrl.calls) == 4 * STEPS
    times = [t for t, _ in ctrl.calls]
    assert times == pytest.approx([DT * i / 4 for i in range(4 * STEPS)], abs=1e-12)
    k = torch.arange(STEPS + 1, dtype=F64)
    torch.testing.assert_close(
        out.x[0, :, 0], (1 - GAIN * DT / 4) ** (4 * k), rtol=1e-14, atol=1e-15
    )
    q = 1 - GAIN * DT / 4  # the four held inputs of step k: x_k q^j, j = 0..3
    expected_sub = out.x[0, :-1, 0, None] * q ** torch.arange(4, dtype=F64)
    torch.testing.assert_close(out.info["u_sub"][0, :, :, 0], expected_sub, rtol=1e-14, atol=0)
