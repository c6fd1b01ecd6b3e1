"""The fused control step (ptsf_torch.control.fused) against the library controller along rollouts."""

import pytest
import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.fused import FusedFilterController, fuse
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=1.03",
    "output.figures=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
]


@pytest.mark.parametrize("gains", ["feasible", "theorem1"])
def test_fused_rollouts_equal_the_library_bit_for_bit(gains):
    """States, inputs and every diagnostic of PTSGPC and PTSC rollouts over both windows; the
    theorem1 policy has infeasible (relaxed) steps, the feasible one LP gains at window starts."""
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + [f"safety.gains.kind={gains}"])
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    plant, horizon = Plant(setup.system, setup.d_true), float(cfg.sim.horizon)
    for name in ("ptsgpc", "ptsc"):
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
    with torch.no_grad():
        assert fuse(oracle) is oracle  # the exact d is not in the artefact
    ptsgpc = setup.controller(specs["ptsgpc"])
    assert fuse(ptsgpc) is ptsgpc  # autograd on: the GP factors would be frozen
