"""Job bookkeeping (issue 18): one run per folder, stale temporary files, one complete
metrics.json, skip_finished that sees code and library changes, the report's incomplete status."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import ptsf_torch.app.train as train
from ptsf_torch.app import jobs
from ptsf_torch.app.jobs import RunFolderBusy, RunFolderLock
from ptsf_torch.app.report import collect
from ptsf_torch.app.report import main as report_main

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.02",
    "output.figures=false",
    "output.save_arrays=false",
    "progress=false",
    "bound.test_points=20",
    "bound.check_resolution=21",
]


def _holder(folder: Path, seconds: float) -> subprocess.Popen:
    """A child process holding the folder's lock (prints 'held' once it does)."""
    code = textwrap.dedent(
        f"""
        import time, sys
        from ptsf_torch.app.jobs import RunFolderLock
        with RunFolderLock({str(folder)!r}):
            print("held", flush=True)
            time.sleep({seconds})
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_second_run_into_a_busy_folder_fails_at_once_with_the_holders_pid(tmp_path):
    """Before: two runs in one folder ended with metrics.json of one and .hydra/config.yaml of
    the other. Now the second run stops before Hydra writes anything into the folder."""
    out = tmp_path / "run"
    holder = _holder(out, 60)
    try:
        start = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "ptsf_torch.app.train", *TINY, f"hydra.run.dir={out}"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        elapsed = time.perf_counter() - start
    finally:
        holder.kill()
        holder.wait()
    assert proc.returncode != 0
    assert f"held by pid {holder.pid}" in proc.stderr, proc.stderr[-2000:]
    assert "hydra.run.dir: expected a folder no other run is writing into" in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [jobs.LOCK_NAME]  # no .hydra/, no log
    assert elapsed < 60  # at once, not after the holder


def test_lock_is_released_when_the_holder_dies(tmp_path):
    holder = _holder(tmp_path, 60)
    with pytest.raises(RunFolderBusy, match=f"pid {holder.pid}"):
        RunFolderLock(tmp_path).acquire()
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    with RunFolderLock(tmp_path):  # the kernel dropped the dead process's lock
        assert (tmp_path / jobs.LOCK_NAME).read_text().startswith(f"pid {os.getpid()} ")
    assert (tmp_path / jobs.LOCK_NAME).read_text() == ""


def test_a_forked_child_does_not_keep_the_lock(tmp_path):
    """A child forked while the lock is held (a worker of core.parallel) closes its copy of the
    lock's descriptor: when the holder dies, the folder is free at once although the child
    still runs (flock belongs to the open file description, which the child shared)."""
    code = textwrap.dedent(
        f"""
        import os, time
        from ptsf_torch.app.jobs import RunFolderLock
        with RunFolderLock({str(tmp_path)!r}):
            child = os.fork()
            if child == 0:
                time.sleep(30)
                os._exit(0)
            print(child, flush=True)
            os._exit(0)  # the holder dies; the child sleeps on
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    try:
        proc.wait(timeout=30)
        with RunFolderLock(tmp_path):  # not refused naming the dead holder's pid
            pass
    finally:
        os.kill(child, signal.SIGKILL)


def test_lock_is_reentrant_within_a_process(tmp_path):
    outer, inner = RunFolderLock(tmp_path), RunFolderLock(tmp_path / "." / "")
    with outer, inner:
        pass
    with outer:  # fully released after both exits
        pass


def test_stale_temporary_files_are_removed(tmp_path):
    """A SIGKILL during an atomic write leaves .<name>.*.tmp (51 MB for rollouts.npz)."""
    for name in (".rollouts.npz.ab12.tmp", ".metrics.json.x.tmp"):
        (tmp_path / name).write_bytes(b"x" * 10)
    (tmp_path / "metrics.json").write_text("{}")
    removed = jobs.clean_stale_temp_files(tmp_path)
    assert removed == [".metrics.json.x.tmp", ".rollouts.npz.ab12.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_metrics_json_is_written_once_and_complete(compose_cfg, tmp_path, monkeypatch):
    """Before: three writes per run, a kill after the first left a file without `job` that the
    report listed as finished."""
    import ptsf_torch.core.io as io
    import ptsf_torch.study.experiment as experiment
    import ptsf_torch.study.study as study_module

    writes = []
    real = io.atomic_write_json

    def counting(path, obj):
        writes.append(Path(path).name)
        return real(path, obj)

    monkeypatch.setattr(io, "atomic_write_json", counting)
    monkeypatch.setattr(experiment, "atomic_write_json", counting, raising=False)
    monkeypatch.setattr(study_module, "atomic_write_json", counting)
    cfg = compose_cfg(TINY)
    job = jobs.job_record(cfg, TINY)
    train.run(cfg, tmp_path, job=job)
    assert writes.count("metrics.json") == 1
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["complete"] is True and saved["job"]["config"] == job["config"]
    assert list(saved)[-1] == "complete"  # the marker is the record's last key


def _finished(tmp_path: Path, job: dict, **extra) -> None:
    (tmp_path / "metrics.json").write_text(
        json.dumps({"controllers": {}, "job": job, "complete": True, **extra})
    )


def test_skip_finished_sees_code_and_library_changes(compose_cfg, tmp_path, caplog):
    cfg = compose_cfg(TINY)
    job = jobs.job_record(cfg, TINY)
    _finished(tmp_path, job)
    assert jobs.is_finished(cfg, tmp_path, job)
    for key, value in (("code_hash", "0" * 16), ("git_revision", "abc"), ("version", "0.0")):
        old = json.loads(json.dumps(job))
        old["provenance"][key] = value
        _finished(tmp_path, old)
        with caplog.at_level(logging.INFO, logger="ptsf_torch"):
            caplog.clear()
            assert not jobs.is_finished(cfg, tmp_path, job)
        assert f"changed: {key} {value} -> {job['provenance'][key]}" in caplog.text
    old = json.loads(json.dumps(job))
    old["provenance"]["libraries"]["torch"] = "1.0.0"
    _finished(tmp_path, old)
    with caplog.at_level(logging.INFO, logger="ptsf_torch"):
        caplog.clear()
        assert not jobs.is_finished(cfg, tmp_path, job)
    assert "torch 1.0.0 -> " in caplog.text


@pytest.mark.parametrize("marker", [{}, {"complete": False}, {"complete": "true"}])
def test_skip_finished_ignores_an_incomplete_record(compose_cfg, tmp_path, caplog, marker):
    """Only ``"complete": true`` is finished; before, a record with the job but without the
    marker was skipped as finished."""
    cfg = compose_cfg(TINY)
    job = jobs.job_record(cfg, TINY)
    _finished(tmp_path, job)
    assert jobs.is_finished(cfg, tmp_path, job)
    (tmp_path / "metrics.json").write_text(json.dumps({"controllers": {}, "job": job, **marker}))
    with caplog.at_level(logging.INFO, logger="ptsf_torch"):
        assert not jobs.is_finished(cfg, tmp_path, job)
    assert "changed: incomplete" in caplog.text
    (tmp_path / "metrics.json").write_text(json.dumps({"controllers": {}}))
    assert not jobs.is_finished(cfg, tmp_path, job)


def test_code_hash_changes_with_the_code(tmp_path, monkeypatch):
    before = jobs.code_hash()
    assert len(before) == 16 and before == jobs.code_hash()
    jobs.code_hash.cache_clear()
    fake = tmp_path / "ptsf_torch"
    fake.mkdir()
    (fake / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(jobs, "__file__", str(fake / "jobs.py"))
    first = jobs.code_hash()
    jobs.code_hash.cache_clear()
    (fake / "a.py").write_text("x = 2\n")
    assert jobs.code_hash() != first
    jobs.code_hash.cache_clear()


def test_report_lists_an_incomplete_record_as_incomplete(tmp_path):
    for job, record in (("0", {"complete": True}), ("1", {})):
        (tmp_path / job / ".hydra").mkdir(parents=True)
        (tmp_path / job / ".hydra" / "overrides.yaml").write_text(f"- seed={job}\n")
        (tmp_path / job / "metrics.json").write_text(json.dumps({"controllers": {}, **record}))
    rows = collect(tmp_path)
    assert [(r["job"], r["status"]) for r in rows] == [("0", "finished"), ("1", "incomplete")]


def test_report_into_an_unwritable_folder_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "0").mkdir()
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as info:
        report_main([str(tmp_path), "--no-plots", "--out", str(blocker / "sub")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--out: expected a folder the report can be written into" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_atomic_writes_get_the_users_umask(tmp_path, mask):
    """Before: mkstemp's 0600 hid metrics.json, rollouts.npz and gp.pt from collaborators."""
    import numpy as np
    import torch

    from ptsf_torch.core.io import atomic_savez, atomic_torch_save, atomic_write_json

    old = os.umask(mask)
    try:
        paths = [
            atomic_write_json(tmp_path / "m.json", {"a": 1}),
            atomic_savez(tmp_path / "r.npz", x=np.zeros(2)),
            atomic_torch_save({"t": torch.zeros(1)}, tmp_path / "g.pt"),
        ]
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
    finally:
        os.umask(old)
    for path in paths:
        assert path.stat().st_mode & 0o777 == 0o666 & ~mask == plain.stat().st_mode & 0o777


def test_report_prints_a_compact_table(tmp_path, capsys):
    """Before: report printed a 26-column markdown table to the terminal."""
    for job, alpha, rates in (("0", 100, [1.0, 0.5]), ("1", 400, [1.0, 1.0])):
        (tmp_path / job / ".hydra").mkdir(parents=True)
        (tmp_path / job / ".hydra" / "overrides.yaml").write_text(f"- safety.alpha={alpha}\n")
        c = {"ptsf_rate": rates, "ptsf_rate_strict": rates, "min_h": [0.1], "tracking_rmse": 1.0}
        record = {"controllers": {"ptsgpc": c}, "complete": True}
        (tmp_path / job / "metrics.json").write_text(json.dumps(record))
    assert report_main([str(tmp_path), "--no-plots"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["job", "status", "safety.alpha", "ptsgpc", "rate_strict"]
    assert out[2].split() == ["0", "finished", "100", "1.00/0.50"]
    assert out[3].split() == ["1", "finished", "400", "1.00/1.00"]
    assert out[4] == "2 jobs: 2 finished, 0 failed, 0 missing, 0 incomplete"
    assert max(len(line) for line in out[:4]) < 80


def test_a_hydra_run_logs_its_summary_and_config_errors_in_one_line(tmp_path):
    """Before: the summary table was printed but not logged (train.log started with matplotlib's
    font-cache message), and a bad override printed its message inside a 15-line traceback."""
    out = tmp_path / "ok"
    cmd = [sys.executable, "-m", "ptsf_torch.app.train", *TINY]
    proc = subprocess.run([*cmd, f"hydra.run.dir={out}"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    log_text = (out / "train.log").read_text()
    assert "summary\ncontroller" in log_text and "tol/strict/cert" in log_text
    bad = subprocess.run(
        [*cmd, "sim.dt=-1", f"hydra.run.dir={tmp_path / 'bad'}"], capture_output=True, text=True
    )
    assert bad.returncode == 1
    both = bad.stdout + bad.stderr  # once: the job's log line (console and train.log)
    assert both.count("ConfigError: sim.dt: expected a finite number > 0 (got -1)") == 1
    assert "Traceback" not in both and "HYDRA_FULL_ERROR" not in both
    assert "sim.dt" in (tmp_path / "bad" / "train.log").read_text()


def test_a_sweep_prints_a_job_config_error_once(tmp_path):
    """Before: the job's log line, then Hydra's repeat of the first failure with its
    HYDRA_FULL_ERROR footer. Both jobs still run, fail (error.json) and the sweep exits 1."""
    cmd = [sys.executable, "-m", "ptsf_torch.app.train", "-m", *TINY, "sim.dt=-1,-2"]
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.run(
        [*cmd, f"hydra.sweep.dir={tmp_path / 'sweep'}"], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 1, proc.stderr[-2000:]
    both = proc.stdout + proc.stderr
    for value in ("-1", "-2"):
        message = f"ConfigError: sim.dt: expected a finite number > 0 (got {value})"
        assert both.count(message) == 1, both[-3000:]
    assert "HYDRA_FULL_ERROR" not in both and "Traceback" not in both
    assert proc.stderr.count("Error executing job with overrides") == 1  # names the job
    for job in ("0", "1"):
        err = json.loads((tmp_path / "sweep" / job / "error.json").read_text())
        assert err["error_type"] == "ConfigError"
    # HYDRA_FULL_ERROR=1 keeps Hydra's full traceback of the first failure
    full = subprocess.run(
        [*cmd, f"hydra.sweep.dir={tmp_path / 'full'}"],
        capture_output=True,
        text=True,
        env={**env, "HYDRA_FULL_ERROR": "1"},
    )
    assert full.returncode == 1
    assert "Traceback" in full.stderr and "StudyError: ConfigError: sim.dt" in full.stderr


def test_sweep_error_callback_leaves_other_failures_alone(tmp_path, monkeypatch):
    """Only a logged library error of a job run in the sweep's own process, under the basic
    sweeper, becomes SystemExit(1); a bug, a job in a launcher's worker process and another
    sweeper keep their exception."""
    from hydra.core.utils import JobReturn, JobStatus
    from omegaconf import OmegaConf

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    job_dir = tmp_path / "0"

    def ended(callback, *, logged=True, sweeper=jobs._BASIC_SWEEPER, error=None):
        cfg = OmegaConf.create(
            {"hydra": {"runtime": {"output_dir": str(job_dir)}, "sweeper": {"_target_": sweeper}}}
        )
        ret = JobReturn()
        ret.status, ret.return_value = JobStatus.FAILED, error or train.StudyError("x")
        monkeypatch.setattr(jobs, "_LOGGED_FAILURES", {job_dir} if logged else set())
        callback.on_job_end(cfg, ret)
        return ret._return_value

    callback = jobs.SweepErrorCallback()
    callback.on_multirun_start(None)
    assert isinstance(ended(callback), SystemExit) and ended(callback).code == 1
    assert isinstance(ended(callback, logged=False), train.StudyError)  # e.g. a bug
    assert isinstance(ended(callback, sweeper="hydra_plugins.optuna.Sweeper"), train.StudyError)
    worker = jobs.SweepErrorCallback()
    worker._sweep_pid = os.getpid() + 1  # the callback as pickled into a launcher's worker
    assert isinstance(ended(worker), train.StudyError)
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
    assert isinstance(ended(callback), train.StudyError)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_second_sweep_into_a_running_sweep_changes_nothing(tmp_path):
    """Before: the second sweep was refused only at its first job's start, after Hydra had
    rewritten the running sweep's multirun.yaml and that job's .hydra/ (metrics of alpha 100,
    a config saying 300). Now the sweep folder is locked in on_multirun_start, before Hydra
    writes anything. The running sweep is stood in for by a process holding the sweep folder's
    lock (as its parent does) and its job 0's (as that job does)."""
    sweep = tmp_path / "sweep"
    hydra_dir = sweep / "0" / ".hydra"
    hydra_dir.mkdir(parents=True)
    (sweep / "multirun.yaml").write_text("safety:\n  alpha: 100\n")
    (hydra_dir / "config.yaml").write_text("safety:\n  alpha: 100\nsim:\n  horizon: 1.0\n")
    (hydra_dir / "overrides.yaml").write_text("- safety.alpha=100\n")
    (sweep / "0" / "train.log").write_text("running\n")
    code = textwrap.dedent(
        f"""
        import time
        from ptsf_torch.app.jobs import RunFolderLock
        with RunFolderLock({str(sweep)!r}), RunFolderLock({str(sweep / "0")!r}):
            print("held", flush=True)
            time.sleep(60)
        """
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _snapshot(sweep)
        proc = subprocess.run(
            [sys.executable, "-m", "ptsf_torch.app.train", "-m", *TINY, "safety.alpha=300"]
            + ["sim.horizon=0.2", f"hydra.sweep.dir={sweep}"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        after = _snapshot(sweep)
    finally:
        holder.kill()
        holder.wait()
    assert proc.returncode != 0
    assert f"held by pid {holder.pid}" in proc.stderr, proc.stderr[-2000:]
    assert "hydra.sweep.dir: expected a folder no other run is writing into" in proc.stderr
    assert sorted(after) == sorted(before)
    for name, content in before.items():
        assert after[name] == content, name


def _busy_elsewhere(folder: Path) -> bool:
    """Whether another process finds ``folder`` locked."""
    code = textwrap.dedent(
        f"""
        from ptsf_torch.app.jobs import RunFolderBusy, RunFolderLock
        try:
            RunFolderLock({str(folder)!r}).acquire()
            print("free")
        except RunFolderBusy:
            print("busy")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return out.stdout.strip() == "busy"


def test_a_job_that_cannot_take_its_folder_keeps_the_sweep_locked(tmp_path):
    """A job whose folder is busy fails in on_job_start; its on_job_end must not release the
    lock of the sweep, which goes on with its next jobs (basic launcher: one process)."""
    from omegaconf import OmegaConf

    sweep = tmp_path / "sweep"
    cfg = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    job0 = OmegaConf.create({"hydra": {"runtime": {"output_dir": str(sweep / "0")}}})
    callback = jobs.RunFolderLockCallback()
    callback.on_multirun_start(config=cfg)
    holder = _holder(sweep / "0", 60)
    try:
        with pytest.raises(RunFolderBusy):
            callback.on_job_start(config=job0)
        callback.on_job_end(config=job0)
        assert _busy_elsewhere(sweep)
    finally:
        holder.kill()
        holder.wait()
    callback.on_multirun_end(config=cfg)
    assert not _busy_elsewhere(sweep)


def test_a_forked_child_cannot_take_the_lock_its_parent_holds(tmp_path):
    """A child forked while the lock is held does not inherit it: its own attempt to take the
    folder is refused naming the parent, not counted as a re-entry of a lock it does not
    hold (exit codes: 0 refused naming the parent, 1 taken, 2 refused otherwise)."""
    code = textwrap.dedent(
        f"""
        import os
        from ptsf_torch.app.jobs import RunFolderBusy, RunFolderLock
        with RunFolderLock({str(tmp_path)!r}):
            child = os.fork()
            if child == 0:
                try:
                    RunFolderLock({str(tmp_path)!r}).acquire()
                    os._exit(1)
                except RunFolderBusy as err:
                    os._exit(0 if f"pid {{os.getppid()}}" in str(err) else 2)
            print(os.waitstatus_to_exitcode(os.waitpid(child, 0)[1]), flush=True)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "0", proc.stdout + proc.stderr[-2000:]
