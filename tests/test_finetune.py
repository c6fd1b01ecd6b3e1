"""Gradients through the differentiable closed loop (issue 5)."""

import math

import pytest
import torch

from ptsf_torch.controllers import GPModel, SafetyFilterController
from ptsf_torch.experiment import MonteCarloSetup
from ptsf_torch.finetune import LossWeights, SharedHyperparameters, closed_loop_loss
from ptsf_torch.learning import ErrorBound, InputMap, MultiOutputGP, make_dataset
from ptsf_torch.reference import SinusoidalReference, pd_controller
from ptsf_torch.robots import TwoLinkArm
from ptsf_torch.safety import (
    BarrierChain,
    GainPolicy,
    LinearBarrier,
    SafetyQP,
    WindowSchedule,
    paper_joint_barrier,
)
from ptsf_torch.simulate import integrator_step
from ptsf_torch.systems import Plant
from ptsf_torch.uncertainty import SinusoidalUncertainty, sample_offsets

D = torch.float64


def _setup(x0_inside: bool):
    gen = torch.Generator().manual_seed(0)
    robot = TwoLinkArm()
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    d = unc.with_offset(sample_offsets(2, 2, 15.0, gen))
    ref = SinusoidalReference(
        [math.pi, math.pi], [1, 1], [math.pi / 4, -math.pi / 4], [math.pi / 2, 0]
    )
    box = [[-2.0, 5.0], [-4.0, 3.0]]
    data = make_dataset(d, 2, InputMap("x1", 2, 4), box, 225, generator=gen)
    # per-run/per-output hyperparameters differ: exercises the dense (differentiable) path
    gp = MultiOutputGP(data, lengthscale=0.7, structure="dense")
    bound = ErrorBound.from_gp(gp, generator=gen)
    barrier = paper_joint_barrier()
    if x0_inside:  # far inside a large safe set: the constraint is inactive
        x0 = torch.tensor([[0.8, 0.3, 0.0, 0.0], [0.7, 0.2, 0.0, 0.0]], dtype=D)
        nominal = lambda t, x: torch.zeros_like(x[:, :2])  # noqa: E731
        barrier = LinearBarrier(
            [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], [100.0, 100.0, 100.0, 100.0]
        )
    else:  # the paper's unsafe start: the constraint is active
        x0 = torch.cat(
            [
                ref.derivative(0.0).expand(2, 2) - torch.tensor([[0.2], [0.5]], dtype=D),
                torch.zeros(2, 2, dtype=D),
            ],
            -1,
        )
        nominal = pd_controller(ref, [50, 50], [25, 25])
    setup = MonteCarloSetup(
        system=robot,
        d_true=d,
        reference=ref,
        nominal=nominal,
        barrier=barrier,
        schedule=WindowSchedule([(0.0, 1.0), (1.0, 3.0)], 400.0),
        gains=GainPolicy(),
        qp_kwargs={},
        x0=x0,
        dt=1e-3,
        horizon=0.01,
        gp=gp,
        bound=bound,
        input_map=InputMap("x1", 2, 4),
        progress=False,
    )
    return setup


def _loss_fn(setup, steps, names):
    params = SharedHyperparameters(
        setup.gp, setup, ("lengthscale", "outputscale", "noise", "c_last", "alpha")
    )

    def f(*raws):
        vals = dict(zip(names, raws))
        sp = torch.nn.functional.softplus
        R = setup.gp.runs
        ls = sp(vals["lengthscale"]).unsqueeze(0)
        setup.gp.set_hyperparameters(
            ls.expand(R, *ls.shape[1:]),
            sp(vals["outputscale"]).expand(R, -1),
            sp(vals["noise"]).expand(R, -1),
        )
        setup.gains.c_last = sp(vals["c_last"])
        setup.schedule.alpha = sp(vals["alpha"])
        chain = BarrierChain(setup.barrier, 2, 2, setup.schedule, setup.gains, setup.dt)
        ctrl = SafetyFilterController(
            setup.system,
            setup.nominal,
            chain,
            SafetyQP(2, 4),
            GPModel(setup.gp, setup.bound, setup.input_map),
        )
        plant = Plant(setup.system, setup.d_true)
        x = setup.x0
        ctrl.reset(0.0, x)
        out = 0.0
        for k in range(steps):
            u, info = ctrl(k * setup.dt, x)
            out = out + (u - info["u_nom"]).pow(2).sum() * 1e-3 + x[:, :2].pow(2).sum()
            x = integrator_step(plant, x, u, setup.dt)
        return out + x.pow(2).sum()

    inits = [getattr(params, f"raw_{n}").detach().clone().requires_grad_(True) for n in names]
    return f, inits


NAMES = ("lengthscale", "outputscale", "noise", "c_last", "alpha")


@pytest.mark.parametrize("inside", [False, True], ids=["constraint-active", "constraint-inactive"])
def test_gradcheck_through_short_rollout(inside):
    setup = _setup(inside)
    f, inits = _loss_fn(setup, 4, NAMES)
    with torch.enable_grad():
        value = f(*inits)
        grads = torch.autograd.grad(value, inits, allow_unused=True)
    if inside:
        # u = u_nom: the loss does not depend on the GP or the gains at all
        assert all(g is None or float(g.abs().max()) == 0.0 for g in grads)
    else:
        assert any(g is not None and float(g.abs().max()) > 0 for g in grads)
    assert torch.autograd.gradcheck(f, tuple(inits), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_full_loss_gradient_matches_finite_differences_in_one_lengthscale():
    setup = _setup(False)
    setup.horizon = 0.02
    weights = LossWeights(tracking=1.0, safety=10.0, slack=1.0, conservatism=1e-4)
    params = SharedHyperparameters(setup.gp, setup, ("lengthscale",))
    params.apply(setup.gp, setup)
    closed_loop_loss(setup, 0.02, weights, tbptt_steps=20, backward=True)  # no truncation
    grad = params.raw_lengthscale.grad[0].item()
    eps = 1e-5
    vals = []
    for sign in (1, -1):
        with torch.no_grad():
            params.raw_lengthscale[0] += sign * eps
        params.apply(setup.gp, setup)
        vals.append(closed_loop_loss(setup, 0.02, weights, backward=False)[0])
        with torch.no_grad():
            params.raw_lengthscale[0] -= sign * eps
    fd = (vals[0] - vals[1]) / (2 * eps)
    assert abs(grad) > 1e-9
    assert math.isclose(grad, fd, rel_tol=1e-4, abs_tol=1e-9), (grad, fd)


def test_posterior_cache_never_stale_after_hyperparameter_updates():
    setup = _setup(False)
    gp = setup.gp
    x = torch.tensor([[[0.3, -0.2]], [[1.0, 0.5]]], dtype=D)
    params = SharedHyperparameters(gp, setup)
    opt = torch.optim.SGD(params.parameters(), lr=0.5)
    for _ in range(2):
        params.apply(gp, setup)
        mean, var = gp.posterior(x)
        (mean.sum() + var.sum()).backward()
        opt.step()
        opt.zero_grad()
        params.apply(gp, setup)
        with torch.no_grad():
            new_mean, new_var = gp.posterior(x)
        fresh = MultiOutputGP(
            gp.data, lengthscale=float(params.value("lengthscale").detach()[0]), structure="dense"
        )
        fresh.set_hyperparameters(
            gp.lengthscale.detach(), gp.outputscale.detach(), gp.noise.detach()
        )
        ref_mean, ref_var = fresh.posterior(x)
        assert torch.allclose(new_mean, ref_mean.detach(), atol=1e-10)
        assert torch.allclose(new_var, ref_var.detach(), atol=1e-12)
        assert not torch.allclose(new_mean, mean.detach(), atol=1e-8)  # it did change
