"""Benchmark command: ``python -m ptsf_torch.bench`` (config ``conf/bench.yaml``).

Measures on the current machine, in one run:

1. control-step latency of one robot (GP mean + variance with the configured data set, error
   bound, barrier chain, QP filter): median and p99 over ``latency_steps`` steps of a rollout;
2. batched throughput of the same step (robot-steps per second) for each of ``batch_sizes``;
   then the exported controller's step (``bench.exported_step``; bench_export):
   the TorchScript artefact of the single-robot filter in the closed loop, with the library's
   step in the same run;
3. wall time, phases and peak memory of the full two-link experiment (a child process);
4. GP training time and peak memory for each of ``gp_sizes`` (fixed and optimised
   hyperparameters; child processes);
5. a straightforward baseline written the way a user would without this project (one run at a
   time, one cvxpy solve per step, the exact GP posterior recomputed per step with a dense
   solve), measured on ``baseline_steps`` steps and extrapolated to the full experiment, with
   the speed-up ratios measured in the same run;
6. the cost of the guarantee features: the single-robot step and the batched step at
   R = 100 with the paper's filter (Theorem 1 gains, no margin), with the sampled-data margin,
   and with the margin plus the feasibility-aware gains (an LP per run at each window start),
   each measured in the same run;
7. robot dynamics (``bench.robot_dynamics``): batched M, C, G per backend and robot;
8. streaming memory (opt-in: ``bench.streaming.enabled=true``, alone with
   ``bench.streaming.only=true``): peak RSS and wall of the two-link experiment as child
   processes for 250 runs unbatched and 2000 and 10000 runs with ``sim.batch_size=250``
   (``bench.streaming.horizon=...`` shortens ``sim.horizon``), and the ratio of the largest
   study's peak to the first one's;
9. fine-tuning (``bench.finetune``): wall time of the default fine-tuning run.

Items run in this order and are numbered as they run (``k/N``; disabled ones are left out).
``bench.quick=true`` is a seconds-long smoke mode (tiny sizes, the full experiment at 2 runs x
0.05 s, no fine-tuning): its numbers are not meaningful, and it gives no target verdicts (the
``met`` column is n/a). No timing is asserted in the test suite; the smoke test runs ``bench.quick=true``.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from ptsf_torch.app.bench_export import Timed as _Timed
from ptsf_torch.app.bench_export import exported_step_item, exported_step_markdown, step_stats
from ptsf_torch.app.bench_finetune import finetune_item, train_child
from ptsf_torch.app.bench_numba import numba_step_item, numba_step_markdown
from ptsf_torch.app.bench_robots import robot_dynamics_item, robot_dynamics_markdown
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.controllers import PTSGPC
from ptsf_torch.core.io import atomic_write_bytes, atomic_write_json
from ptsf_torch.core.memory import peak_rss_gib
from ptsf_torch.dynamics.systems import Plant

__all__ = [
    "main",
    "control_step_latency",
    "batched_throughput",
    "baseline_step",
    "guarantee_costs",
    "streaming_memory",
]

#: the variants of item 6: config overrides on top of the benchmarked config
GUARANTEE_VARIANTS = {
    "paper filter (theorem1 gains, no margin)": {
        "safety.gains.kind": "theorem1",
        "safety.sampled_data.constant": 0.0,
        "safety.sampled_data.drift_factor": 0.0,
    },
    "+ sampled-data margin": {"safety.gains.kind": "theorem1"},
    "+ margin + feasible gains (default)": {},
}


def _ptsgpc(cfg: DictConfig, runs: int):
    from ptsf_torch.app.compose import build_setup, train_gp

    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    cfg.runs = runs
    setup, _ = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    return setup, setup.controller(PTSGPC)


def control_step_latency(cfg: DictConfig, steps: int) -> dict:
    setup, ctrl = _ptsgpc(cfg, 1)
    timed = _Timed(ctrl)
    from ptsf_torch.sim.rollout import rollout

    rollout(
        Plant(setup.system, setup.d_true), timed, setup.x0, steps * setup.dt, setup.dt, setup.method
    )
    return {
        **step_stats(timed.times, setup),
        "note": "includes the gain/cap computation at each window start (t = 0 and t = 1 s)",
    }


def guarantee_costs(cfg: DictConfig, steps: int, batch_steps: int) -> list[dict]:
    """Item 6: per-step cost of the sampled-data margin and the feasibility-aware gains."""
    rows = []
    for name, overrides in GUARANTEE_VARIANTS.items():
        variant = cfg.copy()
        OmegaConf.set_struct(variant, False)
        for key, value in overrides.items():
            OmegaConf.update(variant, key, value)
        lat = control_step_latency(variant, steps)
        (thr,) = batched_throughput(variant, [100], batch_steps)
        rows.append(
            {
                "variant": name,
                "median_ms": lat["median_ms"],
                "p99_ms": lat["p99_ms"],
                "window_start_ms": lat["window_start_ms"],
                "r100_step_ms": thr["step_ms"],
            }
        )
    return rows


def batched_throughput(cfg: DictConfig, batch_sizes, steps: int) -> list[dict]:
    from ptsf_torch.sim.rollout import rollout

    rows = []
    for R in batch_sizes:
        setup, ctrl = _ptsgpc(cfg, int(R))
        timed = _Timed(ctrl)
        rollout(
            Plant(setup.system, setup.d_true),
            timed,
            setup.x0,
            steps * setup.dt,
            setup.dt,
            setup.method,
        )
        per_step = statistics.median(timed.times[1:]) if len(timed.times) > 1 else timed.times[0]
        rows.append({"runs": int(R), "step_ms": per_step * 1e3, "robot_steps_per_s": R / per_step})
    return rows


# ------------------------------------------------------------------------------------ baseline
def baseline_step(cfg: DictConfig, steps: int) -> dict:
    """A user's straightforward loop: numpy + cvxpy, one run, no batching, no caching.

    Per step: the GP posterior of each output by a dense solve with the N x N Gram matrix, the
    hand-derived chain of the four linear barriers, a fresh cvxpy solve (Clarabel)."""
    p = _baseline_problem(cfg)
    x = p.x0.copy()
    times = {"gp": [], "qp": [], "total": []}
    for k in range(steps):
        start = time.perf_counter()
        xdot = _baseline_control(p, x, k * p.dt, times)
        times["total"].append(time.perf_counter() - start)
        x = x + p.dt * xdot
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    return {"steps": steps, "step_ms": med["total"], "gp_ms": med["gp"], "qp_ms": med["qp"]}


def _baseline_problem(cfg: DictConfig) -> SimpleNamespace:
    """The baseline's one-run data, Gram matrix, bound constant, barrier rows and gains."""
    import cvxpy as cp

    from ptsf_torch.learning.bound import ErrorBound
    from ptsf_torch.learning.data import InputMap, make_dataset, paper_box

    setup, _ = _ptsgpc(cfg, 1)
    data = make_dataset(
        setup.d_true,
        1,
        InputMap("x1", 2, 4),
        paper_box(),
        cfg.data.num_points,
        generator=torch.Generator().manual_seed(0),
    )
    X, Y = data.inputs[0].numpy(), data.targets[0].numpy()
    ls, sf2, sn2 = 0.4, 1.0, 0.01**2
    K = sf2 * np.exp(-0.5 * ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1) / ls**2)
    return SimpleNamespace(
        setup=setup,
        X=X,
        Y=Y,
        K=K + sn2 * np.eye(len(X)),
        ls=ls,
        sf2=sf2,
        sqrt_beta=math.sqrt(ErrorBound.from_gp(setup.gp).beta),
        normals=setup.barrier.normals.numpy(),
        offsets=setup.barrier.offsets.numpy(),
        u=cp.Variable(2),
        x0=setup.x0[0].numpy(),
        kp=np.asarray(cfg.nominal.kp),
        kd=np.asarray(cfg.nominal.kd),
        c1=1.1,
        c2=1.0,
        alpha=cfg.safety.alpha,
        T=setup.schedule.windows[0][1],
        dt=cfg.sim.dt,
    )


def _baseline_control(p: SimpleNamespace, x: np.ndarray, t: float, times: dict) -> np.ndarray:
    """One baseline step at (t, x): nominal PD, dense GP posterior, the chain by hand, a fresh
    cvxpy QP; returns the state derivative with the filtered input."""
    import cvxpy as cp

    q, dq = x[:2], x[2:]
    ref = p.setup.reference
    u_nom = p.kp * (ref.derivative(t).numpy() - q) + p.kd * (ref.derivative(t, 1).numpy() - dq)
    ks = p.sf2 * np.exp(-0.5 * ((p.X - q) ** 2).sum(-1) / p.ls**2)
    g0 = time.perf_counter()
    mu = ks @ np.linalg.solve(p.K, p.Y)
    var = p.sf2 - ks @ np.linalg.solve(p.K, ks)
    eta = p.sqrt_beta * math.sqrt(max(var, 0.0)) + 0.08
    times["gp"].append(time.perf_counter() - g0)
    f, g = (v[0].numpy() for v in p.setup.system.f_and_g(torch.as_tensor(x).unsqueeze(0)))
    T, s = p.T, min(t, 0.99 * p.T)
    phi = (T / (T - s)) ** 2 + p.alpha * s**2
    dphi = 2 * T**2 / (T - s) ** 3 + 2 * p.alpha * s
    h, dh = p.normals @ q + p.offsets, p.normals @ dq
    A = p.normals @ g
    b = -(
        p.normals @ (f + mu)
        - np.abs(p.normals).sum(1) * eta
        + (p.c1 * dphi + p.c1 * p.c2 * phi**2) * h
        + (p.c1 + p.c2) * phi * dh
    )
    q0 = time.perf_counter()
    prob = cp.Problem(cp.Minimize(cp.sum_squares(p.u - u_nom)), [A @ p.u >= b])
    prob.solve(solver="CLARABEL")
    u_safe = p.u.value if p.u.value is not None else u_nom
    times["qp"].append(time.perf_counter() - q0)
    return np.concatenate([dq, f + g @ u_safe + mu])


# --------------------------------------------------------------------------- child processes
def _gp_training_child(num_points: int, optimize: bool, iterations: int) -> dict:
    from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
    from ptsf_torch.learning.data import InputMap, make_dataset
    from ptsf_torch.learning.gp import MultiOutputGP

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    k = round(math.sqrt(num_points))
    box = [[-2 * math.pi, 2 * math.pi]] * 2
    data = make_dataset(
        unc, 1, InputMap("x1", 2, 4), box, k * k, generator=torch.Generator().manual_seed(0)
    )
    gp = MultiOutputGP(data)
    start = time.perf_counter()
    out = {"num_points": k * k, "optimize": optimize}
    if optimize:
        losses = gp.fit(iterations, 0.05, progress=False)
        out["iterations"] = iterations
        out["per_iteration_s"] = (time.perf_counter() - start) / max(iterations, 1)
        out["final_loss"] = losses[-1] if losses else None
    with torch.no_grad():
        gp.posterior(torch.zeros(1, 1, 2, dtype=torch.float64))
        out["seconds"] = time.perf_counter() - start
        out["structure"] = "kronecker" if "kron" in gp.posterior_cache() else "dense"
    out["peak_rss_gib"] = peak_rss_gib()
    return out


def _in_child(fn, *args):
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def startup_times(repeats: int) -> dict:
    """Item 0: wall seconds of ``python -c "import ptsf_torch"`` and of
    ``python -m ptsf_torch.train --help`` in fresh processes, the median of ``repeats`` each."""

    def wall(cmd: list[str]) -> float:
        start = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=True)
        return time.perf_counter() - start

    commands = {
        "import_s": [sys.executable, "-c", "import ptsf_torch"],
        "help_s": [sys.executable, "-m", "ptsf_torch.train", "--help"],
    }
    out = {
        key: statistics.median(wall(cmd) for _ in range(repeats)) for key, cmd in commands.items()
    }
    out["repeats"] = repeats
    return out


def full_experiment(overrides: list[str]) -> dict:
    metrics, wall, error = train_child(overrides, "metrics.json")
    if error:
        return {"error": error, "wall_s": wall}
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "wall_s": wall,
        "phases_s": metrics.get("timings_s", {}),
        "peak_rss_gib": metrics.get("peak_rss_gib", usage.ru_maxrss / 2**20),
        "runs": metrics["runs"],
        "controllers": list(metrics["controllers"]),
        "ptsf_rate": {k: v["ptsf_rate"] for k, v in metrics["controllers"].items()},
    }


#: item 7: (runs, sim.batch_size) of each child study (None: one batch); quick mode's sizes
STREAMING_STUDIES = ((250, None), (2000, 250), (10000, 250))
STREAMING_QUICK = ((4, None), (8, 4), (16, 4))


def _streaming_options(b: DictConfig, quick: bool) -> dict:
    """``bench.streaming`` (conf/bench.yaml, ``bench.streaming.<key>=...``): enabled, only,
    horizon (null: the config's), save_arrays, studies ([[runs, batch_size or null], ...])."""
    node = OmegaConf.select(b, "streaming", default=None)
    opts = OmegaConf.to_container(node) if node is not None else {}
    studies = opts.get("studies") or STREAMING_STUDIES
    horizon = opts.get("horizon")
    if quick:  # seconds-long smoke mode: tiny studies whatever the config says
        studies, horizon = STREAMING_QUICK, 0.02
    return {
        "enabled": bool(opts.get("enabled", False) or opts.get("only", False)),
        "only": bool(opts.get("only", False)),
        "horizon": horizon,
        "save_arrays": bool(opts.get("save_arrays", True)),
        "studies": [(int(r), None if s is None else int(s)) for r, s in studies],
    }


def _train_child(overrides: list[str], out_dir: Path) -> dict:
    """``python -m ptsf_torch.train`` with ``overrides`` into ``out_dir``: wall time and the
    child's own peak RSS (os.wait4: this child alone, not every child so far)."""
    cmd = [sys.executable, "-m", "ptsf_torch.app.train", *overrides, f"hydra.run.dir={out_dir}"]
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "child.log", "wb") as log:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    row = {"wall_s": wall, "peak_rss_gib": usage.ru_maxrss / 2**20}
    if proc.returncode != 0:
        row["error"] = (out_dir / "child.log").read_text(errors="replace")[-2000:]
        return row
    metrics = json.loads((out_dir / "metrics.json").read_text())
    row["peak_rss_gib_reported"] = metrics.get("peak_rss_gib")
    row["phases_s"] = metrics.get("timings_s", {})
    row["ptsf_rate_strict"] = {k: v["ptsf_rate_strict"] for k, v in metrics["controllers"].items()}
    return row


def streaming_memory(base: list[str], studies, horizon=None, save_arrays: bool = True) -> dict:
    """Item 7: peak RSS and wall of the experiment ``base`` (overrides) as a child process per
    (runs, batch_size) of ``studies``, without figures, ``sim.horizon=horizon`` if given; and
    ``peak_ratio``: the last study's peak over the first one's (e.g. 10000 runs in batches of
    250 against 250 runs in one batch)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (runs, batch) in enumerate(studies):
            overrides = [*base, f"runs={runs}", "output.figures=false", "skip_finished=false"]
            overrides.append(f"output.save_arrays={str(bool(save_arrays)).lower()}")
            if batch is not None:
                overrides.append(f"sim.batch_size={batch}")
            if horizon is not None:
                overrides.append(f"sim.horizon={horizon}")
            print(f"   streaming: runs={runs} batch_size={batch} ...", flush=True)
            row = {"runs": runs, "batch_size": batch}
            row.update(_train_child(overrides, Path(tmp) / f"study-{i}"))
            rows.append(row)
    ok = [r for r in rows if "error" not in r]
    ratio = ok[-1]["peak_rss_gib"] / ok[0]["peak_rss_gib"] if len(ok) == len(rows) else None
    return {
        "horizon_s": horizon,
        "save_arrays": save_arrays,
        "studies": rows,
        "peak_ratio": ratio,
        "peak_ratio_of": f"runs={rows[-1]['runs']} over runs={rows[0]['runs']}",
    }


def _streaming_table(st: dict) -> list[str]:
    horizon = "config" if st["horizon_s"] is None else f"{st['horizon_s']:g} s"
    lines = [
        "",
        "| runs | sim.batch_size | horizon | wall [s] | peak RSS [GiB] | peak / first |",
        "|---|---|---|---|---|---|",
    ]
    first = st["studies"][0].get("peak_rss_gib")
    for r in st["studies"]:
        if "error" in r:
            lines.append(f"| {r['runs']} | {r['batch_size']} | {horizon} | failed | - | - |")
            continue
        rel = r["peak_rss_gib"] / first if first else math.nan
        lines.append(
            f"| {r['runs']} | {r['batch_size'] or '-'} | {horizon} | {r['wall_s']:.1f} | "
            f"{r['peak_rss_gib']:.2f} | {rel:.2f} |"
        )
    return lines


# ----------------------------------------------------------------------------------- report
def _table(res: dict) -> str:
    lines = ["| item | measured | target | met |", "|---|---|---|---|"]
    for row in res["targets"]:
        met = {True: "yes", False: "no", None: "n/a"}[row["met"]]
        lines.append(f"| {row['item']} | {row['measured']} | {row['target']} | {met} |")
    lines += ["", "| runs R | step [ms] | robot-steps/s |", "|---|---|---|"]
    for row in res["throughput"]:
        lines.append(f"| {row['runs']} | {row['step_ms']:.3f} | {row['robot_steps_per_s']:,.0f} |")
    if res.get("guarantees"):
        lines += [
            "",
            "| filter | step median [ms] | p99 [ms] | window-start steps [ms] | step at R = 100 [ms] |",
            "|---|---|---|---|---|",
        ]
        for row in res["guarantees"]:
            starts = ", ".join(f"{v:.1f}" for v in row["window_start_ms"])
            lines.append(
                f"| {row['variant']} | {row['median_ms']:.3f} | {row['p99_ms']:.3f} | {starts} | {row['r100_step_ms']:.3f} |"
            )
    if res.get("gp_training"):
        lines += [
            "",
            "| GP N | hyperparameters | time [s] | per ML step [s] | peak RSS [GiB] | posterior |",
            "|---|---|---|---|---|---|",
        ]
        for row in res["gp_training"]:
            per = f"{row['per_iteration_s']:.3f}" if "per_iteration_s" in row else "-"
            kind = "optimised" if row["optimize"] else "fixed"
            lines.append(
                f"| {row['num_points']} | {kind} | {row['seconds']:.3f} | {per} | {row['peak_rss_gib']:.2f} | {row['structure']} |"
            )
    if res.get("streaming"):
        lines += _streaming_table(res["streaming"])
    return "\n".join(lines)


def _targets(res: dict, tg: DictConfig) -> list[dict]:
    lat, thr, exp = res["latency"], res["throughput"], res.get("experiment")
    r1000 = next((r["robot_steps_per_s"] for r in thr if r["runs"] == 1000), None)
    rows = [
        ("control step median (1 robot)", lat["median_ms"], tg.step_median_ms, "ms", True),
        ("control step p99 (1 robot)", lat["p99_ms"], tg.step_p99_ms, "ms", True),
        ("robot-steps/s at R = 1000", r1000, tg.throughput_r1000, "/s", False),
    ]
    if "startup" in res:
        rows += [
            ("import ptsf_torch", res["startup"]["import_s"], tg.import_s, "s", True),
            ("python -m ptsf_torch.train --help", res["startup"]["help_s"], tg.help_s, "s", True),
        ]
    if exp and "wall_s" in exp and "error" not in exp:
        rows += [
            ("full experiment wall", exp["wall_s"], tg.experiment_s, "s", True),
            (
                "full experiment speed-up vs baseline",
                res["speedup"]["experiment"],
                tg.experiment_speedup,
                "x",
                False,
            ),
            ("full experiment peak memory", exp["peak_rss_gib"], tg.peak_memory_gib, "GiB", True),
        ]
    rows += _numba_targets(res, tg)
    out = []
    for item, value, target, unit, lower_is_better in rows:
        if value is None:
            out.append(
                {
                    "item": item,
                    "measured": "not measured",
                    "target": f"{target:g} {unit}",
                    "met": None,
                }
            )
            continue
        met = value <= target if lower_is_better else value >= target
        ratio = value / target if lower_is_better else target / value
        text = f"{value:,.3f} {unit}" + ("" if met else f" ({ratio:.2f}x off)")
        out.append(
            {
                "item": item,
                "measured": text,
                "target": f"{'<=' if lower_is_better else '>='} {target:g} {unit}",
                "met": bool(met),
            }
        )
    return out


def _numba_targets(res: dict, tg: DictConfig) -> list[tuple]:
    """Target rows of the deployed numba step (bench_numba) and the experiment with it."""
    item, rows = res.get("numba_step"), []
    if item and "error" not in item:
        r1, thr = item["r1"]["deployed"], item["throughput"]
        rows += [
            (
                "deployed step median (numba, 1 robot)",
                r1["median_us"],
                tg.deployed_median_us,
                "us",
                True,
            ),
            ("deployed step p99 (numba, 1 robot)", r1["p99_us"], tg.deployed_p99_us, "us", True),
            (
                f"deployed robot-steps/s at R = {thr['runs']} (numba)",
                thr["deployed_robot_steps_per_s"],
                tg.throughput_r1000,
                "/s",
                False,
            ),
        ]
    exp = res.get("experiment_numba")
    if exp and "wall_s" in exp and "error" not in exp:
        rows.append(
            ("full experiment wall (numba step)", exp["wall_s"], tg.experiment_s, "s", True)
        )
    return rows


#: printed first in quick mode and after its table: tiny sizes, no verdicts
QUICK_NOTE = (
    "quick mode (bench.quick=true): a seconds-long smoke run on tiny sizes; the numbers are "
    "not meaningful and no target verdicts are given"
)


def run_bench(cfg: DictConfig, out_dir: Path) -> dict:
    """The benchmark items in order (numbered as run), then bench.json, bench.md and the
    console table. ``bench.quick``: tiny sizes, no verdicts (targets reported as n/a)."""
    b = cfg.bench
    quick = bool(b.quick)
    res = _header(cfg, quick)
    streaming = _streaming_options(b, quick)
    if streaming["only"]:
        return _streaming_only(cfg, res, streaming, out_dir)
    if quick:
        print(QUICK_NOTE, flush=True)
    default_threads = torch.get_num_threads()
    torch.set_num_threads(int(b.threads) if b.threads else default_threads)
    items = _items(cfg, quick, streaming)
    try:
        for i, (label, item) in enumerate(items, start=1):
            print(f"{i}/{len(items)} {label} ...", flush=True)
            item(res)
    finally:
        torch.set_num_threads(default_threads)
    _speedups(cfg, res)
    res["targets"] = _targets(res, b.targets)
    res["finetune"] = res.pop("_finetune", None)
    if res["finetune"] is not None:
        res["targets"].append(res.pop("_finetune_target"))
    if quick:
        for row in res["targets"]:
            row["met"] = None
    res["peak_rss_gib_bench_process"] = peak_rss_gib()
    _write_and_print(res, out_dir, quick)
    return res


def _header(cfg: DictConfig, quick: bool) -> dict:
    return {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "threads": int(cfg.bench.threads) if cfg.bench.threads else torch.get_num_threads(),
            "dtype": cfg.dtype,
            "device": cfg.device,
        },
        "date": time.strftime("%Y-%m-%d"),
        "quick": quick,
    }


def _items(cfg: DictConfig, quick: bool, streaming: dict) -> list:
    """(label, fn(res)) of every enabled item, in the order they run and are numbered."""
    b = cfg.bench
    steps_lat = 30 if quick else int(b.latency_steps)
    sizes = [1, 4] if quick else list(b.batch_sizes)
    steps_thr = 10 if quick else int(b.throughput_steps)
    gp_sizes = [100] if quick else list(b.gp_sizes)
    base_steps = 5 if quick else int(b.baseline_steps)

    def put(key, fn):
        return lambda res: res.__setitem__(key, fn())

    items = [
        ("start-up (child processes)", put("startup", lambda: startup_times(1 if quick else 3))),
        ("control-step latency", put("latency", lambda: control_step_latency(cfg, steps_lat))),
        (
            "batched throughput",
            put("throughput", lambda: batched_throughput(cfg, sizes, steps_thr)),
        ),
    ]
    if b.get("exported_step", True):
        items.append(
            (
                "exported controller step",
                put("exported_step", lambda: exported_step_item(cfg, steps_lat, _ptsgpc)),
            )
        )
    numba_opts = OmegaConf.to_container(b.numba_step) if b.get("numba_step") else {}
    if numba_opts.get("enabled", False):
        items.append(
            (
                "deployed step (numba) and its floor",
                put("numba_step", lambda: numba_step_item(cfg, numba_opts, _ptsgpc, quick)),
            )
        )
    if b.full_experiment:
        overrides = list(b.experiment_overrides)
        if quick:
            overrides += ["runs=2", "sim.horizon=0.05", "output.figures=false"]
            overrides += ["bound.test_points=20"]
        items.append(
            (
                "full experiment (child process)",
                put("experiment", lambda: full_experiment(overrides)),
            )
        )
        if numba_opts.get("enabled", False):
            fast = overrides + ["sim.step_backend=numba"]
            items.append(
                (
                    "full experiment, numba step (child process)",
                    put("experiment_numba", lambda: full_experiment(fast)),
                )
            )
    gp = lambda: [  # noqa: E731
        _in_child(_gp_training_child, n, opt, int(b.gp_fit_iterations))
        for n in gp_sizes
        for opt in (False, True)
    ]
    items += [
        ("GP training (child processes)", put("gp_training", gp)),
        ("baseline", put("baseline", lambda: baseline_step(cfg, base_steps))),
        (
            "cost of the guarantee features",
            put("guarantees", lambda: guarantee_costs(cfg, steps_lat, steps_thr)),
        ),
        (
            "robot dynamics",
            put("robot_dynamics", lambda: robot_dynamics_item(b.get("robot_dynamics"), quick)),
        ),
    ]
    return items + _opt_in_items(cfg, quick, streaming, put)


def _opt_in_items(cfg: DictConfig, quick: bool, streaming: dict, put) -> list:
    """The items a config switches on: streaming memory and fine-tuning (after the rest)."""
    b, items = cfg.bench, []
    if streaming["enabled"]:
        items.append(
            (
                "streaming memory (child processes)",
                put("streaming", lambda: _run_streaming(cfg, streaming)),
            )
        )
    gp_scale = b.get("gp_scale", None)
    if gp_scale is not None and gp_scale.get("enabled", False):
        from ptsf_torch.app.bench_gp_scale import gp_scale_item

        opts = {k: v for k, v in dict(gp_scale).items() if k != "enabled"}
        items.append(("GP at scale", put("gp_scale", lambda: gp_scale_item(opts, quick))))
    if b.finetune.enabled and not quick:
        items.append(("fine-tuning (child process)", lambda res: _finetune(b, quick, res)))
    elif b.finetune.enabled:  # quick: not run (a ~1 min child process), row says so
        items.append(("fine-tuning (skipped in quick mode)", lambda res: _finetune(b, quick, res)))
    return items


def _finetune(b: DictConfig, quick: bool, res: dict) -> None:
    rows: list[dict] = []
    res["_finetune"] = finetune_item(b.finetune, quick, rows)
    res["_finetune_target"] = rows[0] if rows else None
    if res["_finetune_target"] is None:
        res.pop("_finetune_target")


def _speedups(cfg: DictConfig, res: dict) -> None:
    """The baseline extrapolated to the full experiment (runs x steps x filtered controllers)
    and the speed-ups measured in this run."""
    runs, steps = 100, int(round(3.0 / cfg.sim.dt))
    base = res["baseline"]
    qp_only = base["step_ms"] - base["gp_ms"]  # PTSC and oracle need no GP
    baseline_exp_s = runs * steps * (base["step_ms"] + 2 * qp_only) / 1e3
    base["extrapolated_experiment_s"] = baseline_exp_s
    base["extrapolation"] = (
        f"{runs} runs x {steps} steps x (PTSGPC step + 2 x filter-only step for PTSC and oracle), "
        f"from {base['steps']} measured steps of one run; GP training and plotting not included"
    )
    res["speedup"] = {"control_step": base["step_ms"] / res["latency"]["median_ms"]}
    exp = res.get("experiment")
    ok = exp and "error" not in exp
    res["speedup"]["experiment"] = baseline_exp_s / exp["wall_s"] if ok else None


def _write_and_print(res: dict, out_dir: Path, quick: bool) -> None:
    atomic_write_json(out_dir / "bench.json", res)
    table = _table(res) + exported_step_markdown(res) + numba_step_markdown(res)
    table += robot_dynamics_markdown(res)
    atomic_write_bytes(out_dir / "bench.md", (table + "\n").encode())
    print(table)
    base = res["baseline"]
    if quick:
        print(QUICK_NOTE)
    else:
        print(
            f"baseline: {base['step_ms']:.2f} ms/step ({base['gp_ms']:.2f} GP, "
            f"{base['qp_ms']:.2f} QP); extrapolated experiment "
            f"{base['extrapolated_experiment_s']:,.0f} s ({base['extrapolation']})"
        )
    print(f"results: {out_dir}")


def _run_streaming(cfg: DictConfig, opts: dict) -> dict:
    base = [o for o in cfg.bench.experiment_overrides]
    return streaming_memory(base, opts["studies"], opts["horizon"], opts["save_arrays"])


def _streaming_only(cfg: DictConfig, res: dict, opts: dict, out_dir: Path) -> dict:
    """``bench.streaming.only``: the streaming item alone, into bench.json and bench.md."""
    print("1/1 streaming memory (child processes) ...", flush=True)
    res["streaming"] = _run_streaming(cfg, opts)
    atomic_write_json(out_dir / "bench.json", res)
    table = "\n".join(_streaming_table(res["streaming"])[1:])
    atomic_write_bytes(out_dir / "bench.md", (table + "\n").encode())
    print(table)
    print(f"peak ratio ({res['streaming']['peak_ratio_of']}): {res['streaming']['peak_ratio']}")
    print(f"results: {out_dir}")
    return res


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="bench")
def main(cfg: DictConfig) -> None:
    from ptsf_torch.app.config import validate_top_level

    validate_top_level(cfg)  # bench.* keys name themselves (bench.latency_steps=-5, ...)
    run_bench(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
