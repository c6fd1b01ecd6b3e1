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
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
from collections.abc import Callable, Iterator, Sequence

import torch

from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.progress import in_worker

__all__ = ["FORK_METHOD", "ForkedMap", "map_forked", "usable_cores", "worker_count"]

#: the start method of the workers: fork shares the parent's objects without pickling them
FORK_METHOD = "fork"

#: the function the forked workers call (set before the fork, inherited, never pickled)
_TASK: Callable | None = None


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


def _init_worker(threads: int, workers: int) -> None:
    """A worker's torch threads (its share of the parent's; OpenMP pools do not survive a fork);
    no progress bars in a worker (core.progress: the workers' bars would share the terminal's
    lines; their phases are log lines)."""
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


def _call(index: int) -> tuple[int, bytes]:
    """A worker's task: the result pickled here with plain pickle (tensors by value, through the
    pool's pipe), not by torch.multiprocessing's shared-memory reduction, whose /dev/shm files
    fail where /dev/shm is small (containers: often 64 MB)."""
    return index, pickle.dumps(_TASK(index), protocol=pickle.HIGHEST_PROTOCOL)


class ForkedMap:
    """The pending results of :func:`map_forked`: iterate for ``(i, fn(items[i]))`` in order
    of completion; :meth:`close` stops whatever is still running (also after an error)."""

    def __init__(self, results: Iterator, pool=None, task: Callable | None = None) -> None:
        self._results, self._pool, self._task = results, pool, task
        self._pickled = pool is not None  # results come pickled from the workers (_call)

    def __iter__(self) -> Iterator[tuple[int, object]]:
        done = False
        try:
            for index, result in self._results:
                # (bytes from this process's own forked children, not from a file)
                yield index, pickle.loads(result) if self._pickled else result
            done = True
        finally:
            self._shutdown(graceful=done)

    def close(self) -> None:
        """Stop the workers (results not yet taken are lost)."""
        self._shutdown(graceful=False)

    def _shutdown(self, *, graceful: bool) -> None:
        global _TASK
        if self._pool is None:
            return
        if graceful:
            self._pool.close()
        else:
            self._pool.terminate()
        self._pool.join()
        self._pool = None
        if _TASK is self._task:  # (a later pool's workers forked with their own)
            _TASK = None


def map_forked(fn: Callable, items: Sequence, workers: int) -> ForkedMap:
    """``(i, fn(items[i]))`` for every item, in order of completion (a :class:`ForkedMap`),
    computed by ``workers`` forked processes, which start at once (the caller may do other
    work before iterating); for ``workers <= 1`` the items run in this process, in order, as
    the results are iterated. ``fn`` and the items are inherited by the workers, not pickled;
    the results are pickled back. An exception in a worker is re-raised here (and the other
    workers stopped). Several maps may run at once (each pool's workers forked with its own
    ``fn``)."""
    if workers <= 1 or len(items) <= 1:
        return ForkedMap((i, fn(item)) for i, item in enumerate(items))
    global _TASK
    _TASK = lambda i: fn(items[i])  # noqa: E731 (a closure the fork inherits)
    workers = max(1, min(workers, len(items)))
    threads = max(1, torch.get_num_threads() // workers)
    context = multiprocessing.get_context(FORK_METHOD)
    pool = context.Pool(workers, initializer=_init_worker, initargs=(threads, workers))
    return ForkedMap(pool.imap_unordered(_call, range(len(items))), pool, _TASK)
