"""The experiments beyond the paper (issue 8) through the Hydra pipeline, CI-sized: the three-link
URDF arm with task-space barriers, the 7-DoF iiwa, the order-3 integrator chain and the online
GP controller. The full-size runs are marked slow."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ptsf_torch.app.compose import build_setup
from ptsf_torch.app.runs import load_arrays
from ptsf_torch.app.train import run

FAST = ["progress=false", "output.formats=[png]", "bound.test_points=50"]
FILES = ("metrics.json", "rollouts.npz", "gp.pt", "barriers.png", "control_inputs.png")


def _check(metrics, out, runs, steps, state_dim, d_h, controllers=("nominal", "ptsc", "ptsgpc")):
    for name in FILES:
        assert (out / name).is_file(), name
    saved = json.loads((out / "metrics.json").read_text())
    for name in controllers:
        c = saved["controllers"][name]
        assert len(c["ptsf_rate"]) == 2 and len(c["min_h"]) == d_h
    arrays = load_arrays(out / "rollouts.npz")
    assert arrays["ptsgpc/x"].shape == (runs, steps + 1, state_dim)
    assert arrays["ptsgpc/h"].shape == (runs, steps + 1, d_h)
    assert metrics["controllers"]["ptsc"]["max_abs_u"] == saved["controllers"]["ptsc"]["max_abs_u"]
    return saved


def test_planar3_short_run(compose_cfg, tmp_path):
    cfg = compose_cfg(
        ["+experiment=planar3", "runs=2", "sim.horizon=0.02", "data.num_points=27", *FAST]
    )
    metrics = run(cfg, tmp_path)
    saved = _check(metrics, tmp_path, 2, 10, 6, 6)
    assert (tmp_path / "task_space.png").is_file()
    assert saved["barrier_names"][0] == "p1:plane0" and saved["barrier_names"][-1] == "p3:circle0"
    # the experiment starts inside the obstacle disc (the tip's circle row is negative)
    assert saved["controllers"]["nominal"]["initially_safe_fraction"][0] == 0.0


def test_integrator3_short_run(compose_cfg, tmp_path):
    """Order n = 3 through the whole pipeline (nominal.gains with three blocks)."""
    cfg = compose_cfg(
        ["+experiment=integrator3", "runs=2", "sim.horizon=0.05", "data.num_points=100", *FAST]
    )
    metrics = run(cfg, tmp_path)
    _check(metrics, tmp_path, 2, 50, 6, 2)
    assert (tmp_path / "joint_space.png").is_file()
    assert not (tmp_path / "task_space.png").exists()  # no forward kinematics


def test_integrator3_barriers_and_bad_gains(compose_cfg):
    cfg = compose_cfg(["+experiment=integrator3", "runs=2"])
    setup, _ = build_setup(cfg)
    assert setup.system.order == 3 and setup.nominal.order == 3 and setup.barrier.dim == 2
    paper, _ = build_setup(
        compose_cfg(["+experiment=integrator3", "barrier=paper_joint", "runs=2"])
    )
    assert paper.barrier.dim == 4
    from ptsf_torch.core.exceptions import ConfigError

    with pytest.raises(ConfigError, match="nominal.gains"):
        build_setup(compose_cfg(["+experiment=integrator3", "nominal.gains=[[1.0,1.0]]"]))


def test_iiwa7_builds_and_steps(compose_cfg, tmp_path):
    pytest.importorskip("pybullet_data")
    cfg = compose_cfg(
        [
            "+experiment=iiwa7",
            "runs=1",
            "sim.horizon=0.008",  # two steps of the config's dt = 4 ms
            "data.num_points=30",
            "gp.optimize=false",
            "output.figures=false",
            *FAST,
        ]
    )
    setup, _ = build_setup(cfg)
    assert setup.system.dof == 7 and setup.barrier.dim == 17  # 14 joint limits + 3 task rows
    lower = setup.barrier.parts[0].offsets[:7]
    torch.testing.assert_close(-lower[3], torch.tensor(-2.09439510239 + 0.25, dtype=torch.float64))
    metrics = run(cfg, tmp_path)
    assert set(metrics["controllers"]) == {"nominal", "ptsc", "ptsgpc", "oracle"}


def test_online_controller_through_the_config(compose_cfg, tmp_path):
    cfg = compose_cfg(
        [
            "+experiment=two_link",
            "+controller@controllers.ptsgpc_online=ptsgpc_online",
            "~controllers.nominal",
            "~controllers.oracle",
            "runs=2",
            "sim.horizon=0.05",
            "output.figures=false",
            *FAST,
        ]
    )
    metrics = run(cfg, tmp_path)
    on, off = metrics["controllers"]["ptsgpc_online"], metrics["controllers"]["ptsgpc"]
    assert len(on["ptsf_rate"]) == 2
    arrays = load_arrays(tmp_path / "rollouts.npz")
    eta_on, eta_off = arrays["ptsgpc_online/eta"], arrays["ptsgpc/eta"]
    # identical until the first online point arrives, then the online model's eta differs
    np.testing.assert_allclose(eta_on[:, :5], eta_off[:, :5], rtol=0, atol=1e-9)
    assert (eta_on[:, -1] < 0.9 * eta_off[:, -1]).all()  # measured points shrink the bound
    # 50 steps, 2 runs: no infeasible step for either model (the counts are those of the flags)
    for name, c in (("ptsgpc", off), ("ptsgpc_online", on)):
        assert c["qp_infeasible_steps"] == int(arrays[f"{name}/infeasible"].sum()) == 0, name
        assert c["qp_infeasible_runs"] == 0 and c["qp_failed_steps"] == 0, name


@pytest.mark.slow
def test_planar3_default_experiment(compose_cfg, tmp_path):
    """`python -m ptsf_torch.train +experiment=planar3` (20 runs, ~4 min here). Measured: PTSf
    window 1 / 2 = 0/0 nominal, 1.00/0.30 ptsc, 1.00/1.00 ptsgpc and oracle."""
    m = run(compose_cfg(["+experiment=planar3", "progress=false"]), tmp_path)["controllers"]
    assert m["nominal"]["ptsf_rate"][0] == 0.0
    assert m["ptsgpc"]["ptsf_rate"][0] >= 0.95 and m["ptsgpc"]["ptsf_rate"][1] >= 0.95
    assert m["ptsc"]["ptsf_rate"][1] <= 0.6


@pytest.mark.slow
def test_integrator3_default_experiment(compose_cfg, tmp_path):
    m = run(
        compose_cfg(
            ["+experiment=integrator3", "barrier=paper_upper", "runs=20", "progress=false"]
        ),
        tmp_path,
    )["controllers"]
    assert m["oracle"]["ptsf_rate"] == [1.0, 1.0]
    assert m["ptsgpc"]["ptsf_rate"][0] >= 0.95
