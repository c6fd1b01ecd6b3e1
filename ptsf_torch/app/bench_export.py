"""Benchmark item "exported controller step": the TorchScript artefact
of the single-robot PTSGPC filter (ptsf_torch.control.export), loaded from disk and run in the closed loop
of the default experiment, one step timed at a time; in the same run the fused library controller
(ptsf_torch.control.fused: window starts on the library path, the rest one scripted call) and the library
controller for comparison.

**Parity with a finished study** (:func:`recorded_parity`, ``python -m ptsf_torch.app.bench_export
RUN_DIR``): each filter controller of a run folder is exported (``load_run(...).controller``),
loaded from disk and driven only by the recorded ``(t, x)`` of every run and step of
rollouts.npz; the result is max |u_artefact - u_recorded| [N m] over all of them, window starts
included (the artefact chooses the gains itself, by the run's gain policy). Exact parity needs
a study saved with ``output.array_dtype=float64`` (float32 arrays round the states).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout

__all__ = [
    "Timed",
    "exported_step_item",
    "exported_step_markdown",
    "recorded_parity",
    "step_stats",
]


class Timed:
    """Controller wrapper recording the wall time of every control step."""

    def __init__(self, ctrl) -> None:
        self.ctrl, self.times = ctrl, []

    def reset(self, t0, x0):
        self.ctrl.reset(t0, x0)

    def __call__(self, t, x):
        start = time.perf_counter()
        out = self.ctrl(t, x)
        self.times.append(time.perf_counter() - start)
        return out


class _TimedModule:
    """The loaded artefact as a rollout controller, recording each step's wall time."""

    def __init__(self, module) -> None:
        self.module, self.times = module, []

    def reset(self, t0, x0) -> None:
        self.module.reset()

    def __call__(self, t, x):
        start = time.perf_counter()
        u, slack, infeasible, failed = self.module(float(t), x)
        self.times.append(time.perf_counter() - start)
        return u, {"slack": slack, "infeasible": infeasible, "qp_failed": failed}


def step_stats(seconds: list[float], setup) -> dict:
    """Steps, median, p99 and max [ms] of per-step wall times, and the window-start steps."""
    ms = np.asarray(seconds) * 1e3
    starts = [int(round(t0 / setup.dt)) for t0, _ in setup.schedule.windows]
    return {
        "steps": int(ms.size),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "window_start_ms": [float(ms[k]) for k in starts if k < ms.size],
    }


def exported_step_item(cfg, steps: int, build) -> dict:
    """Median / p99 of the exported controller's step (1 robot) over ``steps`` closed-loop steps,
    and of the library controller on the same setup. ``build(cfg, runs)`` returns ``(setup,
    controller)`` (bench._ptsgpc)."""
    from ptsf_torch.control.export import export_controller, load_controller
    from ptsf_torch.control.fused import fuse

    setup, ctrl = build(cfg, 1)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = export_controller(ctrl, Path(tmp) / "ptsgpc.pt")
        export_s = time.perf_counter() - start
        size = path.stat().st_size
        module = load_controller(path)
    plant, horizon = Plant(setup.system, setup.d_true), steps * setup.dt
    timed = _TimedModule(module)
    with torch.no_grad():
        rollout(plant, timed, setup.x0, horizon, setup.dt, setup.method)
    library = Timed(ctrl)
    with torch.no_grad():
        rollout(plant, library, setup.x0, horizon, setup.dt, setup.method)
        fused = Timed(fuse(build(cfg, 1)[1]))
        rollout(plant, fused, setup.x0, horizon, setup.dt, setup.method)
    return {
        "exported": step_stats(timed.times, setup),
        "library": step_stats(library.times, setup),
        "fused": step_stats(fused.times, setup),
        "export_s": export_s,
        "artefact_bytes": size,
        "note": "the artefact chooses window-start gains by the run's gain policy (feasible: its LP)",
    }


def exported_step_markdown(res: dict) -> str:
    """The item's table (empty without the item)."""
    item = res.get("exported_step")
    if not item:
        return ""
    lines = [
        "",
        "| controller (1 robot) | step median [ms] | p99 [ms] | max [ms] | window starts [ms] |",
        "|---|---|---|---|---|",
    ]
    for name in ("exported", "fused", "library"):
        row = item[name]
        starts = ", ".join(f"{v:.2f}" for v in row["window_start_ms"])
        lines.append(
            f"| {name} | {row['median_ms']:.3f} | {row['p99_ms']:.3f} | {row['max_ms']:.2f} | {starts} |"
        )
    lines.append(
        f"\nexport (script + save): {item['export_s']:.2f} s, artefact {item['artefact_bytes'] / 1e6:.2f} MB"
    )
    return "\n".join(lines)


def replay(module, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The artefact ``module`` driven by the states ``x (R, T + 1, n)`` at the times ``t
    (T + 1,)``: its ``u (R, T, m)`` and ``failed (R, T)`` at the first T states (reset first)."""
    module.reset()
    us, failed = [], []
    for k in range(x.shape[1] - 1):
        u, _, _, bad = module(float(t[k]), x[:, k].contiguous())
        us.append(u)
        failed.append(bad)
    return torch.stack(us, 1), torch.stack(failed, 1)


def recorded_parity(run_dir, names: list[str] | None = None) -> dict[str, dict]:
    """Per filter controller of the finished run in ``run_dir`` (all that export, or
    ``names``): ``max_abs_du`` [N m] between the artefact driven by the recorded (t, x) and
    the recorded u (module docstring), ``steps`` compared and ``failed`` steps of the
    artefact; a controller the artefact cannot hold gives ``{"error": message}``."""
    from ptsf_torch.app.runs import load_run
    from ptsf_torch.control.controllers import SafetyFilterController
    from ptsf_torch.control.export import export_controller, load_controller
    from ptsf_torch.core.exceptions import ConfigError

    run = load_run(run_dir)
    out: dict[str, dict] = {}
    for name in names or run.controllers:
        ctrl = run.controller(name)
        if not isinstance(ctrl, SafetyFilterController):
            continue
        ro = run.rollout(name)
        with tempfile.TemporaryDirectory() as tmp:
            try:
                module = load_controller(export_controller(ctrl, Path(tmp) / f"{name}.pt"))
            except ConfigError as err:
                out[name] = {"error": str(err)}
                continue
        with torch.no_grad():
            u, failed = replay(module, ro.t, ro.x)
        out[name] = {
            "max_abs_du": float((u - ro.u).abs().max()),
            "steps": int(u.shape[0] * u.shape[1]),
            "failed": int(failed.sum()),
        }
    return out


if __name__ == "__main__":
    import json
    import sys

    for folder in sys.argv[1:]:
        print(folder, json.dumps(recorded_parity(folder), indent=1))
