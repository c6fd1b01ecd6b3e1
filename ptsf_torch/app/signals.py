"""A job ended by a signal (app layer): SIGTERM, what ``timeout``, ``kill``, Slurm preemption and
systemd send, ends a job of ``ptsf_torch.app.train`` the way an error does, not by the default
action that skips every cleanup.

Inside :func:`stop_on_signals` SIGTERM raises :class:`JobTerminated` in the main thread (once: a
further SIGTERM while the job unwinds is ignored), so the job unwinds like any failure: an
atomic write under way removes its temporary file (ptsf_torch.core.io; metrics.json is either
absent or complete), train.main writes error.json and exits with status 128 + 15. Whatever ends
the scope (Ctrl-C's KeyboardInterrupt included), the forked workers still running are stopped
(core.parallel.stop_all) before the caller releases the folder's lock.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

from ptsf_torch.core.parallel import stop_all

__all__ = ["JobTerminated", "exit_status", "stop_on_signals"]


class JobTerminated(BaseException):
    """The job received a termination signal (``signum``). A BaseException, like
    KeyboardInterrupt: code that handles errors (``except Exception``) does not swallow it."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(f"terminated by {signal.Signals(signum).name} (signal {signum})")


def exit_status(err: JobTerminated) -> int:
    """The process exit status of a job ended by ``err``: 128 + the signal's number, the
    shell's convention for a process killed by that signal (143 for SIGTERM)."""
    return 128 + err.signum


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGTERM raises JobTerminated until the scope ends (main thread only: elsewhere Python
    cannot install a handler and nothing changes); on leaving, the forked workers of
    core.parallel still running are stopped and the previous handler is restored."""
    state = {"raised": False}

    def _terminate(signum, frame) -> None:
        if not state["raised"]:  # the job is unwinding already: let it finish doing so
            state["raised"] = True
            raise JobTerminated(signum)

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        yield
    finally:
        state["raised"] = True  # a SIGTERM now: the scope is ending anyway
        try:
            stop_all()
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
