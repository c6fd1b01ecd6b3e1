"""ptsf_torch.core.progress: inside a sweep job's scope every bar and log line names the job, once."""

from __future__ import annotations

import io
import logging

from ptsf_torch.core.progress import job_label, job_scope, progress


def _capture(logger: logging.Logger):
    streams = [io.StringIO(), io.StringIO()]
    handlers = [logging.StreamHandler(s) for s in streams]
    for h in handlers:
        logger.addHandler(h)
    return streams, handlers


def test_log_lines_carry_the_label_once_per_handler():
    root = logging.getLogger()
    streams, handlers = _capture(root)
    level = root.level
    root.setLevel(logging.INFO)
    try:
        with job_scope("job 3"):
            assert job_label() == "job 3"
            logging.getLogger("ptsf_torch.some.module").info("batch %d done", 7)
        logging.getLogger("ptsf_torch.some.module").info("after")
    finally:
        for h in handlers:
            root.removeHandler(h)
        root.setLevel(level)
    for s in streams:  # two handlers: the prefix is added once, not twice
        assert s.getvalue().splitlines() == ["[job 3] batch 7 done", "after"]
    assert job_label() == ""


def test_progress_bars_carry_the_label():
    with job_scope("job 0"):
        bar = progress(range(3), desc="ptsgpc", file=io.StringIO())
        assert bar.desc.startswith("[job 0] ptsgpc")
    assert progress(range(3), desc="ptsgpc", file=io.StringIO()).desc.startswith("ptsgpc")


def test_no_label_changes_nothing():
    with job_scope(None):
        assert job_label() == ""
        assert progress(range(1), desc="x", file=io.StringIO()).desc.startswith("x")
