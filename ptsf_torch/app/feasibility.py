"""Hydra entry point: ``python -m ptsf_torch.feasibility +experiment=two_link``.

Where is the tightened QP of each safety filter infeasible? The tool evaluates, on a 2-D grid of
states at chosen times, the constraint set the filter solves (safety.filter, eq. 13)

    A(t, x) u >= b(t, x) + nu,     u_min <= u <= u_max,

with ``A = J g`` and ``b`` the last chain link tightened by the model of d (safety.chain, eq. 14:
mu = GP mean and eta = Lemma 1 bound for a ``gp`` model, mu = d and eta = 0 for ``oracle``,
mu = eta = 0 for ``none`` = PTSC) and ``nu`` the constant sampled-data margin
(``safety.sampled_data.constant``; its drift part has no history at a window start and is 0).
The gains are chosen as at a window start, from the grid state itself (``BarrierChain.
start_window`` with the configured gain policy; the ``feasible`` policy solves an LP per point).
At a time that is not a window start the gains are likewise chosen from the grid state at that
time (the state at the window start is unknown for a grid point).

**Exact decision (Farkas' lemma).** With the input bounds stacked as rows, A u >= b has no
solution iff some y >= 0 has A^T y = 0 and b^T y > 0. ``safety.feasibility.farkas_certificate``
solves max b^T y s.t. A^T y = 0, 1^T y = 1, y >= 0 (rows normalised) per point: infeasible iff
the optimum exceeds FARKAS_TOL. That LP costs ~1.2 ms per point (HiGHS), so it runs only where
no primal witness is known: the batched QP filter (safety.filter.SafetyQP) proposes u for every
point, and a u with ``max(b_n - A_n u) <= FARKAS_TOL`` (normalised rows) proves feasibility: for
every y of the LP, b_n^T y <= (A_n u + FARKAS_TOL)^T y = FARKAS_TOL, so the LP would answer
"feasible" too. Every other point gets the LP. The map is therefore the Farkas decision at every
point; a seeded random sample of points is re-checked by the LP alone (``spot_check`` in
feasibility.json) together with the agreement of the QP's own ``infeasible`` flag.

Outputs in the Hydra run directory: ``feasibility.npz`` (grid axes, masks ``(C, T, r, r)``,
h_1 ``(T, r, r, d_h)``, h_2 ``(C, T, r, r, d_h)``), ``feasibility.json`` (per controller and
time: infeasible fraction and count, the fraction among safe states, timings) and
``feasibility_map.png`` / ``.pdf``. The core, :func:`feasibility_maps`, is plain Python.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from ptsf_torch.app.compose import apply_threads, build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.progress import progress as progress_bar
from ptsf_torch.core.settings import FARKAS_TOL
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.safety.chain import BarrierChain
from ptsf_torch.safety.feasibility import farkas_certificate, stack_bounds
from ptsf_torch.safety.filter import SafetyQP
from ptsf_torch.study.experiment import MonteCarloSetup

__all__ = ["check_options", "feasibility_maps", "write_outputs", "console_table", "run", "main"]

log = logging.getLogger("ptsf_torch")

SLICES = ("q", "dq")
#: default grid box per slice (both axes)
DEFAULT_BOX = {"q": [-math.pi / 2, math.pi], "dq": [-10.0, 10.0]}
#: points re-checked by the Farkas LP alone per map (seeded), see the module docstring
SPOT_CHECK_POINTS = 200


# ----------------------------------------------------------------------------- options
def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_times(times, schedule) -> list[float]:
    """``times`` -> a non-empty list of floats, each inside some window (default: window starts)."""
    if times is None:
        return [float(t0) for t0, _ in schedule.windows]
    if _number(times):
        times = [times]
    first = schedule.windows[0][0]
    form = f"null or a non-empty list of numbers >= the first window start {first:g}"
    if not isinstance(times, list | tuple) or not times or not all(_number(t) for t in times):
        raise ConfigError(expected("feasibility.times", form, times))
    if any(schedule.index(float(t)) < 0 for t in times):
        raise ConfigError(expected("feasibility.times", form, list(times)))
    return [float(t) for t in times]


def _check_box(box, slice_: str) -> list[list[float]]:
    """``box`` -> two finite pairs [lo, hi] with lo < hi (default: DEFAULT_BOX[slice])."""
    if box is None:
        return [list(DEFAULT_BOX[slice_]), list(DEFAULT_BOX[slice_])]
    ok = isinstance(box, list | tuple) and len(box) == 2
    ok = ok and all(
        isinstance(p, list | tuple) and len(p) == 2 and all(_number(v) for v in p) and p[0] < p[1]
        for p in box
    )
    if not ok:
        raise ConfigError(expected("feasibility.box", "null or [[lo, hi], [lo, hi]], lo < hi", box))
    return [[float(p[0]), float(p[1])] for p in box]


def check_options(
    *, times, run, slice, fixed, box, resolution, block_dim: int, order: int, runs: int, schedule
) -> dict:
    """Validate the ``feasibility`` keys (ConfigError naming the key) and fill the defaults:
    returns ``{times, run, slice, fixed, box, resolution}`` with plain Python values."""
    if slice not in SLICES:
        raise ConfigError(expected("feasibility.slice", f"one of {list(SLICES)}", slice))
    if not (_integer(resolution) and resolution >= 2):
        raise ConfigError(expected("feasibility.resolution", "an integer >= 2", resolution))
    if not (_integer(run) and 0 <= run < runs):
        raise ConfigError(expected("feasibility.run", f"an integer in [0, runs = {runs})", run))
    if block_dim != 2 or order != 2:
        raise ConfigError(
            expected(
                "robot",
                "a system with block_dim 2 and order 2 (state [q_1, q_2, dq_1, dq_2]) for the 2-D grid",
                {"block_dim": block_dim, "order": order},
            )
        )
    if fixed is not None and not (
        isinstance(fixed, list | tuple) and len(fixed) == block_dim and all(map(_number, fixed))
    ):
        raise ConfigError(expected("feasibility.fixed", f"null or {block_dim} numbers", fixed))
    return {
        "times": _check_times(times, schedule),
        "run": run,
        "slice": slice,
        "fixed": None if fixed is None else [float(v) for v in fixed],
        "box": _check_box(box, slice),
        "resolution": resolution,
    }


# -------------------------------------------------------------------------------- grid
def grid_axes(box: Sequence[Sequence[float]], resolution: int, like: torch.Tensor):
    """Two axes ``(r,)`` each, dtype and device of ``like``."""
    kw = dict(dtype=like.dtype, device=like.device)
    return tuple(torch.linspace(lo, hi, resolution, **kw) for lo, hi in box)


def fixed_block(setup: MonteCarloSetup, slice_: str, fixed, t: float) -> torch.Tensor:
    """The value ``(m,)`` of the block the grid does not vary: ``fixed``, or by default zero
    velocity (slice q) / the reference position q_d(t) (slice dq)."""
    like = setup.x0
    m = setup.system.block_dim
    if fixed is not None:
        return torch.as_tensor(fixed, dtype=like.dtype, device=like.device)
    if slice_ == "q":
        return torch.zeros(m, dtype=like.dtype, device=like.device)
    return setup.reference.derivative(float(t)).to(like)


def grid_states(axes, slice_: str, other: torch.Tensor) -> torch.Tensor:
    """States ``x (Q, 2m)``, Q = r^2, 'ij' order (index i * r + j is (axes[0][i], axes[1][j]))."""
    a, b = torch.meshgrid(*axes, indexing="ij")
    block = torch.stack([a.reshape(-1), b.reshape(-1)], -1)
    rest = other.expand_as(block)
    return torch.cat([block, rest] if slice_ == "q" else [rest, block], -1)


# ------------------------------------------------------------------------ run and model
def restrict_to_run(
    setup: MonteCarloSetup, gp: MultiOutputGP | None, bound: ErrorBound | None, run: int
) -> MonteCarloSetup:
    """The setup with the d, GP and bound of run ``run`` only (one run: R = 1)."""
    sub = getattr(setup.d_true, "subset", None)
    if sub is None:
        raise ConfigError(
            expected("uncertainty.model", "an uncertainty with a subset(index) method", None)
        )
    index = torch.tensor([run])
    return dataclasses.replace(
        setup,
        d_true=sub(index),
        gp=None if gp is None else gp.subset([run]),
        bound=None if bound is None else bound.subset([run]),
    )


class ModelTerms:
    """mu, eta ``(Q, m)`` (or None) of a controller's model at grid states ``x (Q, 2m)``; the GP
    posterior (the costly part) is reused while the states do not change."""

    def __init__(self, setup: MonteCarloSetup) -> None:
        self.setup = setup
        self._cache: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def _gp(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._cache is not None and torch.equal(self._cache[0], x):
            return self._cache[1], self._cache[2]
        s = self.setup
        if s.gp is None or s.bound is None:
            raise ValueError("controller model 'gp' needs a trained GP and its bound")
        mean, var = s.gp.posterior(s.input_map(x).unsqueeze(0))
        mu, eta = mean[0], s.bound.eta(var.sqrt())[0]
        self._cache = (x, mu, eta)
        return mu, eta

    def __call__(self, spec: ControllerSpec, x: torch.Tensor):
        if spec.model == "gp":
            return self._gp(x)
        if spec.model == "oracle":
            return self.setup.d_true(x.unsqueeze(0))[0], None
        return None, None


# --------------------------------------------------------------------------- one map
def sampled_data_constant(setup: MonteCarloSetup) -> float:
    """The constant sampled-data margin nu_0 the filters add to b (0 without one)."""
    return float((setup.sampled_data or {}).get("constant", 0.0) or 0.0)


def make_chain(setup: MonteCarloSetup) -> BarrierChain:
    """A fresh chain, built exactly as ``MonteCarloSetup.controller`` builds a filter's
    (``MonteCarloSetup.chain``: with the study's phi cap)"""
    return setup.chain()


def window_constraint(setup, qp: SafetyQP, t: float, x: torch.Tensor, mu, eta) -> dict:
    """Gains chosen at ``t`` from ``x (Q, 2m)`` and the constraint there: ``A (Q, d_h, m)``,
    ``b (Q, d_h)`` (the sampled-data margin included), ``h1``, ``h2 (Q, d_h)``,
    ``no_feasible_gains (Q,)`` (feasible policy) and the gain-selection time."""
    f, g = setup.system.f_and_g(x)
    chain = make_chain(setup)
    nu = sampled_data_constant(setup)
    start = time.perf_counter()
    k = setup.schedule.index(t)
    chain.start_window(
        k, t, x, f=f, g=g, mu=mu, eta=eta, u_min=qp.u_min, u_max=qp.u_max, link_margin=nu
    )
    gains_s = time.perf_counter() - start
    A, b, h1 = chain.constraint(t, x, f, g, mu, eta)
    if nu > 0:
        b = b + nu
    h2 = chain.values(t, x)[1]
    ok = chain.gains_feasible
    bad = torch.zeros(x.shape[0], dtype=torch.bool) if ok is None else ~ok.cpu()
    return {"A": A, "b": b, "h1": h1, "h2": h2, "no_feasible_gains": bad, "gains_s": gains_s}


def _witness_ok(G: torch.Tensor, h: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``(Q,)``: u satisfies G u >= h within FARKAS_TOL on rows normalised as in
    farkas_certificate (a primal feasibility certificate)."""
    scale = G.norm(dim=-1).clamp_min(1e-300)
    resid = (h - (G @ u.unsqueeze(-1)).squeeze(-1)) / scale
    return torch.isfinite(u).all(-1) & (resid.amax(-1) <= FARKAS_TOL)


def decide_feasibility(A, b, qp: SafetyQP, generator: torch.Generator) -> tuple[torch.Tensor, dict]:
    """Exact infeasibility ``(Q,)`` of A u >= b with the QP's input bounds (module docstring:
    a QP witness or else the Farkas LP) and the checks: LP points, spot check, QP flag."""
    G, h = stack_bounds(A, b, qp.u_min, qp.u_max)
    qp.reset()
    res = qp(A, b, torch.zeros(A.shape[0], A.shape[-1], dtype=A.dtype, device=A.device))
    witness = _witness_ok(G, h, res.u).cpu()
    infeasible = torch.zeros(A.shape[0], dtype=torch.bool)
    todo = (~witness).nonzero().flatten()
    if todo.numel():
        feasible, _ = farkas_certificate(G[todo.to(G.device)], h[todo.to(G.device)])
        infeasible[todo] = ~feasible.cpu()
    n = min(SPOT_CHECK_POINTS, A.shape[0])
    pick = torch.randperm(A.shape[0], generator=generator)[:n]
    spot, _ = farkas_certificate(G[pick.to(G.device)], h[pick.to(G.device)])
    info = {
        "lp_points": int(todo.numel()),
        "spot_check": {
            "points": n,
            "agreement": float((~spot.cpu() == infeasible[pick]).double().mean()),
        },
        "qp_flag_agreement": float((res.infeasible.cpu() == infeasible).double().mean()),
    }
    return infeasible, info


def summarize(infeasible: torch.Tensor, h1: torch.Tensor) -> dict:
    """Infeasible fraction and count over all points ``(Q,)`` and over the safe ones (every
    h_1 >= 0; fraction None where the grid has no safe state)."""
    safe = (h1 >= 0).all(-1).cpu()
    n_safe = int(safe.sum())
    bad_safe = int((infeasible & safe).sum())
    return {
        "infeasible_fraction": float(infeasible.double().mean()),
        "infeasible_count": int(infeasible.sum()),
        "points": int(infeasible.numel()),
        "safe_points": n_safe,
        "safe_infeasible_count": bad_safe,
        "safe_infeasible_fraction": bad_safe / n_safe if n_safe else None,
    }


# ---------------------------------------------------------------------------- the core
def _filter_specs(specs: dict[str, ControllerSpec]) -> dict[str, ControllerSpec]:
    out = {name: spec for name, spec in specs.items() if spec.filter}
    if not out:
        raise ConfigError(expected("controllers", "at least one safety-filter controller", specs))
    return out


def _system_facts(setup: MonteCarloSetup) -> dict:
    """What check_options needs to know about the study."""
    s = setup
    return dict(
        block_dim=s.system.block_dim, order=s.system.order, runs=s.x0.shape[0], schedule=s.schedule
    )


def make_qp(setup: MonteCarloSetup) -> SafetyQP:
    """The filters' QP (same options as ``MonteCarloSetup.controller``): input bounds and the
    batched solver that proposes the witnesses."""
    s = setup
    kw = dict(dtype=s.x0.dtype, device=s.x0.device)
    return SafetyQP(
        num_inputs=s.system.block_dim, num_constraints=s.barrier.dim, **kw, **s.qp_kwargs
    )


def _one_map(sub, qp, terms, spec, t, x, generator) -> dict:
    """Feasibility map of one controller at one time (flattened grid)."""
    start = time.perf_counter()
    mu, eta = terms(spec, x)
    con = window_constraint(sub, qp, t, x, mu, eta)
    infeasible, info = decide_feasibility(con["A"], con["b"], qp, generator)
    stats = summarize(infeasible, con["h1"])
    stats["no_feasible_gains_fraction"] = (
        float(con["no_feasible_gains"].double().mean()) if sub.gains.kind == "feasible" else None
    )
    stats.update(info)
    stats["timings_s"] = {"gains": con["gains_s"], "total": time.perf_counter() - start}
    return {"infeasible": infeasible, "h1": con["h1"], "h2": con["h2"], "stats": stats}


def _empty_result(opts: dict, axes, names: list[str], m: int, d_h: int) -> dict:
    r, T, C = opts["resolution"], len(opts["times"]), len(names)
    return {
        "options": opts,
        "controllers": names,
        "axes": [a.cpu().numpy() for a in axes],
        "fixed": np.zeros((T, m)),
        "infeasible": np.zeros((C, T, r, r), dtype=bool),
        "h1": np.zeros((T, r, r, d_h)),
        "h2": np.zeros((C, T, r, r, d_h)),
        "stats": {name: [] for name in names},
    }


def feasibility_maps(
    setup: MonteCarloSetup,
    specs: dict[str, ControllerSpec],
    gp: MultiOutputGP | None,
    bound: ErrorBound | None,
    *,
    times=None,
    run: int = 0,
    slice: str = "q",
    fixed=None,
    box=None,
    resolution: int = 101,
    progress: bool = False,
    seed: int = 0,
) -> dict:
    """Infeasibility maps of every safety-filter controller of ``specs`` (nominal skipped) on
    the grid of run ``run`` (its d, GP and bound), at each of ``times``.

    Returns ``options`` (validated, defaults filled), ``controllers`` (names, C), ``axes`` (two
    ``(r,)`` arrays), ``fixed (T, m)``, ``infeasible (C, T, r, r)`` bool, ``h1 (T, r, r, d_h)``,
    ``h2 (C, T, r, r, d_h)`` (numpy; index [i, j] is (axes[0][i], axes[1][j])) and ``stats``:
    per controller a list over times of summarize() plus checks and timings.
    """
    raw = dict(times=times, run=run, slice=slice, fixed=fixed, box=box, resolution=resolution)
    opts = check_options(**raw, **_system_facts(setup))
    filters = _filter_specs(specs)
    sub = restrict_to_run(setup, gp, bound, opts["run"])
    qp = make_qp(sub)
    axes = grid_axes(opts["box"], opts["resolution"], sub.x0)
    r, names = opts["resolution"], list(filters)
    out = _empty_result(opts, axes, names, sub.system.block_dim, sub.barrier.dim)
    terms, gen = ModelTerms(sub), torch.Generator().manual_seed(seed)
    jobs = [(i, t, c) for i, t in enumerate(opts["times"]) for c in range(len(names))]
    with torch.no_grad():
        for i, t, c in progress_bar(jobs, desc="feasibility", disable=not progress, leave=False):
            other = fixed_block(sub, opts["slice"], opts["fixed"], t)
            x = grid_states(axes, opts["slice"], other)
            res = _one_map(sub, qp, terms, filters[names[c]], t, x, gen)
            out["fixed"][i] = other.cpu().numpy()
            out["infeasible"][c, i] = res["infeasible"].numpy().reshape(r, r)
            out["h1"][i] = res["h1"].cpu().numpy().reshape(r, r, -1)
            out["h2"][c, i] = res["h2"].cpu().numpy().reshape(r, r, -1)
            out["stats"][names[c]].append({"time": t, "window": sub.schedule.index(t)})
            out["stats"][names[c]][-1].update(res["stats"])
    return out


# ----------------------------------------------------------------------------- outputs
def console_table(result: dict) -> str:
    """Controller x time table of the infeasible fraction."""
    times = result["options"]["times"]
    head = f"{'infeasible fraction':<22}" + "".join(f"{f't = {t:g} s':>14}" for t in times)
    lines = [head, "-" * len(head)]
    for name in result["controllers"]:
        cells = "".join(f"{s['infeasible_fraction']:>14.4f}" for s in result["stats"][name])
        lines.append(f"{name:<22}{cells}")
    return "\n".join(lines)


def _draw_zero_levels(ax, a0, a1, h: np.ndarray, style: str, color: str) -> None:
    """Zero-level lines of every row of ``h (r, r, d_h)`` that changes sign on the grid."""
    for i in range(h.shape[-1]):
        field = h[..., i]
        if field.min() < 0 < field.max():
            ax.contour(a0, a1, field.T, levels=[0.0], colors=color, linestyles=style, linewidths=1)


def _draw_panel(ax, result: dict, c: int, i: int) -> None:
    from matplotlib.colors import ListedColormap

    from ptsf_torch.study.plots import COLORS  # the run figures' colour table

    a0, a1 = result["axes"]
    mask, h1, h2 = result["infeasible"][c, i], result["h1"][i], result["h2"][c, i]
    safe = (h1 >= 0).all(-1)
    if safe.any() and not safe.all():
        ax.contourf(
            a0, a1, safe.T.astype(float), levels=[0.5, 1.5], colors=COLORS["safe"], alpha=0.15
        )
    cmap = ListedColormap([(1, 1, 1, 0), COLORS["infeasible"]])
    ax.pcolormesh(a0, a1, mask.T.astype(float), cmap=cmap, vmin=0, vmax=1, shading="nearest")
    _draw_zero_levels(ax, a0, a1, h1, "solid", COLORS["safe"])
    _draw_zero_levels(ax, a0, a1, h2, "dashed", COLORS["h2_zero"])
    name, stats = result["controllers"][c], result["stats"][result["controllers"][c]][i]
    ax.set_title(f"{name}, t = {stats['time']:g} s: {stats['infeasible_fraction']:.1%} infeasible")


def feasibility_figure(result: dict):
    """Rows: times, columns: controllers; infeasible region red, safe set (all h_1 >= 0) green,
    h_1 = 0 solid and h_2 = 0 dashed lines."""
    import matplotlib.pyplot as plt

    C, T = len(result["controllers"]), len(result["options"]["times"])
    fig, axs = plt.subplots(T, C, figsize=(4 * C, 3.6 * T), squeeze=False, constrained_layout=True)
    sym = "q" if result["options"]["slice"] == "q" else "dq"
    unit = "rad" if sym == "q" else "rad/s"
    for i in range(T):
        for c in range(C):
            _draw_panel(axs[i, c], result, c, i)
            axs[i, c].set_xlabel(f"{sym}_1 [{unit}]")
            axs[i, c].set_ylabel(f"{sym}_2 [{unit}]")
    fig.suptitle("tightened QP infeasible (red); h_1 = 0 solid, h_2 = 0 dashed; safe set green")
    return fig


def _json_record(result: dict, meta: dict) -> dict:
    opts = result["options"]
    return {
        "meta": meta,
        "options": opts,
        "fixed": result["fixed"].tolist(),
        "method": "QP witness, else Farkas LP (safety.feasibility.farkas_certificate)",
        "controllers": result["stats"],
    }


def write_outputs(
    result: dict, out_dir: Path, meta: dict | None = None, formats=("png", "pdf")
) -> list[str]:
    """feasibility.npz, feasibility.json and feasibility_map.<formats> in ``out_dir``."""
    from ptsf_torch.core.io import atomic_savez, atomic_write_json
    from ptsf_torch.study.plots import save_figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_savez(
        out_dir / "feasibility.npz",
        axis_0=result["axes"][0],
        axis_1=result["axes"][1],
        times=np.asarray(result["options"]["times"]),
        controllers=np.asarray(result["controllers"]),
        fixed=result["fixed"],
        infeasible=result["infeasible"],
        h1=result["h1"],
        h2=result["h2"],
    )
    atomic_write_json(out_dir / "feasibility.json", _json_record(result, meta or {}))
    paths = [str(out_dir / "feasibility.npz"), str(out_dir / "feasibility.json")]
    return paths + save_figure(feasibility_figure(result), out_dir, "feasibility_map", formats)


# -------------------------------------------------------------------------- the command
def _options_from_cfg(cfg: DictConfig, setup: MonteCarloSetup) -> dict:
    node = OmegaConf.select(cfg, "feasibility", default=None)
    if node is None:
        raise ConfigError(expected("feasibility", "the feasibility section of config.yaml", None))
    raw = OmegaConf.to_container(node, resolve=True)
    known = {"times", "run", "slice", "fixed", "box", "resolution"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(
            expected(f"feasibility.{unknown[0]}", f"one of {sorted(known)}", raw[unknown[0]])
        )
    return check_options(**{k: raw.get(k) for k in known}, **_system_facts(setup))


def run(cfg: DictConfig, out_dir: Path) -> dict:
    """The whole tool for a composed config (no Hydra runtime needed): validate, train the GP if
    a filter uses it, compute the maps, write the outputs, print the table."""
    start = time.perf_counter()
    apply_threads(cfg)
    setup, specs = build_setup(cfg)
    opts = _options_from_cfg(cfg, setup)  # every key checked before any training
    filters = _filter_specs(specs)
    gp = bound = None
    if any(s.model == "gp" for s in filters.values()):
        gp, bound, _, _ = train_gp(cfg, setup)
    result = feasibility_maps(
        setup, specs, gp, bound, progress=bool(cfg.progress), seed=cfg.seed, **opts
    )
    meta = {
        "experiment": cfg.get("experiment_name", None),
        "gains_kind": cfg.safety.gains.kind,
        "sampled_data_constant": sampled_data_constant(setup),
        "barrier_rows": list(setup.barrier.names),
        "windows": [list(w) for w in setup.schedule.windows],
    }
    meta["timings_s"] = {"total": time.perf_counter() - start}
    write_outputs(result, out_dir, meta, tuple(cfg.output.formats))
    print(console_table(result))
    print(f"results: {out_dir} ({meta['timings_s']['total']:.1f} s)")
    return result


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    """One Hydra job: the maps of the composed config into the Hydra run directory."""
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
