"""Forked worker processes (ptsf_torch.core.parallel): results, errors, shutdown, worker count."""

import multiprocessing
import os
import time

import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError, SimulationError
from ptsf_torch.core.parallel import map_forked, worker_count

CPU = torch.device("cpu")


def _pid_and_square(x):
    return os.getpid(), x * x


def test_map_forked_returns_every_result_computed_in_other_processes():
    items = list(range(7))
    out = dict(map_forked(_pid_and_square, items, 2))
    assert sorted(out) == items
    assert [out[i][1] for i in items] == [x * x for x in items]
    assert os.getpid() not in {pid for pid, _ in out.values()}
    assert not multiprocessing.active_children()  # the pool is closed and joined


def test_map_forked_with_one_worker_runs_here_in_order():
    out = list(map_forked(_pid_and_square, [3, 1, 2], 1))
    assert [i for i, _ in out] == [0, 1, 2]
    assert {pid for _, (pid, _) in out} == {os.getpid()}


def test_a_closure_and_unpicklable_state_reach_the_workers_by_fork():
    lock = multiprocessing.Lock()  # not picklable: would fail if the task were pickled
    offset = torch.arange(3.0)
    out = dict(map_forked(lambda i: (lock is not None, offset + i), [0, 1, 2], 2))
    assert all(ok for ok, _ in out.values())
    assert torch.equal(out[2][1], offset + 2)


def _fail_on_two(x):
    if x == 2:
        raise SimulationError("run 0: non-finite state at t = 0.5 s")
    time.sleep(0.05)
    return x


def test_an_error_in_a_worker_is_raised_here_with_its_type_and_stops_the_pool():
    with pytest.raises(SimulationError, match="non-finite state"):
        list(map_forked(_fail_on_two, [0, 1, 2, 3], 2))
    assert not multiprocessing.active_children()


def test_closing_stops_running_workers():
    pending = map_forked(time.sleep, [30.0, 30.0], 2)
    start = time.perf_counter()
    pending.close()
    assert time.perf_counter() - start < 10.0
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_worker_count_rejects_a_bad_request_naming_it(bad):
    with pytest.raises(ConfigError, match=r"workers: expected null or an integer >= 1"):
        worker_count(bad, 4, device=CPU)


def test_worker_count_caps_at_the_tasks_and_keeps_cuda_in_one_process():
    assert worker_count(8, 3, device=CPU) == 3
    assert worker_count(1, 3, device=CPU) == 1
    assert worker_count(4, 4, device=torch.device("cuda")) == 1  # no fork of a CUDA context
    threads = torch.get_num_threads()
    auto = worker_count(None, 100, device=CPU)
    assert 1 <= auto <= max(1, (os.cpu_count() or 1) // threads)


def _workers_inside_a_daemon(_):
    return worker_count(4, 4, device=CPU)


def test_a_daemonic_worker_gets_one_worker_not_an_error():
    """A pool's workers are daemonic and may not have children: a study run inside one (e.g. a
    sweep launcher's worker) runs its items in that process."""
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.map(_workers_inside_a_daemon, [0]) == [1]
    assert worker_count(4, 4, device=CPU) == 4  # here, in the main process
