"""Progress bars and log lines that name their job, and behave off a terminal.

- A bar is drawn only where it can be seen: on a terminal (tqdm's ``disable=None``: off when
  its stream, stderr, is a file, a pipe, nohup, CI or a batch scheduler's log), and never in a
  forked worker process (core.parallel), whose bars would fight over the terminal's lines with
  the other workers' (their phases are log lines instead, :func:`phase`).
- A bar's clock starts after its first item: a controller's first step (the window-start set-up)
  or a fit's first iteration takes seconds, and the rate of the steps after it is what the ETA
  should extrapolate.
- :func:`bars_and_logs` routes the process's log lines around its bars (tqdm.write), so that a
  log line does not break a bar in a terminal.
- In a parallel sweep (``python -m ptsf_torch.train -m ...`` with the joblib or submitit
  launcher) several jobs write to one terminal; inside :func:`job_scope` every progress bar made
  by :func:`progress` and every log line carries the job's label (``[job 3]``), so interleaved
  output stays readable. Outside a scope (a single run, library use) nothing changes.
"""

from __future__ import annotations

import contextvars
import logging
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

from tqdm.auto import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

__all__ = ["bars_and_logs", "in_worker", "job_label", "job_scope", "phase", "progress"]

log = logging.getLogger("ptsf_torch")

_LABEL: contextvars.ContextVar[str] = contextvars.ContextVar("ptsf_job_label", default="")
#: this process is a forked worker of core.parallel: no bars (module docstring)
_IN_WORKER = False


def in_worker(flag: bool = True) -> None:
    """Mark this process as a worker process (core.parallel): its bars are off, its phases
    are log lines (:func:`phase`)."""
    global _IN_WORKER
    _IN_WORKER = flag


def job_label() -> str:
    """The current job's label ("" outside :func:`job_scope`)."""
    return _LABEL.get()


class _Bar(tqdm):
    """A tqdm bar whose clock (elapsed time, rate, ETA) starts after the first item."""

    def __iter__(self):
        if self.disable:
            yield from self.iterable
            return
        items = iter(self.iterable)
        for item in items:
            yield item  # the caller's first step runs here, not timed
            break
        else:
            return
        now = self._time()
        self.n = self.last_print_n = self.initial = 1
        self.start_t = self.last_print_t = now
        self.iterable = items
        yield from super().__iter__()


def progress(iterable: Iterable, *, desc: str, disable: bool = False, **kwargs) -> tqdm:
    """``tqdm(iterable, desc=...)`` with the job label in front of ``desc``, drawn only on a
    terminal and not in a worker process (``disable=False`` means "where it can be seen"),
    its clock started after the first item (module docstring)."""
    label = _LABEL.get()
    off = True if (disable or _IN_WORKER) else None
    return _Bar(iterable, desc=f"[{label}] {desc}" if label else desc, disable=off, **kwargs)


@contextmanager
def phase(what: str, *, level: int = logging.INFO) -> Iterator[None]:
    """Log ``<what> ...`` when a phase starts and ``<what>: done in S s`` when it ends, so that
    a log (or a terminal without bars) shows what the run is doing at every moment."""
    log.log(level, "%s ...", what)
    start = time.perf_counter()
    yield
    log.log(level, "%s: done in %.1f s", what, time.perf_counter() - start)


@contextmanager
def bars_and_logs() -> Iterator[None]:
    """Route the root logger's console lines around this process's bars (tqdm.write) until the
    scope ends. Enter it before :func:`job_scope`, whose label filters go onto the handlers
    this scope installs."""
    with logging_redirect_tqdm(tqdm_class=_Bar):
        yield


class _JobTag(logging.Filter):
    """Prefixes a record's message with the job label, once (a record passes every handler)."""

    def __init__(self, label: str) -> None:
        super().__init__()
        self.label = label

    def filter(self, record: logging.LogRecord) -> bool:
        if not getattr(record, "_ptsf_job_tagged", False):
            record.msg = f"[{self.label}] {record.msg}"
            record._ptsf_job_tagged = True
        return True


@contextmanager
def job_scope(label: str | None) -> Iterator[None]:
    """Label the progress bars and the root logger's handlers' lines with ``label`` (None or
    "": no label) until the scope ends."""
    if not label:
        yield
        return
    token = _LABEL.set(label)
    tag = _JobTag(label)
    handlers = list(logging.getLogger().handlers)
    for handler in handlers:
        handler.addFilter(tag)
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(tag)
        _LABEL.reset(token)
