"""Sweeps (issue 7): launchers, error.json, skip_finished, the report and the experiment configs.

Every sweep runs ``python -m ptsf_torch.train -m`` in a subprocess on a tiny config (2 runs,
50 steps, 100 training points). Default selection ~40 s on 2 CPU cores; the submitit_local sweep
is marked slow (``pytest -m slow tests/test_sweep.py``).
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.report import collect, columns, write_report
from ptsf_torch.app.train import run

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.05",
    "output.figures=false",
    "output.save_arrays=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
NEW_EXPERIMENTS = {
    "ablation_controllers": ("seed", "0,1,2"),
    "sensitivity_delta": ("bound.delta", "0.001,0.01,0.1,0.4"),
    "sensitivity_data": ("data.num_points", "100,400,900,2500"),
    "sensitivity_noise": ("data.noise_std", "0.001,0.01,0.1"),
    "sensitivity_alpha": ("safety.alpha", "0,100,400,1600"),
    "sensitivity_tpre": (
        "safety.windows",
        "[[0.0,0.5],[0.5,3.0]],[[0.0,1.0],[1.0,3.0]],[[0.0,1.5],[1.5,3.0]],[[0.0,2.0],[2.0,3.0]]",
    ),
    "sensitivity_kernel": ("kernel", "rbf,matern32,matern52,rq"),
}


def sweep(sweep_dir, *overrides, base=TINY, cwd=None, timeout=180):
    args = [sys.executable, "-m", "ptsf_torch.app.train", "-m", *base, *overrides]
    if sweep_dir is not None:
        args.append(f"hydra.sweep.dir={sweep_dir}")
    return subprocess.run(args, capture_output=True, text=True, env=ENV, cwd=cwd, timeout=timeout)


@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory):
    """Two jobs through the joblib launcher (loky subprocesses); job 1 fails validation."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    out = tmp_path_factory.mktemp("joblib")
    proc = sweep(out, "sim.dt=0.001,-1", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    return out, proc


def test_joblib_sweep_error_json_and_report(joblib_sweep):
    out, proc = joblib_sweep
    assert proc.returncode != 0, "a failing job must fail the sweep"
    assert (out / "0" / "metrics.json").is_file()
    err = json.loads((out / "1" / "error.json").read_text())
    assert err["error_type"] == "ConfigError" and "sim.dt" in err["message"]
    assert "sim.dt=-1" in err["overrides"] and "Traceback" in err["traceback"]
    saved = json.loads((out / "0" / "metrics.json").read_text())
    assert "sim.dt=0.001" in saved["job"]["overrides"]
    # parallel jobs share the terminal: each job's log lines name it
    log_lines = (out / "0" / "train.log").read_text().splitlines()
    assert log_lines and all("[job 0]" in line for line in log_lines if "ptsf_torch" in line)
    assert any("[job 0]" in line for line in log_lines)
    assert saved["job"]["config"]["sim"]["dt"] == 0.001

    result = write_report(out)
    rows = result["rows"]
    assert [r["job"] for r in rows] == ["0", "1"]
    assert [r["status"] for r in rows] == ["finished", "failed"]
    assert [r["sim.dt"] for r in rows] == [0.001, -1]
    assert rows[1]["error"].startswith("ConfigError: sim.dt")
    cols = result["columns"]
    assert cols[:3] == ["job", "status", "sim.dt"] and cols[-1] == "error"
    assert "runs" not in cols  # constant overrides are no columns
    for c in ("nominal", "ptsc", "ptsgpc", "oracle"):
        for m in ("ptsf_rate_w1", "ptsf_rate_w2", "min_h", "tracking_rmse", "qp_infeasible_steps"):
            assert f"{c}.{m}" in cols
    assert "gp.uniform_coverage" in cols
    assert rows[0]["ptsc.ptsf_rate_w1"] == saved["controllers"]["ptsc"]["ptsf_rate"][0]
    assert rows[0]["ptsc.min_h"] == min(saved["controllers"]["ptsc"]["min_h"])
    assert rows[0]["filtered_controllers"] == ["ptsc", "ptsgpc", "oracle"]
    for name in ("report.csv", "report.md", "report_sim.dt.png"):
        assert (out / name).is_file(), name
    csv_lines = (out / "report.csv").read_text().splitlines()
    assert len(csv_lines) == 3 and csv_lines[0].split(",")[:3] == ["job", "status", "sim.dt"]
    md = (out / "report.md").read_text()
    assert "| 1 | failed | -1 |" in md and "1 finished, 1 failed, 0 missing" in md


def test_rerun_skips_finished_and_retries_failed(joblib_sweep):
    out, _ = joblib_sweep
    metrics = out / "0" / "metrics.json"
    before = metrics.stat().st_mtime_ns
    # the same sweep again (basic launcher: the launcher is no part of the job's config)
    proc = sweep(out, "sim.dt=0.001,-1")
    assert proc.returncode != 0  # job 1 still fails
    assert metrics.stat().st_mtime_ns == before
    assert "skip_finished" in (out / "0" / "train.log").read_text()
    assert (out / "1" / "error.json").is_file()
    assert not (out / "0" / "metrics.previous.json").exists()


@pytest.mark.slow  # ~20-30 s on 2 busy cores (3 Python processes, 1 s polling)
def test_submitit_local_sweep_of_an_experiment(tmp_path):
    """sensitivity_alpha cut to two values through submitit_local, into the experiment's default
    sweep dir multirun/<experiment>/<time>/ (relative to the working directory)."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    base = [t for t in TINY if not t.startswith("+experiment")]
    proc = sweep(
        None,
        "+experiment=sensitivity_alpha",
        "safety.alpha=100,400",
        "hydra/launcher=submitit_local",
        base=base,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (out,) = (tmp_path / "multirun" / "sensitivity_alpha").iterdir()
    for job in ("0", "1"):
        saved = json.loads((out / job / "metrics.json").read_text())
        assert saved["experiment"] == "sensitivity_alpha"
    (out / "1" / "metrics.json").unlink()  # an unfinished job ...
    rows = collect(out)
    assert [(r["safety.alpha"], r["status"]) for r in rows] == [(100, "finished"), (400, "missing")]
    assert columns(rows)[:3] == ["job", "status", "safety.alpha"]
    write_report(out, metric="tracking_rmse")
    assert (out / "report_safety.alpha.png").is_file()


def test_collect_lists_jobs_that_never_started(tmp_path):
    """Jobs of multirun.yaml without a folder (e.g. a killed sweep) are rows with status=missing."""
    (tmp_path / "multirun.yaml").write_text(
        "hydra:\n  sweeper:\n    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper\n"
        "    params:\n      kernel: rbf,rq\n  overrides:\n    task: [runs=2, seed=1]\n"
    )
    rows = collect(tmp_path)
    assert [(r["job"], r["kernel"], r["status"]) for r in rows] == [
        ("0", "rbf", "missing"),
        ("1", "rq", "missing"),
    ]


@pytest.mark.parametrize("name", sorted(NEW_EXPERIMENTS))
def test_experiment_configs_compose(compose_cfg, name):
    cfg = compose_cfg([f"+experiment={name}", "runs=2"])
    assert cfg.experiment_name == name
    setup, specs = build_setup(cfg)
    assert set(specs) == {"nominal", "ptsc", "ptsgpc", "oracle"}
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        full = compose("config", [f"+experiment={name}"], return_hydra_config=True)
    key, values = NEW_EXPERIMENTS[name]
    assert dict(full.hydra.sweeper.params) == {key: values}
    assert full.hydra.sweep.dir.startswith(f"multirun/{name}/")
    # every swept value is a valid config
    first = values.split(",")[0] if key != "safety.windows" else "[[0.0,0.5],[0.5,3.0]]"
    build_setup(compose_cfg([f"+experiment={name}", "runs=2", f"{key}={first}"]))


def test_one_ci_job_of_a_sensitivity_experiment(compose_cfg, tmp_path):
    """One CI-sized job of sensitivity_delta (the sweep cut to one value) through the pipeline."""
    base = [t for t in TINY if not t.startswith("+experiment")]
    cfg = compose_cfg(["+experiment=sensitivity_delta", "bound.delta=0.1", *base])
    metrics = run(cfg, tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["experiment"] == "sensitivity_delta" and saved["controllers"]
    assert saved["gp"]["required_coverage"] == pytest.approx(1 - 2 * 0.1)
    gp = metrics["gp"]
    ratios = np.asarray(gp["uniform_ratio_per_run"])
    assert gp["uniform_coverage"] == float(np.mean(ratios <= 1)) == 1.0  # every run covered
