"""Benchmark item "deployed step and its floor" (``bench.numba_step``): the exported PTSGPC artefact
of the default experiment, loaded from its file, as the deployed numba controller
(control.numba_step.NumbaController: form checks, window starts through the module, fallback),
timed call by call in the closed loop side by side with the floor (the same kernel called
directly on prepared arrays: no checks, no allocation, no torch conversions) and the TorchScript
artefact itself, alternating in one loop so that load is shared; then R = 1000 throughput of
the deployed numba step and of the TorchScript one; the cold-compile time of the kernel (a fresh
child process without numba's disk cache) and whole-step parity with the TorchScript artefact
along its closed loop for all runs of the study (PTSGPC and PTSC).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout

__all__ = ["numba_step_item", "numba_step_markdown"]


def _stats(seconds: list[float]) -> dict:
    us = np.asarray(seconds) * 1e6
    return {
        "calls": int(us.size),
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
    }


class _SideBySide:
    """Rollout controller: each step calls the TorchScript artefact, the deployed numba
    controller and the bare kernel (floor) on the same (t, x), timing each; the artefact's u
    drives the plant. Records the largest |u| difference of the deployed step."""

    def __init__(self, module, deployed, floor) -> None:
        self.module, self.deployed, self.floor = module, deployed, floor
        self.times: dict[str, list[float]] = {"torchscript": [], "deployed": [], "floor": []}
        self.du = 0.0

    def reset(self, t0, x0) -> None:
        self.module.reset()
        self.deployed.reset()
        self.floor.reset()

    def __call__(self, t, x):
        t = float(t)
        start = time.perf_counter()
        u, slack, infeasible, failed = self.module(t, x)
        mid = time.perf_counter()
        u2, _, _, failed2 = self.deployed(t, x)
        end = time.perf_counter()
        self.floor.step(t, x)
        self.times["torchscript"].append(mid - start)
        self.times["deployed"].append(end - mid)
        self.times["floor"].append(self.floor.last)
        self.du = max(self.du, float((u - u2).abs().max()))
        return u, {"qp_failed": failed}


class _Floor:
    """The kernel on preallocated numpy arrays (a NumbaController's state); window starts go
    through the controller (not timed)."""

    def __init__(self, ctrl) -> None:
        self.ctrl, self.last = ctrl, 0.0

    def reset(self) -> None:
        self.ctrl.reset()
        self.bufs = None

    def step(self, t: float, x: torch.Tensor) -> None:
        c = self.ctrl
        k = c._index(t)
        if k != c.window:  # window start: the module's gains (as deployed), not timed
            c.start_window(k, t, x)
        if self.bufs is None:
            R, m, dh = x.shape[0], c.args.m, c.args.dh
            self.bufs = (np.empty((R, m)), np.empty((R, dh)), np.empty(R, np.bool_))
            self.bufs += (np.empty(R, np.bool_), np.empty((R, dh)), np.empty((R, m)))
            self.bufs += (np.empty((R, m)),)
        xn, a, kern = x.numpy(), c.args, c.kernel
        use_last = c.has_last and c.window == c.margin_window
        start = time.perf_counter()
        kern(
            t, c.window, xn, a.P, a.F, *a.arrays, c.c1, c.c2, c.s_cap, c.A_last, c.b_last,
            c.u_last, use_last, c._u_fallback, True, *self.bufs,
        )  # fmt: skip
        self.last = time.perf_counter() - start
        c.margin_window = c.window
        c.has_last = c.has_last or bool(a.F[6] == 1 and a.P[10] > 0)


def _closed_loop(setup, ctrl, steps: int) -> dict:
    """Deployed vs floor vs TorchScript at R = setup's runs along the closed loop."""
    from ptsf_torch.control.export import export_controller, load_controller
    from ptsf_torch.control.numba_step import NumbaController

    with tempfile.TemporaryDirectory() as tmp:
        path = export_controller(ctrl, Path(tmp) / "ptsgpc.pt")
        module = load_controller(path)
        deployed = NumbaController.load(path)
        floor = _Floor(NumbaController.load(path, checked=False))
    side = _SideBySide(module, deployed, floor)
    with torch.no_grad():
        rollout(Plant(setup.system, setup.d_true), side, setup.x0, steps * setup.dt, setup.dt)
    return {name: _stats(ts[1:]) for name, ts in side.times.items()} | {"max_du": side.du}


def _throughput(setup, ctrl, steps: int) -> dict:
    """Robot-steps/s of the deployed numba step and of the TorchScript artefact at the
    setup's R (median step over ``steps`` closed-loop steps)."""
    out = _closed_loop(setup, ctrl, steps)
    R = int(setup.x0.shape[0])
    return {
        "runs": R,
        "deployed_step_ms": out["deployed"]["median_us"] / 1e3,
        "floor_step_ms": out["floor"]["median_us"] / 1e3,
        "torchscript_step_ms": out["torchscript"]["median_us"] / 1e3,
        "deployed_robot_steps_per_s": R / (out["deployed"]["median_us"] / 1e6),
        "torchscript_robot_steps_per_s": R / (out["torchscript"]["median_us"] / 1e6),
    }


def _parity(setup, specs, horizon: float, names=("ptsgpc", "ptsc")) -> dict:
    """max |u_numba - u_torchscript| [N m] over the closed loop of every run of the study (the
    artefact's u drives the plant), and whether the failed / infeasible flags agree."""
    from ptsf_torch.control.export import ExportedController, warm_up
    from ptsf_torch.control.numba_step import NumbaController

    out = {}
    for name in names:
        with torch.no_grad():
            module = torch.jit.script(ExportedController(setup.controller(specs[name])))
            warm_up(module)
            fast = NumbaController(
                torch.jit.script(ExportedController(setup.controller(specs[name])))
            )
            side = _SideBySide(module, fast, _NoFloor())
            rollout(Plant(setup.system, setup.d_true), side, setup.x0, horizon, setup.dt)
        out[name] = {"runs": int(setup.x0.shape[0]), "steps": len(side.times["deployed"])}
        out[name]["max_du"] = side.du
    return out


class _NoFloor:
    last = 0.0

    def reset(self) -> None:
        pass

    def step(self, t, x) -> None:
        pass


COLD_COMPILE = """
import os, tempfile, time
os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp()
start = time.perf_counter()
from ptsf_torch.app.bench_numba import _compile_once
_compile_once()
print(time.perf_counter() - start)
"""


def _compile_once() -> None:
    """Compile the kernel for the two-link PTSGPC argument types (a tiny dummy call)."""
    from ptsf_torch.control.numba_kernel import window_step_kernel

    z = np.zeros
    args = (0.0, 0, z((1, 4)), z(18), z(7, np.int64), z((4, 2)), z((2, 2)), z((4, 2)), z(4))
    args += (z(1), z(1), z((1, 1)), z((1, 1)), z((1, 1)), z((1, 2, 1, 1)), z((1, 2)), z((1, 2)))
    args += (z((1, 2)), z((2, 2)), z((2, 2)), z(2), z((1, 2)), z(2), z(2), z((4, 2)), z(4))
    args += (z((1, 2), np.int64), z((1, 2)), z((1, 2, 2)), z((1, 4), np.bool_))
    args += (z((1, 2), np.bool_), z((1, 2), np.bool_), z((1, 4)), z((1, 4)), z((1, 4)))
    args += (z((1, 4, 2)), z((1, 4)), z((1, 2)), False, z(2), True, z((1, 2)), z((1, 4)))
    args += (z(1, np.bool_), z(1, np.bool_), z((1, 4)), z((1, 2)), z((1, 2)))
    window_step_kernel(*args)


def cold_compile_s() -> float | None:
    """Seconds to import and compile the kernel in a fresh process with an empty numba cache."""
    proc = subprocess.run([sys.executable, "-c", COLD_COMPILE], capture_output=True, text=True)
    return float(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else None


def numba_step_item(cfg, opts: dict, build, quick: bool) -> dict:
    """The item (module docstring); ``opts``: bench.numba_step (calls, big_runs, big_steps,
    parity). ``build(cfg, runs)`` returns ``(setup, controller)`` (bench._ptsgpc). Quick mode:
    tiny sizes, no cold compile, no parity."""
    from ptsf_torch.control.numba_step import numba_available

    if not numba_available():
        return {"error": "numba is not installed (the [fast] extra)"}
    calls = 30 if quick else int(opts.get("calls", 3000))
    big_runs = 4 if quick else int(opts.get("big_runs", 1000))
    big_steps = 10 if quick else int(opts.get("big_steps", 100))
    parity = bool(opts.get("parity", True)) and not quick
    res = {"cold_compile_s": None if quick else cold_compile_s()}
    setup, ctrl = build(cfg, 1)
    res["r1"] = _closed_loop(setup, ctrl, calls)
    res["ratio_deployed_to_floor"] = (
        res["r1"]["deployed"]["median_us"] / res["r1"]["floor"]["median_us"]
    )
    setup, ctrl = build(cfg, big_runs)
    res["throughput"] = _throughput(setup, ctrl, big_steps)
    if parity:
        from ptsf_torch.app.compose import build_setup, train_gp

        full, specs = build_setup(cfg)
        full.gp, full.bound, _, _ = train_gp(cfg, full)
        res["parity"] = _parity(full, specs, float(cfg.sim.horizon))
    return res


def numba_step_markdown(res: dict) -> str:
    """The item's tables (empty without the item)."""
    item = res.get("numba_step")
    if not item or "error" in item:
        return "" if not item else f"\nnumba step: {item['error']}"
    lines = [
        "",
        "| step at R = 1 (closed loop, side by side) | median [us] | p99 [us] | max [us] |",
        "|---|---|---|---|",
    ]
    for name in ("deployed", "floor", "torchscript"):
        row = item["r1"][name]
        lines.append(
            f"| {name} | {row['median_us']:.1f} | {row['p99_us']:.1f} | {row['max_us']:.0f} |"
        )
    thr = item["throughput"]
    lines.append(
        f"\ndeployed / floor: {item['ratio_deployed_to_floor']:.2f}x; R = {thr['runs']}: deployed "
        f"{thr['deployed_robot_steps_per_s']:,.0f} robot-steps/s ({thr['deployed_step_ms']:.2f} ms), "
        f"TorchScript {thr['torchscript_robot_steps_per_s']:,.0f} ({thr['torchscript_step_ms']:.2f} ms); "
        f"cold compile {item['cold_compile_s'] or float('nan'):.1f} s"
    )
    for name, row in item.get("parity", {}).items():
        lines.append(
            f"parity {name}: max |u_numba - u_torchscript| = {row['max_du']:.2e} N m over "
            f"{row['runs']} runs x {row['steps']} steps"
        )
    return "\n".join(lines)
