"""The exported TorchScript controller (ptsf_torch.control.export) against the library, and its loading
with torch alone."""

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
from ptsf_torch.core.exceptions import ConfigError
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


@pytest.mark.parametrize("name", ["ptsgpc", "ptsc"])
def test_exported_controller_equals_the_library_along_a_rollout(default_setup, name, tmp_path):
    """Default two_link filter (feasible gains, sampled-data margin): the artefact loaded from
    disk returns the library's u along the library's rollout (the window-start gains of the
    feasible policy's LP handed in by the host, see ptsf_torch.control.export)."""
    cfg, setup, specs = default_setup
    ctrl = setup.controller(specs[name])
    steps = _record(setup, ctrl, float(cfg.sim.horizon))
    assert sum(c1 is not None for *_, c1 in steps) == 2  # both windows started
    module = load_controller(export_controller(ctrl, tmp_path / f"{name}.pt"))
    worst, _ = _replay(module, steps, host_gains=True)
    assert worst <= 1e-9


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
