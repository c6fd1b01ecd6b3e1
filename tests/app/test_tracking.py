"""The TensorBoard callback (ptsf_torch/app/tracking.py): a tiny real run with
``hydra/callbacks=tensorboard`` writes an event file whose scalars, read back with TensorBoard's
EventAccumulator, are metrics.json's values; incomplete or failed jobs log nothing; figures
become images; a missing ``tensorboard`` names the extra. ~15 s (one subprocess run)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from ptsf_torch.app.config import config_dir
from ptsf_torch.app.tracking import (
    LOGGED_MARK,
    TensorBoardCallback,
    TrackingUnavailable,
    hyperparameters,
    scalars,
)

pytest.importorskip("tensorboard")
from tensorboard.backend.event_processing.event_accumulator import (  # noqa: E402
    EventAccumulator,
)

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.1",
    "data.num_points=49",
    "output.figures=false",
    "progress=false",
]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _events(run_dir: Path) -> EventAccumulator:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def _event_files(folder: Path) -> list[Path]:
    return sorted(folder.rglob("events.out.tfevents.*"))


@pytest.fixture(scope="module")
def tracked_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tracked") / "run"
    args = [sys.executable, "-m", "ptsf_torch.train", *TINY, f"hydra.run.dir={out}"]
    proc = subprocess.run(
        [*args, "hydra/callbacks=tensorboard"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_run_logs_metrics_json_scalars(tracked_run):
    metrics = json.loads((tracked_run / "metrics.json").read_text())
    run_dir = tracked_run / "tensorboard" / tracked_run.name
    assert len(_event_files(tracked_run / "tensorboard")) == 1
    acc = _events(run_dir)
    tags = set(acc.Tags()["scalars"])
    expected = {
        "ptsgpc/ptsf_rate_w1": metrics["controllers"]["ptsgpc"]["ptsf_rate"][0],
        "ptsgpc/ptsf_rate_strict_w1": metrics["controllers"]["ptsgpc"]["ptsf_rate_strict"][0],
        "ptsc/min_h": min(metrics["controllers"]["ptsc"]["min_h"]),
        "oracle/tracking_rmse": metrics["controllers"]["oracle"]["tracking_rmse"],
        "nominal/max_abs_u": metrics["controllers"]["nominal"]["max_abs_u"],
        "ptsgpc/qp_infeasible_steps": metrics["controllers"]["ptsgpc"]["qp_infeasible_steps"],
        "gp/uniform_coverage": metrics["gp"]["uniform_coverage"],
        "gp/pointwise_coverage": metrics["gp"]["pointwise_coverage"],
        "gp/test_rmse_2": metrics["gp"]["test_rmse"][1],
        "timings_s/total": metrics["timings_s"]["total"],
    }
    assert set(expected) <= tags
    assert tags == set(scalars(metrics))
    # the window the 0.1 s horizon does not reach (null) is no scalar
    assert "ptsgpc/ptsf_rate_w2" not in tags
    for tag, value in {**scalars(metrics), **expected}.items():
        (event,) = acc.Scalars(tag)
        assert event.step == 0
        assert event.value == pytest.approx(np.float32(value), rel=1e-6, abs=0), tag


def test_run_logs_the_overrides_as_hparams(tracked_run):
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.plugins.hparams import plugin_data_pb2

    (events,) = _event_files(tracked_run / "tensorboard")
    hparams = {}
    for event in LegacyEventFileLoader(str(events)).Load():
        for value in event.summary.value:
            if value.metadata.plugin_data.plugin_name == "hparams":
                data = plugin_data_pb2.HParamsPluginData.FromString(
                    value.metadata.plugin_data.content
                )
                if data.HasField("session_start_info"):
                    hparams = dict(data.session_start_info.hparams)
    assert hparams["experiment"].string_value == "two_link"
    assert hparams["runs"].number_value == 2
    assert hparams["sim.horizon"].number_value == pytest.approx(0.1)
    assert hparams["output.figures"].bool_value is False


@pytest.mark.parametrize(
    "override",
    [
        "hydra/callbacks=tensorboard",
        "+hydra.callbacks.tensorboard._target_=ptsf_torch.app.tracking.TensorBoardCallback",
    ],
)
def test_both_spellings_keep_the_run_folder_lock(override):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[override], return_hydra_config=True)
    callbacks = OmegaConf.to_container(cfg.hydra.callbacks)
    assert callbacks["tensorboard"]["_target_"] == "ptsf_torch.app.tracking.TensorBoardCallback"
    assert callbacks["run_folder_lock"]["_target_"] == "ptsf_torch.app.jobs.RunFolderLockCallback"
    assert callbacks["sweep_errors"]["_target_"] == "ptsf_torch.app.jobs.SweepErrorCallback"


def _job_folder(tmp_path: Path, tracked_run: Path, **changes) -> Path:
    job = tmp_path / "job"
    job.mkdir()
    metrics = json.loads((tracked_run / "metrics.json").read_text())
    metrics.update(changes)
    (job / "metrics.json").write_text(json.dumps(metrics))
    return job


@pytest.mark.parametrize("marker", [False, None, "true"])
def test_incomplete_metrics_json_logs_nothing(tmp_path, tracked_run, marker):
    job = _job_folder(tmp_path, tracked_run, complete=marker)
    assert TensorBoardCallback().log_job(job, tmp_path / "tb", "job") is None
    assert not (tmp_path / "tb").exists()


def test_missing_or_broken_metrics_json_logs_nothing(tmp_path):
    (tmp_path / "job").mkdir()
    assert TensorBoardCallback().log_job(tmp_path / "job", tmp_path / "tb", "job") is None
    (tmp_path / "job" / "metrics.json").write_text('{"complete": tr')
    assert TensorBoardCallback().log_job(tmp_path / "job", tmp_path / "tb", "job") is None
    assert not (tmp_path / "tb").exists()


def test_unchanged_metrics_are_not_logged_twice(tmp_path, tracked_run):
    """A job skipped by skip_finished ends again with the same metrics.json."""
    job = _job_folder(tmp_path, tracked_run)
    callback = TensorBoardCallback()
    assert callback.log_job(job, tmp_path / "tb", "job") == tmp_path / "tb" / "job"
    assert (tmp_path / "tb" / "job" / LOGGED_MARK).is_file()
    assert callback.log_job(job, tmp_path / "tb", "job") is None
    assert len(_event_files(tmp_path / "tb")) == 1
    (job / "metrics.json").write_text((job / "metrics.json").read_text() + "\n")
    assert callback.log_job(job, tmp_path / "tb", "job") is not None


def test_figures_become_images(tmp_path, tracked_run):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    job = _job_folder(tmp_path, tracked_run)
    fig, ax = plt.subplots(figsize=(2, 1.5), dpi=50)
    ax.plot([0, 1], [1, 0])
    fig.savefig(job / "min_h.png")
    plt.close(fig)
    (job / "broken.png").write_bytes(b"not a png")
    run_dir = TensorBoardCallback().log_job(job, tmp_path / "tb", "job")
    acc = _events(run_dir)
    assert acc.Tags()["images"] == ["figures/min_h"]
    (image,) = acc.Images("figures/min_h")
    assert (image.width, image.height) == (100, 75)
    assert image.encoded_image_string == (job / "min_h.png").read_bytes()
    no_images = TensorBoardCallback(images=False).log_job(job, tmp_path / "tb2", "job")
    assert _events(no_images).Tags()["images"] == []


def _config(mode: str, job_dir: Path, sweep_dir: Path | None = None):
    from hydra.types import RunMode

    hydra = {"mode": RunMode[mode], "runtime": {"output_dir": str(job_dir)}}
    hydra["sweep"] = {"dir": None if sweep_dir is None else str(sweep_dir)}
    return OmegaConf.create({"hydra": hydra})


def test_sweep_jobs_are_runs_under_the_sweep_folder(tmp_path, tracked_run):
    from hydra.core.utils import JobReturn, JobStatus

    sweep = tmp_path / "sweep"
    for num in ("0", "1"):
        shutil.copytree(tracked_run, sweep / num, ignore=shutil.ignore_patterns("tensorboard"))
        done = JobReturn()
        done.status = JobStatus.COMPLETED
        TensorBoardCallback().on_job_end(_config("MULTIRUN", sweep / num, sweep), done)
    assert [p.parent.name for p in _event_files(sweep / "tensorboard")] == ["0", "1"]
    failed = JobReturn()
    failed.status = JobStatus.FAILED
    shutil.copytree(tracked_run, sweep / "2", ignore=shutil.ignore_patterns("tensorboard"))
    TensorBoardCallback().on_job_end(_config("MULTIRUN", sweep / "2", sweep), failed)
    assert not (sweep / "tensorboard" / "2").exists()
    # a single run with a chosen log_dir: the run is named by its folder
    TensorBoardCallback(log_dir=str(tmp_path / "tb")).on_job_end(_config("RUN", sweep / "1"), done)
    assert (tmp_path / "tb" / "1" / LOGGED_MARK).is_file()


def test_hyperparameters_parse_the_overrides():
    got = hyperparameters(["+experiment=two_link", "runs=2", "dt=1e-3", "a.b=true", "~c=x"])
    assert got == {"experiment": "two_link", "runs": 2, "dt": 1e-3, "a.b": True, "c": "x"}


def test_missing_tensorboard_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(TrackingUnavailable, match=r'pip install "ptsf_torch\[tracking\]"') as err:
        TensorBoardCallback()
    assert str(err.value).startswith("TensorBoardCallback: expected the tensorboard package")
    monkeypatch.setitem(sys.modules, "tensorboard.compat.proto.summary_pb2", None)
    with pytest.raises(ImportError, match="tensorboard"):
        TensorBoardCallback()
