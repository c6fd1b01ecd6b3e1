"""A job ended by SIGTERM (app.signals, train.main): its forked workers stopped, its folder lock
released, no partial metrics.json, error.json written, exit status 143. Each case runs in a
child process with a hard timeout, so that a regression fails instead of hanging the suite."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ptsf_torch.app.jobs import RunFolderBusy, RunFolderLock


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def _processes_naming(text: str) -> list[int]:
    """Live processes whose command line contains ``text`` (a job's forked workers share its
    command line, and with it its unique run folder)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmdline and _alive(int(entry.name)):
                out.append(int(entry.name))
    return out


def _workers(pid: int, text: str) -> list[int]:
    """The forked children of ``pid`` (their command line contains ``text``, as the parent's)."""
    return [p for p in _processes_naming(text) if _ppid(p) == pid]


def _ppid(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _kill_all(pids) -> None:
    for pid in pids:  # (a failing run's orphans)
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")

#: a job scope whose map is pending while this process does other work (sleeps): SIGTERM must
#: stop the workers itself (stop_all), before the lock is released; argv: the folder
_SCOPE = """
    import json, os, signal, sys, time
    from pathlib import Path
    # Python's own Ctrl-C handler, as in a terminal (a background job of a non-interactive shell,
    # e.g. a CI runner's, inherits SIGINT ignored and would never see the signal)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from ptsf_torch.app.jobs import RunFolderLock
    from ptsf_torch.app.signals import JobTerminated, exit_status, stop_on_signals
    from ptsf_torch.core.parallel import map_forked

    folder = Path(sys.argv[1])

    def task(x):
        (folder / f"worker.{os.getpid()}").touch()
        time.sleep(60)

    workers = []
    try:
        with RunFolderLock(folder / "run"), stop_on_signals():
            pending = map_forked(task, [0, 1], 2)
            while len(workers) < 2:
                workers = [int(p.name[7:]) for p in folder.glob("worker.*")]
                time.sleep(0.02)
            print("ready", flush=True)
            time.sleep(60)  # not iterating: the ForkedMap's own cleanup does not run
    except (JobTerminated, KeyboardInterrupt) as err:
        alive = [pid for pid in workers if Path(f"/proc/{pid}").exists()]
        print(json.dumps({"error": repr(err), "alive": alive}), flush=True)
        sys.exit(exit_status(err) if isinstance(err, JobTerminated) else 130)
"""


@pytest.mark.parametrize(
    ("sig", "error"),
    [
        (signal.SIGTERM, "JobTerminated('terminated by SIGTERM (signal 15)')"),
        (signal.SIGINT, "KeyboardInterrupt()"),  # Ctrl-C: to the whole process group
    ],
)
def test_a_signal_in_a_job_scope_stops_its_workers_before_the_lock_is_released(
    tmp_path, sig, error
):
    """SIGTERM raises JobTerminated (exit status 143 by exit_status), Ctrl-C KeyboardInterrupt
    (the workers, which got it too, ignore it): either way the scope stops the workers of a map
    whose results nobody is taking (stop_all) before the lock is released."""
    proc = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(_SCOPE), str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal job has
    )
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        os.killpg(proc.pid, sig) if sig == signal.SIGINT else proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=15)
    finally:
        proc.kill()
        _kill_all(int(p.name[7:]) for p in tmp_path.glob("worker.*"))
    assert proc.returncode == 128 + sig, stderr
    out = json.loads(stdout.strip().splitlines()[-1])
    assert out == {"error": error, "alive": []}
    with RunFolderLock(tmp_path / "run"):
        pass


TRAIN = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.3",
    "data.num_points=49",
    "output.figures=false",
    "progress=false",
    "sim.workers=2",
    "bound.check_resolution=21",  # one chunk, checked here: the first workers simulate
]


def test_a_training_job_stopped_by_sigterm_leaves_no_worker_no_lock_and_no_metrics(tmp_path):
    """``python -m ptsf_torch.train`` SIGTERMed while its forked workers simulate: it exits within seconds with status 143, no process of it is left, the folder
    is free, metrics.json was never written and error.json names the signal."""
    out, log = tmp_path / "run", tmp_path / "stderr.txt"
    with open(log, "w") as stderr_file:  # (a file: a pipe would wait for orphans to close it)
        proc = subprocess.Popen(
            [sys.executable, "-m", "ptsf_torch.train", *TRAIN, f"hydra.run.dir={out}"],
            stdout=subprocess.DEVNULL,
            stderr=stderr_file,
        )
    try:
        deadline = time.monotonic() + 240
        while len(_workers(proc.pid, str(out))) < 2 and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()[-3000:]
            time.sleep(0.05)
        workers = _workers(proc.pid, str(out))
        assert len(workers) >= 2, "no worker processes appeared"
        proc.send_signal(signal.SIGTERM)
        start = time.monotonic()
        proc.wait(timeout=30)
        seconds = time.monotonic() - start
        left = [pid for pid in _processes_naming(str(out)) if pid != proc.pid]
    finally:
        proc.kill()
        proc.wait()
        _kill_all(_processes_naming(str(out)))
    stderr = log.read_text()
    assert left == [] and not any(_alive(pid) for pid in workers), f"left running: {left}"
    try:  # a re-run into the folder is not refused
        RunFolderLock(out).acquire()
    except RunFolderBusy as err:
        pytest.fail(f"the folder stayed locked: {err}")
    RunFolderLock(out).release()
    assert not (out / "metrics.json").exists()
    assert not list(out.glob(".*.tmp"))
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    assert seconds < 20.0
    error = json.loads((out / "error.json").read_text())
    assert error["error_type"] == "JobTerminated" and "SIGTERM" in error["message"]


def test_a_second_sigterm_while_unwinding_is_ignored_and_the_handler_is_restored():
    """In the main thread: the first SIGTERM raises JobTerminated, a second one while the job
    unwinds does not interrupt the unwinding, and leaving the scope restores the handler that
    was installed before it."""
    from ptsf_torch.app.signals import JobTerminated, stop_on_signals

    seen = []
    before = signal.signal(signal.SIGTERM, lambda signum, frame: seen.append(signum))
    previous = signal.getsignal(signal.SIGTERM)
    try:
        unwound = False
        with pytest.raises(JobTerminated), stop_on_signals():
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)  # ended by the handler's JobTerminated
            except JobTerminated:
                os.kill(os.getpid(), signal.SIGTERM)  # while unwinding: ignored
                time.sleep(0.05)
                unwound = True
                raise
        assert unwound
        assert signal.getsignal(signal.SIGTERM) is previous
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert seen == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, before)


@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm"])
def test_a_training_job_stopped_by_ctrl_c_or_sigterm_writes_error_json(
    compose_cfg, tmp_path, monkeypatch, stop
):
    """train.main in this process (its Hydra context faked, the study replaced by an
    interruption): Ctrl-C and SIGTERM are recorded in error.json like an error, so the job
    counts as failed; KeyboardInterrupt propagates, SIGTERM exits with status 143."""
    from types import SimpleNamespace

    import torch
    from hydra.types import RunMode

    import ptsf_torch.app.train as train
    from ptsf_torch.app.signals import JobTerminated

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt if stop == "ctrl-c" else JobTerminated(signal.SIGTERM)

    hc = SimpleNamespace(
        runtime=SimpleNamespace(output_dir=str(tmp_path)),
        overrides=SimpleNamespace(task=["seed=3"]),
        mode=RunMode.RUN,
        job=SimpleNamespace(num=0),
    )
    monkeypatch.setattr(train, "HydraConfig", SimpleNamespace(get=lambda: hc))
    monkeypatch.setattr(train, "run", interrupted)
    cfg = compose_cfg(["seed=3"])
    with torch.random.fork_rng(), pytest.raises((KeyboardInterrupt, SystemExit)) as info:
        train.main(cfg)
    if stop == "ctrl-c":
        assert info.type is KeyboardInterrupt
    else:
        assert info.type is SystemExit and info.value.code == 143
    error = json.loads((tmp_path / "error.json").read_text())
    assert error["error_type"] == ("KeyboardInterrupt" if stop == "ctrl-c" else "JobTerminated")
    assert not (tmp_path / "metrics.json").exists()
