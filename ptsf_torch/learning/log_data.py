"""Measurements of d from logged trajectories: ``y = qdd_est - f(x) - g(x) u`` (eq. 1 solved for
d), the other source of :class:`~ptsf_torch.learning.data.TrainingData` besides a formula.

Per segment of each log (learning.logs), in phases:

1. **split** at gaps: a spacing above ``gap_factor`` x the segment's median spacing ends a
   piece; a piece shorter than the filter window is dropped (counted).
2. **resample**: a piece whose spacings differ from their median by more than 1e-6 relative is
   interpolated onto the uniform grid of its median spacing (q, dq linear; u the sample held
   at that time, zero-order hold); a uniform piece is used as recorded.
3. **filter**: Savitzky-Golay on the uniform piece: ``qdd`` is the derivative (deriv=1, the
   actual spacing) of dq, and the states ``x = [q, dq]`` at which f, g and the GP input are
   evaluated are the smoothed (deriv=0) q, dq of the same window, so that x and qdd belong to
   the same instant and carry less noise. The first and last ``window // 2`` samples of a piece
   (where the window leaves the data) are dropped.
4. **targets** ``y = qdd - f(x) - g(x) u`` with the system's known model, where u at t_k is
   the mean of u[k-1] and u[k]: the zero-order hold applies u[k-1] before t_k and u[k] after
   it, and the filter's qdd is a local average centred at t_k; u[k] alone would bias y by
   ``g (u[k] - u[k-1]) / 2`` (on the simulated two-link log of tests/learning/test_logs.py:
   RMS error of y 0.15, 0.30 rad/s^2 with u[k] against 0.0010, 0.0026 with the mean, measured).
5. **noise** of y per output: the dq noise std from the MAD of third differences of dq
   (robust; a smooth motion's third difference at the sampling rate is negligible), times the
   filter's noise gain ``||h||_2 / dt`` (h the derivative weights at unit spacing): the white
   noise on dq passed through the derivative filter. The state noise's effect through f, g is
   left out (smoothed states; checked in tests/learning/test_logs.py).
6. **selection** of ``num_points`` of the pooled samples (``random``: uniformly without
   replacement with the seed, in random order, so a held-out tail, gp.model=sgpr's calibration
   points, is exchangeable with the rest; ``farthest``: greedy farthest-point in the GP input
   space, scaled per dimension by its std, from a seeded start: covers the visited region
   evenly where a trajectory lingers, not i.i.d.).

The defaults (window 31, order 3) are for logs at 250-1000 Hz of arm motions below ~5 Hz. A
cubic fit is exact for dq of degree <= 3 (the derivative's bias starts with the fifth
derivative of q times (window dt)^4); order 2 gives the same derivative as a straight line
(symmetric window) and is biased. On the simulated two-link log (500 Hz, 0.2-0.9 Hz motion,
dq noise 1e-3 rad/s; RMS of y - d per output, measured): order 3 with window 21 / 31 / 51:
bias 0.0011-0.0028 / 0.0010-0.0026 / 0.0009-0.0023, noise 0.045 / 0.025 / 0.012; order 2,
window 31: bias 0.047-0.073. Window 31 (62 ms at 500 Hz, 124 ms at 250 Hz) keeps the noise gain
``||h|| = 0.0504`` (x the dq noise / dt) with room for faster motions than the test's, where a
longer window's bias grows as its span^4.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from ptsf_torch.core.exceptions import ShapeError, ValueRangeError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.learning.data import InputMap, TrainingData
from ptsf_torch.learning.logs import TrajectoryLog

__all__ = [
    "AccelerationFilter",
    "LogMeasurements",
    "LogDataSource",
    "LogDataset",
    "SELECTIONS",
    "check_window",
    "log_measurements",
    "savgol_derivative",
    "training_data_from_logs",
]

#: spacings within this relative distance of their median count as uniform (no resampling)
UNIFORM_RTOL = 1e-6
#: MAD -> std of a normal distribution
_MAD_TO_STD = 1.482602218505602
SELECTIONS = ("random", "farthest")


@dataclass(frozen=True)
class AccelerationFilter:
    """Savitzky-Golay settings: ``window`` (odd number of samples >= 3), polynomial ``order``
    (1 <= order < window) and ``gap_factor`` (> 1: a spacing above it x the median spacing
    splits a segment)."""

    window: int = 31
    order: int = 3
    gap_factor: float = 3.0
    method: str = "savgol"

    def __post_init__(self) -> None:
        w, p = self.window, self.order
        if not (isinstance(w, int) and not isinstance(w, bool) and w >= 3 and w % 2 == 1):
            raise ValueRangeError(expected("window", "an odd integer >= 3", w))
        if not (isinstance(p, int) and not isinstance(p, bool) and 1 <= p < w):
            raise ValueRangeError(expected("order", f"an integer in [1, window = {w})", p))
        g = self.gap_factor
        if not (isinstance(g, int | float) and not isinstance(g, bool) and g > 1 and g < math.inf):
            raise ValueRangeError(expected("gap_factor", "a finite number > 1", g))
        if self.method != "savgol":
            raise ValueRangeError(expected("method", "'savgol'", self.method))

    def noise_gain(self) -> float:
        """``||h||_2`` of the derivative weights at unit spacing (the centre point): the std of
        the estimated derivative of unit white noise, per unit ``1 / dt``."""
        from scipy.signal import savgol_coeffs

        return float(np.linalg.norm(savgol_coeffs(self.window, self.order, deriv=1)))


def savgol_derivative(
    y: np.ndarray, dt: float, *, window: int, order: int, deriv: int = 1
) -> np.ndarray:
    """The ``deriv``-th derivative of uniformly sampled ``y (T, ...)`` (spacing ``dt``) along
    axis 0 by a Savitzky-Golay filter: at each sample, that of the least-squares polynomial of
    degree ``order`` through the ``window`` samples around it (exact for a polynomial of degree
    <= order; near the ends scipy fits the first / last window, mode="interp")."""
    from scipy.signal import savgol_filter

    AccelerationFilter(window=window, order=order)
    if y.shape[0] < window:
        raise ValueRangeError(expected("y", f"at least window = {window} samples", y.shape[0]))
    return savgol_filter(y, window, order, deriv=deriv, delta=dt, axis=0, mode="interp")


@dataclass
class LogMeasurements:
    """The pooled measurements of all usable samples P: ``states (P, 2n)`` (smoothed q, dq),
    ``u (P, n)``, ``qdd (P, n)`` (estimated), ``y (P, n)`` (= qdd - f - g u), ``d_true (P, n)``
    (the logs' d_true at those samples, None unless every log has it), ``noise_std (n,)``
    (estimated noise of y) and the counts of what was kept and dropped."""

    states: np.ndarray
    u: np.ndarray
    qdd: np.ndarray
    y: np.ndarray
    d_true: np.ndarray | None
    noise_std: np.ndarray
    counts: dict = field(default_factory=dict)


@dataclass
class LogDataSource:
    """Where training data from logs came from (metrics.json ``data_source``): the files with
    their SHA-256 and sample counts, the filter, what was dropped, the noise estimate and how
    the points were selected. ``y_minus_d_true_rms``: per output, the RMS of y - d_true over
    the pooled samples when the logs carry d_true (simulated logs), else None."""

    kind: str
    files: list[dict]
    filter: dict
    samples: dict
    selection: dict
    noise_std_estimated: list[float]
    noise_std_used: list[float]
    noise_std_from: str
    y_minus_d_true_rms: list[float] | None = None

    def as_dict(self) -> dict:
        return asdict(self)


class LogDataset(NamedTuple):
    """``(data, source)``: the :class:`TrainingData` and its :class:`LogDataSource`."""

    data: TrainingData
    source: LogDataSource


def log_measurements(
    logs: Sequence[TrajectoryLog],
    *,
    system,
    filter: AccelerationFilter = AccelerationFilter(),  # noqa: A002 - the filter's name
    device: str | torch.device = "cpu",
) -> LogMeasurements:
    """Phases 1-5 of the module docstring on every segment of ``logs`` for a ``system`` of
    order 2 (x = [q, dq]) with block size n = the logs' joints."""
    _check_logs(logs, system)
    check_window(logs, filter)
    pieces, counts, third = [], _new_counts(logs), []
    for log in logs:
        for index in log.segments():
            for piece in _split_at_gaps(log, index, filter.gap_factor, counts):
                if piece["t"].shape[0] < filter.window:
                    counts["samples_in_short_pieces"] += piece["raw"]
                    counts["pieces_dropped_short"] += 1
                    continue
                piece = _uniform(piece, counts)
                third.append(np.diff(piece["dq"], n=3, axis=0))
                pieces.append(_filtered(piece, filter, counts))
    counts.pop("_lengths")
    pooled = {k: np.concatenate([p[k] for p in pieces]) for k in ("states", "u", "qdd", "gain")}
    y = _targets(system, pooled["states"], pooled["u"], pooled["qdd"], device)
    d_true = None
    if all(p["d_true"] is not None for p in pieces):
        d_true = np.concatenate([p["d_true"] for p in pieces])
    noise = _noise_std(np.concatenate(third), pooled["gain"], filter)
    counts["samples_pool"] = int(y.shape[0])
    return LogMeasurements(pooled["states"], pooled["u"], pooled["qdd"], y, d_true, noise, counts)


def check_window(
    logs: Sequence[TrajectoryLog],
    filter: AccelerationFilter,  # noqa: A002 - the filter's name
) -> None:
    """Refuse a filter ``window`` longer than every piece of ``logs`` (segments split at gaps):
    no sample would be left (cheap: phase 1 only)."""
    counts = _new_counts(logs)
    for log in logs:
        for index in log.segments():
            for _ in _split_at_gaps(log, index, filter.gap_factor, counts):
                pass
    longest = max(counts["_lengths"], default=0)
    if longest < filter.window:
        raise ValueRangeError(
            expected(
                "window",
                f"at most the samples of a log segment (after splitting at gaps; longest "
                f"{longest})",
                filter.window,
            )
        )


def training_data_from_logs(
    logs: Sequence[TrajectoryLog],
    *,
    system,
    input_map: InputMap,
    num_points: int,
    runs: int = 1,
    seed: int = 0,
    selection: str = "random",
    filter: AccelerationFilter = AccelerationFilter(),  # noqa: A002 - the filter's name
    noise_std: float | Sequence[float] | None = None,
    box: Sequence[Sequence[float]] | None = None,
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: str | torch.device = "cpu",
) -> LogDataset:
    """:class:`TrainingData` of ``num_points`` measurements of d from ``logs`` (module
    docstring), shared by the ``runs`` Monte Carlo runs (one robot, one d: inputs ``(1, N,
    d_in)``, targets ``(runs, N, n)``, the same in every run), with its :class:`LogDataSource`.

    ``noise_std``: the measurement noise std given to the GP (a number or one per output); None
    uses the estimate. ``box``: the GP input domain ``(d_in, 2)``; None: the bounding box of the
    selected inputs. ``seed`` drives the selection."""
    if selection not in SELECTIONS:
        raise ValueRangeError(expected("selection", f"one of {list(SELECTIONS)}", selection))
    for name, value in (("num_points", num_points), ("runs", runs)):
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise ValueRangeError(expected(name, "an integer >= 1", value))
    if input_map.block_dim != system.block_dim or input_map.state_dim != system.state_dim:
        raise ShapeError(
            expected(
                "input_map", f"one for the system's m = {system.block_dim}", input_map.block_dim
            )
        )
    meas = log_measurements(logs, system=system, filter=filter, device=device)
    pool = meas.y.shape[0]
    if num_points > pool:
        raise ValueRangeError(
            expected("num_points", f"at most the {pool} usable log samples", num_points)
        )
    z_all = input_map(torch.as_tensor(meas.states, dtype=torch.float64))
    idx = _select(z_all, num_points, selection, seed)
    z = z_all[idx].to(dtype)
    y = torch.as_tensor(meas.y[idx], dtype=dtype)
    sigma = _noise_used(noise_std, meas.noise_std, dtype)
    box_t = _box(box, z, dtype)
    data = TrainingData(
        z.unsqueeze(0).to(device),
        y.unsqueeze(0).expand(runs, -1, -1).contiguous().to(device),
        sigma.to(device),
        box_t.to(device),
    )
    chosen = {"method": selection, "seed": seed, "points": num_points, "pool": pool}
    source = _provenance(logs, meas, filter, chosen, sigma, given=noise_std is not None)
    return LogDataset(data, source)


def _provenance(logs, meas: LogMeasurements, filt, chosen: dict, sigma, *, given: bool):
    """The :class:`LogDataSource` record of training data built from ``logs``."""
    rms = None
    if meas.d_true is not None:
        rms = np.sqrt(np.mean((meas.y - meas.d_true) ** 2, axis=0)).tolist()
    return LogDataSource(
        kind="logs",
        files=[{"path": log.source, "sha256": log.sha256, "samples": log.samples} for log in logs],
        filter={
            "method": filt.method,
            "window": filt.window,
            "order": filt.order,
            "gap_factor": filt.gap_factor,
        },
        samples=meas.counts,
        selection=chosen,
        noise_std_estimated=meas.noise_std.tolist(),
        noise_std_used=sigma.tolist(),
        noise_std_from="given" if given else "estimated",
        y_minus_d_true_rms=rms,
    )


def _check_logs(logs: Sequence[TrajectoryLog], system) -> None:
    if not (
        isinstance(logs, Sequence) and logs and all(isinstance(x, TrajectoryLog) for x in logs)
    ):
        raise ShapeError(expected("logs", "a non-empty list of TrajectoryLog", type(logs).__name__))
    if getattr(system, "order", None) != 2:
        raise ShapeError(
            expected(
                "system", "a system of order 2 (state [q, dq])", getattr(system, "order", None)
            )
        )
    for i, log in enumerate(logs):
        if log.dof != system.block_dim:
            where = log.source or f"logs[{i}]"
            raise ShapeError(
                expected(
                    f"logs[{i}].q",
                    f"{system.block_dim} joint columns (the system's dof; {where})",
                    log.dof,
                )
            )


def _new_counts(logs) -> dict:
    return {
        "samples_total": int(sum(log.samples for log in logs)),
        "segments": int(sum(len(log.segments()) for log in logs)),
        "pieces": 0,
        "gaps_split": 0,
        "pieces_dropped_short": 0,
        "samples_in_short_pieces": 0,
        "pieces_resampled": 0,
        "samples_dropped_edges": 0,
        "_lengths": [],
    }


def _split_at_gaps(log: TrajectoryLog, index: np.ndarray, gap_factor: float, counts: dict):
    """The pieces of one segment between gaps (spacing > gap_factor x the median spacing)."""
    t = log.t[index]
    dt = np.diff(t)
    cuts = np.flatnonzero(dt > gap_factor * np.median(dt)) + 1 if dt.size else np.array([], int)
    counts["gaps_split"] += int(cuts.size)
    for part in np.split(index, cuts):
        counts["pieces"] += 1
        counts["_lengths"].append(int(part.size))
        yield {
            "t": log.t[part],
            "q": log.q[part],
            "dq": log.dq[part],
            "u": log.u[part],
            "d_true": None if log.d_true is None else log.d_true[part],
            "raw": int(part.size),
        }


def _uniform(piece: dict, counts: dict) -> dict:
    """The piece on a uniform grid: as recorded if its spacing is uniform (UNIFORM_RTOL), else
    q, dq (and d_true) interpolated linearly and u held (zero-order hold) at each grid time."""
    t = piece["t"]
    dt = np.diff(t)
    h = float(np.median(dt))
    if np.max(np.abs(dt - h)) <= UNIFORM_RTOL * h:
        return {**piece, "dt": h}
    counts["pieces_resampled"] += 1
    grid = t[0] + h * np.arange(int(np.floor((t[-1] - t[0]) / h + 1e-9)) + 1)
    held = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 1)

    def interp(a):
        return None if a is None else np.stack([np.interp(grid, t, c) for c in a.T], axis=1)

    out = {k: interp(piece[k]) for k in ("q", "dq", "d_true")}
    return {**out, "t": grid, "u": piece["u"][held], "dt": h, "raw": piece["raw"]}


def _filtered(piece: dict, filt: AccelerationFilter, counts: dict) -> dict:
    """Savitzky-Golay qdd and smoothed states of a uniform piece, its ends dropped."""
    kw = dict(window=filt.window, order=filt.order)
    h = piece["dt"]
    qdd = savgol_derivative(piece["dq"], h, deriv=1, **kw)
    q = savgol_derivative(piece["q"], h, deriv=0, **kw)
    dq = savgol_derivative(piece["dq"], h, deriv=0, **kw)
    half = filt.window // 2
    keep = slice(half, piece["t"].shape[0] - half)
    counts["samples_dropped_edges"] += 2 * half
    n_keep = piece["t"].shape[0] - 2 * half
    u = piece["u"]
    u_mid = np.concatenate([u[:1], 0.5 * (u[:-1] + u[1:])])  # the hold around t_k (phase 4)
    return {
        "states": np.concatenate([q, dq], axis=1)[keep],
        "u": u_mid[keep],
        "qdd": qdd[keep],
        "d_true": None if piece["d_true"] is None else piece["d_true"][keep],
        "gain": np.full(n_keep, 1.0 / h),
    }


def _targets(system, states, u, qdd, device) -> np.ndarray:
    """``y = qdd - f(x) - g(x) u`` (P, n) with the system's known model (float64)."""
    x = torch.as_tensor(states, dtype=torch.float64, device=device)
    with torch.no_grad():
        f, g = system.f_and_g(x)
        ut = torch.as_tensor(u, dtype=torch.float64, device=device)
        acc = f + (g @ ut.unsqueeze(-1)).squeeze(-1)
    return qdd - acc.cpu().numpy()


def _noise_std(third: np.ndarray, inv_dt: np.ndarray, filt: AccelerationFilter) -> np.ndarray:
    """Per output: dq noise std from the MAD of third differences (variance 20 sigma^2 for
    white noise) times the filter gain ||h|| / dt (RMS over the pooled samples' spacings)."""
    med = np.median(third, axis=0)
    sigma_dq = _MAD_TO_STD * np.median(np.abs(third - med), axis=0) / math.sqrt(20.0)
    return sigma_dq * filt.noise_gain() * math.sqrt(float(np.mean(inv_dt**2)))


def _select(z: torch.Tensor, n: int, selection: str, seed: int) -> torch.Tensor:
    """Indices of the ``n`` selected samples of ``z (P, d_in)`` (module docstring, phase 6)."""
    gen = torch.Generator().manual_seed(int(seed))
    if selection == "random":
        return torch.randperm(z.shape[0], generator=gen)[:n]
    scale = z.std(dim=0).clamp_min(1e-12)
    zs = z / scale
    first = int(torch.randint(z.shape[0], (1,), generator=gen))
    chosen = [first]
    dist = (zs - zs[first]).square().sum(-1)
    for _ in range(n - 1):
        k = int(torch.argmax(dist))
        chosen.append(k)
        dist = torch.minimum(dist, (zs - zs[k]).square().sum(-1))
    return torch.as_tensor(chosen)


def _noise_used(given, estimated: np.ndarray, dtype) -> torch.Tensor:
    m = estimated.shape[0]
    if given is None:
        return torch.as_tensor(estimated, dtype=dtype)
    t = torch.as_tensor(given, dtype=dtype)
    t = t.expand(m).clone() if t.ndim == 0 else t
    if t.shape != (m,) or not torch.isfinite(t).all() or (t < 0).any():
        raise ValueRangeError(expected("noise_std", f"None, a number >= 0 or {m} of them", given))
    return t


def _box(box, z: torch.Tensor, dtype) -> torch.Tensor:
    """The given box, or the bounding box of the selected inputs (a flat dimension widened by
    1e-6 either side so that lower < upper)."""
    if box is not None:
        b = torch.as_tensor(box, dtype=dtype)
        if b.shape != (z.shape[-1], 2):
            raise ShapeError(expected("box", f"{z.shape[-1]} pairs [lower, upper]", box))
        return b
    lo, hi = z.min(dim=0).values, z.max(dim=0).values
    flat = hi <= lo
    return torch.stack([lo - 1e-6 * flat, hi + 1e-6 * flat], dim=-1).to(dtype)
