"""Independent work in forked worker processes (``sim.workers``): a study's controllers
(study.experiment), its figures, and blocks of the uniform bound check's points
(learning.coverage).

Each rollout is a loop of small tensor operations on one core: torch's intra-op threads gain
nothing there (conf/config.yaml ``threads``), threads over controllers are held back by the GIL
(measured 0.88x), but separate processes use every core. :func:`map_forked` runs ``fn(item)``
for every item in processes forked from this one: the workers inherit the study (GP, data,
compiled plants) instead of receiving it pickled, and only the results travel back. Each task's
arithmetic is the one it has in this process, so the results are bit-identical to running the
items one after another (tested).

Forking needs the ``fork`` start method (Linux, macOS; not Windows), a CPU study (a CUDA
context does not survive a fork) and a process that may have children (not a daemonic worker,
e.g. of a multiprocessing pool): :func:`worker_count` returns 1 otherwise, and the items run
here, in order. Each worker's results are copied back to this process: a study too large for
that uses ``sim.batch_size``, whose batches are simulated here, one after another.

Failures end the map, never hang it:

- An exception in a task is re-raised here with its type (the worker's traceback as its
  ``__cause__``) and the other workers are stopped.
- A worker that dies (the out-of-memory killer's SIGKILL, ``os._exit``, a crash in native code)
  raises :class:`~ptsf_torch.core.exceptions.WorkerError` as soon as it is gone, naming the item
  it was running, its pid and its exit code or signal; the other workers are stopped. (The
  workers are this module's own processes, each taking the next item from a shared counter and
  sending its results through its own pipe, so that this process knows which item every worker
  holds and sees a death at once; ``multiprocessing.Pool`` replaces a dead worker and waits for
  its task forever.)
- A worker dies with this process: on Linux it asks the kernel for SIGKILL when its parent ends
  (``prctl(PR_SET_PDEATHSIG)``), so a SIGKILLed or SIGTERMed parent leaves no worker running;
  elsewhere :func:`stop_all` (the app layer calls it when a job ends by a signal) and
  multiprocessing's exit handler stop them. The death signal comes when the *thread* that
  forked the workers ends: call :func:`map_forked` from a thread that outlives its results (the
  main thread, as the study does).
- A worker restores the default SIGTERM action and ignores SIGINT (Ctrl-C reaches the whole
  process group; this process stops its workers when its own KeyboardInterrupt unwinds).
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import sys
import traceback
import weakref
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait

import torch

from ptsf_torch.core.exceptions import ConfigError, WorkerError, expected
from ptsf_torch.core.progress import in_worker

__all__ = ["FORK_METHOD", "ForkedMap", "map_forked", "stop_all", "usable_cores", "worker_count"]

#: the start method of the workers: fork shares the parent's objects without pickling them
FORK_METHOD = "fork"
#: prctl(2) option: the signal a process gets when its parent (thread) ends (linux/prctl.h)
_PR_SET_PDEATHSIG = 1
#: seconds a stopped worker gets to exit after SIGTERM before it is SIGKILLed
_STOP_GRACE_S = 5.0

#: the maps of this process whose workers may still run (stop_all)
_LIVE: weakref.WeakSet[ForkedMap] = weakref.WeakSet()


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


def worker_count(requested: int | None, tasks: int, *, device: torch.device) -> int:
    """Processes for ``tasks`` independent items: ``requested`` (None: one per usable core over
    torch's intra-op threads, so that workers x threads fits the cores), at most ``tasks``; 1
    where forking is not possible (module docstring). Raises ConfigError for a ``requested``
    that is not None or an integer >= 1."""
    if requested is not None and not (
        isinstance(requested, int) and not isinstance(requested, bool) and requested >= 1
    ):
        raise ConfigError(expected("workers", "null or an integer >= 1", requested))
    can_fork = FORK_METHOD in multiprocessing.get_all_start_methods()
    if device.type != "cpu" or not can_fork or multiprocessing.current_process().daemon:
        return 1
    if requested is None:
        requested = usable_cores() // max(1, torch.get_num_threads())
    return max(1, min(requested, tasks))


def stop_all() -> None:
    """Stop the workers of every map of this process that is still running (a job ending by a
    signal or an error while its maps' results were not being taken)."""
    for pending in list(_LIVE):
        pending.close()


# --- the worker side -------------------------------------------------------------------------
def _die_with_parent(parent: int) -> None:
    """SIGKILL for this worker when its parent ends (Linux ``prctl(PR_SET_PDEATHSIG)``; nothing
    elsewhere); a parent that ended before the request was made is seen by ``getppid``."""
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl in this libc: stop_all and atexit remain
            pass
    if os.getppid() != parent:
        os._exit(1)


def _init_worker(threads: int) -> None:
    """A worker's signals (default SIGTERM: the parent's handler would run here; SIGINT
    ignored), torch threads (its share of the parent's; OpenMP pools do not survive a fork);
    no progress bars in a worker (core.progress: the workers' bars would share the terminal's
    lines; their phases are log lines)."""
    _LIVE.clear()  # the parent's maps: not this process's to stop
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    _fresh_bar_lock()
    in_worker()


def _fresh_bar_lock() -> None:
    """A new tqdm write lock in a worker: the parent's could have been held by another of its
    threads (tqdm's monitor) at the fork, and only the forking thread survives it; a worker's
    log lines go through tqdm.write (core.progress.bars_and_logs), which takes it."""
    import threading

    from tqdm import tqdm
    from tqdm.std import TqdmDefaultWriteLock

    TqdmDefaultWriteLock.th_lock = threading.RLock()
    tqdm.set_lock(TqdmDefaultWriteLock())


def _error_record(err: BaseException) -> tuple[bytes | None, str, str]:
    """(the exception pickled, or None where it cannot be; its type and message; the
    worker's traceback) for the parent."""
    text = "".join(traceback.format_exception(type(err), err, err.__traceback__))
    try:
        data = pickle.dumps(err, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:
        data = None
    return data, f"{type(err).__name__}: {err}", text


def _work(fn: Callable, items: Sequence, shared: tuple, slot: int, conn, setup: tuple) -> None:
    """A worker's life: take the next item index from the shared counter (recording it as this
    worker's in ``running[slot]``), send ``(i, True, fn(items[i]) pickled)`` or, after an
    exception, ``(i, False, error record)`` and stop. The result is pickled here with plain
    pickle (tensors by value, through the pipe), not by torch.multiprocessing's shared-memory
    reduction, whose /dev/shm files fail where /dev/shm is small (containers: often 64 MB)."""
    parent, threads = setup
    _die_with_parent(parent)
    _init_worker(threads)
    counter, running = shared
    while True:
        with counter.get_lock():
            i = counter.value
            if i >= len(items):
                break
            running[slot] = i
            counter.value = i + 1
        try:
            message = (i, True, pickle.dumps(fn(items[i]), protocol=pickle.HIGHEST_PROTOCOL))
        except BaseException as err:
            message = (i, False, _error_record(err))
        conn.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))
        if not message[1]:
            break
    conn.close()


# --- the parent side -------------------------------------------------------------------------
def _exit_text(code: int | None) -> str:
    """A worker's end as a person reads it: its exit code or the signal that killed it."""
    if code is None:
        return "still running"
    if code >= 0:
        return f"exit code {code}"
    try:
        name = signal.Signals(-code).name
    except ValueError:
        name = f"signal {-code}"
    hint = " (the kernel's out-of-memory killer or kill -9)" if -code == signal.SIGKILL else ""
    return f"killed by {name}{hint}"


def _raise_task_error(record: tuple[bytes | None, str, str], label: str) -> None:
    """Re-raise a task's exception with its type, the worker's traceback as its cause."""
    data, summary, text = record
    err = None
    if data is not None:
        try:
            err = pickle.loads(data)  # (bytes from this process's own forked child)
        except Exception:
            err = None
    if not isinstance(err, BaseException):
        err = WorkerError(f"{label} failed in a worker process: {summary}")
    raise err from _RemoteTraceback(text)


class _RemoteTraceback(Exception):
    """The traceback of a task's exception in its worker (shown as the re-raised one's cause)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0] if self.args else "")


class ForkedMap:
    """The pending results of :func:`map_forked`: iterate for ``(i, fn(items[i]))`` in order
    of completion; :meth:`close` stops whatever is still running (also after an error)."""

    def __init__(
        self,
        results: Iterator | None = None,
        workers: list | None = None,
        *,
        label: Callable[[int], str] | None = None,
        shared: tuple | None = None,
        total: int = 0,
    ) -> None:
        self._results = results  # in this process: the generator of (i, fn(items[i]))
        self._workers = workers or []  # forked: [(process, connection, slot)]
        self._label = label or (lambda i: f"item {i}")
        self._owner = os.getpid()  # a forked child inherits this object but not the workers
        # (the workers' shared counter and array: held here while they may run, since freed
        # shared memory would be handed to the next map's counter)
        self._shared = shared
        self._running = None if shared is None else shared[1]  # the index each worker took last
        self._total = total
        self._forked = bool(self._workers)
        self._received: set[int] = set()
        if self._workers:
            _LIVE.add(self)

    def __iter__(self) -> Iterator[tuple[int, object]]:
        done = False
        try:
            if not self._forked:
                yield from self._results
            elif self._workers:
                yield from self._forked_results()
            else:
                raise RuntimeError("this ForkedMap is closed (or was iterated already)")
            done = True
        finally:
            self._shutdown(graceful=done)

    def close(self) -> None:
        """Stop the workers (results not yet taken are lost)."""
        self._shutdown(graceful=False)

    def __del__(self) -> None:
        try:
            self._shutdown(graceful=False)
        except Exception:
            pass

    def _forked_results(self) -> Iterator[tuple[int, object]]:
        """Results as the workers send them; a worker's exit is seen by its sentinel (its
        last messages are read first) and, before every item has arrived, is an error
        unless it ended normally."""
        conns = {conn for _, conn, _ in self._workers}
        sentinels = {process.sentinel: (process, conn) for process, conn, _ in self._workers}
        while len(self._received) < self._total:
            if not sentinels:  # (every worker ended normally, yet results are missing)
                raise WorkerError(self._missing("the worker processes ended"))
            for ready in wait(list(conns) + list(sentinels)):
                if ready in sentinels:
                    process, conn = sentinels.pop(ready)
                    while conn in conns and conn.poll():
                        yield from self._take(conn, conns)
                    process.join()
                    if process.exitcode != 0 and len(self._received) < self._total:
                        raise self._death(process)
                elif ready in conns:
                    yield from self._take(ready, conns)

    def _take(self, conn, conns: set) -> Iterator[tuple[int, object]]:
        """One message of a worker: its result (yielded), its task's exception (raised) or the
        end of its pipe (the worker has exited or died: its sentinel says which)."""
        try:
            index, ok, payload = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            conns.discard(conn)
            return
        if not ok:
            _raise_task_error(payload, self._label(index))
        self._received.add(index)
        yield index, pickle.loads(payload)  # (bytes from this process's own forked child)

    def _death(self, process) -> WorkerError:
        """The error of a worker that died before every item had arrived."""
        slot = next(s for p, _, s in self._workers if p is process)
        index = self._running[slot]
        held = (
            f"while running {self._label(index)}"
            if index >= 0 and index not in self._received
            else "between tasks"
        )
        end = _exit_text(process.exitcode)
        return WorkerError(
            self._missing(f"a worker process (pid {process.pid}) died {held}: {end}")
        )

    def _missing(self, what: str) -> str:
        missing = self._total - len(self._received)
        return f"{what}; {missing} of {self._total} results are missing (the map is stopped)"

    def _shutdown(self, *, graceful: bool) -> None:
        """Join the workers (graceful: they are ending by themselves) or stop them: SIGTERM,
        then SIGKILL for any still alive after the grace period. Only in the process that
        forked them."""
        if not self._workers or os.getpid() != self._owner:
            return
        workers, self._workers = self._workers, []
        _LIVE.discard(self)
        processes = [p for p, _, _ in workers]
        for process in processes:
            if graceful:
                process.join(_STOP_GRACE_S)
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(_STOP_GRACE_S)
            if process.is_alive():
                process.kill()
                process.join()
        for _, conn, _ in workers:
            conn.close()


def map_forked(
    fn: Callable,
    items: Sequence,
    workers: int,
    *,
    label: Callable[[int], str] | None = None,
) -> ForkedMap:
    """``(i, fn(items[i]))`` for every item, in order of completion (a :class:`ForkedMap`),
    computed by ``workers`` forked processes, which start at once (the caller may do other
    work before iterating); for ``workers <= 1`` the items run in this process, in order, as
    the results are iterated. ``fn`` and the items are inherited by the workers, not pickled;
    the results are pickled back. An exception in a worker is re-raised here (and the other
    workers stopped); a worker that dies raises WorkerError naming ``label(i)`` of the item it
    ran (default ``"item i"``), its pid and exit code or signal. Several maps may run at once
    (each map's workers forked with its own ``fn``)."""
    if workers <= 1 or len(items) <= 1:
        return ForkedMap(((i, fn(item)) for i, item in enumerate(items)), label=label)
    workers = max(1, min(workers, len(items)))
    context = multiprocessing.get_context(FORK_METHOD)
    counter, running = context.Value("q", 0), context.Array("q", [-1] * workers, lock=False)
    setup = (os.getpid(), max(1, torch.get_num_threads() // workers))
    started: list = []
    try:
        for slot in range(workers):
            reader, writer = context.Pipe(duplex=False)
            process = context.Process(
                target=_work,
                args=(fn, items, (counter, running), slot, writer, setup),
                daemon=True,
                name=f"ptsf-worker-{slot}",
            )
            try:
                process.start()
            finally:
                writer.close()  # the worker's end: its exit (or death) ends the pipe here
            started.append((process, reader, slot))
    except BaseException:
        ForkedMap(workers=started).close()
        raise
    return ForkedMap(workers=started, label=label, shared=(counter, running), total=len(items))
