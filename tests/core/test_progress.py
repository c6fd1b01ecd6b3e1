"""ptsf_torch.core.progress: inside a sweep job's scope every bar and log line names the job, once;
bars only on a terminal and not in a worker; a bar's clock starts after its first item."""

from __future__ import annotations

import io
import logging

from ptsf_torch.core.progress import in_worker, job_label, job_scope, phase, progress


class _Terminal(io.StringIO):
    """A stream that says it is a terminal (tqdm draws bars on it)."""

    def isatty(self) -> bool:
        return True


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
        bar = progress(range(3), desc="ptsgpc", file=_Terminal())
        assert bar.desc.startswith("[job 0] ptsgpc")
    assert progress(range(3), desc="ptsgpc", file=_Terminal()).desc.startswith("ptsgpc")


def test_no_label_changes_nothing():
    with job_scope(None):
        assert job_label() == ""
        assert progress(range(1), desc="x", file=_Terminal()).desc.startswith("x")


def test_bars_only_on_a_terminal():
    assert progress(range(3), desc="x", file=io.StringIO()).disable  # a file, a pipe, CI
    assert not progress(range(3), desc="x", file=_Terminal()).disable
    assert progress(range(3), desc="x", file=_Terminal(), disable=True).disable


def test_no_bars_in_a_worker_process():
    try:
        in_worker()
        assert progress(range(3), desc="x", file=_Terminal()).disable
    finally:
        in_worker(False)
    assert not progress(range(3), desc="x", file=_Terminal()).disable


def test_the_clock_starts_after_the_first_item(monkeypatch):
    """A slow first step (the window-start set-up) is not in the rate: 1 s of set-up, then
    9 steps of 0.01 s: the bar's rate is ~100 it/s, not ~9 it/s."""
    clock = [0.0]
    monkeypatch.setattr("tqdm.std.time", lambda: clock[0])
    bar = progress(range(10), desc="x", file=_Terminal(), mininterval=0, smoothing=0)
    seen = []
    for k in bar:
        clock[0] += 1.0 if k == 0 else 0.01
        seen.append(k)
        if k == 8:
            d = bar.format_dict
            rate = (d["n"] - d["initial"]) / d["elapsed"]
    assert seen == list(range(10))
    assert rate > 50, rate


def test_a_phase_logs_its_start_and_end(caplog):
    with caplog.at_level(logging.INFO, logger="ptsf_torch"):
        with phase("figures"):
            pass
    assert [r.getMessage().split(":")[0] for r in caplog.records] == ["figures ...", "figures"]
    assert "done in" in caplog.records[-1].getMessage()


def test_log_lines_go_around_the_bars_and_keep_the_label(capsys):
    """Inside bars_and_logs the console handler writes through tqdm.write (which clears and
    redraws this process's bars); a job_scope entered inside labels those lines."""
    import sys

    from tqdm.contrib.logging import _TqdmLoggingHandler

    from ptsf_torch.core.progress import bars_and_logs

    root = logging.getLogger()
    console = logging.StreamHandler(sys.stdout)
    root.addHandler(console)
    level = root.level
    root.setLevel(logging.INFO)
    try:
        with bars_and_logs():
            assert console not in root.handlers
            assert any(isinstance(h, _TqdmLoggingHandler) for h in root.handlers)
            with job_scope("job 1"):
                logging.getLogger("ptsf_torch.x").info("fit done")
        assert console in root.handlers
    finally:
        root.removeHandler(console)
        root.setLevel(level)
    assert "[job 1] fit done" in capsys.readouterr().out
