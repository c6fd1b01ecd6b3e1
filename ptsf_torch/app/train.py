"""Hydra entry point: ``python -m ptsf_torch.train +experiment=two_link``.

One Hydra job: the folder's lock and bookkeeping (app.jobs), then ``run``: the config becomes a
Study (app.compose.build) which runs and writes metrics.json, rollouts.npz, figures and gp.pt
into the Hydra run directory.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException
from omegaconf import DictConfig

from ptsf_torch.app.compose import apply_threads, build, config_path
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.finetune_run import run_finetune
from ptsf_torch.app.jobs import (
    RunFolderLock,
    clean_stale_temp_files,
    is_finished,
    job_record,
    note_logged_failure,
    set_aside_previous,
    write_error,
)
from ptsf_torch.app.signals import JobTerminated, exit_status, stop_on_signals
from ptsf_torch.core.exceptions import PTSFError
from ptsf_torch.core.progress import bars_and_logs, job_scope
from ptsf_torch.study.experiment import (
    summary_table,
)

__all__ = ["run", "main", "StudyError"]

log = logging.getLogger("ptsf_torch")


def run(cfg: DictConfig, out_dir: Path, *, job: dict | None = None) -> dict:
    """The whole experiment for a composed config (app.compose.build, then Study.run); writes
    metrics.json once, at the end (with ``job``, the record of train.main, and ``complete:
    true``), shows the summary and returns the metrics dict."""
    apply_threads(cfg)
    study = build(cfg)
    # errors that only the run can raise, with their config keys (everything else unchanged)
    with config_path(None, batch_size="sim", on_fault="sim", on_failure="health"):
        results = study.run(out_dir, meta=None if job is None else {"job": job})
    _show(f"{summary_table(results.metrics)}\nresults: {out_dir}")
    return results.metrics


def _show(text: str) -> None:
    """The summary on the console and in the job's log (train.log, Hydra's handlers) in a
    Hydra job; printed otherwise (plain Python use)."""
    if HydraConfig.initialized():
        log.info("summary\n%s", text)
    else:
        print(text)


class StudyError(CompactHydraException):
    """A ptsf_torch error (bad config, failed health check, busy folder, unusable file) as
    Hydra shows it in a sweep: one line, no traceback (``HYDRA_FULL_ERROR=1`` shows the full
    one)."""


@contextlib.contextmanager
def _compact_errors(*, single: bool, out_dir: Path | None = None):
    """The library's own errors (PTSFError) as one clear line; anything else (a bug) keeps its
    traceback. In a single run (``single``) the error is logged once (write_error's line, or
    here) and the process exits with status 1: Hydra would print it a second time, with its
    overrides and a HYDRA_FULL_ERROR footer (also for a CompactHydraException), unless
    HYDRA_FULL_ERROR is set. In a sweep it is re-raised as StudyError, so that the job counts
    as failed and the sweep goes on; a logged one is noted for app.jobs.SweepErrorCallback
    (``out_dir``: the job's folder), which keeps Hydra from printing it again."""
    try:
        yield
    except PTSFError as err:
        if single and not os.environ.get("HYDRA_FULL_ERROR"):
            if not getattr(err, "_ptsf_logged", False):
                log.error("%s: %s", type(err).__name__, err)
            raise SystemExit(1) from None
        if getattr(err, "_ptsf_logged", False) and out_dir is not None:
            note_logged_failure(out_dir)
        raise StudyError(f"{type(err).__name__}: {err}") from err


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    """One Hydra job (a single run or one job of a ``-m`` sweep), holding the folder's lock
    (ptsf_torch.app.jobs; the config's Hydra callback takes it before Hydra writes into the folder).

    A job whose directory already holds a complete metrics.json of the same config, code and
    library versions is skipped when ``skip_finished`` is true (default); a failing job writes
    error.json (type, message, traceback, overrides) into its directory and re-raises, so the
    job still counts as failed. So does a job stopped by SIGTERM or Ctrl-C (app.signals): its
    worker processes are stopped before the lock is released, metrics.json is absent or
    complete, and SIGTERM exits with status 143 (128 + 15).
    """
    hc = HydraConfig.get()
    out_dir = Path(hc.runtime.output_dir)
    overrides = [str(o) for o in hc.overrides.task]
    label = _sweep_label(hc)
    with (
        _compact_errors(single=label is None, out_dir=out_dir),
        RunFolderLock(out_dir),
        stop_on_signals(),  # inside the lock: workers stop before it is released
        bars_and_logs(),
        job_scope(label),
    ):
        try:
            job = job_record(cfg, overrides)
            if is_finished(cfg, out_dir, job):
                return
            clean_stale_temp_files(out_dir)
            set_aside_previous(out_dir)
            if isinstance(cfg.get("seed"), int):  # jobs in one process share no global RNG
                torch.manual_seed(cfg.seed)
            if cfg.get("finetune") is not None and cfg.finetune.get("enabled", False):
                run_finetune(cfg, out_dir)
                return
            run(cfg, out_dir, job=job)
        except (Exception, KeyboardInterrupt) as err:
            write_error(out_dir, err, overrides)  # logs the error
            err._ptsf_logged = True
            raise
        except JobTerminated as err:
            write_error(out_dir, err, overrides)
            raise SystemExit(exit_status(err)) from err


def _sweep_label(hc) -> str | None:
    """``job N`` for the N-th job of a ``-m`` sweep (its lines and bars carry it), else None."""
    from hydra.types import RunMode

    return f"job {hc.job.num}" if hc.mode == RunMode.MULTIRUN else None


if __name__ == "__main__":
    main()
