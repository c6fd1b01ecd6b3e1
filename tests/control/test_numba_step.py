"""The numba step (ptsf_torch.control.numba_step) against the TorchScript step it mirrors: whole-step
parity along closed-loop rollouts, the artefact's input handling, the fused study step and the
missing-numba paths."""

import math

import pytest
import torch
from control_helpers import TINY
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.control import numba_step
from ptsf_torch.control.export import ExportedController, export_controller, warm_up
from ptsf_torch.control.fused import FusedFilterController, fuse
from ptsf_torch.core.exceptions import ConfigError, ShapeError
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout

needs_numba = pytest.mark.skipif(not numba_step.numba_available(), reason="numba ([fast] extra)")

#: the parity condition of a second implementation of the step [N m]
TOL = 1e-9


def _study(overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    return cfg, setup, specs


@pytest.fixture(scope="module")
def study():
    """The default gain policy (feasible: the artefact solves its window-start LP)."""
    return _study(TINY)


@pytest.fixture(scope="module")
def rule_study():
    """Theorem 1's rule gains: the PTSGPC rollout has infeasible steps (the QP's relaxation)."""
    return _study([*TINY, "safety.gains.kind=theorem1"])


def _scripted(setup, spec):
    with torch.no_grad():
        module = torch.jit.script(ExportedController(setup.controller(spec)))
    warm_up(module)
    return module


class _Both:
    """Runs the TorchScript artefact and the numba controller on the same (t, x) (the
    artefact's u drives the plant) and records the largest difference."""

    def __init__(self, module, fast) -> None:
        self.module, self.fast, self.du, self.dslack, self.infeasible = module, fast, 0.0, 0.0, 0

    def reset(self, t0, x0) -> None:
        self.module.reset()
        self.fast.reset()

    def __call__(self, t, x):
        u, slack, infeasible, failed = self.module(float(t), x)
        u2, slack2, infeasible2, failed2 = self.fast(float(t), x)
        assert torch.equal(failed, failed2) and torch.equal(infeasible, infeasible2), t
        self.du = max(self.du, (u - u2).abs().max().item())
        self.dslack = max(self.dslack, (slack - slack2).abs().max().item())
        self.infeasible += int(infeasible.sum())
        return u, {}


@needs_numba
@pytest.mark.parametrize(
    ("name", "policy"),
    [("ptsgpc", "feasible"), ("ptsc", "feasible"), ("oracle", "feasible"), ("ptsgpc", "theorem1")],
)
def test_numba_step_equals_the_artefact_along_closed_loop_rollouts(request, name, policy):
    """Both windows (their starts on the module's path); with Theorem 1's rule gains the
    PTSGPC rollout has infeasible (relaxed) steps, so the relaxation is compared too."""
    cfg, setup, specs = request.getfixturevalue("study" if policy == "feasible" else "rule_study")
    module = _scripted(setup, specs[name])
    both = _Both(module, numba_step.NumbaController(_scripted(setup, specs[name])))
    plant = Plant(setup.system, setup.d_true)
    with torch.no_grad():
        rollout(plant, both, setup.x0, float(cfg.sim.horizon), setup.dt)
    assert both.du <= TOL and both.dslack <= TOL, (both.du, both.dslack)
    if policy == "theorem1":
        assert both.infeasible > 0


@needs_numba
def test_numba_step_reads_a_saved_artefact(study, tmp_path):
    """pack() takes every number from the artefact file: the same u as from the module."""
    cfg, setup, specs = study
    with torch.no_grad():
        path = export_controller(setup.controller(specs["ptsgpc"]), tmp_path / "c.pt")
    loaded = numba_step.NumbaController.load(path)
    direct = numba_step.NumbaController(_scripted(setup, specs["ptsgpc"]))
    x = setup.x0.clone()
    for i in range(5):
        u1, *_ = loaded(i * setup.dt, x)
        u2, *_ = direct(i * setup.dt, x)
        assert torch.equal(u1, u2)


@needs_numba
def test_numba_controller_handles_bad_input_as_the_artefact(study):
    cfg, setup, specs = study
    module = _scripted(setup, specs["ptsgpc"])
    fast = numba_step.NumbaController(_scripted(setup, specs["ptsgpc"]))
    x = setup.x0.clone()
    x[1, 0] = math.nan  # one row non-finite at the window start, finite from the next step on
    for t, state in ((0.0, x), (0.001, setup.x0), (math.nan, setup.x0), (0.002, setup.x0)):
        ref = module(t, state)
        got = fast(t, state)
        assert all(torch.equal(a.isnan(), b.isnan()) for a, b in zip(ref, got, strict=True))
        assert torch.allclose(ref[0], got[0], atol=TOL, rtol=0), t
        assert torch.equal(ref[3], got[3]) and torch.isfinite(got[0]).all()
    with pytest.raises(ShapeError, match=r"x: expected a float64 cpu tensor of shape \(2, 4\)"):
        fast(0.003, setup.x0.float())
    with pytest.raises(ShapeError, match="x: expected"):
        fast(0.003, setup.x0[:1])


@needs_numba
def test_study_step_backend_numba_matches_torchscript(study):
    """sim.step_backend=numba: the studies' fused step runs the kernel inside windows. Each
    controller drives its own plant, so the step's round-off (<= TOL, the test above) grows
    along the trajectory (~6e-9 N m at 1.03 s measured): u to 1e-7, flags exactly."""
    cfg, setup, specs = study
    plant = Plant(setup.system, setup.d_true)
    for name in ("ptsgpc", "ptsc"):
        with torch.no_grad():
            ref_ctrl = fuse(setup.controller(specs[name]))
            fast_ctrl = fuse(setup.controller(specs[name]), backend="numba")
            assert isinstance(fast_ctrl, FusedFilterController) and fast_ctrl.fast is not None
            ref = rollout(plant, ref_ctrl, setup.x0, float(cfg.sim.horizon), setup.dt)
            out = rollout(plant, fast_ctrl, setup.x0, float(cfg.sim.horizon), setup.dt)
        assert (out.u - ref.u).abs().max() <= 1e-7, name
        assert out.info.keys() == ref.info.keys()
        for key, value in ref.info.items():
            if value.dtype == torch.bool:
                assert torch.equal(out.info[key], value), (name, key)
            else:
                diff = (out.info[key] - value).abs().nan_to_num(0.0).max()
                assert diff <= 1e-6 * (1 + value.abs().nan_to_num(0.0).max()), (name, key)


def test_missing_numba_names_the_extra_and_fuse_falls_back(study, monkeypatch, caplog):
    cfg, setup, specs = study
    monkeypatch.setitem(__import__("sys").modules, "numba", None)
    monkeypatch.delitem(__import__("sys").modules, "ptsf_torch.control.numba_kernel", raising=False)
    monkeypatch.delattr("ptsf_torch.control.numba_kernel", raising=False)
    assert not numba_step.numba_available()
    with pytest.raises(ConfigError, match=r"step_backend: .*numba.*\[fast\].*torchscript"):
        numba_step.require_numba()
    with torch.no_grad():
        ctrl = fuse(setup.controller(specs["ptsc"]), backend="numba")
    assert isinstance(ctrl, FusedFilterController) and ctrl.fast is None
    assert "numba is not installed" in caplog.text
    with pytest.raises(ConfigError, match="step_backend: expected one of"):
        fuse(setup.controller(specs["ptsc"]), backend="cuda")
