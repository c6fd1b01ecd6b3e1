"""A study with the scalable GP (gp.model=sgpr) end to end: scattered data, the conformal bound
in metrics.json (statement, calibration size, scale), its health check, the library step."""

from __future__ import annotations

import json

from ptsf_torch.app.train import run


def test_sgpr_study_end_to_end(compose_cfg, tmp_path, caplog):
    cfg = compose_cfg(
        [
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
    )
    with caplog.at_level("INFO", logger="ptsf_torch"):
        run(cfg, tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    bound = saved["gp"]["bound"]
    assert bound["kind"] == "conformal" and bound["calibration_points"] == 200
    assert bound["rank"] == 191 and "exchangeable" in bound["statement"]
    assert len(bound["scale"]["mean"]) == 2
    assert "pointwise_coverage" in saved["gp"]["health"]["checks"]
    assert "runs the library step" in caplog.text  # sim.fused_step cannot hold it
