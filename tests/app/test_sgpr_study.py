"""A study with the scalable GP (gp.model=sgpr) end to end: scattered data, the conformal bound
in metrics.json (statement, calibration size, scale), its health check, the library step; the
run folder reopens (app.runs.load_run) with the same SparseGP and bound, and the fused step and
the export refuse it by name, so the study keeps the library controller."""

from __future__ import annotations

import json

import pytest
import torch

from ptsf_torch.app.jobs import job_record
from ptsf_torch.app.runs import load_run
from ptsf_torch.app.train import run
from ptsf_torch.control.fused import FusedFilterController, fuse
from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.learning.sparse import SparseGP


def test_sgpr_study_end_to_end(compose_cfg, tmp_path, caplog):
    overrides = [
        "+experiment=two_link",
        "gp.model=sgpr",
        "data.sampling=uniform",
        "data.num_points=600",
        "gp.inducing_points=64",
        "gp.calibration_points=200",
        "bound.delta=0.05",
        "runs=2",
        "sim.horizon=0.05",
        "progress=false",
        "output.figures=false",
        "bound.test_points=100",
        "bound.check_resolution=11",
    ]
    cfg = compose_cfg(overrides)
    with caplog.at_level("INFO", logger="ptsf_torch"):
        run(cfg, tmp_path, job=job_record(cfg, overrides))
    saved = json.loads((tmp_path / "metrics.json").read_text())
    bound = saved["gp"]["bound"]
    assert bound["kind"] == "conformal" and bound["calibration_points"] == 200
    assert bound["rank"] == 191 and "exchangeable" in bound["statement"]
    assert len(bound["scale"]["mean"]) == 2
    assert "pointwise_coverage" in saved["gp"]["health"]["checks"]
    assert "runs the library step" in caplog.text  # sim.fused_step cannot hold it

    _reopened_run_has_the_same_gp_and_bound(tmp_path, saved)


def _reopened_run_has_the_same_gp_and_bound(path, saved):
    setup = load_run(path).setup()
    gp = setup.gp
    assert type(gp) is SparseGP and gp.num_inducing == 64 and gp.data.num_points == 400
    hyper = saved["gp"]["hyperparameters_mean"]
    assert hyper["signal_std"] == gp.outputscale.sqrt().mean(0).tolist()
    bound = setup.bound.report()
    assert bound["kind"] == "conformal" and bound["calibration_points"] == 200
    assert bound["scale"] == saved["gp"]["bound"]["scale"]
    x = torch.zeros(2, 1, 2, dtype=gp.data.inputs.dtype)
    with torch.no_grad():
        mean, var = gp.posterior(x)
    assert torch.isfinite(mean).all() and (var > 0).all()
    ctrl = load_run(path).controller("ptsgpc")
    with torch.no_grad():
        assert fuse(ctrl) is ctrl
        with pytest.raises(
            ConfigError, match=r"gp: expected an exact Kronecker .*got 'SparseGP \(gp.model=sgpr"
        ):
            FusedFilterController(ctrl)
