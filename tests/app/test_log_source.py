"""``data.source: logs``: the config keys, their checks before any work, and a tiny train run
on a simulated two-link log (ptsf_torch.testing.logs) with metrics.json ``data_source``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ptsf_torch.app.compose import build_setup
from ptsf_torch.app.train import run
from ptsf_torch.core.exceptions import ArtifactError, ConfigError, ValueRangeError
from ptsf_torch.learning.logs import write_log
from ptsf_torch.testing.logs import two_link_log

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.1",
    "progress=false",
    "output.figures=false",
    "output.save_arrays=false",
    "bound.test_points=50",
    "bound.check_resolution=21",
    "uncertainty.offset_width=0",
]


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    """A folder with one simulated, noisy log (3 segments x 1 s at 500 Hz)."""
    folder = tmp_path_factory.mktemp("logs")
    log = two_link_log(segments=3, seconds=1.0, noise_q=1e-4, noise_dq=1e-3, seed=2)
    write_log(folder / "arm.npz", log)
    return folder


def test_a_tiny_train_run_learns_from_logs(compose_cfg, log_dir, tmp_path):
    cfg = compose_cfg([*TINY, "data.source=logs", f"data.path={log_dir}", "data.num_points=200",
                       "data.noise_std=null"])  # fmt: skip
    metrics = run(cfg, tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    src = saved["data_source"]
    assert src == metrics["data_source"] and src["kind"] == "logs"
    assert (
        src["files"][0]["path"] == str(log_dir / "arm.npz") and len(src["files"][0]["sha256"]) == 64
    )
    assert src["selection"] == {"method": "random", "seed": src["selection"]["seed"], "points": 200,
                                "pool": 3 * (500 - 30)}  # fmt: skip
    assert (
        src["noise_std_from"] == "estimated" and src["noise_std_used"] == src["noise_std_estimated"]
    )
    np.testing.assert_allclose(src["noise_std_estimated"], 1e-3 * 0.0504 * 500, rtol=0.2)
    for section in ("controllers", "gp", "windows"):
        assert "data_source" not in saved[section]
    assert saved["gp"]["uniform_coverage"] > 0.9 and saved["controllers"]["oracle"]["ptsf_rate"]


def test_skip_finished_reruns_a_job_whose_log_files_changed(compose_cfg, tmp_path):
    from ptsf_torch.app.jobs import is_finished, job_record
    from ptsf_torch.core.integrity import file_sha256

    log = write_log(tmp_path / "arm.npz", two_link_log(segments=1, seconds=0.2))
    cfg = compose_cfg([*TINY, "data.source=logs", f"data.path={log}"])
    job = job_record(cfg, [])
    source = {"files": [{"path": str(log), "sha256": file_sha256(log), "samples": 100}]}
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text(
        json.dumps({"job": job, "complete": True, "data_source": source})
    )
    assert is_finished(cfg, out, job)
    write_log(log, two_link_log(segments=1, seconds=0.2, seed=1))  # same path, other data
    assert not is_finished(cfg, out, job)


def test_a_relative_path_is_taken_from_the_launch_folder(compose_cfg, log_dir, monkeypatch):
    monkeypatch.chdir(log_dir.parent)
    cfg = compose_cfg([*TINY, "data.source=logs", f"data.path=[{log_dir.name}/arm.npz]"])
    build_setup(cfg)  # reads and validates the log: found from the launch folder
    monkeypatch.chdir(log_dir)
    with pytest.raises(ArtifactError, match=r"^data\.path: expected an existing log file"):
        build_setup(cfg)


def test_function_source_needs_no_log_keys(compose_cfg, log_dir):
    with pytest.raises(ConfigError, match=r"^data\.path: expected null unless data\.source=logs"):
        build_setup(compose_cfg([*TINY, f"data.path={log_dir}"]))
    with pytest.raises(
        ConfigError, match=r"^data\.noise_std: expected a number >= 0 .*data\.source=function"
    ):
        build_setup(compose_cfg([*TINY, "data.noise_std=null"]))


@pytest.mark.parametrize(
    ("override", "error", "message"),
    [
        ("data.source=log", ConfigError, r"^data\.source: expected one of \['function', 'logs'\]"),
        (
            "data.acceleration.window=4",
            ValueRangeError,
            r"^data\.acceleration\.window: expected an odd integer",
        ),
        (
            "data.acceleration.window=1",
            ConfigError,
            r"^data\.acceleration\.window: expected an integer >= 3",
        ),
        (
            "data.acceleration.order=40",
            ValueRangeError,
            r"^data\.acceleration\.order: expected an integer in \[1, window",
        ),
        (
            "data.acceleration.gap_factor=1",
            ConfigError,
            r"^data\.acceleration\.gap_factor: expected a finite number > 1",
        ),
        (
            "data.acceleration.method=butter",
            ConfigError,
            r"^data\.acceleration\.method: expected one of \['savgol'\]",
        ),
        ("data.selection=grid", ConfigError, r"^data\.selection: expected one of"),
        (
            "uncertainty.offset_width=15",
            ConfigError,
            r"^uncertainty\.offset_width: expected 0 with data\.source=logs",
        ),
        (
            "data.acceleration.window=1001",
            ValueRangeError,
            r"^data\.acceleration\.window: expected at most the samples",
        ),
    ],
)
def test_bad_log_settings_are_refused_before_any_work(
    compose_cfg, log_dir, override, error, message
):
    cfg = compose_cfg([*TINY, "data.source=logs", f"data.path={log_dir}", override])
    with pytest.raises(error, match=message):
        build_setup(cfg)


def test_logs_source_needs_a_path(compose_cfg):
    with pytest.raises(ConfigError, match=r"^data\.path: expected a log file \(\.npz / \.csv\)"):
        build_setup(compose_cfg([*TINY, "data.source=logs"]))


def test_sgpr_with_logs_needs_the_random_selection(compose_cfg, log_dir):
    logs = [*TINY, "data.source=logs", f"data.path={log_dir}", "gp.model=sgpr"]
    logs += ["data.num_points=1200", "gp.calibration_points=200", "gp.inducing_points=64"]
    build_setup(compose_cfg([*logs, "data.selection=random"]))  # data.sampling=grid: not used
    with pytest.raises(ConfigError, match=r"^data\.selection: expected random with gp\.model=sgpr"):
        build_setup(compose_cfg([*logs, "data.selection=farthest"]))
