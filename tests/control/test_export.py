"""The exported TorchScript controller (ptsf_torch.control.export) against the library, and its loading
with torch alone."""

import math
import subprocess
import sys

import pytest
import torch
from control_helpers import TINY
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.control.export import ExportedController, export_controller, load_controller
from ptsf_torch.control.models import OracleModel
from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout


def _setup(*overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + list(overrides))
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    return cfg, setup, specs


@pytest.fixture(scope="module")
def default_setup():
    return _setup()


def _record(setup, ctrl, horizon):
    """The library rollout's (t, x, u, infeasible) per step and, at window starts, the gains c_1
    the library chose (its feasible policy's LP)."""
    steps = []

    class Recorder:
        def reset(self, t0, x0):
            ctrl.reset(t0, x0)

        def __call__(self, t, x):
            k = ctrl.chain.schedule.index(t)
            started = k >= 0 and k != ctrl.chain.window
            u, info = ctrl(t, x)
            c1 = ctrl.chain.gains[0].clone() if started else None
            steps.append((t, x.clone(), u.clone(), info["infeasible"].clone(), c1))
            return u, info

    with torch.no_grad():
        rollout(Plant(setup.system, setup.d_true), Recorder(), setup.x0, horizon, setup.dt)
    return steps


def _replay(module, steps, host_gains: bool) -> tuple[float, int]:
    """Worst relative |u_exported - u_library| along the recorded states and the number of
    infeasible steps."""
    module.reset()
    worst, infeasible = 0.0, 0
    for t, x, u, inf, c1 in steps:
        if host_gains and c1 is not None:
            module.start_window(module.index(t), t, x, c1)
        u_e, _, inf_e, failed = module(t, x)
        assert torch.equal(inf_e, inf) and not failed.any()
        worst = max(worst, float(((u_e - u).abs() / (1 + u.abs())).max()))
        infeasible += int(inf.sum())
    return worst, infeasible


@pytest.mark.parametrize("host_gains", [False, True])
@pytest.mark.parametrize("name", ["ptsgpc", "ptsc"])
def test_exported_controller_equals_the_library_along_a_rollout(
    default_setup, name, host_gains, tmp_path
):
    """Default two_link filter (feasible gains, sampled-data margin): the artefact loaded from
    disk returns the library's u along the library's rollout, choosing the window-start gains
    itself (the feasible policy's LP, raised at both starts) or given them by the host."""
    cfg, setup, specs = default_setup
    ctrl = setup.controller(specs[name])
    steps = _record(setup, ctrl, float(cfg.sim.horizon))
    assert sum(c1 is not None for *_, c1 in steps) == 2  # both windows started
    module = load_controller(export_controller(ctrl, tmp_path / f"{name}.pt"))
    worst, _ = _replay(module, steps, host_gains=host_gains)
    assert worst <= 1e-9


def test_feasible_gains_with_input_bounds_equal_the_library():
    """Input bounds enter the feasible policy's LP (box rows) and the QP: the artefact's own
    window-start gains equal the library's, bit for bit, and so does every u."""
    cfg, setup, specs = _setup("qp.u_min=[-40,-30]", "qp.u_max=[40,30]")
    ctrl = setup.controller(specs["ptsgpc"])
    steps = _record(setup, ctrl, float(cfg.sim.horizon))
    module = torch.jit.script(ExportedController(ctrl))
    worst, _ = _replay(module, steps, host_gains=False)
    assert worst <= 1e-9
    module.reset()
    for t, x, _, _, c1 in steps:
        module(t, x)
        if c1 is not None:
            assert torch.equal(module.c1, c1) and bool((c1 > module.window_gains(x)).any())


def test_exported_theorem1_gains_and_infeasible_steps_equal_the_library():
    """With the theorem1 gain policy the artefact chooses the gains itself; its QP is infeasible
    at some steps (relaxed solution) and still equal."""
    cfg, setup, specs = _setup("safety.gains.kind=theorem1")
    ctrl = setup.controller(specs["ptsgpc"])
    steps = _record(setup, ctrl, float(cfg.sim.horizon))
    worst, infeasible = _replay(torch.jit.script(ExportedController(ctrl)), steps, False)
    assert infeasible > 0 and worst <= 1e-9


def test_artefact_runs_with_torch_only(default_setup, tmp_path):
    """Loaded in a fresh interpreter where Hydra, cvxpy, gpytorch, scipy and ptsf_torch itself
    cannot be imported: the same u as in this process."""
    cfg, setup, specs = default_setup
    ctrl = setup.controller(specs["ptsgpc"])
    path = export_controller(ctrl, tmp_path / "ptsgpc.pt")
    module = load_controller(path)
    x = setup.x0.clone()
    expected_u = torch.stack([module(t, x)[0] for t in (0.0, 0.001, 0.5)])
    torch.save({"x": x, "u": expected_u}, tmp_path / "io.pt")
    blocked = ["hydra", "omegaconf", "cvxpy", "cvxpylayers", "gpytorch", "scipy", "ptsf_torch"]
    code = (
        "import sys\n"
        f"for name in {blocked!r}: sys.modules[name] = None\n"
        "import torch\n"
        f"io = torch.load({str(tmp_path / 'io.pt')!r}, weights_only=True)\n"
        f"m = torch.jit.load({str(path)!r}); m.reset()\n"
        "u = torch.stack([m(t, io['x'])[0] for t in (0.0, 0.001, 0.5)])\n"
        "print(torch.equal(u, io['u']), sorted(n for n in "
        + repr(blocked)
        + " if sys.modules.get(n)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "[]"], out.stderr


def test_unsupported_controllers_are_refused(default_setup, tmp_path):
    cfg, setup, specs = default_setup
    with pytest.raises(ConfigError, match="^controller: expected a SafetyFilterController"):
        export_controller(setup.controller(specs["nominal"]), tmp_path / "nominal.pt")
    oracle = setup.controller(ControllerSpec("oracle", True, "oracle"))
    oracle.model = OracleModel(lambda x: setup.d_true(x))  # not a SinusoidalUncertainty
    with pytest.raises(ConfigError, match="^model: expected a GPModel, ZeroModel or OracleModel"):
        export_controller(oracle, tmp_path / "oracle.pt")


# --- input checks of the artefact (module docstring "Inputs") --------------------------------


@pytest.fixture(scope="module")
def loaded(default_setup, tmp_path_factory):
    """The default PTSGPC artefact (2 runs), saved and loaded from disk, with its setup."""
    cfg, setup, specs = default_setup
    path = tmp_path_factory.mktemp("artefact") / "ptsgpc.pt"
    return setup, load_controller(export_controller(setup.controller(specs["ptsgpc"]), path))


def _refused(call, message: str) -> None:
    """``call()`` raises inside the scripted code; Python sees a torch.jit.Error whose last line
    is the ValueError's message."""
    with pytest.raises(torch.jit.Error) as err:
        call()
    assert str(err.value).splitlines()[-1] == "builtins.ValueError: " + message


FORM = "x: expected a float64 cpu tensor of shape (R, n) = (2, 4) (got {}){}"
HINT = "; one robot of a study: export_controller(..., run=r)"


@pytest.mark.parametrize(
    "x, got",
    [
        (torch.zeros(3, 4, dtype=torch.float64), "(3, 4) float64 on cpu"),
        (torch.zeros(2, 4), "(2, 4) float32 on cpu"),
        (torch.zeros(2, 5, dtype=torch.float64), "(2, 5) float64 on cpu"),
        (torch.zeros(4, dtype=torch.float64), "(4) float64 on cpu"),
        (torch.zeros(2, 4, dtype=torch.int64), "(2, 4) int64 on cpu"),
        (torch.zeros(2, 4, dtype=torch.float64, device="meta"), "(2, 4) float64 on meta"),
    ],
)
def test_artefact_refuses_a_state_of_the_wrong_form(loaded, x, got):
    """Shape, dtype, device and the number of runs R are checked inside the scripted code,
    before any computation, with the expected and the given form."""
    _, module = loaded
    module.reset()
    _refused(lambda: module(0.5, x), FORM.format(got, HINT))
    _refused(lambda: module.nominal(0.5, x), FORM.format(got, HINT))
    assert module.window == -1  # nothing ran


def test_artefact_refuses_wrong_window_arguments(loaded):
    setup, module = loaded
    x = setup.x0.clone()
    module.reset()
    _refused(
        lambda: module.start_window(2, 1.0, x, None), "k: expected a window index in [0, 2) (got 2)"
    )
    c1 = torch.ones(2, 3, dtype=torch.float64)
    _refused(
        lambda: module.start_window(0, 0.0, x, c1),
        "c1: expected a float64 cpu tensor of shape (2, 4) (got (2, 3) float64 on cpu)",
    )
    _refused(
        lambda: module.window_step(0.0, x, torch.zeros(2, 2, dtype=torch.float64)),
        "window_step: expected a window started by start_window (got none)",
    )
    module.start_window(0, 0.0, x, None)
    _refused(
        lambda: module.window_step(0.0, x, torch.zeros(2, 2)),
        "u_nom: expected a float64 cpu tensor of shape (2, 2) (got (2, 2) float32 on cpu)",
    )


#: t of each case and the (clean) steps before it: before the first window, at a window's first
#: step (from a fresh reset, and the second window's start), inside a window, after the last
CASES = {
    "before": ([], -0.5),
    "first start": ([], 0.0),
    "inside": ([0.0, 0.001], 0.5),
    "second start": ([0.0, 0.5], 1.0),
    "after last": ([0.0, 1.0, 1.001], 5.0),
}


def _run(module, clean, t, x):
    """Reset, the steps at the times ``clean`` with the state ``x[0]``, then ``t`` with
    ``x[1]``: the module's output."""
    module.reset()
    for s in clean:
        module(s, x[0])
    return module(t, x[1])


@pytest.mark.parametrize("case", list(CASES))
def test_non_finite_state_is_flagged_with_the_fallback(loaded, case):
    """NaN, +inf or -inf in each state component of run 1: that row is failed with u =
    u_fallback (0 within the bounds), slack NaN, infeasible; run 0 is bit-identical to the
    step with a clean state; u is finite everywhere."""
    setup, module = loaded
    before, t = CASES[case]
    x = setup.x0.clone()
    ref = _run(module, before, t, (x, x))
    for value in (math.nan, math.inf, -math.inf):
        for j in range(4):
            bad = x.clone()
            bad[1, j] = value
            u, slack, infeasible, failed = _run(module, before, t, (x, bad))
            assert failed.tolist() == [bool(ref[3][0]), True], (value, j)
            assert torch.equal(u[0], ref[0][0]) and torch.equal(slack[0], ref[1][0])
            assert bool(infeasible[0] == ref[2][0]) and bool(infeasible[1])
            assert torch.equal(u[1], module.u_fallback) and bool(slack[1].isnan().all())
            assert bool(torch.isfinite(u).all())


def test_fallback_input_is_zero_clipped_to_the_input_bounds():
    """With input bounds that exclude 0 for joint 2 the fallback is the nearest bound (for a
    non-finite state and for a non-finite t)."""
    cfg, setup, specs = _setup("qp.u_min=[-50,5]", "qp.u_max=[50,60]")
    module = torch.jit.script(ExportedController(setup.controller(specs["ptsc"])))
    bad = setup.x0.clone()
    bad[0, 1] = math.nan
    module.reset()
    u, _, _, failed = module(0.5, bad)
    assert failed.tolist() == [True, False]
    assert module.u_fallback.tolist() == [0.0, 5.0] and u[0].tolist() == [0.0, 5.0]
    for t in (math.nan, math.inf):  # every row failed: the clipped fallback too
        u, _, _, failed = module(t, setup.x0.clone())
        assert failed.all() and u.tolist() == [[0.0, 5.0], [0.0, 5.0]]


def test_non_finite_time_fails_every_row_and_keeps_the_state(loaded):
    """t = NaN, +inf, -inf: every row failed with the fallback, and the window, gains and
    margin history are untouched (the next finite step is that of a controller that never saw
    the bad t)."""
    setup, module = loaded
    x = setup.x0.clone()
    _run(module, [0.0], 0.001, (x, x))
    expected_next = module(0.002, x)
    for t in (math.nan, math.inf, -math.inf):
        _run(module, [0.0], 0.001, (x, x))
        u, slack, infeasible, failed = module(t, x)
        assert bool(failed.all() and infeasible.all() and slack.isnan().all())
        assert torch.equal(u, module.u_fallback.expand(2, 2)) and module.window == 0
        for a, b in zip(module(0.002, x), expected_next, strict=True):
            assert torch.equal(a, b)


def test_overflow_of_u_for_finite_inputs_is_flagged(loaded):
    """A finite but huge state overflows u_nom to inf before the first window and f inside a
    window: flagged failed, fallback u, the other run unaffected."""
    setup, module = loaded
    x = setup.x0.clone()
    for clean, t, j in (([], -0.5, 0), ([0.0], 0.001, 3)):
        bad = x.clone()
        bad[1, j] = 1e308
        ref = _run(module, clean, t, (x, x))
        u, _, _, failed = _run(module, clean, t, (x, bad))
        assert failed.tolist() == [False, True] and torch.equal(u[0], ref[0][0])
        assert torch.equal(u[1], module.u_fallback)


def test_row_non_finite_at_a_window_start_engages_at_its_next_finite_state(loaded):
    """A run whose state is NaN at the window's first step gets no gains then; at its next
    finite state it gets the gains of the policy (feasible: the LP) at that state, and its u is the library-equivalent
    window step with those gains (the other run keeps its window-start gains)."""
    setup, module = loaded
    x = setup.x0.clone()
    bad = x.clone()
    bad[1, 0] = math.nan
    module.reset()
    assert module(0.0, bad)[3].tolist() == [False, True]
    c1_run0 = module.c1[0].clone()
    failed = [module(0.001, x)[3].tolist()]
    expected_c1 = module.policy_gains(0.001, x)[1]
    failed.append(module(0.002, x)[3].tolist())
    assert torch.equal(module.c1[0], c1_run0) and torch.equal(module.c1[1], expected_c1)
    # the drift margin's history of run 1 is the failed step's constraint: one more failed step
    assert failed == [[False, True], [False, False]]


def test_a_pending_row_engages_once_at_its_first_finite_state(loaded):
    """A row NaN at the window's first step and at the next one stays without gains (it is not
    engaged from a non-finite state); at its first finite state it gets that state's policy
    gains and keeps them at the later steps of the window (they are not re-chosen per step)."""
    setup, module = loaded
    x = setup.x0.clone()
    bad = x.clone()
    bad[1, 0] = math.nan
    later = x.clone()
    later[1, 2:] = -20.0 * module.normals[0]  # moving towards barrier 0: a larger c_1
    assert not torch.equal(module.window_gains(later)[1], module.window_gains(x)[1])
    module.reset()
    assert module(0.0, bad)[3].tolist() == [False, True]
    assert module(0.001, bad)[3].tolist() == [False, True] and bool(module.c1[1].isnan().all())
    module(0.002, x)
    engaged = module.policy_gains(0.002, x)[1]
    assert not torch.equal(engaged, module.window_gains(x)[1])  # the LP raised a gain
    assert torch.equal(module.c1[1], engaged)
    module(0.003, later)
    assert torch.equal(module.c1[1], engaged) and not module.has_pending


def test_after_the_last_window_the_artefact_equals_the_library(default_setup):
    """After the last window ends (t >= 4 s) the artefact, like the library, keeps the last
    window's constraint with phi frozen at its cap."""
    cfg, setup, specs = default_setup
    ctrl = setup.controller(specs["ptsgpc"])
    module = torch.jit.script(ExportedController(ctrl))
    x = setup.x0.clone()
    with torch.no_grad():
        ctrl.reset(0.0, x)
        ctrl(1.0, x)
        module.reset()
        module.start_window(1, 1.0, x, ctrl.chain.gains[0])
        module(1.0, x)
        for t in (4.0, 5.0, 50.0):
            u, info = ctrl(t, x)
            u_e, _, inf_e, failed = module(t, x)
            assert (
                module.window == 1 and not failed.any() and torch.equal(inf_e, info["infeasible"])
            )
            assert float(((u_e - u).abs() / (1 + u.abs())).max()) <= 1e-9


# --- one robot of a study ---------------------------------------------------------------------


def test_one_run_of_a_study_exports_as_a_one_robot_artefact(default_setup, tmp_path):
    """export_controller(..., run=1): an artefact of run 1's GP alone (R = 1) that returns the
    library's run-1 u along the library's rollout of the 2-run study."""
    cfg, setup, specs = default_setup
    ctrl = setup.controller(specs["ptsgpc"])
    steps = _record(setup, ctrl, 0.05)
    module = load_controller(export_controller(ctrl, tmp_path / "run1.pt", run=1))
    assert module.runs == 1 and not module.any_runs
    one = [(t, x[1:], u[1:], inf[1:], None if c1 is None else c1[1:]) for t, x, u, inf, c1 in steps]
    worst, _ = _replay(module, one, host_gains=True)
    assert worst <= 1e-9
    with pytest.raises(ValueRangeError, match=r"^run: expected a run index in \[0, 2\) \(got 2\)"):
        export_controller(ctrl, tmp_path / "run2.pt", run=2)


def test_artefact_without_per_run_data_accepts_any_number_of_robots(default_setup):
    """PTSC holds no per-run data: one artefact serves R = 1 and R = 3 robots alike (R fixed
    from a window start until reset)."""
    cfg, setup, specs = default_setup
    module = torch.jit.script(ExportedController(setup.controller(specs["ptsc"])))
    assert module.any_runs
    x = setup.x0[:1].clone()
    module.reset()
    u1 = module(0.0, x)[0]
    module.reset()
    u3 = module(0.0, x.expand(3, 4).clone())[0]
    assert torch.equal(u3, u1.expand(3, 2))
    _refused(
        lambda: module(0.001, x),
        "x: expected a float64 cpu tensor of shape (R, 4) with the R of the current window, 3"
        " (got (1, 4) float64 on cpu); reset() to change R",
    )
    module.reset()
    _refused(
        lambda: module(0.0, torch.zeros(0, 4, dtype=torch.float64)),
        "x: expected a float64 cpu tensor of shape (R, 4) with any R >= 1 (got (0, 4) float64 on cpu)",
    )


# --- the GP part against the library at a non-unit signal and noise ---------------------------


def test_exported_gp_equals_the_library_posterior_at_non_unit_signal_and_noise():
    """signal_std = 2.5, noise_std = 0.3: the artefact's GP mean and bound eta (sqrt(beta)
    sigma + gamma, var = s^2 - s^4 quad) equal the library's MultiOutputGP posterior (GPModel)
    at random states. With signal_std = 1, s^2 = s^4 and a wrong power would go unseen."""
    cfg, setup, specs = _setup("kernel.signal_std=2.5", "gp.noise_std=0.3")
    ctrl = setup.controller(specs["ptsgpc"])
    assert float(ctrl.model.gp.outputscale.detach().max()) == pytest.approx(6.25)
    module = torch.jit.script(ExportedController(ctrl))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(20):
            x = (torch.rand(2, 4, generator=gen, dtype=torch.float64) - 0.5) * 4
            mu, eta = ctrl.model(x)
            mu_e, eta_e = module.model(x)
            mean, var = ctrl.model.gp.posterior(x[:, :2], return_var=True)
            assert torch.allclose(mu_e, mu, rtol=1e-10, atol=1e-10)
            assert torch.allclose(eta_e, eta, rtol=1e-10, atol=1e-10)
            sigma = (eta_e - ctrl.model.bound.gamma) / math.sqrt(ctrl.model.bound.beta)
            assert torch.allclose(sigma**2, var, rtol=1e-8, atol=1e-12)
