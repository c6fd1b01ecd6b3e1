"""The Monte Carlo experiment as plain Python (Hydra only builds the objects, see train.py).

data per run -> batched GP fit -> error bound -> every controller on the same runs ->
metrics.json, rollouts.npz, figures, console table

With ``sim.batch_size`` the runs are simulated batch by batch and every batch's rollouts are
reduced to per-run facts (metrics.reduce_rollout, the between-samples and along-trajectory
checks), spooled to disk and dropped before the next batch (:class:`BatchedRollouts`,
:func:`write_results`): peak memory is bounded by the batch, and the metrics, rollouts.npz and
figures are those of one batch, bit for bit.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import logging
import math
import re
import shutil
import time
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ptsf_torch.control.controllers import (
    ControllerSpec,
    NominalController,
    SafetyFilterController,
)
from ptsf_torch.control.fused import fuse
from ptsf_torch.control.models import DeclaredBoundModel, ModelContext, build_model
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.io import _atomic
from ptsf_torch.core.memory import peak_rss_gib
from ptsf_torch.core.parallel import map_forked, worker_count
from ptsf_torch.core.progress import phase
from ptsf_torch.core.seeding import seeded
from ptsf_torch.dynamics.systems import ControlAffineSystem, Plant, plant_for
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.coverage import (
    GRID_MAX_DIM,
    WorstRatio,
    bound_ratio,
    check_points,
    uniform_check,
)
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.learning.ratio_bound import bracket
from ptsf_torch.safety.barriers import Barrier
from ptsf_torch.safety.blowup import PhiCap, WindowSchedule
from ptsf_torch.safety.chain import BarrierChain
from ptsf_torch.safety.filter import SafetyQP
from ptsf_torch.safety.gains import GainPolicy
from ptsf_torch.safety.sampled_data import SampledDataMargin
from ptsf_torch.sim.metrics import (
    concat_reductions,
    reduce_rollout,
    summarise_rollout,
    summarise_windows,
    window_reduction,
    with_between_samples,
)
from ptsf_torch.sim.rollout import Fault, Rollout, between_samples, rollout
from ptsf_torch.study.margin import margin_lines, note_visited

__all__ = [
    "MonteCarloSetup",
    "BatchedRollouts",
    "gp_quality",
    "run_controllers",
    "write_results",
    "summary_table",
]

log = logging.getLogger("ptsf_torch")

#: runs per chunk of the between-samples re-check (at most; fewer with a smaller sim.batch_size):
#: the fine record of 50 runs x 3000 steps x 10 substeps is ~0.4 GB of states and barrier
#: values, transient (the 1000-run soak test stays below its 4 GiB peak). 10, not 50: the
#: plant's (runs, T, ...) temporaries (M, its factor and inverse: 15 MB per 50-run panda call)
#: stay cache-sized, ~25% faster per plant call (measured); each run's arithmetic is unchanged
BETWEEN_SAMPLES_CHUNK = 10

#: runs per block of the barrier on the fine between-samples states: the forward kinematics
#: of 2 panda runs x 750 steps x 9 substeps (13500 states, ~12 frame transforms each) fit the
#: cache (5.2 s -> 2.9 s per 50 runs, measured); the same values as one call
BETWEEN_SAMPLES_BARRIER_RUNS = 2

#: runs per chunk of gp_quality's held-out test points (more runs: the GP, bound and d of a
#: chunk, bit-identical per run): the posterior at 500 points per run took 1.4 GB transiently
#: for 2000 runs at once (measured), ~0.2 GB per 250-run chunk
GP_QUALITY_CHUNK = 250

#: floating dtypes of rollouts.npz (``output.array_dtype``): float32 halves the raw arrays (the
#: paper experiment's file: 38.7 MB); the metrics are computed in float64 either way
ARRAY_DTYPES = ("float32", "float64")

#: zlib level of rollouts.npz: 1 wrote the paper experiment's 64.7 MB of arrays in 1.3 s (39.4 MB)
#: against 2.2 s (38.7 MB) at numpy's default 6 (measured); numpy.load reads either
NPZ_COMPRESSLEVEL = 1


@dataclass
class MonteCarloSetup:
    """Everything one Monte Carlo study needs, as library objects."""

    system: ControlAffineSystem
    d_true: Callable[
        [torch.Tensor], torch.Tensor
    ]  # per-run unknown dynamics, (R, ..., mn) -> (R, ..., m)
    reference: object
    nominal: Callable[[float, torch.Tensor], torch.Tensor]
    barrier: Barrier
    schedule: WindowSchedule
    gains: GainPolicy
    qp_kwargs: dict
    x0: torch.Tensor
    dt: float
    horizon: float
    method: str = "rk4"
    kappa: float = 0.5
    #: how phi is frozen under sampling (None: PhiCap("relative", kappa=kappa))
    cap: PhiCap | None = None
    gp: MultiOutputGP | None = None
    bound: ErrorBound | None = None
    input_map: InputMap | None = None
    tol: float = 1e-3
    progress: bool = True
    timings: dict[str, float] = field(default_factory=dict)
    #: simulate the runs in chunks of this many (None: all in one batch); see run_controllers
    batch_size: int | None = None
    #: sim.rollout.rollout's on_fault: "raise" | "isolate"
    on_fault: str = "raise"
    #: SampledDataMargin options (constant, drift_factor) of every filter; None: no margin
    sampled_data: dict | None = None
    #: the sampled-data bound's options (kind, velocity_bound, input_bound; study.margin)
    sampled_data_bound: dict | None = None
    #: per-joint maxima of |dq| and |u| the filters visited (study.margin.note_visited; shared
    #: by the batches' subsets): the box of the a-posteriori sampled-data bound
    visited: dict = field(default_factory=dict)
    #: re-check the PTSf rates on this many times finer grid of the held inputs (<= 1: off)
    fine_substeps: int = 10
    #: simulate supported filters with the fused step (control.fused: in-window steps as one
    #: TorchScript call, bit-identical u and diagnostics); False: the library's Python step
    fused_step: bool = False
    #: the fused step's in-window kernel: "torchscript" (bit-identical to the library) or
    #: "numba" (control.numba_step, equal to round-off; the [fast] extra, else torchscript)
    step_backend: str = "torchscript"
    #: processes simulating the controllers at once (core.parallel; None: one per usable core
    #: over torch's threads); 1: one after another in this process. Bit-identical results
    workers: int | None = 1

    def subset(self, index: torch.Tensor) -> MonteCarloSetup:
        """The same study restricted to the runs ``index``: x0, the per-run d (``d_true.subset``),
        the GP (``MultiOutputGP.subset``) and its bound. Shares timings with this setup."""
        sub = self._d_subset()
        return dataclasses.replace(
            self,
            d_true=sub(index),
            x0=self.x0[index.to(self.x0.device)],
            gp=None if self.gp is None else self.gp.subset(index),
            bound=None if self.bound is None else self.bound.subset(index),
            timings=self.timings,
            visited=self.visited,
        )

    def _d_subset(self):
        """``d_true.subset``; a ConfigError naming sim.batch_size if d_true has none."""
        sub = getattr(self.d_true, "subset", None)
        if sub is None:
            raise ConfigError(
                expected(
                    "batch_size",
                    "null for an uncertainty without a subset(index) method",
                    self.batch_size,
                )
            )
        return sub

    def chain(self) -> BarrierChain:
        """A fresh barrier chain of this study (every filter and the feasibility tool use it)."""
        return BarrierChain(
            self.barrier,
            order=self.system.order,
            dof=self.system.block_dim,
            schedule=self.schedule,
            gains=self.gains,
            dt=self.dt,
            kappa=self.kappa,
            cap=self.cap,
        )

    def plant(self, d_true=None, *, exact: bool) -> Callable:
        """The true plant (``d_true``: this study's or a chunk's) for gradient-free simulation:
        with ``fused_step`` a fused one where the robot or d offers it
        (dynamics.systems.plant_for; ``exact``: bit-identical to Plant only, for the
        closed-loop rollouts), else :class:`Plant`."""
        d_true = self.d_true if d_true is None else d_true
        own = getattr(d_true, "true_plant", None)  # d of another simulator (sim.mujoco_plant)
        if own is not None:
            plant = own(self.dt)
            self._check_fine_substeps(plant)
            return plant
        if not self.fused_step:
            return Plant(self.system, d_true)
        return plant_for(self.system, d_true, exact=exact)

    def _check_fine_substeps(self, plant) -> None:
        """A plant that records its own substeps (sim.rollout.SteppedPlant) gives the
        between-samples re-check its states: ``fine_substeps`` must be its substeps per dt."""
        s = getattr(plant, "substeps", None)
        if s is not None and self.fine_substeps > 1 and self.fine_substeps != s:
            raise ConfigError(
                expected(
                    "metrics.fine_substeps",
                    f"{s} (the plant's own steps per control period, whose states the "
                    "between-samples re-check uses) or 0",
                    self.fine_substeps,
                )
            )

    def simulated_controller(self, spec: ControllerSpec):
        """:meth:`controller` as the study's (gradient-free) rollouts run it: fused where
        ``fused_step`` is set and control.fused can hold the filter."""
        controller = self.controller(spec)
        if not self.fused_step:
            return controller
        with torch.no_grad():
            return fuse(controller, backend=self.step_backend)

    def controller(self, spec: ControllerSpec):
        if not spec.filter:
            return NominalController(self.nominal)
        context = ModelContext(
            system=self.system,
            d_true=self.d_true,
            gp=self.gp,
            bound=self.bound,
            input_map=self.input_map,
        )
        if spec.assumed_disturbance_bound is not None:
            return self.filter(DeclaredBoundModel(self.declared_bound(spec)))
        return self.filter(build_model(spec.model, context, online=spec.online))

    def declared_bound(self, spec: ControllerSpec) -> torch.Tensor:
        """``spec.assumed_disturbance_bound`` as ``(m,)`` (one number: the same for every
        output); a ConfigError when its length is neither 1 nor m."""
        values = torch.as_tensor(
            spec.assumed_disturbance_bound, dtype=self.x0.dtype, device=self.x0.device
        )
        m = self.system.block_dim
        if values.numel() not in (1, m):
            raise ConfigError(
                expected("assumed_disturbance_bound", f"1 or {m} numbers", values.tolist())
            )
        return values.expand(m).clone()

    def filter(self, model) -> SafetyFilterController:
        """This study's safety filter (chain, QP, sampled-data margin) around ``model`` (a
        control.models model of d, e.g. one built outside the MODELS registry)."""
        chain = self.chain()
        qp = SafetyQP(
            num_inputs=self.system.block_dim,
            num_constraints=self.barrier.dim,
            dtype=self.x0.dtype,
            device=self.x0.device,
            **self.qp_kwargs,
        )
        margin = SampledDataMargin(**self.sampled_data) if self.sampled_data else None
        return SafetyFilterController(
            self.system, nominal=self.nominal, chain=chain, qp=qp, model=model, margin=margin
        )


def run_controllers(
    setup: MonteCarloSetup, specs: dict[str, ControllerSpec]
) -> dict[str, Rollout] | BatchedRollouts:
    """Simulate every controller on the same runs (same x0, same per-run d).

    Without ``setup.batch_size`` (or with B >= R) all runs are simulated in one batch per
    controller and the rollouts returned. With B < R nothing is simulated yet: the
    :class:`BatchedRollouts` returned simulates the runs in consecutive chunks of B runs (runs
    [0, B), [B, 2B), ...; each chunk has its own controller, GP subset and bound subset) when
    they are used: :func:`write_results` streams them batch by batch (memory bounded by the
    batch, not by R), indexing by a controller's name assembles its full rollout. Every run's
    arithmetic is independent of the others, so on CPU the result is bit-identical to one batch
    (tested); an online GP model (``controller.online``) draws its measurement noise per chunk,
    so its results depend on B.

    Without batches the controllers are simulated by ``setup.workers`` forked processes at once
    (core.parallel; one process: one after another), a worker's rollout with its barrier
    values and between-samples facts (``Rollout.derived``); the results do not depend on the
    number of workers, bit for bit (tested). ``setup.timings``: ``rollout_<name>`` and
    ``between_samples`` add up the processes' seconds, ``simulation_wall`` is the elapsed time.
    """
    R = setup.x0.shape[0]
    B = setup.batch_size
    if B is not None and not (isinstance(B, int) and not isinstance(B, bool) and B >= 1):
        raise ConfigError(expected("batch_size", "null or an integer >= 1", B))
    if B is not None and B < R:
        return BatchedRollouts(setup, specs)
    # filters first (the long rollouts), so that parallel workers end at about the same time
    order = sorted(specs, key=lambda name: not specs[name].filter)
    workers = worker_count(setup.workers, len(order), device=setup.x0.device)
    start, out = time.perf_counter(), {}
    simulate = functools.partial(_simulate, setup, specs, derive=workers > 1)
    label = lambda i: f"controller {order[i]!r} (simulation)"  # noqa: E731
    for i, (ro, timings) in map_forked(simulate, order, workers, label=label):
        name = order[i]
        out[name] = ro
        for key, seconds in timings.items():
            setup.timings[key] = setup.timings.get(key, 0.0) + seconds
        _log_faults(name, ro.faults)
        _log_rollout(setup, name, ro.u.shape[1])
    setup.timings["simulation_wall"] = time.perf_counter() - start
    if workers > 1:
        log.info("%d controllers simulated in %d worker processes", len(order), workers)
    return {name: out[name] for name in specs}


def _simulate(
    setup: MonteCarloSetup, specs: dict[str, ControllerSpec], name: str, *, derive: bool
) -> tuple[Rollout, dict[str, float]]:
    """Controller ``name``'s rollout of all runs and the seconds it took. With ``derive`` (in a
    worker process) also its barrier values and (for a filter) its between-samples facts in
    ``derived``, as part of the worker's work; without, write_results computes them one
    controller at a time, so that one process holds one barrier record at a time."""
    start = time.perf_counter()
    steps = int(round(setup.horizon / setup.dt))
    log.info("%s: simulating %d runs x %d steps ...", name, setup.x0.shape[0], steps)
    ro = rollout(
        setup.plant(exact=True),
        setup.simulated_controller(specs[name]),
        setup.x0,
        setup.horizon,
        setup.dt,
        setup.method,
        progress=setup.progress,
        desc=name,
        on_fault=setup.on_fault,
    )
    timings = {f"rollout_{name}": time.perf_counter() - start}
    if not derive:
        return ro, timings
    ro.derived["h"] = _barrier_values(setup, ro)
    if _checks_between(setup, specs[name]):
        ro.derived["between"], timings["between_samples"] = _timed_between(
            setup, ro, ro.derived["h"], name=name
        )
    ro.derived.pop("x_fine", None)  # used; not copied back from the worker
    return ro, timings


def _barrier_values(setup: MonteCarloSetup, ro: Rollout) -> torch.Tensor:
    """h(x) ``(R, T+1, d_h)`` on every recorded state."""
    with torch.no_grad():
        return setup.barrier(ro.x[..., : setup.system.block_dim])


def _checks_between(setup: MonteCarloSetup, spec: ControllerSpec | None) -> bool:
    """Whether a controller's rates are re-checked between samples (a filter, fine grid on)."""
    return setup.fine_substeps > 1 and (spec is None or spec.filter)


def _log_faults(name: str, faults: list[Fault], offset: int = 0) -> None:
    for f in faults:
        fault = Fault(f.run + offset, f.time, f.what)
        log.warning("%s: %s (run frozen, on_fault=isolate)", name, fault)


def _log_rollout(setup: MonteCarloSetup, name: str, steps: int) -> None:
    log.info(
        "%s: %d runs x %d steps in %.1f s",
        name,
        setup.x0.shape[0],
        steps,
        setup.timings[f"rollout_{name}"],
    )


class BatchedRollouts(Mapping):
    """The rollouts of :func:`run_controllers` with ``setup.batch_size`` = B < R, simulated in
    consecutive batches of B runs only when used.

    :meth:`batches` yields one batch at a time (its setup and its controllers' rollouts, each
    simulated when reached): :func:`write_results` reduces every rollout to per-run facts and
    drops it, so no record of all R runs exists. Indexing by a controller's name simulates all
    batches of that controller and assembles its full rollout ``(R, ...)`` (kept), as
    run_controllers returned it before. ``setup.timings["rollout_<name>"]`` adds up the
    batches' simulation times.
    """

    def __init__(self, setup: MonteCarloSetup, specs: dict[str, ControllerSpec]) -> None:
        setup._d_subset()  # fail now, not at the first batch, if d cannot be split
        self.setup, self.specs = setup, specs
        self.runs, self.batch_size = setup.x0.shape[0], setup.batch_size
        self.starts = list(range(0, self.runs, self.batch_size))
        self._full: dict[str, Rollout] = {}

    def __getitem__(self, name: str) -> Rollout:
        if name not in self._full:
            if name not in self.specs:
                raise KeyError(name)
            parts = (self.simulate(name, j, part) for j, (_, part) in enumerate(self.parts()))
            self._full[name] = _assemble(parts, self.runs)
            _log_rollout(self.setup, name, self._full[name].u.shape[1])
        return self._full[name]

    def __iter__(self):
        return iter(self.specs)

    def __len__(self) -> int:
        return len(self.specs)

    def parts(self):
        """(run offset, the setup restricted to the batch's runs) per batch, built on demand."""
        for start in self.starts:
            stop = min(start + self.batch_size, self.runs)
            yield start, self.setup.subset(torch.arange(start, stop))

    def batches(self):
        """(run offset, batch setup, iterator of (controller name, its rollout of the batch))
        per batch; each rollout is simulated when the iterator reaches it."""
        for j, (start, part) in enumerate(self.parts()):
            yield start, part, ((name, self.simulate(name, j, part)) for name in self.specs)

    def simulate(self, name: str, j: int, part: MonteCarloSetup) -> Rollout:
        """Controller ``name`` on batch ``j`` (its setup ``part``); timed, faults logged with
        run indices of the whole study."""
        start = time.perf_counter()
        ro = rollout(
            part.plant(exact=True),
            part.simulated_controller(self.specs[name]),
            part.x0,
            part.horizon,
            part.dt,
            part.method,
            progress=part.progress,
            desc=f"{name} [{j + 1}/{len(self.starts)}]",
            on_fault=part.on_fault,
        )
        key = f"rollout_{name}"
        self.setup.timings[key] = self.setup.timings.get(key, 0.0) + time.perf_counter() - start
        _log_faults(name, ro.faults, self.starts[j])
        return ro


def _assemble(parts, runs: int) -> Rollout:
    """The rollouts of consecutive run chunks (an iterator: each is simulated on demand) copied
    into preallocated ``(runs, ...)`` records as they finish, so that at most one chunk exists
    besides the full record (``concat_rollouts`` of all chunks would hold the record twice)."""
    full, start, faults = None, 0, []
    for part in parts:
        n = part.runs
        if full is None:
            full = Rollout(
                t=part.t,
                x=part.x.new_empty((runs, *part.x.shape[1:])),
                u=part.u.new_empty((runs, *part.u.shape[1:])),
                info={k: v.new_empty((runs, *v.shape[1:])) for k, v in part.info.items()},
            )
        full.x[start : start + n] = part.x
        full.u[start : start + n] = part.u
        for key, value in part.info.items():
            full.info[key][start : start + n] = value
        faults += [Fault(f.run + start, f.time, f.what) for f in part.faults]
        start += n
        del part
    full.faults = sorted(faults, key=lambda f: (f.time, f.run))
    return full


def gp_quality(
    gp: MultiOutputGP,
    bound: ErrorBound,
    d_true: Callable,
    input_map: InputMap,
    test_points: int,
    generator: torch.Generator,
    *,
    check_resolution: int = 301,
    check_points: int = 65536,
    check_seed: int = 0,
    keep_map: bool = False,
    workers: int = 1,
    certify: dict | None = None,
) -> dict[str, object]:
    """The GP's quality and its error bound, checked against the true d.

    - ``test_rmse`` and ``pointwise_coverage``: on ``test_points`` uniform points per run of the
      input box, the fraction of (run, point) pairs with |d_j - mu_j| <= eta_j for all j (a
      pooled pointwise figure: it does *not* test Lemma 1's "for all x" claim);
    - ``uniform_coverage``: the fraction of runs whose bound holds at every point of a dense check
      set of the box, jointly for all outputs (learning.coverage), to be compared with
      1 - m delta (Theorem 1); ``worst_ratio`` the largest |d - mu| / eta over runs, with
      its run, output and input; ``uniform_ratio_per_run`` the worst ratio of each run.

    With ``keep_map`` the worst run's ratio map is returned under ``"uniform_map"`` (tensors, not
    JSON: the caller takes it out for the figure). ``workers``: forked processes for the uniform
    check (learning.coverage.uniform_check; the same result).
    """
    uniform = _uniform_check(
        gp,
        bound,
        d_true,
        input_map,
        resolution=check_resolution,
        points=check_points,
        seed=check_seed,
        keep_maps=keep_map,
        workers=workers,
    )
    required = 1 - gp.num_outputs * bound.delta
    coverage, check, worst = _decide_coverage(
        gp,
        bound,
        d_true,
        input_map,
        uniform,
        resolution=check_resolution,
        points=check_points,
        seed=check_seed,
        certify=certify,
    )
    report = {
        **_pointwise_quality(gp, bound, d_true, input_map, test_points, generator),
        "required_coverage": required,
        "uniform_coverage": coverage,
        "uniform_coverage_ok": bool(coverage >= required),
        "uniform_coverage_grid": uniform["coverage"],
        "uniform_coverage_per_output": uniform["coverage_per_output"],
        "worst_ratio": worst,
        "uniform_ratio_per_run": uniform["per_run"].tolist(),
        "uniform_check": check,
        "bound": bound.report(),
        "prior_mean": _prior_mean_report(gp),
        "hyperparameters_mean": {
            k: np.asarray(v).reshape(gp.runs, gp.num_outputs, -1).mean((0, 2)).tolist()
            for k, v in gp.hyperparameters().items()
        },
    }
    if keep_map:
        report["uniform_map"] = uniform["map"]
    return report


#: runs per chunk of the certified bracket (learning.ratio_bound): its grid records are
#: (runs, resolution^d_in, m) twice, 72 MB per 50 runs at 301^2 and m = 2
BRACKET_RUN_CHUNK = 50
#: at most this many entries per grid record of a run chunk (|e| and sigma, float64: 400 MB
#: each); a grid larger than this for one run is not bracketed (e.g. 301^3 points in 3-D)
BRACKET_MAX_ELEMENTS = 50_000_000


def _decide_coverage(
    gp, bound, d_true, input_map, uniform: dict, *, resolution, points, seed, certify
):
    """(uniform coverage, ``uniform_check`` description, ``worst_ratio``) of gp_quality.

    d_in <= GRID_MAX_DIM: the grid's worst ratio is bracketed (learning.ratio_bound.bracket,
    options ``certify``; ``{"enabled": False}`` skips it): ``worst_ratio`` gains ``lower``
    (attained) and ``upper`` (certified), a run covers if its upper bound is <= 1, and
    ``uniform_check.decided_on`` says so (the grid's maximum where no certified bound exists).
    Above: a spot check of the check points, with the Monte Carlo fraction of the box volume
    within one lengthscale of one of them (``uniform_check.spot_check``)."""
    check, worst = dict(uniform["check"]), dict(uniform["worst"])
    options = dict(certify or {})
    if gp.input_dim > GRID_MAX_DIM:
        box = gp.data.box
        x, _ = check_points(box, resolution=resolution, points=points, seed=seed)
        ls = float(gp.lengthscale.detach().amin())  # the smallest: the most local reading
        check["spot_check"] = spot_check_volume(x, box, ls, seed=seed)
        check["decided_on"] = "spot check of the check points (not a bound for all x)"
        return uniform["coverage"], check, worst
    if not options.pop("enabled", True):
        check["decided_on"] = "grid maximum (a lower estimate of the supremum; bracket off)"
        return uniform["coverage"], check, worst
    parts = []
    R = gp.runs
    subset = getattr(d_true, "subset", None)
    per_run = resolution**gp.input_dim * gp.num_outputs
    step = min(R if subset is None else BRACKET_RUN_CHUNK, BRACKET_MAX_ELEMENTS // per_run)
    if step < 1 or (subset is None and step < R):
        check["decided_on"] = (
            f"grid maximum (a lower estimate; bracket skipped: {resolution}^{gp.input_dim} grid "
            "points too many for its records, lower bound.check_resolution)"
        )
        return uniform["coverage"], check, worst
    for i in range(0, R, step):
        idx = torch.arange(i, min(i + step, R))
        sub = (gp, bound, d_true) if step >= R else (gp.subset(idx), bound.subset(idx), subset(idx))
        part = bracket(*sub, input_map, resolution=resolution, **options)
        part["lower_run"] += i
        if part["upper_run"] is not None:
            part["upper_run"] += i
        parts.append(part)
    lower = [v for p in parts for v in p["lower_per_run"]]
    best = max(range(len(parts)), key=lambda j: parts[j]["lower"])
    worst.update(
        lower=parts[best]["lower"],
        lower_run=parts[best]["lower_run"],
        lower_input=parts[best]["lower_input"],
        grid_value=worst["value"],
    )
    check["bracket_evaluated_points"] = sum(p["evaluated_points"] for p in parts)
    check["ratio_quantiles_box"] = _pooled_quantiles(parts)
    if parts[0]["upper"] is None:
        worst.update(upper=None, upper_reason=parts[0]["reason"])
        check["decided_on"] = (
            f"grid maximum (a lower estimate; no certified bound: {parts[0]['reason']})"
        )
        return uniform["coverage"], check, worst
    upper = [v for p in parts for v in p["upper_per_run"]]
    worst.update(upper=max(upper), upper_run=int(np.argmax(upper)))
    check["decided_on"] = "certified upper bound (grid + cell bound, refined: learning.ratio_bound)"
    check["lower_per_run"], check["upper_per_run"] = lower, upper
    check["coverage_attained"] = sum(v <= 1 for v in lower) / R  # no violation found
    return sum(u <= 1 for u in upper) / R, check, worst


def _pooled_quantiles(parts: list[dict]) -> dict:
    """Median, 90 % and 99 % of |d - mu| / eta per output over the bracket's check grid, pooled
    over the runs (the run chunks' quantiles weighted by their runs: exact for one chunk)."""
    runs = np.array([len(p["lower_per_run"]) for p in parts], dtype=float)
    out = {}
    for key in ("median", "q90", "q99"):
        values = np.array([p["quantiles"][key] for p in parts])  # (chunks, m)
        out[key] = (values * runs[:, None]).sum(0).__truediv__(runs.sum()).tolist()
    return out


def spot_check_volume(
    x: torch.Tensor, box: torch.Tensor, lengthscale: float, *, seed: int, samples: int = 4096
) -> dict:
    """A check set ``x (Q, d_in)`` of the ``box (d_in, 2)`` as what it is above GRID_MAX_DIM
    dimensions, a spot check: its size and the Monte Carlo estimate (``samples`` uniform
    points) of the fraction of the box volume within one ``lengthscale`` (Euclidean) of one of
    its points, with the binomial standard error."""
    g = torch.Generator().manual_seed(seed + 1)
    u = torch.rand(samples, box.shape[0], generator=g, dtype=box.dtype).to(box.device)
    y = box[:, 0] + u * (box[:, 1] - box[:, 0])
    near = torch.zeros(samples, dtype=torch.bool, device=box.device)
    for chunk in x.split(4096):
        near |= (torch.cdist(y, chunk) <= lengthscale).any(1)
    frac = float(near.double().mean())
    return {
        "points": int(x.shape[0]),
        "volume_fraction_within_lengthscale": frac,
        "standard_error": math.sqrt(frac * (1 - frac) / samples),
        "lengthscale": float(lengthscale),
        "samples": samples,
    }


def _uniform_check(gp: MultiOutputGP, bound: ErrorBound, d_true: Callable, input_map, **options):
    """learning.coverage.uniform_check; for runs that are one GP (MultiOutputGP.repeat_runs, the
    bound repeated with it) and one d (``d_true.same_in_every_run``) on run 0 alone, its result
    standing for every run: the check points are the same in every run, so is each run's
    check (R times the posterior and the d evaluations saved)."""
    shared = getattr(gp, "repeated_runs", False) and getattr(d_true, "same_in_every_run", False)
    if not (gp.runs > 1 and shared):
        return uniform_check(gp, bound, d_true, input_map, **options)
    one = torch.zeros(1, dtype=torch.long)
    out = uniform_check(gp.subset(one), bound.subset(one), d_true, input_map, **options)
    out["per_run"] = out["per_run"].expand(gp.runs)
    return out


def _pointwise_quality(gp, bound, d_true, input_map, test_points, generator) -> dict:
    """Held-out RMSE, the pooled pointwise coverage and error statistics on ``test_points``
    uniform points per run of the GP's input box, accumulated chunk by chunk of runs
    (:func:`_run_chunks`): memory is one chunk's ``(runs, Q, m)``, not the study's (the points
    are drawn chunk by chunk from the same generator stream: the same points as one draw)."""
    box = gp.data.box
    m = gp.num_outputs
    sq, eta_sum, err_max, covered_out = (box.new_zeros(m) for _ in range(4))
    covered = 0
    with torch.no_grad():
        for gp_c, bound_c, d_c in _run_chunks(gp, bound, d_true):
            u = torch.rand(
                gp_c.runs, test_points, box.shape[0], generator=generator, dtype=box.dtype
            )
            x = box[:, 0] + u.to(box.device) * (box[:, 1] - box[:, 0])
            err, eta = _test_errors(gp_c, bound_c, d_c, input_map, x)
            inside = err <= eta
            sq += err.pow(2).sum((0, 1))
            eta_sum += eta.sum((0, 1))
            err_max = torch.maximum(err_max, err.amax((0, 1)))
            covered_out += inside.sum((0, 1))
            covered += int(inside.all(-1).sum())
    n = gp.runs * test_points
    return {
        "test_points_per_run": test_points,
        "test_rmse": (sq / n).sqrt().tolist(),
        "pointwise_coverage": covered / n,
        "pointwise_coverage_per_output": (covered_out / n).tolist(),
        "mean_eta": (eta_sum / n).tolist(),
        "max_abs_error": err_max.tolist(),
    }


def _run_chunks(gp, bound, d_true):
    """``(gp, bound, d)`` restricted to consecutive chunks of GP_QUALITY_CHUNK runs (each run's
    arithmetic unchanged), or the whole study when d cannot be restricted or is one chunk."""
    subset = getattr(d_true, "subset", None)
    R = gp.runs
    if subset is None or R <= GP_QUALITY_CHUNK:
        yield gp, bound, d_true
        return
    for i in range(0, R, GP_QUALITY_CHUNK):
        index = torch.arange(i, min(i + GP_QUALITY_CHUNK, R))
        yield gp.subset(index), bound.subset(index), subset(index)


def _test_errors(gp, bound, d_true, input_map, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``|d - mu|`` and ``eta`` ``(R, Q, m)`` at the GP inputs ``x (R, Q, d_in)``."""
    mean, var = gp.posterior(x)
    eta = bound.eta(var.sqrt())
    return (d_true(input_map.to_state(x)) - mean).abs(), eta


def _prior_mean_report(gp: MultiOutputGP) -> dict[str, object]:
    mean = gp.prior_mean
    out: dict[str, object] = {"kind": mean.kind}
    if mean.kind == "constant":
        c = mean.constant.detach()
        out.update(
            estimate=mean.estimate,
            constant={
                "mean": c.mean(0).tolist(),
                "min": c.amin(0).tolist(),
                "max": c.amax(0).tolist(),
            },
        )
        if gp.prior_mean_std is not None:
            out["constant_posterior_std_max"] = gp.prior_mean_std.amax(0).tolist()
    return out


def _trajectory_bound(setup: MonteCarloSetup, ro: Rollout) -> dict[str, torch.Tensor]:
    """|d - mu|, eta and their ratio along a rollout ``(R, T, m)`` (eta as recorded by the
    controller, the mean re-evaluated: cheap, no variance), and ``bound_ok (R, T)``: the bound
    held for every output at the visited state. d is the plant's own along the trajectory where
    the true plant has one (``d_true.d_along(x, u)``, sim.mujoco_plant: the true d under the
    torque the loop applied, not the model's d(x)), else ``d_true(x)``. Evaluated in chunks of
    256 time steps: the posterior's intermediates are (R, m * n, queries), 1.4 GB for 1000 runs x
    3000 steps at once."""
    x = ro.x[:, :-1]
    err = torch.empty(*x.shape[:-1], setup.system.block_dim, dtype=x.dtype, device=x.device)
    with torch.no_grad():
        d = _d_along(setup, x, ro.u)
        for i in range(0, x.shape[1], 256):
            xi = x[:, i : i + 256]
            mean, _ = setup.gp.posterior(setup.input_map(xi), return_var=False)
            di = setup.d_true(xi) if d is None else d[:, i : i + 256]
            err[:, i : i + 256] = (di - mean).abs()
    ratio = bound_ratio(err, ro.info["eta"])
    return {"err": err, "eta": ro.info["eta"], "ratio": ratio, "bound_ok": (ratio <= 1).all(-1)}


def _d_along(setup: MonteCarloSetup, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor | None:
    """The true plant's d ``(R, T, m)`` at the visited states ``x (R, T, n)`` under the applied
    inputs ``u (R, T, m)`` (its ``d_along``, whole trajectories: a delay shifts along T), or
    None for a plant whose d is a function of x alone."""
    along = getattr(setup.d_true, "d_along", None)
    return None if along is None else along(x, u[:, : x.shape[1]])


def _trajectory_reduction(traj: dict[str, torch.Tensor], ro: Rollout) -> dict:
    """Per-run facts of the bound along the visited states: the worst ratio per run and output
    ``value (R, m)`` at step ``index (R, m)`` and the state there ``state (R, m, n)``
    (learning.coverage.WorstRatio), and ``ok_steps (R,)`` of ``steps`` with the bound held."""
    ratio = traj["ratio"]
    acc = WorstRatio(ro.runs, ratio.shape[-1], ratio.dtype, ratio.device)
    acc.update(ratio, 0)
    return {
        "runs": ro.runs,
        "value": acc.value,
        "index": acc.index,
        "state": acc.inputs_at_worst(ro.x[:, :-1]),
        "ok_steps": traj["bound_ok"].sum(1),
        "steps": traj["bound_ok"].shape[1],
        "ratio": ratio.float(),  # (R, T, m): the quantiles of all runs (4 bytes an entry)
    }


def _trajectory_report(red: dict, t: torch.Tensor) -> dict[str, object]:
    """The per-run uniform check along the visited states (learning.coverage.ratio_summary)
    from the :func:`_trajectory_reduction` of all runs."""
    acc = WorstRatio.from_maxima(red["value"], red["index"])
    summary = acc.summary(worst_inputs=red["state"])
    worst = summary["worst"]
    worst["state"], worst["time"] = worst.pop("input"), float(t[worst.pop("point")])
    return {
        "uniform_coverage": summary["coverage"],
        "uniform_coverage_per_output": summary["coverage_per_output"],
        "worst_ratio": worst,
        "pointwise_coverage": int(red["ok_steps"].sum()) / (red["runs"] * red["steps"]),
        "ratio_quantiles": _quantiles(red["ratio"]),
    }


def _quantiles(ratio: torch.Tensor) -> dict[str, list[float]]:
    """Median, 90 % and 99 % per output of the finite ratios ``(R, T, m)`` (runs pooled)."""
    flat = ratio.reshape(-1, ratio.shape[-1]).double().cpu().numpy()
    out = {}
    for key, q in (("median", 0.5), ("q90", 0.9), ("q99", 0.99)):
        out[key] = [
            float(np.quantile(col[np.isfinite(col)], q)) if np.isfinite(col).any() else None
            for col in flat.T
        ]
    return out


def _timed_between(
    setup: MonteCarloSetup, ro: Rollout, h: torch.Tensor, *, name: str
) -> tuple[dict, float]:
    """:func:`_between_samples` of controller ``name`` and the seconds it took (logged)."""
    start = time.perf_counter()
    with phase(f"{name}: rates re-checked between samples ({setup.fine_substeps}x finer)"):
        between = _between_samples(setup, ro, h)
    return between, time.perf_counter() - start


def _between_samples(setup: MonteCarloSetup, ro: Rollout, h: torch.Tensor) -> dict:
    """Per-run facts of the PTSf rates re-checked on a ``setup.fine_substeps`` times finer time
    grid of the same held inputs (simulate.between_samples): does h >= 0 hold between the
    samples? ``ptsf`` (metrics.window_reduction on the fine grid), ``after_w1 (R,)`` (each run's
    smallest h between samples after the first window, NaN: none) and ``end_error (R,)``.
    Evaluated in chunks of runs (the fine barrier record is ``substeps`` times the rollout's)."""
    R = h.shape[0]
    subset = getattr(setup.d_true, "subset", None)  # the per-run d of a chunk of runs
    chunk = R if subset is None else min(setup.batch_size or R, BETWEEN_SAMPLES_CHUNK)
    u_all = ro.info.get("u_sub", ro.u)  # the inputs actually held (several per step near T)
    fault_time = ro.info.get("fault_time")
    x_fine = ro.derived.get("x_fine")  # the plant's own substep states (sim.rollout.SteppedPlant)
    parts = []
    for i in range(0, R, chunk):
        idx = slice(i, min(i + chunk, R))
        d = setup.d_true if chunk >= R else subset(torch.arange(idx.start, idx.stop))
        ft = None if fault_time is None else fault_time[idx]
        mid = None if x_fine is None else x_fine[idx]
        parts.append(_between_samples_chunk(setup, d, ro.t, ro.x[idx], u_all[idx], h[idx], ft, mid))
    return concat_reductions(parts)


def _between_samples_chunk(setup, d_true, t, x, u, h, fault_time, x_fine=None) -> dict:
    """:func:`_between_samples` of one chunk of runs ``x (R', T+1, n)``, ``h (R', T+1, d_h)``;
    ``x_fine (R', T, s - 1, n)``: the states the plant itself passed between the samples (a
    SteppedPlant's record: used as they are, end error 0), else the held inputs re-integrated."""
    s = setup.fine_substeps
    if x_fine is not None:
        x_mid, end_error = x_fine, torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
    else:
        plant = setup.plant(d_true, exact=False)  # e.g. the fused panda plant (round-off)
        x_mid, end_error = between_samples(plant, x, u, setup.dt, s, setup.method)
    m = setup.system.block_dim
    with torch.no_grad():  # (R', T, s - 1, d_h)
        h_mid = torch.cat(
            [setup.barrier(b) for b in x_mid[..., :m].split(BETWEEN_SAMPLES_BARRIER_RUNS)]
        )
    R, T, d_h = h.shape[0], h.shape[1] - 1, h.shape[-1]
    fine = torch.cat([h[:, :-1].unsqueeze(2), h_mid], dim=2).reshape(R, T * s, d_h)
    fine = torch.cat([fine, h[:, -1:]], dim=1)
    return {
        "runs": R,
        "ptsf": window_reduction(fine, _fine_grid(t, setup), setup.schedule, setup.tol, fault_time),
        "after_w1": _min_after(h_mid, t, setup),
        "end_error": end_error,
    }


def _fine_grid(t: torch.Tensor, setup: MonteCarloSetup) -> torch.Tensor:
    """The ``fine_substeps`` times finer time grid ``(T s + 1,)`` of ``t (T+1,)``."""
    s, T = setup.fine_substeps, t.numel() - 1
    return t[0] + (setup.dt / s) * torch.arange(T * s + 1, dtype=t.dtype, device=t.device)


def _min_after(h_mid: torch.Tensor, t: torch.Tensor, setup: MonteCarloSetup) -> torch.Tensor:
    """Each run's smallest h between samples ``(R,)`` in hold intervals starting at or after the
    first window's end (NaN if there is none)."""
    t0, T = setup.schedule.windows[0]
    k = int((t[:-1] < t0 + T - 0.5 * setup.dt).sum())
    tail = h_mid[:, k:].reshape(h_mid.shape[0], -1)
    if not tail.shape[1]:
        return torch.full((h_mid.shape[0],), float("nan"), dtype=h_mid.dtype)
    return tail.amin(1)


def _between_samples_summary(red: dict, t: torch.Tensor, setup: MonteCarloSetup) -> dict:
    """metrics.json ``between_samples`` from the :func:`_between_samples` facts of all runs."""
    rates = summarise_windows(red["ptsf"], _fine_grid(t, setup), setup.schedule)
    after = red["after_w1"][~torch.isnan(red["after_w1"])]
    end_error = red["end_error"]
    return {
        "substeps": setup.fine_substeps,
        "ptsf_rate": rates["ptsf_rate"],
        "ptsf_rate_strict": rates["ptsf_rate_strict"],
        "min_h": rates["min_h"],
        "min_h_between_samples_after_w1": float(after.amin()) if after.numel() else None,
        "integrator_end_error_max": float(end_error.amax()) if end_error.numel() else 0.0,
    }


#: states of the plant record's misspecification check: every PLANT_CHECK_STRIDE-th step of the
#: first PLANT_CHECK_RUNS runs of one controller (a few hundred mj_forward calls per input)
PLANT_CHECK_RUNS, PLANT_CHECK_STRIDE = 8, 25


def plant_record(setup: MonteCarloSetup, rollouts) -> dict | None:
    """metrics.json ``plant`` for a study whose true plant is another simulator (``d_true``
    with ``describe`` and ``misspecification``, sim.mujoco_plant): what it is (kind, version,
    timestep, effects) and how far the library's d(x) is from the true d(x, u) on states the
    loop visited (``controller``'s rollout, the nominal law's where there is one), the inputs
    it applied and inputs uniform in the QP's torque box. None for the library's own plant."""
    describe = getattr(setup.d_true, "describe", None)
    check = getattr(setup.d_true, "misspecification", None)
    if describe is None or check is None:
        return None
    names = list(rollouts)
    name = "nominal" if "nominal" in names else names[0]
    ro = rollouts[name]
    runs = slice(0, min(PLANT_CHECK_RUNS, ro.runs))
    x = ro.x[runs, :-1:PLANT_CHECK_STRIDE]
    u = ro.u[runs, ::PLANT_CHECK_STRIDE]
    lo, hi = setup.qp_kwargs.get("u_min"), setup.qp_kwargs.get("u_max")
    box = None
    if lo is not None and hi is not None:
        box = tuple(torch.as_tensor(b, dtype=x.dtype).expand(x.shape[-1] // 2) for b in (lo, hi))
    with torch.no_grad():
        report = check(x, u, u_box=box, generator=seeded(0, 7))
    return {**describe(), "misspecification": {"controller": name, **report}}


def _gp_controllers(rollouts, specs: dict | None) -> list[str]:
    """Names of the controllers that use the offline GP (spec.model == "gp"; a model that also
    learns online checks its own bound along its trajectory, learning.online)."""
    if specs is not None:
        return [
            n for n in rollouts if n in specs and specs[n].model == "gp" and specs[n].online is None
        ]
    return [n for n in rollouts if n == "ptsgpc"]


def write_results(
    setup: MonteCarloSetup,
    rollouts: dict[str, Rollout] | BatchedRollouts,
    out_dir: Path,
    meta: dict,
    gp_report: dict | None,
    save_arrays: bool = True,
    figures: bool = True,
    formats=("png", "pdf"),
    plot_runs: int = 100,
    *,
    specs: dict[str, ControllerSpec] | None = None,
    bound_map: dict | None = None,
    array_dtype: str = "float32",
    animation: bool = False,
) -> dict:
    """The metrics dict (for metrics.json), rollouts.npz and figures of a finished study. ``specs`` tells which
    controllers use the learned model (their error bound is checked along their trajectories and
    enters their certified rate); ``bound_map`` is gp_quality's ``uniform_map`` (ratio figure);
    ``array_dtype`` the floating dtype of rollouts.npz (:class:`_Arrays`; metrics are float64).

    Phases: every controller's rollout, batch by batch (:class:`BatchedRollouts`; one batch
    for a dict of rollouts), is reduced to per-run facts (metrics.reduce_rollout, the
    between-samples and along-trajectory checks), its arrays written and its figure runs kept;
    the facts of all runs are then summarised (metrics.summarise_rollout): the same metrics for
    every batch size, with memory bounded by the batch."""
    out_dir = Path(out_dir)
    learned = _gp_controllers(rollouts, specs) if setup.gp is not None else []
    batched = isinstance(rollouts, BatchedRollouts)
    arrays = _Arrays(out_dir, batched, array_dtype) if save_arrays else None
    shown = _FigureRuns(plot_runs, learned, bound_map) if figures else None
    outputs = _Outputs(specs, learned, arrays, shown, gp_arrays=gp_report is not None)
    reduced, t = _reduce_study(setup, rollouts, outputs)
    metrics: dict[str, object] = {**meta, "tol": setup.tol}
    metrics["controllers"] = {
        name: _controller_metrics(setup, red, t) for name, red in reduced.items()
    }
    if gp_report is not None:
        traj = {name: _trajectory_report(reduced[name]["trajectory"], t) for name in learned}
        metrics["gp"] = _with_trajectory_checks(gp_report, traj)
        if arrays is not None:
            for key, value in _gp_arrays(gp_report, bound_map).items():
                arrays.add(key, value, per_run=False, tail=True)
    metrics["barrier_names"] = setup.barrier.names
    metrics["windows"] = setup.schedule.windows
    metrics["windows_described"] = [
        setup.schedule.describe(k, setup.horizon) for k in range(len(setup.schedule))
    ]
    drawn = _write_files(setup, arrays, shown, t, out_dir, formats, plot_runs, bound_map, animation)
    if figures:
        metrics["figures"] = drawn
    metrics["timings_s"] = dict(setup.timings)
    return metrics  # Study.run writes metrics.json once, complete, at the very end


def _write_files(setup, arrays, shown, t, out_dir, formats, plot_runs, bound_map, animation):
    """Write rollouts.npz (``arrays``; None: none) and the figures (``shown``; None: none),
    the figures rendering in worker processes (if any) while rollouts.npz is written here;
    returns the figure file names (None without figures)."""
    drawn = None
    if shown is not None:
        drawn = _all_figures(setup, shown, t, out_dir, formats, plot_runs, bound_map, animation)
    if arrays is not None:
        start = time.perf_counter()
        with phase("rollouts.npz: writing"):
            arrays.finish()
        setup.timings["arrays"] = time.perf_counter() - start  # rollouts.npz
    return None if drawn is None else drawn()


def _all_figures(setup, shown, t, out_dir, formats, plot_runs, bound_map, animation):
    """Start rendering the run figures (:func:`_figure_tasks`) and, for a 2-D GP input, the
    bound-ratio map, in ``setup.workers`` forked processes (core.parallel; they draw while
    this process goes on, e.g. writing rollouts.npz); returns a function that waits for them
    and returns the file names, in a fixed order. The time from the start to the last figure
    goes to ``setup.timings["plotting"]``."""
    import ptsf_torch.study.plots  # noqa: F401 (matplotlib once, before the fork)

    start = time.perf_counter()
    q_ref = setup.reference.derivative(t).to(setup.x0)
    tasks = _figure_tasks(setup, shown, t, q_ref, out_dir, formats, plot_runs, animation=animation)
    if bound_map is not None and bound_map["points"].shape[-1] == 2:
        tasks.append(
            functools.partial(_ratio_figure, setup, bound_map, shown, out_dir, formats, plot_runs)
        )
    workers = worker_count(setup.workers, len(tasks), device=setup.x0.device)
    log.info("figures: drawing %d in %d process(es) ...", len(tasks), workers)
    label = lambda i: _figure_label(tasks[i])  # noqa: E731
    pending = map_forked(lambda task: task(), tasks, workers, label=label)

    def finish() -> list[str]:
        names: list[list[str]] = [[] for _ in tasks]
        for i, paths in pending:
            names[i] = paths
        setup.timings["plotting"] = time.perf_counter() - start
        log.info("figures: %d files in %.1f s", sum(map(len, names)), setup.timings["plotting"])
        return [Path(p).name for paths in names for p in paths]

    return finish


def _figure_label(task) -> str:
    """A figure task as a worker's error names it: its key (_figure_tasks) or its function."""
    name = getattr(task, "__name__", None) or getattr(getattr(task, "func", None), "__name__", "")
    return f"figure task {name!r}"


@dataclass
class _Outputs:
    """What the reduction of each rollout feeds besides the per-run facts: the controllers'
    specs, the learned ones (bound checked along their trajectories), rollouts.npz (None: no
    arrays; ``gp_arrays``: with the GP's) and the figure runs (None: no figures)."""

    specs: dict | None
    learned: list[str]
    arrays: _Arrays | None
    shown: _FigureRuns | None
    gp_arrays: bool


def _reduce_study(setup, rollouts, out: _Outputs) -> tuple[dict, torch.Tensor]:
    """(per-run facts of every controller, concatenated over the batches; the time grid
    ``t (T+1,)``). Each batch's rollouts are reduced one controller at a time and dropped."""
    batched = isinstance(rollouts, BatchedRollouts)
    batches = rollouts.batches() if batched else [(0, setup, iter(rollouts.items()))]
    parts: dict[str, list] = {name: [] for name in rollouts}
    t = q_ref = None
    for j, (offset, part, items) in enumerate(batches):
        start = time.perf_counter()
        if out.arrays is not None:
            out.arrays.begin(j, offset)
        for name, ro in items:
            if t is None:
                t, q_ref = ro.t, setup.reference.derivative(ro.t).to(setup.x0)
                if out.arrays is not None:
                    out.arrays.add("t", t.cpu().numpy(), per_run=False)
                    out.arrays.add("q_ref", q_ref.cpu().numpy(), per_run=False)
            parts[name].append(_reduce_controller(part, name, ro, offset, q_ref, out))
            del ro
        if out.arrays is not None:
            out.arrays.end()
        if batched:
            _release_freed_memory()
            _log_batch(rollouts, j, offset, time.perf_counter() - start)
    if batched:
        for name in rollouts:
            _log_rollout(setup, name, t.numel() - 1)
    return {name: concat_reductions(p) for name, p in parts.items()}, t


def _log_batch(rollouts: BatchedRollouts, j: int, offset: int, seconds: float) -> None:
    last = min(offset + rollouts.batch_size, rollouts.runs) - 1
    log.info(
        "batch %d/%d (runs %d..%d) simulated and reduced in %.1f s; peak RSS %.2f GiB",
        j + 1,
        len(rollouts.starts),
        offset,
        last,
        seconds,
        peak_rss_gib(),
    )


def _reduce_controller(part, name, ro, offset: int, q_ref, out: _Outputs) -> dict:
    """Per-run facts of one controller's rollout of one batch (setup ``part``, runs from
    ``offset``): ``summary`` (metrics.reduce_rollout), ``between`` (between-samples re-check;
    None: off or not a filter) and ``trajectory`` (the error bound along the visited states;
    None: no learned model). Adds the batch's arrays and figure runs to ``out``."""
    m = part.system.block_dim
    h = ro.derived.pop("h", None)  # from a worker process (then dropped here)
    if h is None:
        h = _barrier_values(part, ro)
    spec = None if out.specs is None else out.specs[name]
    traj = _trajectory_bound(part, ro) if name in out.learned else None
    bound_ok = None if traj is None else traj["bound_ok"]
    between = None
    if _checks_between(part, spec):
        between = ro.derived.get("between")
        if between is None:  # a batch of BatchedRollouts (or a rollout from elsewhere)
            between, seconds = _timed_between(part, ro, h, name=name)
            part.timings["between_samples"] = part.timings.get("between_samples", 0.0) + seconds
    if out.specs is not None and out.specs[name].filter:
        note_visited(part.visited, ro, m)
    summary = reduce_rollout(
        ro,
        h,
        q_ref,
        m,
        part.schedule,
        part.tol,
        bound_ok,
        u_bounds=_u_bounds(part),
        assumptions=_model_assumptions(part, spec, ro),
    )
    if between is not None:
        with_between_samples(summary["ptsf"], between["ptsf"])
    red = {
        "runs": ro.runs,
        "summary": summary,
        "between": between,
        "trajectory": None if traj is None else _trajectory_reduction(traj, ro),
        "certificate": None if spec is None else spec.certificate(),
    }
    if out.arrays is not None:
        unfiltered = out.specs is not None and not out.specs[name].filter
        _add_arrays(out.arrays, name, ro, h, traj if out.gp_arrays else None, unfiltered=unfiltered)
    if out.shown is not None:
        out.shown.add(name, offset, ro, h, traj)
    return red


def _model_assumptions(part: MonteCarloSetup, spec: ControllerSpec | None, ro: Rollout) -> dict:
    """The certified conjunction's checks of a controller's model of d (sim.metrics
    ``STEP_CHECKS`` and ``unchecked``) beyond the offline GP's ``bound_ok``: no filter, no
    result (``no_safety_filter``); a model-free filter needs d = 0 (``known_d_ok``) or |d| <=
    its declared bound (``declared_bound_ok``) at every visited state; a GP that learns online
    records no per-run bound (``bound_unchecked``). Nothing for the oracle (mu = d) or without
    a spec."""
    if spec is None or spec.model == "oracle":
        return {}
    every = torch.ones(ro.runs, dtype=torch.bool, device=ro.x.device)
    if not spec.filter:
        return {"unchecked": {"no_safety_filter": every}}
    if spec.model == "gp":
        return {"unchecked": {"bound_unchecked": every}} if spec.online is not None else {}
    with torch.no_grad():
        d = part.d_true(ro.x[:, :-1]).abs()  # (R, T, m)
    if spec.assumed_disturbance_bound is None:
        return {"known_d_ok": (d == 0).all(-1)}
    return {"declared_bound_ok": (d <= part.declared_bound(spec).to(d)).all(-1)}


#: rollout records that are not written: ``t`` (stored once, top level) and the filter's ``h``
#: at the step starts (the first T entries of ``<ctrl>/h``, which is h(x) on all T + 1 states)
_NOT_SAVED = ("t", "h")
#: records always written (the rest are skipped when all zero / False in every run)
_ALWAYS_SAVED = ("x", "u", "h")


def _u_bounds(part: MonteCarloSetup) -> tuple | None:
    """The QP's input bounds (u_min, u_max) for the torque-limit activity (None: unbounded)."""
    lo, hi = part.qp_kwargs.get("u_min"), part.qp_kwargs.get("u_max")
    return None if lo is None and hi is None else (lo, hi)


def _add_arrays(
    arrays: _Arrays, name: str, ro: Rollout, h: torch.Tensor, traj, *, unfiltered: bool
) -> None:
    """One controller's arrays of rollouts.npz: its records without duplicates (no ``u_nom``
    for an ``unfiltered`` controller, whose u is u_nom), ``h (R, T+1, rows)`` and, with
    ``traj``, the GP's error along the trajectories (its eta is the record ``eta``)."""
    records = {"x": ro.x, "u": ro.u, **ro.info}
    if unfiltered:
        records.pop("u_nom", None)
    for key, value in records.items():
        if key not in _NOT_SAVED:
            arrays.add(f"{name}/{key}", _numpy(value), optional=key not in _ALWAYS_SAVED)
    arrays.add(f"{name}/h", _numpy(h))
    if traj is not None:
        arrays.add(f"{name}/gp_abs_error", _numpy(traj["err"]), tail=True)


def _numpy(value: torch.Tensor) -> np.ndarray:
    return value.detach().cpu().numpy()


def _controller_metrics(setup: MonteCarloSetup, red: dict, t: torch.Tensor) -> dict:
    """metrics.json entry of one controller from its per-run facts of all runs."""
    out = summarise_rollout(red["summary"], t, setup.schedule)
    if red.get("certificate") is not None:
        out["certificate"] = red["certificate"]
    if red["between"] is not None:
        out["between_samples"] = _between_samples_summary(red["between"], t, setup)
    return out


_SPOOLED = object()  # placeholder of an array kept in the batch spool files


class _Arrays:
    """The arrays of rollouts.npz, added batch by batch (:meth:`begin`, :meth:`add`,
    :meth:`end`, then :meth:`finish`), in the order they are added (``tail`` ones last).

    Unbatched, they are collected and written at the end by io.atomic_savez, as ever. In
    batches, each batch's per-run arrays go to ``rollouts/batch-NNNN.npz`` as they come
    (uncompressed, with its ``run_offset``) and :meth:`finish` joins them into rollouts.npz key
    by key (memory: one batch's array of one key) and removes the spool: the same rollouts.npz
    for every batch size. Arrays that are not per run (``per_run=False``) are kept once.

    Floating arrays are stored as ``dtype`` (float32 by default: half the size; the metrics are
    computed in float64 before). An ``optional`` array that is all zero / False in every run is
    not stored; ``_skipped`` lists it as ``"key;dtype;shape"`` (``load_run`` restores it)."""

    def __init__(self, out_dir: Path, batched: bool, dtype: str = "float32") -> None:
        if dtype not in ARRAY_DTYPES:
            raise ConfigError(expected("array_dtype", f"one of {list(ARRAY_DTYPES)}", dtype))
        self.out_dir, self.batched = out_dir, batched
        self.dtype = np.dtype(dtype)
        self.optional: dict[str, bool] = {}  # optional key -> any non-zero value seen
        self.spool_dir = out_dir / "rollouts"
        self.head: dict[str, object] = {}
        self.tail: dict[str, object] = {}
        self.shapes: dict[str, tuple] = {}  # spooled key -> (dtype, rows, trailing shape)
        self.files: list[Path] = []
        self._zip = None

    def begin(self, index: int, run_offset: int) -> None:
        if not self.batched:
            return
        self.spool_dir.mkdir(parents=True, exist_ok=True)
        self.files.append(self.spool_dir / f"batch-{index:04d}.npz")
        self._zip = zipfile.ZipFile(self.files[-1], "w", zipfile.ZIP_STORED, allowZip64=True)
        self._write(self._zip, "run_offset", np.asarray(run_offset, dtype=np.int64))

    def add(
        self,
        key: str,
        value: np.ndarray,
        *,
        per_run: bool = True,
        tail: bool = False,
        optional: bool = False,
    ):
        if value.dtype.kind == "f" and value.dtype != self.dtype:
            value = value.astype(self.dtype)
        if optional:
            self.optional[key] = self.optional.get(key, False) or bool(value.any())
        store = self.tail if tail else self.head
        if not (self.batched and per_run):
            store.setdefault(key, value)
            return
        store.setdefault(key, _SPOOLED)
        dtype, rows, rest = self.shapes.get(key, (value.dtype, 0, value.shape[1:]))
        self.shapes[key] = (dtype, rows + value.shape[0], rest)
        self._write(self._zip, key, value)

    def end(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    def _drop_empty(self) -> None:
        """Remove the optional keys that were all zero in every run; list them in ``_skipped``."""
        skipped = []
        for key, nonzero in self.optional.items():
            if nonzero:
                continue
            for store in (self.head, self.tail):
                value = store.pop(key, None)
                if value is None:
                    continue
                if value is _SPOOLED:
                    dtype, rows, rest = self.shapes[key]
                    shape = (rows, *rest)
                else:
                    dtype, shape = value.dtype, value.shape
                skipped.append(f"{key};{np.dtype(dtype).str};{','.join(map(str, shape))}")
        self.tail["_skipped"] = np.asarray(skipped, dtype=np.str_)

    def finish(self) -> None:
        path = self.out_dir / "rollouts.npz"
        self._drop_empty()
        start = time.perf_counter()
        _atomic(path, self._join)
        if not self.batched:
            return
        for f in self.files:
            f.unlink()
        if not any(self.spool_dir.iterdir()):
            self.spool_dir.rmdir()
        log.info(
            "rollouts.npz joined from %d batches in %.1f s",
            len(self.files),
            time.perf_counter() - start,
        )

    def _join(self, fh) -> None:
        """rollouts.npz (deflate-compressed as numpy.savez_compressed writes it, at
        NPZ_COMPRESSLEVEL) into ``fh``, key by
        key: a kept array as it is (a record in :func:`_time_series_layout`, converted one array
        at a time); a spooled key's .npy header for all runs, then the raw data of each batch
        copied in 1 MiB pieces (C order: the batches' rows follow each other)."""
        spools = [zipfile.ZipFile(f) for f in self.files]
        try:
            with zipfile.ZipFile(
                fh, "w", zipfile.ZIP_DEFLATED, allowZip64=True, compresslevel=NPZ_COMPRESSLEVEL
            ) as zf:
                for key, value in (*self.head.items(), *self.tail.items()):
                    if value is not _SPOOLED:
                        self._write(zf, key, _time_series_layout(np.asanyarray(value)))
                        continue
                    dtype, rows, rest = self.shapes[key]
                    header = {
                        "descr": np.lib.format.dtype_to_descr(dtype),
                        "fortran_order": False,
                        "shape": (rows, *rest),
                    }
                    with zf.open(f"{key}.npy", "w", force_zip64=True) as out:
                        np.lib.format.write_array_header_1_0(out, header)
                        for spool in spools:
                            _copy_npy_data(spool, key, out)
        finally:
            for spool in spools:
                spool.close()

    @staticmethod
    def _write(zf: zipfile.ZipFile, key: str, value: np.ndarray) -> None:
        with zf.open(f"{key}.npy", "w", force_zip64=True) as out:
            np.lib.format.write_array(out, np.asanyarray(value), allow_pickle=False)


def _time_series_layout(value: np.ndarray) -> np.ndarray:
    """A floating ``(R, T, ...)`` record in Fortran order (runs fastest: neighbouring bytes are
    the runs' values at one step, which deflate compresses ~11% better; the paper experiment's
    rollouts.npz 43.6 -> 38.9 MB). Shape and values are unchanged; ``numpy.load`` returns the
    same array. Batched studies keep C order: their batches are joined by appending rows."""
    if value.dtype.kind == "f" and value.ndim >= 3:
        return np.asfortranarray(value)
    return value


def _copy_npy_data(spool: zipfile.ZipFile, key: str, out) -> None:
    """The raw data of the .npy member ``key`` of an uncompressed spool file into ``out``."""
    readers = {
        (1, 0): np.lib.format.read_array_header_1_0,
        (2, 0): np.lib.format.read_array_header_2_0,
    }
    with spool.open(f"{key}.npy") as src:
        readers[np.lib.format.read_magic(src)](src)
        shutil.copyfileobj(src, out, 1 << 20)


@functools.cache
def _libc():
    """glibc (None elsewhere), for :func:`_release_freed_memory`."""
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def _release_freed_memory() -> None:
    """Hand the heap's free pages back to the system after a batch (glibc ``malloc_trim``):
    without it the RSS of a batched study crept up with every batch (heap fragmentation by the
    batch's large temporaries: ~7 MB per 250-run batch at 4000 runs, flat with it; measured),
    so with the number of runs. No-op without glibc."""
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


class _FigureRuns:
    """The runs the figures show, kept while the rollouts stream past (copies: a batch's records
    are freed): per controller the first ``plot_runs`` runs' x, u and h; the GP error and eta
    of the first learned controller, and its x of the ratio figure's worst run."""

    def __init__(
        self,
        plot_runs: int,
        learned: list[str],
        bound_map: dict | None,
    ) -> None:
        self.plot_runs = max(int(plot_runs), 0)
        self.learned = learned[0] if learned else None
        self.worst_run = None if bound_map is None else int(bound_map["run"])
        self.t, self.worst_x = None, None
        self.parts: dict[str, dict[str, list]] = {}

    def add(self, name: str, offset: int, ro: Rollout, h: torch.Tensor, traj) -> None:
        self.t = ro.t
        n = min(max(self.plot_runs - offset, 0), ro.runs)
        if n or offset == 0:
            kept = self.parts.setdefault(
                name, {"x": [], "u": [], "h": [], "err": [], "eta": [], "u_nom": []}
            )
            for key, value in (("x", ro.x), ("u", ro.u), ("h", h)):
                kept[key].append(value[:n].clone())
            if offset == 0 and "u_nom" in ro.info:  # run 0's nominal input (control figure)
                kept["u_nom"].append(ro.info["u_nom"][0].clone())
            if traj is not None and name == self.learned:
                kept["err"].append(traj["err"][:n].clone())
                kept["eta"].append(traj["eta"][:n].clone())
        if name == self.learned and self.worst_run is not None:
            if offset <= self.worst_run < offset + ro.runs:
                self.worst_x = ro.x[self.worst_run - offset].clone()

    def rollouts(self) -> dict[str, Rollout]:
        """Per controller the kept runs as a Rollout (x, u only)."""
        return {
            n: Rollout(self.t, torch.cat(p["x"]), torch.cat(p["u"])) for n, p in self.parts.items()
        }

    def h(self) -> dict[str, torch.Tensor]:
        return {n: torch.cat(p["h"]) for n, p in self.parts.items()}

    def u_nom(self, name: str) -> torch.Tensor | None:
        """Run 0's nominal input ``(T, m)`` of controller ``name`` (None: not recorded)."""
        p = self.parts.get(name)
        return p["u_nom"][0] if p and p["u_nom"] else None

    def traj(self) -> dict[str, torch.Tensor] | None:
        """``err`` and ``eta`` of the kept runs of the first learned controller (None: none)."""
        p = self.parts.get(self.learned) if self.learned is not None else None
        if p is None or not p["err"]:
            return None
        return {"err": torch.cat(p["err"]), "eta": torch.cat(p["eta"])}


def _with_trajectory_checks(gp_report: dict, per_ctrl: dict[str, dict]) -> dict:
    """gp_quality's report plus the bound checked along the learned controllers' trajectories
    (``per_ctrl``: :func:`_trajectory_report` per controller; the first one's figures at the
    top level, every controller's under ``trajectory``)."""
    if not per_ctrl:
        return gp_report
    first = per_ctrl[next(iter(per_ctrl))]
    return {
        **gp_report,
        "trajectory_uniform_coverage": first["uniform_coverage"],
        "trajectory_worst_ratio": first["worst_ratio"],
        "trajectory_pointwise_coverage": first["pointwise_coverage"],
        "trajectory_ratio_quantiles": first["ratio_quantiles"],
        "trajectory": per_ctrl,
    }


def _gp_arrays(gp_report: dict, bound_map: dict | None) -> dict[str, np.ndarray]:
    """The GP's arrays of rollouts.npz that are not along trajectories: the per-run worst
    ratios and the worst run's ratio map."""
    arrays = {"gp/uniform_ratio_per_run": np.asarray(gp_report["uniform_ratio_per_run"])}
    if bound_map is not None:
        arrays["gp/uniform_map_ratio"] = bound_map["ratio"].cpu().numpy()
        arrays["gp/uniform_map_points"] = bound_map["points"].cpu().numpy()
    return arrays


def _ratio_figure(setup, bound_map, shown, out_dir, formats, plot_runs) -> list[str]:
    """|d - mu| / eta over the GP input box for the worst run, with that run's trajectories (and
    up to ``plot_runs`` others in grey) of the first learned controller."""
    import ptsf_torch.study.plots as plots

    run = bound_map["run"]
    name = shown.learned
    paths = None
    if name is not None and shown.worst_x is not None:
        worst = setup.input_map(shown.worst_x.unsqueeze(0))[0].cpu().numpy()
        others = setup.input_map(shown.rollouts()[name].x).cpu().numpy()
        paths = {"worst": worst, "others": others[:plot_runs]}
    fig = plots.bound_ratio_figure(
        bound_map["points"].cpu().numpy(),
        bound_map["ratio"].cpu().numpy(),
        run,
        paths,
        name,
        units=_joint_units(setup.system) if setup.system.block_dim == 2 else (None, None),
    )
    return plots.save_figure(fig, out_dir, "gp_bound_ratio", formats)


def _figure_tasks(
    setup, shown: _FigureRuns, t, q_ref, out_dir, formats, plot_runs, *, animation: bool = False
) -> list[Callable[[], list[str]]]:
    """The run figures, each a function that draws and saves it and returns its paths: joint
    space (2-dof systems, over the configured barrier's safe set), task space (robots),
    barriers, GP error and bound (a learned controller), control inputs; with ``animation``,
    run 0's arm with min h(t) as GIF/MP4 (robots only). The data are prepared here."""
    import ptsf_torch.study.plots as plots

    rollouts, hs, traj_gp = shown.rollouts(), shown.h(), shown.traj()
    t = t.cpu().numpy()
    names = list(rollouts)  # every simulated controller
    windows = setup.schedule.windows
    tasks: list[Callable[[], list[str]]] = []

    def add(key: str, draw: Callable, *args, **kwargs) -> None:
        task = lambda: plots.save_figure(draw(*args, **kwargs), out_dir, key, formats)  # noqa: E731
        task.__name__ = key  # (names the figure in a worker's error)
        tasks.append(task)

    if setup.system.block_dim == 2:
        add("joint_space", _joint_space_figure, setup, rollouts, names, t, q_ref, plot_runs)
    if callable(getattr(setup.system, "frame_positions", None)):  # a robot: task-space picture
        arm = shown.learned  # run 0's arm drawn: the learned controller's (None: the last)
        add("task_space", _task_space_figure, setup, rollouts, names, q_ref, plot_runs, len(t), arm)
    h = {n: hs[n][:plot_runs].cpu().numpy() for n in names}
    unit = _barrier_unit(setup.barrier, setup.system)
    add("barriers", plots.barrier_figure, t, h, setup.barrier.names, windows, unit=unit)
    if traj_gp is not None:
        err, eta = (traj_gp[k][:plot_runs].cpu().numpy() for k in ("err", "eta"))
        add("gp_error_bound", plots.gp_error_figure, t[:-1], err, eta, windows=windows)
    name = shown.learned if shown.learned in rollouts else names[-1]
    u = {n: rollouts[n].u[:plot_runs].cpu().numpy() for n in names}
    u_nom = shown.u_nom(name)
    u_nom = None if u_nom is None else u_nom.cpu().numpy()
    title = "Control inputs (median, min..max over runs)"
    add(
        "control_inputs",
        plots.control_figure,
        t[:-1],
        u,
        title,
        controller=name,
        windows=windows,
        u_nom=u_nom,
    )
    if animation:
        tasks.append(functools.partial(_animation, setup, rollouts, hs, names, t, out_dir))
    return tasks


def _joint_units(system) -> tuple[str | None, ...]:
    """The unit of each q_i: the robot's ``joint_units`` (rad revolute, m prismatic); None
    (no unit shown) for a system that does not name them."""
    units = getattr(system, "joint_units", None)
    return tuple(units) if units is not None else (None,) * system.block_dim


def _barrier_unit(barrier, system=None) -> str | None:
    """The unit of h for the figure labels: the joints' unit for linear joint-space barriers
    (rad when ``system`` is not given; None if its joints mix rad and m), m for task-space
    half-planes only; None (no unit shown) for anything else."""
    from ptsf_torch.safety.barriers import LinearBarrier, TaskSpaceBarrier

    if isinstance(barrier, LinearBarrier):
        units = set(_joint_units(system)) if system is not None else {"rad"}
        return units.pop() if len(units) == 1 else None
    if isinstance(barrier, TaskSpaceBarrier) and barrier.circles.shape[0] == 0:
        return "m"
    return None


def _joint_space_figure(setup, rollouts, names, t, q_ref, plot_runs):
    """Joint-space figure over the safe set of ``setup.barrier`` (evaluated on a grid)."""
    import ptsf_torch.study.plots as plots

    m = setup.system.block_dim
    return plots.joint_space_figure(
        q_ref.cpu().numpy(),
        {n: rollouts[n].x[:plot_runs, :, :m].cpu().numpy() for n in names},
        plot_runs,
        barrier=lambda q: setup.barrier(q.to(setup.x0)),
        t=t,
        windows=setup.schedule.windows,
        units=_joint_units(setup.system),
    )


def _task_space_figure(setup, rollouts, names, q_ref, plot_runs, steps: int, arm=None):
    """Task-space figure of a robot in the plane of its largest motion (plots.task_plane)."""
    import ptsf_torch.study.plots as plots

    m, stride = setup.system.block_dim, max(1, steps // 300)
    ref = plots.robot_frames(setup.system, q_ref, stride)
    fr = {
        n: plots.robot_frames(setup.system, rollouts[n].x[:plot_runs, :, :m], stride) for n in names
    }
    geometry = plots.task_space_geometry(setup.barrier)
    plane = plots.task_plane(ref, *fr.values())
    return plots.task_space_figure(ref, fr, geometry, plane, plot_runs, arm=arm)


def _animation(setup, rollouts, hs, names, t, out_dir) -> list[str]:
    """output.animation: run 0's arm and min h(t) per shown controller (robots only; skipped
    with a logged message for other systems or without a writer)."""
    import ptsf_torch.study.plots as plots

    if not callable(getattr(setup.system, "frame_positions", None)):
        log.info("output.animation: the system is not a robot (no forward kinematics); skipped")
        return []
    m, stride = setup.system.block_dim, max(1, len(t) // 120)
    frames = {
        n: plots.robot_frames(setup.system, rollouts[n].x[:1, :, :m], stride)[0] for n in names
    }
    h = {n: hs[n][0, ::stride].cpu().numpy() for n in names}
    axes = plots.task_plane(*frames.values())
    path = plots.write_arm_animation(
        out_dir, "animation", frames, t[::stride], h, axes=axes, windows=setup.schedule.windows
    )
    return [] if path is None else [path]


def _num(value, spec: str) -> str:
    """A number for the console; None (e.g. every run faulted) prints as n/a."""
    return "n/a" if value is None else format(value, spec)


#: the horizon as WindowSchedule.describe names it in a cut window's description
_CUT_AT = re.compile(r"\(cut by the horizon at t = ([^)]+)\)")


def _window_status(window, described: str) -> tuple[str, str]:
    """(``"full"`` | ``"cut"`` | ``"not reached"``, the column's interval): a window the
    horizon cuts is named by its simulated part, ``[0, 0.3) of [0, 1)``."""
    t0, T = window
    match = _CUT_AT.search(described)
    interval = described.split(" (")[0]
    if match is None:
        return "full", interval
    horizon = float(match.group(1))
    if t0 >= horizon - 1e-9:
        return "not reached", interval
    return "cut", f"[{t0:g}, {horizon:g}) of {interval}"


def summary_table(metrics: dict) -> str:
    """Console table: per controller and window the tolerant / strict / certified PTSf rates
    (metrics.py), headline figures, what removed runs from the certified rates, and the checks of
    the GP's error bound.

    A window the horizon cuts is headed by its simulated part (``w1 [0, 0.3) of [0, 1)``) and
    its rates are starred (its initially unsafe runs count as not satisfied: Definition 2 needs
    the window's end); a window that starts after the horizon is ``not reached``. The text only:
    metrics.json keeps the numbers (None where not reached)."""
    ctrls = metrics["controllers"]
    windows = metrics["windows"]
    described = metrics.get("windows_described") or [f"[{a:g}, {a + b:g})" for a, b in windows]
    status = [_window_status(w, d) for w, d in zip(windows, described)]
    head = (
        ["controller"]
        + [
            f"w{k + 1} {interval}" + (" tol/strict/cert" if kind != "not reached" else "")
            for k, (kind, interval) in enumerate(status)
        ]
        + ["min h (after w1)", "RMSE", "infeas. steps", "max|u|"]
    )
    kinds = [kind for kind, _ in status]
    rows = [_table_row(name, c, kinds) for name, c in ctrls.items()]
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "  ".join(s.rjust(w) for s, w in zip(r, widths))  # noqa: E731
    lines = [fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows]
    lines += _certificate_lines(ctrls)
    for name, c in ctrls.items():
        lines += _assumption_lines(name, c)
    lines += _between_samples_lines(ctrls, kinds)
    lines += margin_lines(metrics.get("sampled_data_margin"))
    lines += _window_notes(status)
    if "gp" in metrics:
        lines += _gp_lines(metrics["gp"])
    return "\n".join(lines)


def _window_notes(status: list[tuple[str, str]]) -> list[str]:
    """What the starred (cut) and ``not reached`` columns mean, when there are any."""
    lines = []
    cut = [f"w{k + 1}" for k, (kind, _) in enumerate(status) if kind == "cut"]
    if cut:
        lines.append(
            f"* {', '.join(cut)} cut by the horizon: rates of the simulated part, "
            "runs that start unsafe count as not satisfied"
        )
    missed = [f"w{k + 1}" for k, (kind, _) in enumerate(status) if kind == "not reached"]
    if missed:
        lines.append(f"not reached (start after the horizon): {', '.join(missed)}")
    return lines


def _rates_text(triple, kind: str) -> str:
    """A window's tol/strict/cert cell: ``not reached``, or the rates (starred when cut)."""
    if kind == "not reached":
        return "not reached"
    text = "/".join(_num(r, ".2f") for r in triple)
    return text + ("*" if kind == "cut" else "")


def _table_row(name: str, c: dict, kinds: list[str] | None = None) -> list[str]:
    """One controller's row: tol/strict/cert per window, min h, RMSE, infeasible steps, max|u|."""
    missing = [None] * len(c["ptsf_rate"])
    kinds = kinds or ["full"] * len(missing)
    rates = [
        _rates_text(triple, kind)
        for triple, kind in zip(
            zip(
                c["ptsf_rate"],
                c.get("ptsf_rate_strict", missing),
                c.get("ptsf_rate_certified", missing),
            ),
            kinds,
        )
    ]
    min_h = [v for v in c["min_h"] if v is not None]
    return [
        name,
        *rates,
        _num(min(min_h) if min_h else None, ".3g"),
        _num(c["tracking_rmse"], ".3f"),
        str(c["qp_infeasible_steps"]),
        _num(c["max_abs_u"], ".1f"),
    ]


def _certificate_lines(ctrls: dict) -> list[str]:
    """What each controller's certified rate rests on (ControllerSpec.certificate)."""
    named = {n: c["certificate"] for n, c in ctrls.items() if c.get("certificate")}
    if not named:
        return []
    lines = ["cert = strictly safe and every assumption of the result checked in the run:"]
    for n, cert in named.items():
        lines.append(f"  {n}: {cert['result'] or 'no result applies (never certified)'}")
    return lines


def _assumption_lines(name: str, c: dict) -> list[str]:
    """What made a controller's runs uncertified, faulted or without feasible gains."""
    lines = []
    removed = [
        f"w{k + 1}: " + ", ".join(f"{n} {v}" for n, v in r.items() if v)
        for k, r in enumerate(c.get("certified_removed") or [])
        if r and any(r.values())
    ]
    if removed:
        lines.append(
            f"{name}: not certified although strictly safe (failed assumption: runs): "
            + "; ".join(removed)
        )
    if c.get("faulted_runs"):
        runs = [f["run"] for f in c["faulted_runs"]]
        lines.append(f"{name}: {len(runs)} faulted run(s) {runs[:10]}")
    nf = [n for n in c.get("no_feasible_gains_runs") or [] if n]
    if nf:
        lines.append(
            f"{name}: no gains make the window-start QP feasible in {nf} run(s) "
            "(Farkas certificates in metrics.json farkas_examples)"
        )
    return lines


def _between_samples_lines(ctrls: dict, kinds: list[str] | None = None) -> list[str]:
    between = {n: c["between_samples"] for n, c in ctrls.items() if "between_samples" in c}
    if not between:
        return []
    substeps = next(iter(between.values()))["substeps"]
    lines = [f"between samples ({substeps}x finer re-simulation of the held inputs), strict rates:"]
    for n, b in between.items():
        rates = b["ptsf_rate_strict"]
        cells = [
            "not reached"
            if kind == "not reached"
            else _num(r, ".2f") + ("*" if kind == "cut" else "")
            for r, kind in zip(rates, kinds or ["full"] * len(rates))
        ]
        lines.append(f"  {n}: {' / '.join(cells)}")
    return lines


def _quantile_line(where: str, q: dict) -> str:
    """One console line of the ratio quantiles ``q`` (median, q90, q99: one value per output)."""
    per_output = zip(q["median"], q["q90"], q["q99"], strict=True)
    return f"GP |d - mu|/eta {where}, median / 90% / 99% per output: " + "; ".join(
        f"{a:.2g} / {b:.2g} / {c:.2g}" for a, b, c in per_output
    )


def _gp_lines(g: dict) -> list[str]:
    req = g["required_coverage"]
    worst = g["worst_ratio"]
    check = g.get("uniform_check") or {}
    verdict = (
        "ok" if g["uniform_coverage_ok"] else "FAILED: the bound does not hold on this d family"
    )
    attained = check.get("coverage_attained")
    if not g["uniform_coverage_ok"] and attained is not None and attained >= req:
        verdict = (
            f"NOT CERTIFIED (no violation attained in {attained:.2f} of runs; upper bound > 1)"
        )
    if g["bound"]["kind"] == "conformal":  # promises coverage at random points, not for all x
        verdict = "not promised by the conformal bound; its check is the pointwise coverage"
    rmse = ", ".join(f"{v:.3g}" for v in g["test_rmse"])
    lines = [
        f"GP ({g['prior_mean']['kind']} prior mean, {g['bound']['kind']} bound): test RMSE {rmse}; "
        f"pointwise coverage {g['pointwise_coverage']:.4f}",
    ]
    spot = check.get("spot_check")
    if spot is not None:
        what = (
            f"spot check ({spot['points']} points, {spot['volume_fraction_within_lengthscale']:.2g}"
            " of the box volume within one lengthscale of a point)"
        )
    elif worst.get("upper") is not None:
        what = "on the whole box, certified (upper bound of the worst ratio <= 1)"
    else:
        what = f"at the {check.get('resolution', '?')}-per-axis grid points (not a bound for all x)"
    lines += [
        f"GP bound |d - mu| <= eta on the true d (this d family; 1 - m delta = {req:.2f} is a pass "
        "mark, not Lemma 1's probability)",
        f"  {what}: held in {g['uniform_coverage']:.2f} of runs: {verdict}",
    ]
    x = [round(v, 3) for v in worst.get("lower_input", worst.get("input", []))]
    if worst.get("upper") is not None:
        lines.append(
            f"GP worst |d - mu|/eta on the box: attained {worst['lower']:.3g} (run "
            f"{worst['lower_run']}, x = {x}), certified <= {worst['upper']:.3g} (grid "
            f"{worst['value']:.3g}; margin {1 / worst['upper']:.3g}x)"
        )
    else:
        where = f", x = {x}" if len(x) <= 3 else ""
        lines.append(
            f"GP worst |d - mu|/eta at the check points = {worst['value']:.3g} (a lower estimate; "
            f"run {worst['run']}, output {worst['output'] + 1}{where})"
        )
    q = check.get("ratio_quantiles_box")
    if q is not None:
        lines.append(_quantile_line("on the box grid", q))
    if "trajectory_uniform_coverage" in g:
        tw = g["trajectory_worst_ratio"]
        headline = " (the headline check above 3 input dimensions)" if spot is not None else ""
        lines.append(
            f"GP bound along the visited states (true d){headline}: held in "
            f"{g['trajectory_uniform_coverage']:.2f} of runs; worst ratio {tw['value']:.3g} "
            f"(run {tw['run']}, t = {tw['time']:.4g} s)"
        )
        tq = g.get("trajectory_ratio_quantiles")
        if tq is not None:
            lines.append(_quantile_line("along the visited states", tq))
    health = g.get("health")
    if health is not None:
        failed = health["failed"]
        lines.append(
            "GP health: ok (coverage, fit, limits, finite)"
            if not failed
            else "GP health: FAILED, results kept under health.on_failure=warn: "
            + "; ".join(f"{n}: {health['checks'][n]['message']}" for n in failed)
        )
    return lines
