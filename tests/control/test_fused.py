"""The fused control step (ptsf_torch.control.fused) against the library controller along rollouts."""

import pytest
import torch
from control_helpers import TINY
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.fused import FusedFilterController, fuse
from ptsf_torch.control.models import OracleModel
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout


@pytest.mark.parametrize("gains", ["feasible", "theorem1"])
def test_fused_rollouts_equal_the_library_bit_for_bit(gains):
    """States, inputs and every diagnostic of PTSGPC, PTSC and oracle rollouts over both windows;
    the theorem1 policy has infeasible (relaxed) steps, the feasible one LP gains at window
    starts."""
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + [f"safety.gains.kind={gains}"])
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    plant, horizon = Plant(setup.system, setup.d_true), float(cfg.sim.horizon)
    for name in ("ptsgpc", "ptsc", "oracle"):
        with torch.no_grad():
            ref = rollout(plant, setup.controller(specs[name]), setup.x0, horizon, setup.dt)
            fused = fuse(setup.controller(specs[name]))
            assert isinstance(fused, FusedFilterController)
            out = rollout(plant, fused, setup.x0, horizon, setup.dt)
        assert torch.equal(out.x, ref.x) and torch.equal(out.u, ref.u), name
        assert out.info.keys() == ref.info.keys()
        for key in ref.info:
            assert torch.equal(out.info[key], ref.info[key]), (name, key)
        if gains == "theorem1" and name == "ptsgpc":
            assert ref.info["infeasible"].any()


def test_fuse_keeps_the_library_controller_where_it_cannot_fuse():
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + ["sim.horizon=0.01"])
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    oracle = setup.controller(specs["oracle"])
    oracle.model = OracleModel(lambda x: setup.d_true(x))  # a d the artefact cannot hold
    with torch.no_grad():
        assert fuse(oracle) is oracle
    ptsgpc = setup.controller(specs["ptsgpc"])
    assert fuse(ptsgpc) is ptsgpc  # autograd on: the GP factors would be frozen


def test_study_rollouts_use_the_fused_step_by_config_and_match_without_it():
    """sim.fused_step (default true) makes run_controllers simulate the filters with the fused
    step and the nominal controller as it is; the rollouts equal those of sim.fused_step=false
    bit for bit."""
    from ptsf_torch.study.experiment import run_controllers

    out = {}
    for flag in ("true", "false"):
        with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
            cfg = compose(config_name="config", overrides=TINY + [f"sim.fused_step={flag}"])
        setup, specs = build_setup(cfg)
        assert setup.fused_step is (flag == "true")
        setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
        kinds = {n: type(setup.simulated_controller(s)).__name__ for n, s in specs.items()}
        out[flag] = run_controllers(setup, specs)
        fused = dict.fromkeys(("ptsgpc", "ptsc", "oracle"), "FusedFilterController")
        library = dict.fromkeys(("ptsgpc", "ptsc", "oracle"), "SafetyFilterController")
        assert kinds["nominal"] == "NominalController"
        assert {n: kinds[n] for n in fused} == (fused if flag == "true" else library)
    for name, ref in out["false"].items():
        got = out["true"][name]
        assert torch.equal(got.x, ref.x) and torch.equal(got.u, ref.u), name
        assert all(torch.equal(got.info[k], ref.info[k]) for k in ref.info), name


@pytest.mark.parametrize(
    ("change", "error"),
    [
        (lambda n: n.float(), "^dtype: expected float64"),
        (lambda n: n.to("meta"), "^device: expected cpu"),
    ],
)
def test_fuse_keeps_non_float64_or_non_cpu_filters_on_the_library_step(change, error, tmp_path):
    """The artefact computes with float64 CPU buffers: a filter with other tensors (here its
    barrier's) is refused by export with the reason and kept as it is by fuse, so
    sim.fused_step=true never changes a study's dtype, device or results (e.g. device=cuda)."""
    from ptsf_torch.control.export import export_controller
    from ptsf_torch.core.exceptions import ConfigError

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + ["sim.horizon=0.01"])
    setup, specs = build_setup(cfg)
    ptsc = setup.controller(specs["ptsc"])
    ptsc.chain.barrier.normals = change(ptsc.chain.barrier.normals)
    with torch.no_grad():
        assert fuse(ptsc) is ptsc
    with pytest.raises(ConfigError, match=error):
        export_controller(ptsc, tmp_path / "ptsc.pt")
