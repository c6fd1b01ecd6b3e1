"""Feasibility-aware gains and Farkas certificates (safety.feasibility) on hand-built cases."""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.control.controllers import OracleModel, SafetyFilterController
from ptsf_torch.dynamics.systems import IntegratorChain, Plant
from ptsf_torch.safety import BarrierChain, GainPolicy, SafetyQP, WindowSchedule
from ptsf_torch.safety.barriers import LinearBarrier
from ptsf_torch.safety.feasibility import farkas_certificate, feasible_gains, stack_bounds
from ptsf_torch.sim.rollout import rollout

D = torch.float64


def _check_certificate(A, b, y):
    """Farkas: y >= 0, sum y = 1, A_n^T y = 0 and b_n^T y > 0 for the normalised rows."""
    scale = A.norm(dim=-1)
    An, bn = A / scale.unsqueeze(-1), b / scale
    assert (y >= -1e-12).all() and torch.allclose(y.sum(-1), torch.ones(()).to(y))
    assert torch.allclose(An.mT @ y.unsqueeze(-1), torch.zeros(()).to(y), atol=1e-9)
    assert float((bn * y).sum()) > 0


def test_farkas_on_an_opposite_pair():
    # u >= 1 and -u >= 0 (u <= 0): infeasible, certificate (1/2, 1/2); u >= -1, -u >= 0: feasible
    A = torch.tensor([[[1.0], [-1.0]], [[2.0], [-3.0]]], dtype=D)
    b = torch.tensor([[1.0, 0.0], [-2.0, 0.0]], dtype=D)
    feasible, y = farkas_certificate(A, b)
    assert feasible.tolist() == [False, True]
    torch.testing.assert_close(y[0], torch.tensor([0.5, 0.5], dtype=D), atol=1e-9, rtol=0)
    _check_certificate(A[:1], b[:1], y[0])
    assert torch.equal(y[1], torch.zeros(2, dtype=D))


def test_farkas_with_input_bounds():
    # a u >= 5 with |u| <= 2 (a = 1): infeasible only because of the bound
    A, b = stack_bounds(
        torch.tensor([[[1.0]]], dtype=D),
        torch.tensor([[5.0]], dtype=D),
        torch.tensor([-2.0], dtype=D),
        torch.tensor([2.0], dtype=D),
    )
    assert A.shape == (1, 3, 1) and b.tolist() == [[5.0, -2.0, -2.0]]
    feasible, y = farkas_certificate(A, b)
    assert not bool(feasible[0])
    _check_certificate(A, b, y[0])
    assert float(y[0, 1]) == pytest.approx(0.0, abs=1e-9)  # the lower bound plays no part


def test_feasible_gains_raise_the_opposite_barrier_only_as_needed():
    # two opposite rows a = +-1 (m = 1): a_1 u + k0_1 + c_1 k1_1 >= rho, -u + k0_2 + c_2 k1_2 >= rho
    # feasible iff k0_1 + k0_2 + c_1 k1_1 + c_2 k1_2 >= 2 rho. At c_low = (1, 1): -3 + 1 + 0 < 0;
    # raising c_1 (k1_1 = 2 > 0) is the only way: c_1 >= (2 rho + 2) / 2 = 1.5 for rho = 0.5
    A = torch.tensor([[[1.0], [-1.0]]], dtype=D)
    k0 = torch.tensor([[-3.0, 1.0]], dtype=D)
    k1 = torch.tensor([[2.0, 0.0]], dtype=D)
    c_low = torch.ones(1, 2, dtype=D)
    c, ok, cert = feasible_gains(A, k0, k1, c_low, 100.0, margin=0.5)
    assert bool(ok[0]) and torch.equal(cert, torch.zeros(1, 2, dtype=D))
    torch.testing.assert_close(c, torch.tensor([[1.5, 1.0]], dtype=D), atol=1e-7, rtol=0)
    # and the QP with those gains and the margin is feasible (an independent check)
    feasible, _ = farkas_certificate(A, -(k0 + c * k1) + 0.5 * A.norm(dim=-1))
    assert bool(feasible[0])


def test_no_feasible_gains_gives_a_valid_certificate():
    # k1 <= 0: raising gains cannot help; c = c_low and the Farkas vector of the QP at c_low
    A = torch.tensor([[[1.0], [-1.0]]], dtype=D)
    k0 = torch.tensor([[-3.0, 1.0]], dtype=D)
    k1 = torch.tensor([[-1.0, 0.0]], dtype=D)
    c_low = torch.tensor([[1.0, 2.0]], dtype=D)
    c, ok, cert = feasible_gains(A, k0, k1, c_low, 100.0)
    assert not bool(ok[0]) and torch.equal(c, c_low)
    _check_certificate(A, -(k0 + c_low * k1), cert[0])


def test_feasible_policy_removes_window_start_infeasibility_in_closed_loop():
    """Opposite half-planes 0 <= q <= 1 on q'' = u + d with a known disturbance pushing out, a
    state on the upper boundary moving outward at the start of window 2: with Theorem 1's gains
    the tightened QP of the oracle is infeasible at the window start (the rows a u >= b_1,
    -a u >= b_2 with b_1 + b_2 > 0); the feasible policy raises c_1 of the lower barrier."""
    system = IntegratorChain(2, 1)
    barrier = LinearBarrier([[1.0], [-1.0]], [0.0, 1.0])
    sched = WindowSchedule([(0.0, 0.05), (0.05, 1.0)], 0.0)

    def d(x):
        return torch.full_like(x[..., :1], 30.0)

    results = {}
    for kind in ("theorem1", "feasible"):
        chain = BarrierChain(
            barrier,
            order=2,
            dof=1,
            schedule=sched,
            gains=GainPolicy(kind=kind, feasibility_margin=0.0),
            dt=1e-3,
        )
        ctrl = SafetyFilterController(
            system,
            nominal=lambda t, x: torch.zeros_like(x[..., :1]),
            chain=chain,
            qp=SafetyQP(num_inputs=1, num_constraints=2),
            model=OracleModel(d),
        )
        x0 = torch.tensor([[0.999, 0.0], [0.5, 0.0]], dtype=D)
        ro = rollout(Plant(system, d), ctrl, x0, 0.2, 1e-3)
        results[kind] = ro
    theorem1, feasible = results["theorem1"], results["feasible"]
    assert int(theorem1.info["infeasible"].sum()) > 0, "the case must be infeasible with Theorem 1"
    assert not bool(feasible.info["no_feasible_gains"].any())
    assert not bool(feasible.info["infeasible"].any())
