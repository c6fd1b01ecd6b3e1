"""``python -m ptsf_torch.feasibility``: infeasibility maps of the tightened QP on a state grid.

Small grids (11 x 11, two runs): ~25 s on 2 CPU cores, most of it the subprocess run.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.optimize import linprog

from ptsf_torch.app import feasibility as tool
from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.safety.chain import BarrierChain

BASE = ["+experiment=two_link", "runs=2", "feasibility.resolution=11", "progress=false"]
ROOT = Path(__file__).resolve().parents[2]


def _maps(compose_cfg, overrides=()):
    """(result of feasibility_maps, setup, gp, bound) for the composed config."""
    cfg = compose_cfg([*BASE, *overrides])
    setup, specs = build_setup(cfg)
    gp, bound, _, _ = train_gp(cfg, setup)
    opts = OmegaConf.to_container(cfg.feasibility)
    return tool.feasibility_maps(setup, specs, gp, bound, **opts), setup, gp, bound


def _fraction(result, name, i=0):
    return result["stats"][name][i]["infeasible_fraction"]


def _linprog_infeasible(setup, gp, bound, spec, t, x):
    """Independent check per point: gains, model and constraint for the single state x (1, 4),
    then an LP "find u with A u >= b + nu" straight from scipy (no normalisation, no Farkas)."""
    run0 = setup.d_true.subset(torch.tensor([0]))
    if spec.model == "gp":
        mean, var = gp.subset([0]).posterior(x[:, :2].unsqueeze(0))
        mu, eta = mean[0], bound.subset([0]).eta(var.sqrt())[0]
    elif spec.model == "oracle":
        mu, eta = run0(x.unsqueeze(0))[0], None
    else:
        mu = eta = None
    s = setup
    chain = BarrierChain(
        s.barrier, order=2, dof=2, schedule=s.schedule, gains=s.gains, dt=s.dt, kappa=s.kappa
    )
    f, g = s.system.f_and_g(x)
    nu = s.sampled_data["constant"]
    chain.start_window(s.schedule.index(t), t, x, f=f, g=g, mu=mu, eta=eta, link_margin=nu)
    A, b, _ = chain.constraint(t, x, f, g, mu, eta)
    A, b = A[0].detach().numpy(), (b[0] + nu).detach().numpy()
    res = linprog(np.zeros(2), A_ub=-A, b_ub=-b, bounds=[(None, None)] * 2, method="highs")
    assert res.status in (0, 2), res.message
    return res.status == 2


def test_maps_shapes_tightening_and_independent_check(compose_cfg):
    result, setup, gp, bound = _maps(
        compose_cfg, ["safety.gains.kind=theorem1", "feasibility.times=[1.0]"]
    )
    names = result["controllers"]
    assert names == ["ptsc", "ptsgpc", "oracle"]  # the nominal controller has no QP
    r, d_h = 11, setup.barrier.dim
    assert result["infeasible"].shape == (3, 1, r, r) and result["infeasible"].dtype == bool
    assert result["h1"].shape == (1, r, r, d_h) and result["h2"].shape == (3, 1, r, r, d_h)
    assert [a.shape for a in result["axes"]] == [(r,), (r,)]
    assert np.allclose(result["fixed"], 0.0)  # slice q: zero velocity by default
    # the GP bound tightens every row: PTSC's feasible set contains PTSGPC's (theorem1 gains
    # depend on the state only; the GP mean cancels in the opposite row pairs of paper_joint)
    ptsc, ptsgpc = result["infeasible"][0, 0], result["infeasible"][1, 0]
    assert _fraction(result, "ptsc") <= _fraction(result, "ptsgpc")
    assert not (ptsc & ~ptsgpc).any() and ptsgpc.any()
    for name, stats in result["stats"].items():
        assert stats[0]["spot_check"]["agreement"] == 1.0, name
        # the safe points of the slice (zero velocity): every barrier >= 0 at q = (a0_i, a1_j)
        a0, a1 = (torch.as_tensor(a) for a in result["axes"])
        q = torch.stack(torch.meshgrid(a0, a1, indexing="ij"), -1).reshape(-1, 2)
        n_safe = int((setup.barrier(q) >= 0).all(-1).sum())
        assert 0 < n_safe < r * r and stats[0]["safe_points"] == n_safe, name
    a0, a1 = (torch.as_tensor(a) for a in result["axes"])
    specs = {"ptsc": "none", "ptsgpc": "gp", "oracle": "oracle"}
    for c, name in enumerate(names):
        spec = ControllerSpec(name=name, model=specs[name])
        for i, j in [(0, 0), (2, 7), (5, 5), (6, 3), (8, 1), (10, 10)]:
            x = torch.stack([a0[i], a1[j], a0.new_zeros(()), a0.new_zeros(())]).unsqueeze(0)
            expected = _linprog_infeasible(setup, gp, bound, spec, 1.0, x)
            assert bool(result["infeasible"][c, 0, i, j]) == expected, (name, i, j)


def test_feasible_gains_do_not_enlarge_the_infeasible_set(compose_cfg):
    rule, *_ = _maps(compose_cfg, ["safety.gains.kind=theorem1", "feasibility.times=[1.0]"])
    lp, *_ = _maps(compose_cfg, ["safety.gains.kind=feasible", "feasibility.times=[1.0]"])
    assert _fraction(rule, "ptsgpc") > 0
    for name in rule["controllers"]:
        assert _fraction(lp, name) <= _fraction(rule, name), name
        assert lp["stats"][name][0]["no_feasible_gains_fraction"] is not None


def test_dq_slice_uses_the_reference_position(compose_cfg):
    result, setup, *_ = _maps(
        compose_cfg,
        [
            "safety.gains.kind=theorem1",
            "feasibility.slice=dq",
            "feasibility.resolution=5",
            "controllers.ptsgpc=null",
            "controllers.oracle=null",
        ],
    )
    assert result["controllers"] == ["ptsc"] and result["options"]["times"] == [0.0, 1.0]
    for i, t in enumerate(result["options"]["times"]):
        assert np.allclose(result["fixed"][i], setup.reference.derivative(t).numpy())
    assert np.allclose(result["axes"][0], np.linspace(-10, 10, 5))


def test_entry_point_end_to_end(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ptsf_torch.app.feasibility", *BASE, f"hydra.run.dir={out}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    for name in ("feasibility.npz", "feasibility.json", "feasibility_map.png"):
        assert (out / name).is_file(), name
    arrays = np.load(out / "feasibility.npz")
    assert arrays["infeasible"].shape == (3, 2, 11, 11)
    assert list(arrays["controllers"]) == ["ptsc", "ptsgpc", "oracle"]
    saved = json.loads((out / "feasibility.json").read_text())
    for c, name in enumerate(("ptsc", "ptsgpc", "oracle")):
        assert [s["time"] for s in saved["controllers"][name]] == [0.0, 1.0]
        for k, s in enumerate(saved["controllers"][name]):
            assert s["points"] == 121
            assert s["infeasible_fraction"] == float(arrays["infeasible"][c, k].mean())
    assert "infeasible fraction" in proc.stdout and "ptsgpc" in proc.stdout


@pytest.mark.parametrize(
    "override, key",
    [
        ("feasibility.resolution=1", "feasibility.resolution"),
        ("feasibility.slice=x", "feasibility.slice"),
        ("feasibility.run=2", "feasibility.run"),
        ("feasibility.times=[-1.0]", "feasibility.times"),
        ("feasibility.box=[[1.0,0.0],[0.0,1.0]]", "feasibility.box"),
        ("feasibility.fixed=[1.0]", "feasibility.fixed"),
    ],
)
def test_bad_options_fail_before_gp_training(compose_cfg, tmp_path, monkeypatch, override, key):
    def no_training(*args, **kwargs):
        raise AssertionError("the GP was trained before the options were checked")

    monkeypatch.setattr(tool, "train_gp", no_training)
    cfg = compose_cfg([*BASE, override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        tool.run(cfg, tmp_path)
    assert not (tmp_path / "feasibility.json").exists()


def test_grid_needs_a_two_dimensional_block(compose_cfg):
    setup, _ = build_setup(compose_cfg(BASE))
    common = dict(times=None, run=0, slice="q", fixed=None, box=None, resolution=5, runs=2)
    with pytest.raises(ConfigError, match="block_dim 2"):
        tool.check_options(**common, block_dim=3, order=2, schedule=setup.schedule)
