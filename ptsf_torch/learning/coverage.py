"""Checks of the uniform error bound: does |d_j(x) - mu_j(x)| <= eta_j(x) hold for all x?

Lemma 1 (eq. 5) is a statement per run about the whole input box, jointly for the m outputs
(union bound):

    Pr{ |d_j(x) - mu_j(x)| <= eta_j(x)  for all x in X and all j } >= 1 - m delta.

A pooled fraction of (run, point) pairs (``pointwise_coverage``) cannot test it: a run whose bound
fails at 1% of the box counts 0.99 there but is a failed run here. This module measures, per run,
the worst ratio

    rho = max_j max_x |d_j(x) - mu_j(x)| / eta_j(x)

over a dense set of the box (:func:`check_points`: a full grid of ``resolution`` points per input
dimension for d_in <= ``GRID_MAX_DIM``, else a scrambled Sobol set of ``points`` points plus the
box's corners), and over recorded states (:func:`ratio_summary` of errors along rollouts). A run
*covers* if rho <= 1; the uniform coverage is the fraction of covering runs, the quantity Lemma 1
bounds below by 1 - m delta. A dense finite set can miss a violation between its points, so the
result is an upper estimate of the true uniform coverage, exact as the resolution grows.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.parallel import map_forked
from ptsf_torch.core.settings import COVERAGE_CHUNK
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.gp import MultiOutputGP

__all__ = [
    "GRID_MAX_DIM",
    "RUN_CHUNK",
    "WorstRatio",
    "check_points",
    "bound_ratio",
    "ratio_summary",
    "uniform_check",
]

#: a full grid is used up to this GP input dimension (301^3 = 27M points is the practical limit)
GRID_MAX_DIM = 3

#: runs per chunk of uniform_check for more runs: the posterior on one 301-point
#: slab of the grid and its ratios are ~10 tensors (R, 301, m), 0.5 GB for 10000 runs at once
#: (measured), ~50 MB per chunk of 1000
RUN_CHUNK = 1000


def check_points(
    box: torch.Tensor,
    *,
    resolution: int = 301,
    points: int = 65536,
    seed: int = 0,
) -> tuple[torch.Tensor, dict]:
    """The check set ``(Q, d_in)`` of ``box (d_in, 2)`` and a description of it: a grid with
    ``resolution`` points per dimension (incl. the box edges) for d_in <= GRID_MAX_DIM, else
    ``points`` scrambled Sobol points (seed ``seed``) plus the 2^d_in corners."""
    if not (isinstance(resolution, int) and not isinstance(resolution, bool) and resolution >= 2):
        raise ConfigError(expected("resolution", "an integer >= 2", resolution))
    if not (isinstance(points, int) and not isinstance(points, bool) and points >= 1):
        raise ConfigError(expected("points", "an integer >= 1", points))
    d = box.shape[0]
    lo, hi = box[:, 0], box[:, 1]
    if d <= GRID_MAX_DIM:
        axes = [
            torch.linspace(float(a), float(b), resolution, dtype=box.dtype, device=box.device)
            for a, b in box
        ]
        x = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, d)
        return x, {"method": "grid", "resolution": resolution, "points": x.shape[0]}
    engine = torch.quasirandom.SobolEngine(d, scramble=True, seed=seed)
    u = engine.draw(points, dtype=box.dtype).to(box.device)
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=box.dtype)] * d)
    u = torch.cat([u, corners.to(box.device)])
    x = lo + u * (hi - lo)
    return x, {"method": "sobol", "seed": seed, "points": x.shape[0]}


def bound_ratio(err: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """|d - mu| / eta elementwise; 0 where both are 0, inf where only eta is 0."""
    safe = torch.where(eta > 0, eta, torch.ones_like(eta))
    ratio = err / safe
    return torch.where(eta > 0, ratio, torch.where(err > 0, torch.inf, 0.0))


class WorstRatio:
    """Running per-run, per-output maximum of |d - mu| / eta over chunks of points, with the
    index of the point where it occurs (memory ``(R, m)``, whatever the number of points)."""

    def __init__(self, runs: int, outputs: int, dtype: torch.dtype, device) -> None:
        self.value = torch.full((runs, outputs), -torch.inf, dtype=dtype, device=device)
        self.index = torch.zeros(runs, outputs, dtype=torch.long, device=device)

    def update(self, ratio: torch.Tensor, offset: int) -> None:
        """Fold in ``ratio (R, C, m)`` of the points ``offset .. offset + C - 1``."""
        value, index = ratio.max(1)
        better = value > self.value
        self.value = torch.where(better, value, self.value)
        self.index = torch.where(better, index + offset, self.index)

    def fold(self, later: WorstRatio) -> None:
        """Fold in the accumulator of later points (e.g. a worker's block of chunks): exactly
        :meth:`update` of their chunks after this one's (a strictly larger ratio wins)."""
        better = later.value > self.value
        self.value = torch.where(better, later.value, self.value)
        self.index = torch.where(better, later.index, self.index)

    @classmethod
    def from_maxima(cls, value: torch.Tensor, index: torch.Tensor) -> WorstRatio:
        """The accumulator of known maxima ``value (R, m)`` at points ``index (R, m)``, e.g. the
        per-run maxima of consecutive run batches concatenated (exact: each run's is its own)."""
        out = cls.__new__(cls)
        out.value, out.index = value, index
        return out

    def inputs_at_worst(self, inputs: torch.Tensor) -> torch.Tensor:
        """``(R, m, d)``: the input of ``inputs (R, Q, d)`` at each run's and output's worst
        point (what :meth:`summary` needs of the inputs, to keep instead of all of them)."""
        R, m = self.index.shape
        index = self.index.unsqueeze(-1).expand(R, m, inputs.shape[-1])
        return torch.gather(inputs, 1, index)

    def summary(
        self, inputs: torch.Tensor | None = None, worst_inputs: torch.Tensor | None = None
    ) -> dict:
        """``per_run (R,)`` worst ratio, ``coverage`` (fraction of runs with ratio <= 1 at every
        point and output: the quantity of eq. 5 with the union bound), ``coverage_per_output``,
        ``worst`` (value, run, output, point index and, with ``inputs (R or 1, Q, d)`` or
        ``worst_inputs (R, m, d)`` of :meth:`inputs_at_worst`, the input)."""
        per_run = self.value.amax(-1)
        flat = int(torch.argmax(self.value.reshape(-1)))
        run, output = divmod(flat, self.value.shape[1])
        point = int(self.index[run, output])
        worst = {"value": float(self.value[run, output]), "run": run, "output": output}
        worst["point"] = point
        if inputs is not None:
            worst["input"] = inputs[min(run, inputs.shape[0] - 1), point].tolist()
        elif worst_inputs is not None:
            worst["input"] = worst_inputs[run, output].tolist()
        return {
            "per_run": per_run,
            "coverage": float((per_run <= 1).double().mean()),
            "coverage_per_output": (self.value <= 1).double().mean(0).tolist(),
            "worst": worst,
        }


def ratio_summary(ratio: torch.Tensor, inputs: torch.Tensor | None = None) -> dict:
    """:meth:`WorstRatio.summary` of one block ``ratio (R, Q, m)`` (e.g. along rollouts)."""
    acc = WorstRatio(ratio.shape[0], ratio.shape[-1], ratio.dtype, ratio.device)
    acc.update(ratio, 0)
    return acc.summary(inputs)


def _chunk_plan(x: torch.Tensor, description: dict) -> list[tuple[int, list[torch.Tensor] | None]]:
    """The chunks of the check points ``x`` the posterior is evaluated on, in order: (offset,
    the grid slab's axes) for a grid, walked in slabs of its first axis (separable products on
    a Kronecker posterior, :meth:`MultiOutputGP.posterior_grid`); (offset, None) for other sets,
    point-wise in COVERAGE_CHUNK."""
    if description["method"] == "grid":
        k, d = description["resolution"], x.shape[-1]
        axes = [x[:: k ** (d - 1 - i), i][:k] for i in range(d)]  # 'ij' order: axis i
        slab = max(1, COVERAGE_CHUNK // k ** (d - 1))
        return [(i * k ** (d - 1), [axes[0][i : i + slab], *axes[1:]]) for i in range(0, k, slab)]
    return [(start, None) for start in range(0, x.shape[0], COVERAGE_CHUNK)]


def _posterior_chunks(gp: MultiOutputGP, x: torch.Tensor, plan):
    """(offset, mean, var) of the GP posterior on each chunk of :func:`_chunk_plan`."""
    for start, slab in plan:
        if slab is not None:
            mean, var = gp.posterior_grid(slab)
        else:
            mean, var = gp.posterior(x[start : start + COVERAGE_CHUNK].unsqueeze(0))
        yield start, mean, var


def uniform_check(
    gp: MultiOutputGP,
    bound: ErrorBound,
    d_true: Callable[[torch.Tensor], torch.Tensor],
    input_map: InputMap,
    *,
    resolution: int = 301,
    points: int = 65536,
    seed: int = 0,
    keep_maps: bool = False,
    workers: int = 1,
) -> dict:
    """The per-run uniform check of eq. (5) on :func:`check_points` of the GP's input box.

    ``d_true`` maps states ``(R, Q, m*n)`` to ``(R, Q, m)``; GP inputs are embedded into states
    by ``input_map.to_state`` (other blocks zero for ``x1`` inputs). Returns
    :meth:`WorstRatio.summary` plus ``check`` (the set's description) and, with ``keep_maps``,
    ``map`` = the worst run's ratio (max over outputs) at the check points ``ratio (Q,)`` and the
    points ``(Q, d_in)`` (the figure of 2-D inputs; recomputed for that run, or, for a d_true
    without ``subset``, kept as float32 ``(R, Q)`` during the check).
    Evaluated in chunks of COVERAGE_CHUNK points, and for more than RUN_CHUNK runs (with a
    ``d_true.subset``) in chunks of RUN_CHUNK runs: memory is bounded for any resolution and any
    number of runs. ``workers`` > 1: blocks of the point chunks in forked worker processes
    (:func:`_ratios`; the same result bit for bit).
    """
    x, description = check_points(gp.data.box, resolution=resolution, points=points, seed=seed)
    # the map of the worst run: recomputed for that run alone afterwards when d_true can be
    # restricted to one run; otherwise kept for all runs while the check runs
    keep_all = keep_maps and getattr(d_true, "subset", None) is None
    if keep_all or gp.runs <= RUN_CHUNK:
        acc, maps = _ratios(gp, bound, d_true, input_map, x, description, keep_all, workers)
    else:
        sub = (gp, bound, d_true, input_map, x, description)
        acc, maps = _ratios_in_run_chunks(*sub, workers), None
    out = acc.summary(x.unsqueeze(0))
    out["check"] = description
    if keep_maps:
        run = out["worst"]["run"]
        if maps is None:
            one = torch.tensor([run])
            _, maps = _ratios(
                gp.subset(one),
                bound.subset(one),
                d_true.subset(one),
                input_map,
                x,
                description,
                True,
            )
            maps = maps[:1]
        else:
            maps = maps[run : run + 1]
        out["map"] = {"run": run, "ratio": maps[0], "points": x}
    return out


def _ratios_in_run_chunks(
    gp, bound, d_true, input_map, x, description, workers: int = 1
) -> WorstRatio:
    """:func:`_ratios` (no maps) of consecutive chunks of RUN_CHUNK runs (the GP, bound and d
    restricted to the chunk: bit-identical per run), joined: the posterior's intermediates per
    check-point chunk are the run chunk's, not ``(R, chunk, m)`` of all R runs."""
    values, indices = [], []
    for i in range(0, gp.runs, RUN_CHUNK):
        idx = torch.arange(i, min(i + RUN_CHUNK, gp.runs))
        sub = (gp.subset(idx), bound.subset(idx), d_true.subset(idx))
        acc, _ = _ratios(*sub, input_map, x, description, False, workers)
        values.append(acc.value)
        indices.append(acc.index)
    return WorstRatio.from_maxima(torch.cat(values), torch.cat(indices))


def _ratios(gp, bound, d_true, input_map, x, description, keep_maps, workers: int = 1):
    """(WorstRatio over the check points ``x``, the per-run ratio maps (max over outputs,
    float32 ``(R, Q)``) if ``keep_maps`` else None). With ``workers`` > 1 (no maps) consecutive
    blocks of the chunks are checked by forked processes (core.parallel.map_forked) and their
    maxima folded in point order: every chunk's arithmetic is the sequential loop's and a later
    block wins only a strictly larger ratio, so the result is the same bit for bit."""
    plan = _chunk_plan(x, description)
    if workers <= 1 or keep_maps or len(plan) < 2:
        return _fold(gp, bound, d_true, input_map, x, plan, keep_maps)
    size = -(-len(plan) // workers)
    blocks = [plan[i : i + size] for i in range(0, len(plan), size)]

    def label(i: int) -> str:
        return f"bound check block {i} ({len(blocks[i])} chunks from check point {blocks[i][0][0]})"

    parts = dict(
        map_forked(
            lambda block: _fold(gp, bound, d_true, input_map, x, block, False)[0],
            blocks,
            workers,
            label=label,
        )
    )
    acc = parts[0]
    for i in range(1, len(blocks)):
        acc.fold(parts[i])
    return acc, None


def _fold(gp, bound, d_true, input_map, x, plan, keep_maps):
    """:func:`_ratios` of the chunks ``plan``, one after another."""
    R, m = gp.runs, gp.num_outputs
    acc = WorstRatio(R, m, x.dtype, x.device)
    maps = torch.empty(R, x.shape[0], dtype=torch.float32, device=x.device) if keep_maps else None
    with torch.no_grad():
        for start, mean, var in _posterior_chunks(gp, x, plan):
            xi = x[start : start + mean.shape[1]].unsqueeze(0).expand(R, -1, -1)
            err = (d_true(input_map.to_state(xi)) - mean).abs()
            ratio = bound_ratio(err, bound.eta(var.sqrt()))
            acc.update(ratio, start)
            if maps is not None:
                maps[:, start : start + xi.shape[1]] = ratio.amax(-1).float()
    return acc, maps
