"""The excess over the oracle and its gradients through the differentiable closed loop
(issues 5, 14)."""

import math

import pytest
import torch

from ptsf_torch.control.controllers import (
    ControllerSpec,
    GPModel,
    OracleModel,
    SafetyFilterController,
)
from ptsf_torch.control.reference import SinusoidalReference, pd_controller
from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
from ptsf_torch.learning import ErrorBound, InputMap, MultiOutputGP, make_dataset
from ptsf_torch.safety import (
    BarrierChain,
    GainPolicy,
    LinearBarrier,
    SafetyQP,
    WindowSchedule,
    paper_joint_barrier,
)
from ptsf_torch.sim.rollout import integrator_step, rollout
from ptsf_torch.study.experiment import MonteCarloSetup
from ptsf_torch.study.finetune import (
    CostWeights,
    ExactModel,
    SharedHyperparameters,
    closed_loop_cost,
    excess_over_oracle,
    split_cost,
    stack_runs,
)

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
        chain = BarrierChain(
            setup.barrier, order=2, dof=2, schedule=setup.schedule, gains=setup.gains, dt=setup.dt
        )
        ctrl = SafetyFilterController(
            setup.system,
            nominal=setup.nominal,
            chain=chain,
            qp=SafetyQP(num_inputs=2, num_constraints=4),
            model=GPModel(setup.gp, setup.bound, setup.input_map),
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


WINDOW = (0.0, 0.02)


def _excess_mean(setup, weights, window, scale=None, backward=False, tbptt=100):
    from ptsf_torch.learning.calibration import with_scale

    bound = setup.bound if scale is None else with_scale(setup.bound, scale)
    model = GPModel(setup.gp, bound, setup.input_map)
    cost = closed_loop_cost(
        setup, model, weights=weights, window=window, tbptt_steps=tbptt, backward=backward
    )
    return cost


def test_excess_is_exactly_zero_for_the_exact_d_with_zero_eta():
    """The GP replaced by mu = d, eta = 0 through the GP controller's code path: the excess over
    the oracle (same runs) is exactly 0, per run and per term; a real GP's is not."""
    setup = _setup(False)
    setup.horizon = 0.03
    weights = CostWeights(tracking=1.0, slack=1.0, safety=100.0)
    window = (0.0, 0.03)
    oracle = closed_loop_cost(setup, OracleModel(setup.d_true), weights=weights, window=window)
    exact = closed_loop_cost(setup, ExactModel(setup.d_true), weights=weights, window=window)
    ex = excess_over_oracle(exact, oracle)
    assert torch.equal(ex["total"], torch.zeros_like(ex["total"]))
    assert all(torch.equal(v, torch.zeros_like(v)) for v in ex["terms"].values())
    # the same in one stacked batch (the evaluation's path), and a GP's excess is not 0
    both, model, sizes = stack_runs(
        [(setup, OracleModel(setup.d_true)), (setup, ExactModel(setup.d_true))]
    )
    parts = split_cost(closed_loop_cost(both, model, weights=weights, window=window), sizes)
    assert torch.equal(excess_over_oracle(parts[1], parts[0])["total"], torch.zeros(2, dtype=D))
    gp = _excess_mean(setup, weights, window)
    assert float(excess_over_oracle(gp, oracle)["total"].abs().max()) > 1e-6


def test_cost_terms_follow_their_definitions():
    """Tracking is the time average of ||q - q_d||^2 over the window; safety counts h < 0 only
    from the end of the first window on; window checked against the horizon."""
    setup = _setup(False)
    setup.horizon = 0.02
    w = CostWeights(tracking=2.0, slack=0.0, safety=1.0)
    cost = closed_loop_cost(
        setup, OracleModel(setup.d_true), weights=w, window=(0.0, 0.02), record=True
    )
    assert cost.h.shape == (2, 21, 4) and cost.t.shape == (21,)
    assert torch.equal(cost.terms["safety"], torch.zeros(2, dtype=D))  # t < 1: first window
    # independently: the library's rollout of the oracle filter, averaged by hand
    ro = rollout(
        Plant(setup.system, setup.d_true),
        setup.controller(ControllerSpec(name="o", filter=True, model="oracle")),
        setup.x0,
        0.02,
        setup.dt,
    )
    err = ro.x[:, :20, :2] - setup.reference.derivative(ro.t[:20]).to(ro.x)
    assert torch.allclose(cost.terms["tracking"], 2.0 * err.pow(2).sum(-1).mean(-1), rtol=1e-12)
    assert torch.allclose(cost.h[:, :20], setup.barrier(ro.x[:, :20, :2]), rtol=1e-12, atol=1e-14)
    with pytest.raises(ConfigError, match=r"^loss_window: expected"):
        closed_loop_cost(setup, OracleModel(setup.d_true), weights=w, window=(0.0, 0.5))
    with pytest.raises(ConfigError, match=r"^weights\.safety: expected"):
        CostWeights(safety=-1.0)


@pytest.mark.parametrize("calibrated", [False, True], ids=["lemma1-scale", "calibrated-scale"])
def test_excess_gradient_matches_finite_differences_in_one_lengthscale(calibrated):
    """d(mean excess)/d(raw lengthscale of output 1) by autograd (no truncation) equals central
    differences (float64); with the calibrated scale the gradient also flows through the
    conformal order statistic of the training runs' scores."""
    from ptsf_torch.learning.calibration import conformal_scale, scores_at
    from ptsf_torch.learning.coverage import check_points

    setup = _setup(False)
    setup.horizon = 0.02
    weights = CostWeights(tracking=1.0, slack=1.0, safety=10.0)
    params = SharedHyperparameters(setup.gp, setup, ("lengthscale",))
    grid = check_points(setup.gp.data.box, resolution=9)[0]

    def scale():
        if not calibrated:
            return None
        return conformal_scale(
            scores_at(setup.gp, setup.bound, setup.d_true, setup.input_map, grid), 0.02, clip=True
        )

    params.apply(setup.gp, setup)
    _excess_mean(setup, weights, WINDOW, scale(), backward=True, tbptt=50)
    grad = params.raw_lengthscale.grad[0].item()
    eps, vals = 1e-5, []
    for sign in (1, -1):
        with torch.no_grad():
            params.raw_lengthscale[0] += sign * eps
            params.apply(setup.gp, setup, detach=True)
            vals.append(float(_excess_mean(setup, weights, WINDOW, scale()).total.mean()))
            params.raw_lengthscale[0] -= sign * eps
    fd = (vals[0] - vals[1]) / (2 * eps)
    assert abs(grad) > 1e-9
    assert math.isclose(grad, fd, rel_tol=1e-4, abs_tol=1e-10), (grad, fd)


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


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("finetune.scale=sqrt", "finetune.scale"),
        ("finetune.lr_decay=0", "finetune.lr_decay"),
        ("finetune.loss_window=[1.0,-1]", "finetune.loss_window"),
        ("finetune.weights.safety=-1", "finetune.weights.safety"),
    ],
)
def test_finetune_keys_are_checked_before_any_work(compose_cfg, override, key):
    from ptsf_torch.app.config import validate_top_level

    cfg = compose_cfg(["+experiment=two_link_finetune", override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate_top_level(cfg)


TINY = [
    "+experiment=two_link_finetune",
    "progress=false",
    "finetune.epochs=2",
    "finetune.eval_every=1",
    "finetune.train_runs=2",
    "finetune.eval_runs=2",
    "finetune.calibration_runs=49",
    "finetune.loss_window=[1.0,1.02]",
    "finetune.scale_resolution=9",
    "sim.horizon=1.05",
    "bound.check_resolution=21",
    "data.num_points=16",
    "gp.iterations=2",
]


@pytest.mark.slow
def test_tiny_finetune_run_writes_the_issue_keys(compose_cfg, tmp_path):
    """End to end on tiny sets: finetune.json holds the keys issue 14 names, the figures."""
    import json

    from ptsf_torch.app.finetune_run import run_finetune

    run_finetune(compose_cfg(TINY), tmp_path)
    res = json.loads((tmp_path / "finetune.json").read_text())
    h = res["held_out"]
    for when in ("before", "after"):
        assert set(h[when]) >= {"excess_over_oracle", "ptsf_rate_strict", "uniform_coverage"}
        assert len(h[when]["ptsf_rate_strict"]) == 2  # one per window
    assert {"paper", "ml_recalibrated", "oracle"} <= set(h)
    assert res["calibration"]["scale"] > 0 and res["calibration"]["runs"] == 49
    assert res["calibration"]["uniform_coverage"] >= 1 - res["calibration"]["miscoverage"]
    assert res["wall_s"] > 0 and len(res["excess_per_epoch"]["train"]) == 2
    assert (tmp_path / "finetune_excess.png").is_file() and (
        tmp_path / "finetune_eta.png"
    ).is_file()


def test_too_few_calibration_runs_fail_before_any_fit(compose_cfg, tmp_path):
    from ptsf_torch.app.finetune_run import run_finetune
    from ptsf_torch.core.exceptions import ValueRangeError

    cfg = compose_cfg([*TINY, "finetune.calibration_runs=10"])
    with pytest.raises(ValueRangeError, match="calibration runs: expected at least 49"):
        run_finetune(cfg, tmp_path)
