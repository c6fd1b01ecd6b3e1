"""Job bookkeeping of ``ptsf_torch.app.train`` (app layer): provenance, skip_finished, one run per
folder, stale temporary files, error.json and a sweep job's error printed once.

- **Provenance**: the package version, a hash of the package's code and configs, the git
  revision and the versions of the numerical libraries (``LIBRARIES``). ``skip_finished``
  re-uses a finished job only if its config *and* its provenance are unchanged, and says which
  one changed when it re-runs (so a code fix or a library upgrade never keeps old results).
- **One run per folder**: :class:`RunFolderLock` holds an exclusive ``fcntl`` lock on
  ``<dir>/.ptsf.lock`` (released by the kernel if the process dies, so a killed run never
  leaves a stale lock); a second run into a busy folder fails at once with the holder's pid.
  :class:`RunFolderLockCallback` takes the lock in Hydra's ``on_run_start``, before Hydra writes
  ``.hydra/config.yaml``, so the second run cannot overwrite the first one's config either; a
  sweep's folder likewise in ``on_multirun_start``, before multirun.yaml and any job's .hydra/.
- **Errors printed once**: :class:`SweepErrorCallback` keeps Hydra from repeating, at the end
  of a sweep, a job's library error that the job's log line already showed.
- **Debris**: temporary files of ``ptsf_torch.core.io``'s atomic writes (``.<name>.*.tmp``) left by a
  killed run are removed when the next run takes the folder.
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import logging
import os
import subprocess
import traceback
from pathlib import Path
from typing import Any

from ptsf_torch._version import __version__
from ptsf_torch.core.exceptions import PTSFError, expected

__all__ = [
    "LIBRARIES",
    "RunFolderBusy",
    "RunFolderLock",
    "RunFolderLockCallback",
    "library_versions",
    "git_revision",
    "code_hash",
    "provenance",
    "job_record",
    "is_finished",
    "set_aside_previous",
    "clean_stale_temp_files",
    "write_error",
    "SweepErrorCallback",
    "note_logged_failure",
]

log = logging.getLogger("ptsf_torch")

#: distributions whose versions metrics.json records (the numerics depend on them)
LIBRARIES = (
    "torch",
    "gpytorch",
    "linear_operator",
    "cvxpy",
    "cvxpylayers",
    "moreau",
    "diffcp",
    "pytorch_kinematics",
    "hydra-core",
    "omegaconf",
    "numpy",
    "scipy",
)
#: config keys that do not change a job's results (ignored when comparing with a finished job)
NOT_RESULT_KEYS = ("skip_finished", "progress", "feasibility")
LOCK_NAME = ".ptsf.lock"


class RunFolderBusy(PTSFError, RuntimeError):
    """Another live process is writing into the run folder."""


# --- provenance ---------------------------------------------------------------------------
def library_versions() -> dict[str, str | None]:
    """Installed version of each of LIBRARIES (None where not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision() -> str | None:
    """HEAD of the checkout the package runs from (None outside a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """SHA-256 (first 16 hex digits) of the package's Python files and packaged configs: changes
    with any code edit, committed or not (the git revision misses uncommitted fixes)."""
    from ptsf_torch.app.config import config_dir

    digest = hashlib.sha256()
    package = Path(__file__).resolve().parents[1]  # the whole package, not only app/
    files = sorted(package.rglob("*.py"))
    try:
        files += sorted(config_dir().rglob("*.yaml"))
    except PTSFError:
        pass
    for path in files:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def provenance() -> dict[str, Any]:
    """What besides the config decides a job's results."""
    return {
        "version": __version__,
        "code_hash": code_hash(),
        "git_revision": git_revision(),
        "libraries": library_versions(),
    }


# --- skip_finished -------------------------------------------------------------------------
def job_record(cfg, overrides: list[str]) -> dict:
    """Overrides, resolved config (JSON-normalised, without NOT_RESULT_KEYS) and provenance of
    this job, recorded in metrics.json."""
    from omegaconf import OmegaConf

    config = OmegaConf.to_container(cfg, resolve=True)
    for key in NOT_RESULT_KEYS:
        config.pop(key, None)
    return {
        "overrides": overrides,
        "config": json.loads(json.dumps(config)),
        "provenance": provenance(),
    }


def _changes(recorded: dict, job: dict) -> list[str]:
    """What differs between a finished job's record and this job: 'config' and/or the
    provenance entries (with old -> new values)."""
    out = [] if recorded.get("config") == job["config"] else ["config"]
    old, new = recorded.get("provenance") or {}, job["provenance"]
    for key in ("version", "code_hash", "git_revision"):
        if old.get(key) != new.get(key):
            out.append(f"{key} {old.get(key)} -> {new.get(key)}")
    old_libs, new_libs = old.get("libraries") or {}, new.get("libraries") or {}
    for name in sorted(set(old_libs) | set(new_libs)):
        if old_libs.get(name) != new_libs.get(name):
            out.append(f"{name} {old_libs.get(name)} -> {new_libs.get(name)}")
    return out


def _data_file_changes(source) -> list[str]:
    """The training data files recorded in metrics.json ``data_source`` (data.source=logs)
    whose bytes changed or that are gone: the same config then holds other data."""
    from ptsf_torch.core.integrity import file_sha256

    out = []
    files = source.get("files") if isinstance(source, dict) else None
    for entry in files if isinstance(files, list) else []:
        path = entry.get("path") if isinstance(entry, dict) else None
        try:
            now = file_sha256(path) if path else None
        except OSError:
            now = None
        if now is None or now != entry.get("sha256"):
            out.append(f"data file {path}")
    return out


def is_finished(cfg, out_dir: Path, job: dict) -> bool:
    """True (and a log line) if skip_finished is on and out_dir holds a complete metrics.json
    (``"complete": true``) of this config and provenance; otherwise a log line says what
    changed."""
    from ptsf_torch.core.exceptions import ConfigError

    skip = cfg.get("skip_finished", True)
    if not isinstance(skip, bool):
        raise ConfigError(expected("skip_finished", "true or false", skip))
    path = out_dir / "metrics.json"
    if not (skip and path.is_file()):
        return False
    try:
        saved = json.loads(path.read_text())
        recorded = saved.get("job") or {}
    except (OSError, ValueError, AttributeError):
        return False
    changes = _changes(recorded, job) if saved.get("complete") is True else ["incomplete"]
    changes += _data_file_changes(saved.get("data_source"))
    if changes:
        log.info("skip_finished: re-running %s (changed: %s)", out_dir, "; ".join(changes))
        return False
    log.info(
        "skip_finished: %s already holds metrics.json of this config and code; skipping the job "
        "(skip_finished=false re-runs it)",
        out_dir,
    )
    return True


def set_aside_previous(out_dir: Path) -> None:
    """Before a job (re-)runs: keep an older metrics.json as metrics.previous.json (never a
    silent overwrite) and drop error.json of an earlier failed attempt."""
    old = out_dir / "metrics.json"
    if old.is_file():
        log.warning(
            "%s holds metrics.json of another config, code or library version (or "
            "skip_finished=false): moved to metrics.previous.json; the job's other result files "
            "are overwritten",
            out_dir,
        )
        old.replace(out_dir / "metrics.previous.json")
    stale = out_dir / "error.json"
    if stale.is_file():
        log.info("removing error.json of an earlier failed attempt in %s", out_dir)
        stale.unlink()


def clean_stale_temp_files(out_dir: Path) -> list[str]:
    """Remove temporary files of interrupted atomic writes (``.<name>.*.tmp``, ptsf_torch.core.io);
    call only while holding the folder's lock. Returns the removed names."""
    removed = []
    for path in sorted(Path(out_dir).glob(".*.tmp")):
        if path.is_file():
            path.unlink()
            removed.append(path.name)
    if removed:
        log.warning("removed %d temporary file(s) of an interrupted run: %s", len(removed), removed)
    return removed


def write_error(out_dir: Path, err: BaseException, overrides: list[str]) -> None:
    """error.json (type, message, traceback, overrides, time) of a failed job; never masks the
    job's own error."""
    from ptsf_torch.core.io import atomic_write_json

    record = {
        "status": "failed",
        "error_type": type(err).__name__,
        "error_module": type(err).__module__,
        "message": str(err),
        "traceback": "".join(traceback.format_exception(type(err), err, err.__traceback__)),
        "overrides": overrides,
        "time": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
    }
    try:
        atomic_write_json(out_dir / "error.json", record)
        log.error("job failed: %s: %s (details in %s)", record["error_type"], err, out_dir)
    except OSError as io_err:
        log.error("job failed (%s); error.json could not be written: %s", err, io_err)


# --- one run per folder --------------------------------------------------------------------
class RunFolderLock:
    """Exclusive lock of a run folder, re-entrant within one process (the Hydra callback and
    ``train.main`` both take it). Usable as a context manager. Not inherited: a forked child
    (a worker of core.parallel) closes its copies of the descriptors, so a child outliving its
    parent cannot keep the folder locked."""

    _held: dict[Path, tuple[int, int]] = {}  # folder -> (fd, depth), this process

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder).resolve()

    def acquire(self) -> None:
        import fcntl

        fd, depth = self._held.get(self.folder, (-1, 0))
        if depth:
            self._held[self.folder] = (fd, depth + 1)
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "unknown pid"
            os.close(fd)
            raise RunFolderBusy(
                expected(
                    "hydra.run.dir",
                    "a folder no other run is writing into (it is held by "
                    f"{holder}; choose another hydra.run.dir or wait)",
                    str(self.folder),
                )
            ) from None
        os.ftruncate(fd, 0)
        stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        os.write(fd, f"pid {os.getpid()} since {stamp}\n".encode())
        self._held[self.folder] = (fd, 1)

    def release(self) -> None:
        import fcntl

        fd, depth = self._held.get(self.folder, (-1, 0))
        if depth > 1:
            self._held[self.folder] = (fd, depth - 1)
        elif depth == 1:
            del self._held[self.folder]
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    @classmethod
    def _forget_in_child(cls) -> None:
        """In a forked child (os.register_at_fork): close the inherited lock descriptors without
        unlocking (the lock belongs to the open file description the parent still holds), so a
        child that outlives its parent cannot keep the folder locked."""
        for fd, _ in cls._held.values():
            try:
                os.close(fd)
            except OSError:
                pass
        cls._held.clear()

    def __enter__(self) -> RunFolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=RunFolderLock._forget_in_child)


def _run_dir(config) -> Path | None:
    from omegaconf import OmegaConf

    path = OmegaConf.select(config, "hydra.run.dir", default=None)
    return None if path is None else Path(str(path))


def _job_dir(config) -> Path | None:
    from omegaconf import OmegaConf

    path = OmegaConf.select(config, "hydra.runtime.output_dir", default=None)
    return None if path is None else Path(str(path))


try:  # Hydra is a dependency of the app layer only
    from hydra.experimental.callback import Callback as _Callback
except ImportError:  # pragma: no cover
    _Callback = object


def _sweep_dir(config) -> Path | None:
    from omegaconf import OmegaConf

    path = OmegaConf.select(config, "hydra.sweep.dir", default=None)
    return None if path is None else Path(str(path))


class RunFolderLockCallback(_Callback):
    """Hydra callback (conf/config.yaml ``hydra.callbacks``): the run folder's lock from before
    Hydra writes into it (``on_run_start``) to the end of the run; a sweep's folder
    (``hydra.sweep.dir``) from ``on_multirun_start``, which Hydra 1.3 calls before the sweeper
    writes multirun.yaml and before any job's .hydra/, to the end of the sweep, so a second
    sweep into a running one stops with nothing written; each multirun job's folder from its
    start to its end (a subfolder, its own lock file: a job in a launcher's worker process
    takes it while the sweep's parent holds the sweep folder's)."""

    def __init__(self) -> None:
        # per scope ("run", "sweep", "job"): a job that failed to take its folder must not
        # release the sweep's lock at its end
        self._locks: dict[str, list[RunFolderLock]] = {"run": [], "sweep": [], "job": []}

    def _take(self, scope: str, folder: Path | None) -> None:
        if folder is not None:
            lock = RunFolderLock(folder)
            lock.acquire()
            self._locks[scope].append(lock)

    def _drop(self, scope: str) -> None:
        if self._locks[scope]:
            self._locks[scope].pop().release()

    def on_run_start(self, config, **kwargs) -> None:
        # Hydra turns a callback's exceptions into warnings: leave with the message instead,
        # before Hydra writes .hydra/ and the log into the other run's folder
        try:
            self._take("run", _run_dir(config))
        except RunFolderBusy as err:
            raise SystemExit(f"Error: {err}") from None

    def on_run_end(self, config, **kwargs) -> None:
        self._drop("run")

    def on_multirun_start(self, config, **kwargs) -> None:
        # as on_run_start: leave before the sweeper rewrites the running sweep's multirun.yaml
        try:
            self._take("sweep", _sweep_dir(config))
        except RunFolderBusy as err:
            raise SystemExit(
                f"Error: {str(err).replace('hydra.run.dir', 'hydra.sweep.dir')}"
            ) from None

    def on_multirun_end(self, config, **kwargs) -> None:
        self._drop("sweep")

    def on_job_start(self, config, **kwargs) -> None:
        self._take("job", _job_dir(config))  # re-entrant: in a single run, the run folder again

    def on_job_end(self, config, **kwargs) -> None:
        self._drop("job")


# --- a sweep job's error printed once -----------------------------------------------------
#: job folders of this process whose library error was logged and re-raised as StudyError
_LOGGED_FAILURES: set[Path] = set()
_BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"


def note_logged_failure(job_dir: Path) -> None:
    """Record that the job in ``job_dir`` failed with a library error its log line already
    showed (app.train re-raises it as StudyError; SweepErrorCallback reads this)."""
    _LOGGED_FAILURES.add(Path(job_dir))


class SweepErrorCallback(_Callback):
    """Hydra callback (conf/config.yaml ``hydra.callbacks``): a sweep job's library error is
    printed once, by the job's own log line.

    Hydra's basic sweeper runs every job of a batch, then re-raises the first failed job's
    exception (``JobReturn.return_value``), which Hydra prints a second time with a
    HYDRA_FULL_ERROR footer. For a job that ran in the sweep's own process (the basic launcher:
    its log line went to the same console) and failed with a logged PTSFError, ``on_job_end``
    stores ``SystemExit(1)`` as its return value instead: the job stays failed, the batch's
    other jobs still run, and the sweep then exits with status 1 after Hydra's line naming the
    failed job's overrides. Unchanged: a job in another process (joblib, submitit: there
    Hydra's repeat is the console's only copy), any other error (a bug keeps its traceback),
    other sweepers, and everything with ``HYDRA_FULL_ERROR`` set."""

    def __init__(self) -> None:
        self._sweep_pid: int | None = None

    def on_multirun_start(self, config, **kwargs) -> None:
        self._sweep_pid = os.getpid()

    def on_job_end(self, config, job_return=None, **kwargs) -> None:
        from hydra.core.utils import JobStatus
        from omegaconf import OmegaConf

        if job_return is None or job_return.status != JobStatus.FAILED:
            return
        job_dir = OmegaConf.select(config, "hydra.runtime.output_dir", default=None)
        if (
            self._sweep_pid == os.getpid()
            and not os.environ.get("HYDRA_FULL_ERROR")
            and OmegaConf.select(config, "hydra.sweeper._target_") == _BASIC_SWEEPER
            and job_dir is not None
            and Path(str(job_dir)) in _LOGGED_FAILURES
        ):
            job_return.return_value = SystemExit(1)
