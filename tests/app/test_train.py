"""End-to-end: the Hydra pipeline on a few short runs writes every result file."""

import json

import numpy as np
import pytest
import torch

from ptsf_torch.app.runs import load_arrays
from ptsf_torch.app.train import run
from ptsf_torch.safety import WindowSchedule
from ptsf_torch.sim.metrics import ptsf_metrics


def test_short_end_to_end_run(compose_cfg, tmp_path, capsys):
    cfg = compose_cfg(
        [
            "+experiment=two_link",
            "runs=3",
            "sim.horizon=1.1",
            "progress=false",
            "output.formats=[png]",
            "bound.test_points=200",
            "bound.check_resolution=21",
        ]
    )
    metrics = run(cfg, tmp_path)
    for name in (
        "metrics.json",
        "rollouts.npz",
        "gp.pt",
        "joint_space.png",
        "barriers.png",
        "gp_error_bound.png",
        "control_inputs.png",
        "gp_bound_ratio.png",
    ):
        assert (tmp_path / name).is_file(), name
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["runs"] == 3 and saved["seed"] == 0 and saved["tol"] == 1e-3
    arrays = load_arrays(tmp_path / "rollouts.npz")
    schedule = WindowSchedule([(0.0, 1.0), (1.0, 3.0)], 400.0)
    # exact rates (3 runs: multiples of 1/3). The paper's x(0) is unsafe in every run, window 2
    # [1, 4) is cut at t = 1.1: a run counts there only if safe at t = 1 and on [1, 1.1].
    # nominal never reaches the safe set; ptsc (no model) ends window 1 within the tolerance
    # but not strictly safe and leaves the set after t = 1; ptsgpc and oracle are safe (measured)
    expected = {
        "nominal": ([0.0, 0.0], [0.0, 0.0]),
        "ptsc": ([1.0, 0.0], [0.0, 0.0]),
        "ptsgpc": ([1.0, 1.0], [1.0, 1.0]),
        "oracle": ([1.0, 1.0], [1.0, 1.0]),
    }
    for name, (tolerant, strict) in expected.items():
        c = saved["controllers"][name]
        assert (c["ptsf_rate"], c["ptsf_rate_strict"]) == (tolerant, strict), name
        assert c["initially_safe_fraction"][0] == 0.0, name
        assert len(c["violation_rate_per_barrier"][0]) == 4 and len(c["min_h"]) == 4
        # the saved rates are those of the saved barrier values (recomputed here)
        h = torch.from_numpy(arrays[f"{name}/h"])
        again = ptsf_metrics(h, torch.from_numpy(arrays["t"]), schedule, 1e-3)
        assert again["ptsf_rate"] == c["ptsf_rate"], name
        assert again["ptsf_rate_strict"] == c["ptsf_rate_strict"], name
        flags = arrays[f"{name}/infeasible"] if f"{name}/infeasible" in arrays else np.zeros(1)
        assert c["qp_infeasible_steps"] == int(flags.sum()) == 0, name
        for key in ("tracking_rmse", "max_abs_u"):
            assert key in c
    # the paper's x(0) is unsafe; the nominal PD controller never reaches the safe set by t = 1
    assert saved["controllers"]["nominal"]["ptsf_rate"][0] == 0.0
    assert saved["controllers"]["oracle"]["ptsf_rate"][0] == 1.0
    assert saved["gp"]["uniform_coverage"] == 1.0 and len(saved["gp"]["test_rmse"]) == 2
    _assert_guarantee_reports(saved, capsys.readouterr().out)
    assert arrays["gp/uniform_ratio_per_run"].shape == (3,)
    assert arrays["gp/uniform_map_ratio"].shape == (21 * 21,)
    assert arrays["ptsgpc/x"].shape == (3, 1101, 4) and arrays["ptsgpc/u"].shape == (3, 1100, 2)
    assert arrays["ptsgpc/h"].shape == (3, 1101, 4)
    assert metrics["controllers"]["ptsc"]["max_abs_u"] == saved["controllers"]["ptsc"]["max_abs_u"]


def _assert_guarantee_reports(saved: dict, console: str) -> None:
    """Every experiment that trains a GP reports the uniform bound check, and every controller
    the three kinds of PTSf rate with what removed runs from the certified one (issue 12)."""
    g = saved["gp"]
    for key in ("uniform_coverage", "worst_ratio", "uniform_ratio_per_run"):
        assert key in g, key
    check = g["uniform_check"]
    assert {k: check[k] for k in ("method", "resolution", "points")} == {
        "method": "grid",
        "resolution": 21,
        "points": 441,
    }
    assert len(g["uniform_ratio_per_run"]) == saved["runs"]
    assert g["worst_ratio"]["value"] == max(g["uniform_ratio_per_run"])
    assert g["uniform_coverage_grid"] == np.mean(np.asarray(g["uniform_ratio_per_run"]) <= 1)
    # decided on the certified upper bound, which is above the attained value
    assert check["decided_on"].startswith("certified upper bound")
    assert g["uniform_coverage"] == np.mean(np.asarray(check["upper_per_run"]) <= 1)
    assert g["worst_ratio"]["upper"] >= g["worst_ratio"]["lower"] >= g["worst_ratio"]["value"]
    assert g["prior_mean"]["kind"] == "constant" and g["bound"]["kind"] == "lederer"
    for key in ("trajectory_uniform_coverage", "trajectory_worst_ratio", "pointwise_coverage"):
        assert key in g, key
    for name, c in saved["controllers"].items():
        tol, strict, cert = c["ptsf_rate"], c["ptsf_rate_strict"], c["ptsf_rate_certified"]
        assert len(tol) == len(strict) == len(cert) == 2
        # certified <= strict: it adds conditions; removed runs are counted per condition
        assert all(c_ <= s_ for c_, s_ in zip(cert, strict)), name
        for k in range(2):
            removed = c["uncertified_runs"][k]
            assert round((strict[k] - cert[k]) * saved["runs"]) == len(removed)
    assert "bound_violated" in saved["controllers"]["ptsgpc"]["certified_removed"][0]
    assert "bound_violated" not in saved["controllers"]["ptsc"]["certified_removed"][0]
    assert saved["windows_described"] == ["[0, 1)", "[1, 4) (cut by the horizon at t = 1.1)"]
    assert "tol/strict/cert" in console and "GP bound |d - mu| <= eta on the true d" in console
    assert "w2 [1, 1.1) of [1, 4) tol/strict/cert" in console
    assert "* w2 cut by the horizon" in console


def test_paper_literal_experiment_composes_with_a_zero_prior_mean(compose_cfg):
    cfg = compose_cfg(["+experiment=two_link_paper_literal"])
    assert cfg.gp.mean.kind == "zero" and cfg.experiment_name == "two_link_paper_literal"
    assert compose_cfg(["+experiment=two_link"]).gp.mean.kind == "constant"


@pytest.mark.slow
def test_full_paper_experiment(compose_cfg, tmp_path):
    """The paper's setting with 100 runs (minutes). Acceptance figures of the README."""
    cfg = compose_cfg(["+experiment=two_link", "progress=false"])
    out = run(cfg, tmp_path)
    m = out["controllers"]
    assert m["ptsc"]["ptsf_rate"][0] >= 0.95 and m["ptsgpc"]["ptsf_rate"][0] >= 0.95
    assert m["ptsc"]["ptsf_rate"][1] <= 0.10
    assert m["ptsgpc"]["ptsf_rate"][1] >= 0.95
    # issue 12: the bound holds uniformly in >= 1 - m delta of the runs, and PTSGPC is strictly
    # safe (h >= 0 on the half-open windows) in >= 95% of them
    assert out["gp"]["uniform_coverage"] >= 0.98
    assert min(m["ptsgpc"]["ptsf_rate_strict"]) >= 0.95
    # issue 13: no infeasible QP step (feasibility-aware gains), every certified / strict rate of
    # PTSGPC >= 0.95, oracle and PTSGPC strictly safe at and between samples (sampled-data margin)
    assert m["ptsgpc"]["qp_infeasible_steps"] == 0
    assert min(m["ptsgpc"]["ptsf_rate_certified"]) >= 0.95
    for name in ("oracle", "ptsgpc"):
        assert m[name]["ptsf_rate_strict"] == [1.0, 1.0], name
        assert m[name]["between_samples"]["ptsf_rate_strict"] == [1.0, 1.0], name
        assert m[name]["between_samples"]["min_h_between_samples_after_w1"] >= 0.0, name


@pytest.mark.slow
def test_full_paper_literal_experiment_reports_the_failed_assumption(compose_cfg, tmp_path):
    """The paper's zero prior mean: the uniform check must show that Lemma 1's assumption fails
    in most runs (measured 0.11 of runs covered; README)."""
    cfg = compose_cfg(["+experiment=two_link_paper_literal", "progress=false"])
    out = run(cfg, tmp_path)
    m = out["controllers"]  # ptsf_torch 0.1's figures (README)
    assert m["ptsgpc"]["ptsf_rate"] == [1.0, 1.0] and m["ptsgpc"]["qp_infeasible_steps"] == 358
    assert m["oracle"]["ptsf_rate_strict"] == [0.0, 0.0]
    assert out["gp"]["uniform_coverage"] < 0.5
    assert out["gp"]["worst_ratio"]["value"] > 1.5
    assert not out["gp"]["uniform_coverage_ok"]
