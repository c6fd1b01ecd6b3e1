"""Benchmark item "robot dynamics": time of one batched ``dynamics_terms`` call (M, C, G) for
R = 1, 100, 1000 states per backend and robot (conf/robot/*.yaml, ``bench.robot_dynamics``).

Rows: ``autograd`` (URDFArm, the reference), ``pinocchio`` (the backend as shipped: C and G by
Pinocchio's C++ batch loop ``rneaInParallel``, M by a Python loop over ``crba``) and
``pinocchio_loop`` (every term by a Python loop over single-state Pinocchio calls, the
alternative the shipped backend was chosen against). Each entry is the median of ``repeats``
calls at random states (no autograd graph) with the torch thread count of ``bench.threads``.
The acceptance ratio: autograd / pinocchio at R = 100 on the iiwa (target: >= 50x).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

__all__ = ["robot_dynamics_item", "robot_dynamics_markdown"]


def _robot(name: str, backend: str):
    from hydra.utils import instantiate

    from ptsf_torch.app.config import config_dir

    node = OmegaConf.load(config_dir() / "robot" / f"{name}.yaml")
    node.backend = backend
    return instantiate(node)


def _loop_terms(arm, q: torch.Tensor, dq: torch.Tensor):
    """M, C, G by a Python loop of single-state Pinocchio calls (crba, rnea of the gravity-free
    model, computeGeneralizedGravity): the alternative to the batched C++ loop."""
    eng, pin = arm.engine, arm.engine.pin
    qn, vn = q.numpy(), dq.numpy()
    B, m = qn.shape
    M, C, G = np.empty((B, m, m)), np.empty((B, m)), np.empty((B, m))
    zero = np.zeros(m)
    for b in range(B):
        M[b] = pin.crba(eng.model, eng.data, qn[b])
        C[b] = pin.rnea(eng.model0, eng.data0, qn[b], vn[b], zero)
        G[b] = pin.computeGeneralizedGravity(eng.model, eng.data, qn[b])
    return tuple(torch.from_numpy(a) for a in (M, C, G))


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _time_robot(name: str, backends, sizes, repeats: int) -> list[dict]:
    rows = []
    arms = {b: _robot(name, b) for b in backends}
    if "pinocchio" in arms:
        arms["pinocchio_loop"] = arms["pinocchio"]
    gen = torch.Generator().manual_seed(0)
    for R in sizes:
        m = next(iter(arms.values())).dof
        q = (2 * torch.rand(R, m, generator=gen, dtype=torch.float64) - 1) * 1.5
        dq = torch.randn(R, m, generator=gen, dtype=torch.float64)
        for kind, arm in arms.items():
            call = _loop_terms if kind == "pinocchio_loop" else type(arm).dynamics_terms
            fn = lambda call=call, arm=arm, q=q, dq=dq: call(arm, q, dq)  # noqa: E731
            with torch.no_grad():
                sec = _median_s(fn, repeats if R < 1000 or kind != "autograd" else 2)
            rows.append({"robot": name, "backend": kind, "R": R, "dof": m, "ms": sec * 1e3})
    return rows


def robot_dynamics_item(node: DictConfig | None, quick: bool) -> dict | None:
    """The item's results (None: ``bench.robot_dynamics.enabled`` false or absent)."""
    if node is None or not node.enabled:
        return None
    print("robot dynamics (batched M, C, G per backend and robot) ...", flush=True)
    sizes = [1, 10] if quick else list(node.batch_sizes)
    robots = list(node.robots)[:1] if quick else list(node.robots)
    rows = []
    for name in robots:
        rows += _time_robot(name, list(node.backends), sizes, 2 if quick else int(node.repeats))
    ms = {(r["robot"], r["backend"], r["R"]): r["ms"] for r in rows}
    key = ("iiwa7", "autograd", 100), ("iiwa7", "pinocchio", 100)
    speedup = ms[key[0]] / ms[key[1]] if all(k in ms for k in key) else None
    return {
        "rows": rows,
        "threads": torch.get_num_threads(),
        "speedup_iiwa7_r100": speedup,
        "target_speedup": float(node.target_speedup),
        "met": None if speedup is None else speedup >= float(node.target_speedup),
    }


def robot_dynamics_markdown(res: dict) -> str:
    """Markdown table of the item (empty string when it did not run)."""
    item = res.get("robot_dynamics")
    if not item:
        return ""
    sizes = sorted({r["R"] for r in item["rows"]})
    head = "| robot | backend | " + " | ".join(f"R={R} [ms]" for R in sizes) + " |"
    lines = ["", "Robot dynamics: one batched M, C, G call (median)", "", head]
    lines.append("|" + "---|" * (2 + len(sizes)))
    cells: dict = {}
    for r in item["rows"]:
        cells.setdefault((r["robot"], r["backend"]), {})[r["R"]] = r["ms"]
    for (robot, backend), by_r in cells.items():
        vals = " | ".join(f"{by_r[R]:.3f}" if R in by_r else "-" for R in sizes)
        lines.append(f"| {robot} | {backend} | {vals} |")
    s = item["speedup_iiwa7_r100"]
    if s is not None:
        verdict = "met" if item["met"] else "NOT met"
        lines.append(
            f"\niiwa7, R=100: pinocchio {s:.1f}x faster than autograd (target >= "
            f"{item['target_speedup']:.0f}x: {verdict}; torch threads {item['threads']})"
        )
    return "\n".join(lines) + "\n"


def study_report(run_dir) -> dict:
    """Per controller of a finished study (``metrics.json`` + ``rollouts.npz`` in ``run_dir``):
    PTSf rates per window (tolerant, strict, certified), infeasible QP steps with the barrier
    rows that needed slack (steps and largest slack per row), and the torque-limit activity
    (fraction of steps with some input on its bound, per joint; the bounds from the run's
    ``.hydra/config.yaml``, resolved as compose.build_setup does)."""
    import json
    from pathlib import Path

    from ptsf_torch.app.runs import load_arrays
    from ptsf_torch.sim.metrics import input_saturation

    run_dir = Path(run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    arrays = load_arrays(run_dir / "rollouts.npz")
    lo, hi = _study_bounds(run_dir)
    out = {"wall_s": metrics.get("timings_s", {}).get("total"), "u_min": lo, "u_max": hi}
    names = metrics.get("barrier_names") or metrics.get("barrier", {}).get("names")
    for ctrl, c in metrics["controllers"].items():
        row = {k: c.get(k) for k in ("ptsf_rate", "ptsf_rate_strict", "ptsf_rate_certified")}
        row["qp_infeasible_steps"] = c.get("qp_infeasible_steps")
        row["qp_infeasible_runs"] = c.get("qp_infeasible_runs")
        slack = arrays.get(f"{ctrl}/slack")
        if slack is not None:
            pos = slack > 0
            rows = np.nonzero(pos.any((0, 1)))[0]
            row["slack_rows"] = {
                (names[i] if names else str(i)): {
                    "steps": int(pos[..., i].sum()),
                    "max_slack": float(slack[..., i].max()),
                }
                for i in rows
            }
        u = torch.from_numpy(arrays[f"{ctrl}/u"])
        if lo is not None or hi is not None:
            steps = u.shape[0] * u.shape[1]
            sat_any = input_saturation(u, lo, hi, any_joint=True)
            sat = input_saturation(u, lo, hi)
            row["torque_limit_active_fraction"] = float(sat_any.sum()) / steps
            row["torque_limit_active_fraction_per_joint"] = (sat.sum(0).double() / steps).tolist()
            row["torque_limit_active_runs"] = int((sat_any > 0).sum())
        out[ctrl] = row
    return out


def _study_bounds(run_dir):
    """The study's QP input bounds from its Hydra record (robot.torque_limits=urdf: the URDF's
    effort limits, resolved as compose.build_setup does); the record is data from the folder,
    so its robot node's targets pass app.targets' allow-list before it is built."""
    from hydra.utils import instantiate

    from ptsf_torch.app.targets import check_targets
    from ptsf_torch.dynamics.robots import resolve_input_limits

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    check_targets(cfg.robot, source=f"run folder {run_dir} (.hydra/config.yaml)", prefix="robot")
    robot = instantiate(cfg.robot)
    u_min, u_max = (OmegaConf.to_container(cfg.qp)[k] for k in ("u_min", "u_max"))
    return resolve_input_limits(robot, u_min=u_min, u_max=u_max)


def main(argv=None) -> None:
    """``python -m ptsf_torch.app.bench_robots RUN_DIR [RUN_DIR ...]``: :func:`study_report` of
    finished studies as JSON."""
    import json
    import sys

    for run_dir in argv if argv is not None else sys.argv[1:]:
        print(json.dumps({str(run_dir): study_report(run_dir)}, indent=1))


if __name__ == "__main__":
    main()
