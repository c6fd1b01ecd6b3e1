"""Progress bars and log lines that name their job.

In a parallel sweep (``python -m ptsf_torch.train -m ...`` with the joblib or submitit
launcher) several jobs write to one terminal; inside :func:`job_scope` every progress bar made
by :func:`progress` and every log line carries the job's label (``[job 3]``), so interleaved
output stays readable. Outside a scope (a single run, library use) nothing changes.
"""

from __future__ import annotations

import contextvars
import logging
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

from tqdm.auto import tqdm

__all__ = ["job_label", "job_scope", "progress", "set_bar_line"]

_LABEL: contextvars.ContextVar[str] = contextvars.ContextVar("ptsf_job_label", default="")
#: the terminal line of this process's bars (a worker process of core.parallel: its own line)
_LINE: int | None = None


def set_bar_line(line: int | None) -> None:
    """Draw this process's progress bars on terminal line ``line`` (tqdm's ``position``; None:
    tqdm's choice), so that the bars of parallel worker processes do not overwrite each other."""
    global _LINE
    _LINE = line


def job_label() -> str:
    """The current job's label ("" outside :func:`job_scope`)."""
    return _LABEL.get()


def progress(iterable: Iterable, *, desc: str, **kwargs) -> tqdm:
    """``tqdm(iterable, desc=...)`` with the job label in front of ``desc``."""
    label = _LABEL.get()
    if _LINE is not None:
        kwargs.setdefault("position", _LINE)
    return tqdm(iterable, desc=f"[{label}] {desc}" if label else desc, **kwargs)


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
