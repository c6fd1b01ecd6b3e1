"""Validated configuration (issue 9): every bad config fails before any work, with a message that
names the key, the expected form or range and the given value (see also tests/test_config.py)."""

from __future__ import annotations

import pytest

import ptsf_torch.app.compose as compose
import ptsf_torch.app.train as train
import ptsf_torch.study.study as study_module
from ptsf_torch.core.exceptions import ConfigError, PTSFError
from ptsf_torch.learning import MultiOutputGP

# (override(s), key named in the message, expected form / range, given value as repr)
BAD = [
    # wrong types
    ("runs=abc", "runs", "an integer >= 1", "'abc'"),
    ("runs=1.5", "runs", "an integer >= 1", "1.5"),
    ("runs=true", "runs", "an integer >= 1", "True"),
    ("seed=abc", "seed", "an integer", "'abc'"),
    ("sim.dt=[1]", "sim.dt", "a finite number > 0", "[1]"),
    ("sim.horizon=abc", "sim.horizon", "a finite number > 0", "'abc'"),
    ("sim.batch_size=2.5", "sim.batch_size", "null or an integer >= 1", "2.5"),
    ("bound.delta=abc", "bound.delta", "a finite number in (0, 1)", "'abc'"),
    ("safety.alpha=abc", "safety.alpha", "a finite number >= 0", "'abc'"),
    ("safety.gains.floor=[1]", "safety.gains.floor", "a finite number > 0", "[1]"),
    ("kernel.lengthscale=abc", "kernel.lengthscale", "a finite number > 0", "'abc'"),
    ("data.noise_std=abc", "data.noise_std", "a finite number >= 0", "'abc'"),
    ("gp.optimize=maybe", "gp.optimize", "true or false", "'maybe'"),
    ("output.figures=1", "output.figures", "true or false", "1"),
    ("qp.u_min=abc", "qp.u_min", "null or a finite number", "'abc'"),
    ("gp.cache_dir=5", "gp.cache_dir", "null or a directory path", "5"),
    # choices
    ("dtype=float16", "dtype", "one of ['float64', 'float32']", "'float16'"),
    ("sim.method=rk2", "sim.method", "one of ['rk4', 'euler']", "'rk2'"),
    ("sim.on_fault=ignore", "sim.on_fault", "one of ['raise', 'isolate']", "'ignore'"),
    ("data.sampling=random", "data.sampling", "one of ['grid', 'uniform']", "'random'"),
    ("gp.optimizer=sgd", "gp.optimizer", "one of ['adam', 'lbfgs']", "'sgd'"),
    ("kernel.kernel=linear", "kernel.kernel", "one of ['rbf'", "'linear'"),
    # the scalable GP (learning.sparse) and its conformal bound
    ("gp.model=svgp", "gp.model", "one of ['exact', 'sgpr']", "'svgp'"),
    ("gp.inducing_points=0", "gp.inducing_points", "an integer >= 1", "0"),
    ("gp.calibration_points=1.5", "gp.calibration_points", "an integer >= 1", "1.5"),
    ("gp.model=sgpr", "data.sampling", "uniform with gp.model=sgpr", "'grid'"),
    (
        ["gp.model=sgpr", "data.sampling=uniform", "gp.calibration_points=50"],
        "gp.calibration_points",
        "an integer in [99, data.num_points = 900)",
        "50",
    ),
    (
        ["gp.model=sgpr", "data.sampling=uniform", "gp.calibration_points=900"],
        "gp.calibration_points",
        "an integer in [99, data.num_points = 900)",
        "900",
    ),
    (
        ["gp.model=sgpr", "data.sampling=uniform", "bound.kind=rkhs", "bound.rkhs_norm=1"],
        "bound.kind",
        "lederer (the default) with gp.model=sgpr",
        "'rkhs'",
    ),
    # ranges: step, horizon, runs
    ("sim.dt=0", "sim.dt", "a finite number > 0", "0"),
    ("sim.dt=-0.001", "sim.dt", "a finite number > 0", "-0.001"),
    ("sim.dt=nan", "sim.dt", "a finite number > 0", "nan"),
    ("sim.horizon=-1", "sim.horizon", "a finite number > 0", "-1"),
    ("sim.horizon=inf", "sim.horizon", "a finite number > 0", "inf"),
    (["sim.dt=0.1", "sim.horizon=0.05"], "sim.dt", "<= sim.horizon = 0.05", "0.1"),
    ("sim.batch_size=0", "sim.batch_size", "null or an integer >= 1", "0"),
    ("runs=0", "runs", "an integer >= 1", "0"),
    # the error bound
    ("bound.delta=0", "bound.delta", "a finite number in (0, 1)", "0"),
    ("bound.delta=1.5", "bound.delta", "a finite number in (0, 1)", "1.5"),
    ("bound.delta=0.6", "bound.delta", "(0, 0.5) for m = 2", "0.6"),  # Theorem 1: delta < 1/m
    ("bound.tau=0", "bound.tau", "a finite number > 0", "0"),
    ("bound.tau=-1e-10", "bound.tau", "a finite number > 0", "-1e-10"),
    ("bound.safety_factor=0.5", "bound.safety_factor", "a finite number >= 1", "0.5"),
    ("bound.test_points=0", "bound.test_points", "an integer >= 1", "0"),
    # blow-up, windows, gains
    ("safety.alpha=-2", "safety.alpha", "a finite number >= 0", "-2"),
    ("safety.kappa=0", "safety.kappa", "a finite number > 0", "0"),
    ("safety.windows=[[0.0,-1.0]]", "safety.windows[0].duration", "a finite number > 0", "-1.0"),
    ("safety.windows=[[-1.0,1.0]]", "safety.windows[0].t0", "a finite number >= 0", "-1.0"),
    ("safety.windows=[[0.0,1.0],[0.5,1.0]]", "safety.windows[1].t0", "non-overlapping", "0.5"),
    (
        "safety.windows=abc",
        "safety.windows",
        "a list of windows {t0: start, duration: T_pre}",
        "'abc'",
    ),
    ("safety.windows=[[nan,1.0]]", "safety.windows[0].t0", "a finite number >= 0", "nan"),
    ("safety.windows=[[0.0,inf]]", "safety.windows[0].duration", "a finite number > 0", "inf"),
    (
        "safety.windows=[{t0:0.0,length:1.0}]",
        "safety.windows[0]",
        "the keys t0 and duration",
        "{'t0': 0.0, 'length': 1.0}",
    ),
    # sampled-data margin, gains, cap (issue 13)
    (
        "safety.sampled_data.constant=-0.1",
        "safety.sampled_data.constant",
        "a finite number >= 0",
        "-0.1",
    ),
    (
        "safety.sampled_data.drift_factor=-1",
        "safety.sampled_data.drift_factor",
        "a finite number >= 0",
        "-1",
    ),
    ("safety.cap.substeps=0", "safety.cap.substeps", "an integer >= 1", "0"),
    ("safety.cap.phi_max=0", "safety.cap.phi_max", "a finite number > 0", "0"),
    ("safety.cap.dphi_max=-5.0", "safety.cap.dphi_max", "a finite number > 0", "-5.0"),
    ("safety.cap.kind=clip", "safety.cap.kind", "one of ['relative', 'absolute']", "'clip'"),
    (
        ["safety.cap.kind=absolute", "safety.cap.substeps=2"],
        "safety.cap.substeps",
        "1 unless kind='relative'",
        "2",
    ),
    (
        "safety.gains.kind=greedy",
        "safety.gains.kind",
        "one of ['theorem1', 'feasible']",
        "'greedy'",
    ),
    (
        "safety.gains.feasibility_margin=-1.0",
        "safety.gains.feasibility_margin",
        "a finite number >= 0",
        "-1.0",
    ),
    ("metrics.fine_substeps=-1", "metrics.fine_substeps", "an integer >= 0", "-1"),
    # error bound and prior mean (issue 12)
    ("bound.check_resolution=1", "bound.check_resolution", "an integer >= 2", "1"),
    (
        "bound.kind=rkhs",
        "bound.rkhs_norm",
        "a number > 0 (or one per output) with bound.kind=rkhs",
        "None",
    ),
    (["bound.kind=rkhs", "bound.rkhs_norm=0"], "bound.rkhs_norm", "a finite number > 0", "0"),
    (["bound.kind=rkhs", "bound.rkhs_norm=-2.0"], "bound.rkhs_norm", "a finite number > 0", "-2.0"),
    ("bound.rkhs_norm=3.0", "bound.rkhs_norm", "null otherwise", "3.0"),
    ("bound.kind=rkhs2", "bound.kind", "one of ['lederer', 'rkhs']", "'rkhs2'"),
    ("gp.mean.kind=linear", "gp.mean.kind", "one of ['zero', 'constant', 'function']", "'linear'"),
    ("gp.mean.estimate=fixed", "gp.mean.value", "exactly when gp.mean.kind=constant", "None"),
    ("gp.mean.value=2.0", "gp.mean.value", "exactly when gp.mean.kind=constant", "2.0"),
    ("gp.mean.kind=function", "gp.mean.function", "exactly when gp.mean.kind=function", "None"),
    ("+gp.mean.valeu=1.0", "gp.mean.valeu", "a known key of 'gp.mean'", "1.0"),
    ("safety.gains.c_last=0", "safety.gains.c_last", "a finite number > 0", "0"),
    ("safety.gains.c_last=[1.0,-1.0]", "safety.gains.c_last", "a finite number > 0", "[1.0, -1.0]"),
    ("safety.gains.floor=0", "safety.gains.floor", "a finite number > 0", "0"),
    ("safety.gains.margin=-0.1", "safety.gains.margin", "a finite number > 0", "-0.1"),
    ("safety.gains.ceiling=0.5", "safety.gains.ceiling", "a number >= floor = 1.0", "0.5"),
    ("safety.gains.fixed=[-1.0]", "safety.gains.fixed", "null or a finite number > 0", "[-1.0]"),
    ("nominal.kp=[-50.0,50.0]", "nominal.kp", "a finite number >= 0", "[-50.0, 50.0]"),
    ("nominal.kd=-1", "nominal.kd", "a finite number >= 0", "-1"),
    # data, noise, kernel
    ("data.num_points=0", "data.num_points", "an integer >= 1", "0"),
    ("data.num_points=101", "data.num_points", "a perfect 2-th power for a grid", "101"),
    ("data.noise_std=-0.1", "data.noise_std", "a finite number >= 0", "-0.1"),
    ("data.noise_std=[0.1,0.1,0.1]", "data.noise_std", "a number or 2 numbers", "[0.1, 0.1, 0.1]"),
    ("data.box=[[1.0,-1.0],[0.0,1.0]]", "data.box", "lower < upper", "[[1.0, -1.0], [0.0, 1.0]]"),
    ("gp.noise_std=0", "gp.noise_std", "null or a finite number > 0", "0"),
    ("gp.noise_std=-0.01", "gp.noise_std", "null or a finite number > 0", "-0.01"),
    ("gp.iterations=-1", "gp.iterations", "an integer >= 0", "-1"),
    ("gp.lr=0", "gp.lr", "a finite number > 0", "0"),
    ("kernel.lengthscale=0", "kernel.lengthscale", "a finite number > 0", "0"),
    ("kernel.lengthscale=-0.4", "kernel.lengthscale", "a finite number > 0", "-0.4"),
    ("kernel.lengthscale=[0.4,0.4]", "kernel.lengthscale", "kernel.ard=true", "[0.4, 0.4]"),
    ("kernel.signal_std=0", "kernel.signal_std", "a finite number > 0", "0"),
    ("kernel.rq_alpha=-1", "kernel.rq_alpha", "a finite number > 0", "-1"),
    ("uncertainty.offset_width=-1", "uncertainty.offset_width", "a finite number >= 0", "-1"),
    ("initial_state.spread=-1", "initial_state.spread", "a finite number >= 0", "-1"),
    ("metrics.tol=-1", "metrics.tol", "a finite number >= 0", "-1"),
    ("qp.slack_weight=0", "qp.slack_weight", "a finite number > 0", "0"),
    ("output.plot_runs=-1", "output.plot_runs", "an integer >= 1", "-1"),
    # unknown keys (added with '+': Hydra itself rejects a plain misspelt override)
    ("+sim.dtt=0.1", "sim.dtt", "a known key of 'sim'", "0.1"),
    ("+gp.iters=5", "gp.iters", "a known key of 'gp'", "5"),
    ("+bound.detla=0.01", "bound.detla", "a known key of 'bound'", "0.01"),
    ("+safety.gains.c1=2", "safety.gains.c1", "a known key of 'safety.gains'", "2"),
    # --- issue 18: the adversarial pass (each used to run silently, or fail after the work) ---
    # typos in the open sections and the top level, with the closest valid key suggested
    ("+dtyp=float32", "dtyp", "top level (did you mean 'dtype'?", "'float32'"),
    ("+uncertainty.offset_widht=100", "uncertainty.offset_widht", "'offset_width'?", "100"),
    ("+finetune.epocs=1", "finetune.epocs", "(did you mean 'epochs'?", "1"),
    ("+bench.quik=true", "bench.quik", "(did you mean 'quick'?", "True"),
    ("+kernel.lenghtscale=1", "kernel.lenghtscale", "(did you mean 'lengthscale'?", "1"),
    ("+robot.masss=[1,1]", "robot.masss", "(did you mean 'masses'?", "[1, 1]"),
    (
        "+uncertainty.model.constnt=[0,30]",
        "uncertainty.model.constnt",
        "(did you mean 'constant'?",
        "[0, 30]",
    ),
    ("+foo.bar=1", "foo", "a known key of the top level", "{'bar': 1}"),
    # non-finite numbers anywhere (RANGES keys name their range, others 'a finite number')
    ("robot.gravity=nan", "robot.gravity", "a finite number", "nan"),
    ("reference.amplitude=[inf,1.0]", "reference.amplitude[0]", "a finite number", "inf"),
    ("qp.u_max=nan", "qp.u_max", "null or a finite number", "nan"),
    # errors that used to come after the work
    ("output.formats=[svgx]", "output.formats", "a non-empty list from ['png'", "['svgx']"),
    ("output.formats=[]", "output.formats", "a non-empty list from ['png'", "[]"),
    ("output.plot_runs=0", "output.plot_runs", "an integer >= 1", "0"),
    (
        "safety.gains.c_last=[1,2,3]",
        "safety.gains.c_last",
        "4 numbers (one per barrier",
        "[1, 2, 3]",
    ),
    ("safety.gains.fixed=[1,2]", "safety.gains.fixed", "1 numbers (c_1..c_(n-1)", "[1, 2]"),
    ("barrier=planar3_task", "barrier", "a barrier for the robot TwoLinkArm", "'TaskSpaceBarrier'"),
    ("+finetune.trainable=[foo]", "finetune.trainable", "a non-empty list from", "['foo']"),
    # float32: refused for the GP bound and QP path, with the measured reason
    (
        "dtype=float32",
        "dtype",
        "float64 (float32 breaks the QP and the GP error bound",
        "'float32'",
    ),
    # steps, seeds, devices, sizes
    (
        "sim.dt=1e-300",
        "sim.horizon / sim.dt",
        "at most 1e+08 integration steps",
        "3 / 1e-300 = 3e+300 steps",
    ),
    ("sim.horizon=1e6", "sim.horizon / sim.dt", "at most 1e+08", "1e+06 / 0.001 = 1e+09 steps"),
    ("sim.horizon=3.0005", "sim.horizon", "a whole number of steps of sim.dt = 0.001", "3.0005"),
    ("seed=9223372036854775808", "seed", "|seed| <= 2^63 - 1", "9223372036854775808"),
    ("device=tpu", "device", "a torch device such as 'cpu'", "'tpu'"),
    ("device=meta", "device", "(one that holds data)", "'meta'"),
    ("runs=10000000", "runs (or sim.batch_size) x sim.horizon / sim.dt", "fits in memory", "runs="),
    ("bound.test_points=100000000", "runs x bound.test_points", "fits in memory", "runs=100"),
    (
        ["data.num_points=40000", "data.sampling=uniform"],
        "runs x data.num_points^2 (data.sampling=uniform)",
        "fits in memory",
        "runs=100, batch=100",
    ),
    ("health.on_failure=maybe", "health.on_failure", "one of ['raise', 'warn']", "'maybe'"),
    # bench and fine-tuning keys name themselves (used to say sim.horizon / runs)
    ("+bench.latency_steps=-5", "bench.latency_steps", "an integer >= 1", "-5"),
    ("+bench.batch_sizes=[0]", "bench.batch_sizes", "an integer >= 1", "[0]"),
]


def _id(case):
    over = case[0]
    return over if isinstance(over, str) else " ".join(over)


@pytest.fixture
def no_training(monkeypatch):
    """Fail loudly if anything expensive starts."""

    def forbidden(*args, **kwargs):
        raise AssertionError("a GP was trained / fitted for an invalid config")

    monkeypatch.setattr(compose, "train_gp", forbidden)
    monkeypatch.setattr(MultiOutputGP, "fit", forbidden)
    monkeypatch.setattr(study_module, "run_controllers", forbidden)


@pytest.mark.parametrize("case", BAD, ids=[_id(c) for c in BAD])
def test_bad_config_fails_before_any_work(compose_cfg, tmp_path, no_training, case):
    overrides, key, form, given = case
    overrides = [overrides] if isinstance(overrides, str) else overrides
    cfg = compose_cfg(["+experiment=two_link", "progress=false", *overrides])
    out = tmp_path / "run"
    with pytest.raises(PTSFError) as info:
        train.run(cfg, out)
    msg = str(info.value)
    assert msg.startswith(f"{key}: expected "), msg
    assert form in msg, msg
    assert f"(got {given}" in msg or f"(got '{given}" in msg, msg
    assert not (out / "gp.pt").exists() and not (out / "metrics.json").exists()


def test_messages_are_config_errors_with_the_standard_form(compose_cfg, no_training):
    cfg = compose_cfg(["bound.tau=0"])
    with pytest.raises(ConfigError, match=r"^bound\.tau: expected a finite number > 0 \(got 0\)$"):
        compose.build_setup(cfg)


def test_valid_configs_pass(compose_cfg, no_training):
    """Boundary values that are allowed do not trip the checks."""
    for overrides in (
        ["sim.batch_size=1", "sim.on_fault=isolate", "gp.cache_dir=/tmp/x"],
        ["bound.delta=0.49", "safety.alpha=0", "initial_state.spread=0", "data.noise_std=0"],
        ["kernel.ard=true", "kernel.lengthscale=[0.4,0.5]", "gp.noise_std=[0.01,0.02]"],
        ["safety.gains.fixed=[2.0]", "qp.u_min=-100", "qp.u_max=[100,100]"],
    ):
        compose.build_setup(compose_cfg(overrides))


def test_feasible_gain_policy_needs_order_two(compose_cfg, tmp_path, no_training):
    cfg = compose_cfg(["+experiment=integrator3", "safety.gains.kind=feasible", "progress=false"])
    with pytest.raises(PTSFError) as info:
        train.run(cfg, tmp_path / "run")
    assert str(info.value).startswith(
        "safety.gains.kind: expected theorem1 for a system of order n = 3"
    )


def test_seeds_up_to_2_63_minus_1_are_accepted_and_small_seeds_keep_their_streams():
    """Before: seed=9223372036854775807 -> 'Overflow when unpacking long long'."""
    from ptsf_torch.core.seeding import seeded

    assert seeded(5, 2).initial_seed() == 5 * 1_000_003 + 2  # earlier results unchanged
    assert seeded(-7, 1).initial_seed() == (-7 * 1_000_003 + 1) % 2**64
    big = [seeded(2**63 - k, 3).initial_seed() for k in (1, 2)]
    assert big[0] != big[1] and all(0 <= v < 2**64 for v in big)
    assert seeded(2**63 - 1, 3).initial_seed() == ((2**63 - 1) * 1_000_003 + 3) % 2**64


def test_qp_and_error_bound_refuse_float32():
    """Before: dtype=float32 gave 23-24k infeasible steps of 30k for every filtered controller."""
    import torch

    from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
    from ptsf_torch.learning.bound import build_bound
    from ptsf_torch.learning.data import InputMap, make_dataset, paper_box
    from ptsf_torch.safety.filter import SafetyQP

    with pytest.raises(ConfigError, match=r"^dtype: expected torch.float64 \(float32 breaks"):
        SafetyQP(num_inputs=2, num_constraints=4, dtype=torch.float32)
    d = SinusoidalUncertainty([[5.0, 0.0], [0.0, 5.0]], [[0.0, 3.0], [3.0, 0.0]], [0.0, 30.0])
    d = d.with_offset(torch.zeros(1, 2, dtype=torch.float32))
    data = make_dataset(d, 1, InputMap("x1", 2, 4), paper_box(), 16, dtype=torch.float32)
    gp = MultiOutputGP(data)
    with pytest.raises(ConfigError, match=r"^gp dtype: expected torch.float64"):
        build_bound("lederer", gp, delta=0.01)


def _experiments() -> list[str]:
    from ptsf_torch.app.config import config_dir

    return sorted(p.stem for p in (config_dir() / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("name", _experiments())
def test_every_packaged_experiment_passes_the_start_checks_at_full_size(
    compose_cfg, no_training, log_overrides, name
):
    """The schema, finite, memory and compatibility checks refuse no packaged experiment (the
    memory estimate once refused planar3's 301^3-point uniform check, which is chunked)."""
    setup, specs = compose.build_setup(compose_cfg([f"+experiment={name}", *log_overrides(name)]))
    assert specs and setup.x0.shape[0] >= 1
