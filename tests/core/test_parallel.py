"""Forked worker processes (ptsf_torch.core.parallel): results, errors, shutdown, worker count,
and no hang and no orphan when a process dies (a worker, or the parent by SIGTERM / SIGKILL).

The death tests run their map in a child Python process with a hard timeout, so that a
regression (a map waiting forever for a dead worker) fails instead of hanging the suite."""

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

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


def _touch(path):
    Path(path).touch()
    return path


def test_workers_go_on_while_the_caller_does_other_work_and_maps_run_at_once(tmp_path):
    """More items than workers: every item is done before the caller iterates (the workers
    take the next item themselves); two maps pending at once give each its own results."""
    paths = [str(tmp_path / f"{i}") for i in range(6)]
    first = map_forked(_touch, paths, 2)
    second = map_forked(_pid_and_square, [5, 6, 7], 2)
    deadline = time.monotonic() + 30
    while not all(Path(p).exists() for p in paths) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert all(Path(p).exists() for p in paths)
    assert {i: sq for i, (_, sq) in second} == {0: 25, 1: 36, 2: 49}
    assert dict(first) == dict(enumerate(paths))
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


# --- a process that dies: no hang, no orphan ---------------------------------------------------
def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the kernel (a zombie counts as alive there)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def _gone_within(pids, seconds: float) -> list[int]:
    """The pids still alive after waiting up to ``seconds`` for them to end."""
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


def _python(code: str, *args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


#: maps of 4 items in 2 workers, one per way of dying (argv[2:]): item 1 dies once the others
#: sleep in their items; a JSON line per map: the error, its seconds, the workers still alive
_DYING_WORKER = """
    import json, os, signal, sys, time
    from pathlib import Path
    from ptsf_torch.core.parallel import map_forked

    for how in sys.argv[2:]:
        pids = Path(sys.argv[1]) / how
        pids.mkdir()

        def task(x):
            (pids / str(os.getpid())).touch()
            if x == 1:
                time.sleep(0.5)
                os._exit(3) if how == "exit" else os.kill(os.getpid(), signal.SIGKILL)
            time.sleep(20)

        start = time.monotonic()
        try:
            dict(map_forked(task, [0, 1, 2, 3], 2))
            out = {"error": None}
        except Exception as err:
            out = {"error": type(err).__name__, "message": str(err)}
        out["seconds"] = time.monotonic() - start
        out["workers"] = [int(p.name) for p in pids.iterdir()]
        out["alive"] = [pid for pid in out["workers"] if Path(f"/proc/{pid}").exists()]
        print(json.dumps(out), flush=True)
"""


def test_a_worker_that_dies_fails_the_map_naming_its_item_and_stops_the_others(tmp_path):
    """A worker ending by os._exit(3) or killed by SIGKILL (the OOM killer's signal):
    WorkerError within seconds, naming the item, the pid and the exit code or signal; the other
    worker (asleep in its item) is stopped, not left running. (multiprocessing.Pool waited
    forever here.)"""
    proc = _python(_DYING_WORKER, str(tmp_path), "exit", "sigkill")
    try:
        stdout, stderr = proc.communicate(timeout=40)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
        pytest.fail(f"map_forked hung on a dead worker; it printed {stdout!r}")
    finally:
        for pid in [int(p.name) for p in tmp_path.glob("*/*")]:  # (a failing run's orphans)
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    lines = [json.loads(line) for line in stdout.strip().splitlines()]
    assert len(lines) == 2, stderr
    for out, end in zip(lines, ["exit code 3", "killed by SIGKILL"], strict=True):
        assert out["error"] == "WorkerError", out
        assert "while running item 1" in out["message"] and end in out["message"], out
        assert out["seconds"] < 10.0
        assert len(out["workers"]) == 2 and out["alive"] == [], "a worker was left running"


#: a process holding a run folder's lock while 2 workers sleep in their items (argv: folder)
_LOCK_HOLDER = """
    import os, sys, time
    from pathlib import Path
    from ptsf_torch.app.jobs import RunFolderLock
    from ptsf_torch.core.parallel import map_forked

    folder = Path(sys.argv[1])

    def task(x):
        (folder / f"worker.{os.getpid()}").touch()
        time.sleep(60)

    with RunFolderLock(folder / "run"):
        pending = map_forked(task, [0, 1], 2)
        while len(list(folder.glob("worker.*"))) < 2:
            time.sleep(0.02)
        print("ready", flush=True)
        list(pending)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_die_with_their_parent_and_do_not_keep_its_folder_lock(tmp_path, sig):
    """A parent (holding a run folder's lock) ended by SIGTERM (timeout, kill, Slurm, systemd)
    or SIGKILL: its sleeping workers end with it (PR_SET_PDEATHSIG) and, not holding the lock's
    descriptor (RunFolderLock closes it in a forked child), leave the folder free at once."""
    from ptsf_torch.app.jobs import RunFolderBusy, RunFolderLock

    proc = _python(_LOCK_HOLDER, str(tmp_path))
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        workers = [int(p.name.split(".")[1]) for p in tmp_path.glob("worker.*")]
        with pytest.raises(RunFolderBusy):  # held by the parent
            RunFolderLock(tmp_path / "run").acquire()
        proc.send_signal(sig)
        proc.wait(timeout=10)
        alive = _gone_within(workers, 5.0)
        free = True
        try:
            RunFolderLock(tmp_path / "run").acquire()
            RunFolderLock(tmp_path / "run").release()
        except RunFolderBusy:
            free = False
    finally:
        proc.kill()
        proc.communicate()
        for pid in [int(p.name.split(".")[1]) for p in tmp_path.glob("worker.*")]:
            if _alive(pid):  # (a failing run's orphans)
                os.kill(pid, signal.SIGKILL)
    assert len(workers) == 2 and not alive, f"workers outlived their parent: {alive}"
    assert free, "the folder lock outlived the parent (kept by its workers)"


def test_a_worker_ignores_sigint(tmp_path):
    """Ctrl-C reaches the whole process group; a worker ignores SIGINT (this process stops its
    workers when its own KeyboardInterrupt unwinds), so a SIGINT to the workers alone does not
    end their tasks."""

    def task(x):
        (tmp_path / f"started.{x}").touch()
        time.sleep(1.0)
        return x

    pending = map_forked(task, [0, 1], 2)
    deadline = time.monotonic() + 30
    while len(list(tmp_path.glob("started.*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    for process, _, _ in pending._workers:
        os.kill(process.pid, signal.SIGINT)
    assert sorted(result for _, result in pending) == [0, 1]


def test_a_worker_that_dies_between_tasks_is_named_so(tmp_path):
    """A worker that sent its item's result and then died (here: a thread its task left
    behind ends the process with os._exit(9) after the worker found no item left) held no
    item: the error says "between tasks", not "while running" the item already received."""
    import threading

    from ptsf_torch.core.exceptions import WorkerError

    def task(x):
        if x == 0:  # once the other worker holds item 1: none left for this one
            deadline = time.monotonic() + 10
            while not (tmp_path / "started.1").exists() and time.monotonic() < deadline:
                time.sleep(0.01)
            threading.Thread(target=lambda: (time.sleep(0.3), os._exit(9))).start()
        else:
            (tmp_path / "started.1").touch()
            time.sleep(3.0)
        return x

    with pytest.raises(WorkerError) as info:
        list(map_forked(task, [0, 1], 2))
    text = str(info.value)
    assert "died between tasks: exit code 9" in text and "while running" not in text, text
    assert "1 of 2 results are missing" in text
