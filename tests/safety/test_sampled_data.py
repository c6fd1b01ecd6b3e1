"""The sampled-data margin (safety.sampled_data) on a discrete-time double integrator."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.control.controllers import SafetyFilterController, ZeroModel
from ptsf_torch.core.exceptions import ValueRangeError
from ptsf_torch.dynamics.systems import IntegratorChain, Plant
from ptsf_torch.safety import BarrierChain, GainPolicy, SafetyQP, WindowSchedule
from ptsf_torch.safety.barriers import LinearBarrier
from ptsf_torch.safety.sampled_data import SampledDataMargin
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
