"""Prescribed-time safety metrics of recorded rollouts (paper Definitions 1 and 2).

A window (t0, T_pre) is the half-open interval [t0, t0 + T_pre). Per window and run, three rates:

- ``ptsf_rate`` (tolerant, tolerance ``tol``: barriers >= -tol count as satisfied): the run is
  *initially safe* if every barrier h^(i)(x(t0)) >= -tol; Definition 1 (initially safe) is
  satisfied if every barrier >= -tol at every recorded time of the simulated part of the closed
  interval [t0, t0 + T_pre]; Definition 2 (initially unsafe) if every barrier >= -tol at
  t0 + T_pre.
- ``ptsf_rate_strict``: the definitions literally, no tolerance: initially safe if every
  h^(i)(x(t0)) >= 0; Definition 1 needs h >= 0 at every recorded time t in [t0, t0 + T_pre)
  (half-open), Definition 2 h >= 0 at t0 + T_pre.
- ``ptsf_rate_certified``: the runs that satisfy the strict definition *and* for which every
  assumption of the result their certificate rests on (Theorem 1 of the paper, see
  control.controllers.ControllerSpec.certificate) was checked to hold in the window: the QP was
  feasible (no slack, no solver failure) at every control step t_k in [t0, t0 + T_pre), the
  gain condition c_i > max{0, -dh_i(t0)/h_i(t0)} held at the window start (no ceiling hit, no
  violating fixed gain), the model of d was right along the visited states (``STEP_CHECKS``:
  for a learned model |d - mu| <= eta; for a model-free filter d = 0, or |d| <= a declared
  bound), and, where the study re-simulates between samples (:func:`with_between_samples`),
  the strict definition held on that finer grid too (Theorem 1 is a continuous-time result).
  A controller no result covers (no safety filter) is certified in no run (``unchecked``).
  ``certified_removed[k]`` counts, among the strictly satisfying runs, how many each failed
  condition removed (a run can fail several).

A window end beyond the horizon cannot be checked for Definition 2: its initially unsafe runs
count as *not* satisfied (``notes`` says so); initially safe runs are checked over the simulated
part. ``windows_described`` prints each window as its interval and whether the horizon cuts it.

``violation_rate_per_barrier[k][i]`` is the fraction of runs in which barrier i fails the
tolerant definition. ``min_h`` is the minimum of each barrier over all runs and recorded times
after the first window's end (the first window may start unsafe by design); ``min_h_per_window``
within each window's checked times.

**Faulted runs** (``sim.on_fault=isolate``: a run whose input or state turned non-finite is frozen,
see sim.rollout.rollout): such a run counts as *not satisfied* (every barrier violated, all three
rates) in every window whose checked interval reaches its fault time (windows completed before
the fault keep their result), so rates keep the denominator R and stay comparable across
controllers. Its frozen trajectory is excluded from ``min_h``, ``min_h_per_window``,
``tracking_rmse`` and ``max_abs_u`` (None when every run faulted). ``faulted_runs`` lists run
index, time and cause; ``qp_infeasible_steps`` counts every flagged step of the recorded arrays
(faulted runs too).

**Two steps** (memory bounded by ``sim.batch_size``, not by the number of runs): every
metric is computed as (1) a per-run reduction of the records (:func:`window_reduction`,
:func:`reduce_rollout`: small tensors with the runs as leading dim, e.g. per window and run the
satisfied flags and the minimum h), which :func:`concat_reductions` joins across consecutive
run batches, and (2) a summary of the reduction of all runs (:func:`summarise_windows`,
:func:`summarise_rollout`). :func:`ptsf_metrics` and :func:`rollout_summary` are both steps at
once, so results are the same for every batch size: rates are counts / R, minima and maxima are
exact, and ``tracking_rmse`` is the square root of the exactly rounded sum (math.fsum) of the
per-run sums of squares over their number (each run's sum independent of its batch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ptsf_torch.safety.blowup import WINDOW_TIME_TOL, WindowSchedule
from ptsf_torch.sim.rollout import Fault, Rollout

__all__ = ["ptsf_metrics", "tracking_rmse", "WindowIndices", "window_indices"]


def _index(t: torch.Tensor, time: float) -> int:
    return int(torch.argmin((t - time).abs()))


@dataclass(frozen=True)
class WindowIndices:
    """Sample indices of one window on the time grid ``t (T+1,)`` (steps k: ``u[:, k]`` is held
    on [t_k, t_k+1)).

    ``start``: the sample at t0; ``end``: the sample at t0 + T_pre (or the last one);
    ``end_reached``: t0 + T_pre lies within the horizon; ``open_stop``: one past the last sample
    with t < t0 + T_pre (the half-open window, Definition 1 strict); ``step_stop``: one past the
    last control step with t_k < t0 + T_pre.
    """

    start: int
    end: int
    end_reached: bool
    open_stop: int
    step_stop: int


def window_indices(t: torch.Tensor, t0: float, T: float) -> WindowIndices:
    """:class:`WindowIndices` of the window (t0, T) on ``t`` (uniform steps). The end t0 + T is
    checked at its nearest sample; it counts as reached when it lies within the horizon up to
    round-off (``WINDOW_TIME_TOL``, as ``WindowSchedule.describe`` decides "cut by the
    horizon")."""
    dt = float(t[1] - t[0]) if t.numel() > 1 else 0.0
    horizon = float(t[-1])
    end = t0 + T
    i1 = _index(t, min(end, horizon))
    end_reached = end <= horizon + WINDOW_TIME_TOL
    open_stop = int((t < end - 0.5 * dt).sum())
    return WindowIndices(_index(t, t0), i1, end_reached, open_stop, min(open_stop, t.numel() - 1))


def _lost_to_faults(faulted, fault_time, t, stop: int) -> torch.Tensor | None:
    """Runs faulted at or before the window's last checked sample (None: no fault at all)."""
    if not bool(faulted.any()):
        return None
    return faulted & (fault_time <= float(t[min(stop, t.numel() - 1)]) + 1e-12)


def _tolerant(h, w: WindowIndices, tol, lost):
    """(per-run-and-barrier satisfied ``(R, d_h)``, initially safe ``(R,)``): tolerant
    definitions on the closed window."""
    ok_h = h >= -tol
    safe0 = ok_h[:, w.start].all(-1)
    in_window_ok = ok_h[:, w.start : w.end + 1].all(1)
    end_ok = ok_h[:, w.end] if w.end_reached else torch.zeros_like(ok_h[:, w.end])
    per_barrier = torch.where(safe0.unsqueeze(-1), in_window_ok, end_ok)
    if lost is not None:
        per_barrier = per_barrier & ~lost.unsqueeze(-1)
    return per_barrier, safe0


def _strict(h, w: WindowIndices, lost) -> tuple[torch.Tensor, torch.Tensor]:
    """(satisfied ``(R,)``, initially safe ``(R,)``): Definitions 1-2 literally, h >= 0 on the
    half-open window [t0, t0 + T) / at t0 + T."""
    ok_h = h >= 0
    safe0 = ok_h[:, w.start].all(-1)
    stop = max(w.open_stop, w.start + 1)
    in_window = ok_h[:, w.start : stop].all(1).all(-1)
    at_end = ok_h[:, w.end].all(-1) if w.end_reached else torch.zeros_like(safe0)
    ok = torch.where(safe0, in_window, at_end)
    return (ok & ~lost if lost is not None else ok), safe0


#: per-step records ``(R, T)`` of a model's assumption holding at the visited state, and the
#: ``certified_removed`` name of its failure: the learned bound |d - mu| <= eta (``bound_ok``),
#: a model-free filter's d = 0 (``known_d_ok``: Theorem 1 with mu = 0, eta = 0 needs d known,
#: here d = 0) or its declared bound |d| <= eta_declared (``declared_bound_ok``)
STEP_CHECKS = {
    "bound_ok": "bound_violated",
    "known_d_ok": "dynamics_unknown",
    "declared_bound_ok": "declared_bound_violated",
}


def _assumptions(w: WindowIndices, R: int, device, checks: dict) -> dict[str, torch.Tensor]:
    """Per-run flags ``(R,)`` of Theorem 1's checkable assumptions *failing* in the window, from
    the per-step records (each optional): ``infeasible``/``qp_failed (R, T)``,
    ``gain_violated (R, T, d_h)`` (read at the window's first step), the ``STEP_CHECKS``
    ``(R, T)`` and ``unchecked`` {name: ``(R,)``}: assumptions that no record can confirm (e.g.
    ``no_safety_filter``: no result applies), failing in every window."""
    steps = slice(w.start, max(w.step_stop, w.start + 1))
    out = {}
    bad = torch.zeros(R, dtype=torch.bool, device=device)
    for key in ("infeasible", "qp_failed"):
        if checks.get(key) is not None:
            bad = bad | checks[key][:, steps].to(device).any(1)
    out["qp_infeasible"] = bad
    gv = checks.get("gain_violated")
    out["gain_condition"] = (
        gv[:, w.start].to(device).reshape(R, -1).any(-1)
        if gv is not None and gv.shape[1] > w.start
        else torch.zeros(R, dtype=torch.bool, device=device)
    )
    for key, name in STEP_CHECKS.items():
        if checks.get(key) is not None:
            out[name] = ~checks[key][:, steps].to(device).all(1)
    for name, flag in (checks.get("unchecked") or {}).items():
        out[name] = flag.to(device=device, dtype=torch.bool).reshape(R)
    return out


def with_between_samples(red: dict, fine: dict) -> dict:
    """The :func:`window_reduction` ``red`` with the between-samples check in its certified
    conjunction: per window, ``failing["between_samples"]`` marks the runs whose strict
    definition fails on the finer grid ``fine`` (a :func:`window_reduction` of the same runs and
    schedule on the re-simulated states between samples): h < 0 between two samples of an
    initially safe run, or at t0 + T_pre of an initially unsafe one. In place; returns ``red``."""
    for wr, wf in zip(red["windows"], fine["windows"]):
        if wr is not None:
            strict = wf["strict"] if wf is not None else torch.zeros_like(wr["strict"])
            wr["failing"]["between_samples"] = ~strict.to(wr["strict"].device)
    return red


#: per-window entries of ptsf_metrics (lists over windows); the per-barrier ones are lists
_WINDOW_KEYS = (
    "ptsf_rate",
    "ptsf_rate_strict",
    "ptsf_rate_certified",
    "certified_removed",
    "violation_rate_per_barrier",
    "min_h_per_window",
    "initially_safe_fraction",
    "initially_safe_fraction_strict",
    "strict_failed_runs",
    "uncertified_runs",
)
_PER_BARRIER_KEYS = ("violation_rate_per_barrier", "min_h_per_window")


# ------------------------------------------------------------------ step 1: per-run reductions
def window_reduction(
    h: torch.Tensor,
    t: torch.Tensor,
    schedule: WindowSchedule,
    tol: float,
    fault_time: torch.Tensor | None = None,
    checks: dict[str, torch.Tensor] | None = None,
) -> dict:
    """Step 1 of :func:`ptsf_metrics`: the per-run facts its metrics are made of, from barrier
    values ``h (R, T+1, d_h)`` at times ``t (T+1,)`` (arguments as there).

    Returns ``runs`` (R), ``barriers`` (d_h), ``faulted (R,)``, ``min_h_after (R, d_h)`` (each
    run's minimum after the first window's end) and ``windows``: per window None (it starts
    after the horizon) or a dict of ``tolerant (R, d_h)``, ``safe0``, ``strict``,
    ``safe0_strict (R,)``, ``failing`` {assumption: ``(R,)``}, ``min_h (R, d_h)`` and
    ``complete (R,)`` (not faulted before the window's last checked sample). Every
    tensor has the runs as leading dim: :func:`concat_reductions` joins consecutive batches."""
    R = h.shape[0]
    if fault_time is None:
        faulted = torch.zeros(R, dtype=torch.bool, device=h.device)
    else:
        fault_time = fault_time.to(h.device)
        faulted = ~torch.isnan(fault_time)
    horizon = float(t[-1])
    windows = []
    for t0, T in schedule.windows:
        if t0 > horizon + WINDOW_TIME_TOL:
            windows.append(None)
            continue
        w = window_indices(t, t0, T)
        lost = _lost_to_faults(faulted, fault_time, t, w.end)
        per_barrier, safe0 = _tolerant(h, w, tol, lost)
        strict, safe0_strict = _strict(h, w, lost)
        windows.append(
            {
                "tolerant": per_barrier,
                "safe0": safe0,
                "strict": strict,
                "safe0_strict": safe0_strict,
                "failing": _assumptions(w, R, h.device, checks or {}),
                "min_h": h[:, w.start : w.end + 1].amin(1),
                "complete": torch.ones(R, dtype=torch.bool, device=h.device)
                if lost is None
                else ~lost,
            }
        )
    first_end = schedule.windows[0][0] + schedule.windows[0][1]
    after = h[:, _index(t, min(first_end, horizon)) :]
    return {
        "runs": R,
        "barriers": h.shape[-1],
        "faulted": faulted,
        "min_h_after": after.amin(1) if after.shape[1] else None,
        "windows": windows,
    }


def reduce_rollout(
    ro: Rollout,
    h: torch.Tensor,
    q_ref: torch.Tensor,
    m: int,
    schedule,
    tol,
    bound_ok: torch.Tensor | None = None,
    u_bounds: tuple | None = None,
    assumptions: dict | None = None,
) -> dict:
    """Step 1 of :func:`rollout_summary`: its per-run facts (arguments as there; ``assumptions``:
    further entries of the certified conjunction's ``checks``, see :func:`_assumptions`;
    ``u_bounds``:
    the QP's ``(u_min, u_max)``, each None or ``(m,)``, for the torque-limit activity
    ``saturated (R, m)``, see :func:`input_saturation`).

    ``ptsf`` (:func:`window_reduction`), ``keep (R,)`` (not faulted), ``sq_err (R,)`` (sum of
    the squared tracking errors over the ``sq_numel`` = (T+1) m entries of the run), ``faults``
    (:class:`Fault` list, batch-local run indices), per-run counts ``qp_failed``,
    ``infeasible`` and ``cap_active`` ``(R,)`` (None: not recorded; ``cap_numel`` entries per
    run), ``max_abs_u (R,)``, ``gain_violated (R,)`` and ``diagnostics`` (per window, see
    :func:`_diagnostics_reduction`)."""
    info = ro.info
    if u_bounds is not None and all(b is None for b in u_bounds):
        u_bounds = None  # no input bounds: no torque-limit activity to report
    checks = {k: info.get(k) for k in ("infeasible", "qp_failed", "gain_violated")}
    checks["bound_ok"] = bound_ok
    checks.update(assumptions or {})
    fault = info.get("fault")
    keep = ~fault if fault is not None else torch.ones(ro.runs, dtype=torch.bool)
    cap, gv = info.get("cap_active"), info.get("gain_violated")
    return {
        "runs": ro.runs,
        "ptsf": window_reduction(h, ro.t, schedule, tol, info.get("fault_time"), checks),
        "keep": keep.to(ro.x.device),
        "sq_err": _row_sums((ro.x[..., :m] - q_ref).pow(2)),
        "sq_numel": ro.x.shape[1] * m,
        "faults": list(ro.faults),
        "qp_failed": _row_counts(info.get("qp_failed")),
        "infeasible": _row_counts(info.get("infeasible")),
        "max_abs_u": ro.u.abs().reshape(ro.runs, -1).amax(1) if ro.u.shape[1] else None,
        "cap_active": _row_counts(cap),
        "cap_numel": cap[0].numel() if cap is not None and cap.shape[0] else 0,
        "gain_violated": gv.reshape(ro.runs, -1).any(1) if gv is not None else None,
        "diagnostics": _diagnostics_reduction(ro, h, schedule),
        "saturated": None if u_bounds is None else input_saturation(ro.u, *u_bounds),
        "saturated_any": None if u_bounds is None else input_saturation(ro.u, *u_bounds, True),
    }


#: an input within this relative distance of its bound counts as saturated (the QP's solution on
#: an active bound is exact to ~1e-12; the polish solves the active set exactly)
SATURATION_RTOL = 1e-6


def input_saturation(u: torch.Tensor, u_min=None, u_max=None, any_joint: bool = False):
    """Per-run number of steps with input j on a bound, ``(R, m)`` int64 for ``u (R, T, m)``;
    ``any_joint``: steps with some input on a bound ``(R,)``. u_j saturated where
    u_j >= u_max,j - eps_j or u_j <= u_min,j + eps_j, eps_j = SATURATION_RTOL max(1, |bound_j|).
    """
    sat = torch.zeros(u.shape, dtype=torch.bool, device=u.device)
    for bound, sign in ((u_max, 1.0), (u_min, -1.0)):
        if bound is not None:
            b = torch.as_tensor(bound, dtype=u.dtype, device=u.device).expand(u.shape[-1])
            eps = SATURATION_RTOL * b.abs().clamp_min(1.0)
            sat |= sign * (u - b) >= -eps
    return sat.any(-1).sum(1) if any_joint else sat.sum(1)


def _row_sums(x: torch.Tensor) -> torch.Tensor:
    """Per-run sum ``(R,)`` of ``x (R, ...)``, each run's independent of the batch: torch splits
    a reduction with one output across threads (other rounding), so a one-run batch is reduced
    with a zero row beside it, like every larger batch (row by row)."""
    flat = x.reshape(x.shape[0], -1)
    if flat.shape[0] == 1:
        return torch.cat([flat, torch.zeros_like(flat)]).sum(1)[:1]
    return flat.sum(1)


def _row_counts(flags: torch.Tensor | None) -> torch.Tensor | None:
    """Per-run number of set flags ``(R,)`` int64 of ``flags (R, ...)`` (None stays None)."""
    return None if flags is None else flags.reshape(flags.shape[0], -1).sum(1)


def _diagnostics_reduction(ro: Rollout, h: torch.Tensor, schedule) -> list[dict | None]:
    """Per window (None: it starts after the horizon or after the last step): ``no_feasible
    (R,)`` (no feasible gains at the window start), ``farkas (R, rows)`` (their certificates;
    None: not recorded), ``cap_hit (R, d_h)`` and ``cap_first (R, d_h)`` (the first step of the
    window with the phi cap active; None: not recorded), ``unsafe (R,)`` (strictly unsafe at
    t0) and ``h_end_min (R,)`` (the smallest barrier at t0 + T_pre; None beyond the horizon).
    Copies, not views: a batch's records are freed once it is reduced."""
    nf, farkas, cap = (ro.info.get(k) for k in ("no_feasible_gains", "farkas", "cap_active"))
    if nf is None:
        nf = torch.zeros(ro.runs, ro.u.shape[1], dtype=torch.bool)
    T, out = ro.u.shape[1], []
    for t0, dur in schedule.windows:
        w = window_indices(ro.t, t0, dur)
        if t0 > float(ro.t[-1]) + WINDOW_TIME_TOL or w.start >= T:
            out.append(None)
            continue
        active = None if cap is None else cap[:, w.start : max(w.step_stop, w.start + 1)]
        out.append(
            {
                "no_feasible": nf[:, w.start].clone(),
                "farkas": None if farkas is None else farkas[:, w.start].clone(),
                "cap_hit": None if active is None else active.any(1),
                "cap_first": None if active is None else active.double().argmax(1),
                "unsafe": ~(h[:, w.start] >= 0).all(-1),
                "h_end_min": h[:, w.end].amin(-1) if w.end_reached else None,
            }
        )
    return out


def concat_reductions(parts: list[dict]) -> dict:
    """The reduction of consecutive run batches (in run order) as the reduction of all their
    runs: tensors concatenated along the runs, ``runs`` added, ``faults`` renumbered to global
    run indices and sorted by (time, run) as :func:`sim.rollout.rollout` sorts them; every other
    entry (sizes, None) must agree between the parts."""
    if len(parts) == 1:
        return parts[0]
    out = _cat_tree([{k: v for k, v in p.items() if k not in ("runs", "faults")} for p in parts])
    out["runs"] = sum(p["runs"] for p in parts)
    if "faults" in parts[0]:
        offsets = [sum(p["runs"] for p in parts[:i]) for i in range(len(parts))]
        faults = [
            Fault(f.run + o, f.time, f.what) for p, o in zip(parts, offsets) for f in p["faults"]
        ]
        out["faults"] = sorted(faults, key=lambda f: (f.time, f.run))
    return out


def _cat_tree(values: list):
    """Join the same entry of several parts: tensors along dim 0, dicts and lists entry by
    entry (a nested reduction's ``runs`` added), anything else must be equal."""
    first = values[0]
    if isinstance(first, torch.Tensor):
        return torch.cat(values)
    if isinstance(first, dict):
        if "runs" in first:
            return concat_reductions(values)
        return {k: _cat_tree([v[k] for v in values]) for k in first}
    if isinstance(first, list):
        return [_cat_tree([v[i] for v in values]) for i in range(len(first))]
    if any(v != first for v in values[1:]):
        raise ValueError(f"reductions of run batches disagree: {values}")
    return first


# ----------------------------------------------------------------- step 2: metrics of all runs
def _rate(flags: torch.Tensor) -> float:
    """Fraction of set flags ``(R,)``: count / R, exactly what ``flags.double().mean()`` gives."""
    return int(flags.sum()) / flags.shape[0] if flags.shape[0] else math.nan


def _min_over(mins: torch.Tensor | None, keep: torch.Tensor, width: int) -> list:
    """Minimum per barrier of per-run minima ``mins (R, d_h)`` over the runs ``keep``; None
    entries when there is none."""
    if mins is None or not bool(keep.any()):
        return [None] * width
    return mins[keep].amin(0).tolist()


def summarise_windows(red: dict, t: torch.Tensor, schedule: WindowSchedule) -> dict[str, object]:
    """Step 2 of :func:`ptsf_metrics`: its metrics dict from a :func:`window_reduction` (of all
    runs, possibly joined from batches) on the time grid ``t (T+1,)``."""
    faulted, d_h = red["faulted"], red["barriers"]
    horizon = float(t[-1])
    out: dict[str, list] = {key: [] for key in _WINDOW_KEYS}
    notes = []
    for k, wr in enumerate(red["windows"]):
        if wr is None:
            for key in out:
                out[key].append([None] * d_h if key in _PER_BARRIER_KEYS else None)
            notes.append(f"window {k + 1} starts after the horizon")
            continue
        w = window_indices(t, *schedule.windows[k])
        values, note = _window_metrics(wr, w, wr["complete"], d_h)
        for key, value in values.items():
            out[key].append(value)
        if note is not None:
            notes.append(f"window {k + 1} {schedule.describe(k, horizon)}: {note}")
    if bool(faulted.any()):
        notes.append(
            f"{int(faulted.sum())} run(s) faulted (non-finite input or state, frozen): not "
            "satisfied in every window not completed before the fault and excluded from its "
            "min_h_per_window; excluded from min_h, tracking_rmse and max_abs_u"
        )
    return {
        **out,
        "min_h": _min_over(red["min_h_after"], ~faulted, d_h),
        "windows_described": [schedule.describe(k, horizon) for k in range(len(schedule))],
        "notes": notes,
        "runs": red["runs"],
    }


def _window_metrics(wr: dict, w: WindowIndices, keep, d_h: int) -> tuple[dict, str | None]:
    """Every per-window entry (``_WINDOW_KEYS``) of one window's reduction ``wr``, and a note
    when its end lies beyond the horizon (Definition 2 cannot be checked)."""
    per_barrier, strict, failing = wr["tolerant"], wr["strict"], wr["failing"]
    safe0, safe0_strict = wr["safe0"], wr["safe0_strict"]
    certified = strict.clone()
    for flag in failing.values():
        certified &= ~flag
    values = {
        "ptsf_rate": _rate(per_barrier.all(-1)),
        "ptsf_rate_strict": _rate(strict),
        "ptsf_rate_certified": _rate(certified),
        "certified_removed": {name: int((strict & flag).sum()) for name, flag in failing.items()},
        "violation_rate_per_barrier": [_rate(~per_barrier[:, i]) for i in range(d_h)],
        "min_h_per_window": _min_over(wr["min_h"], keep, d_h),
        "initially_safe_fraction": _rate(safe0),
        "initially_safe_fraction_strict": _rate(safe0_strict),
        "strict_failed_runs": (~strict).nonzero().flatten().tolist(),
        "uncertified_runs": (strict & ~certified).nonzero().flatten().tolist(),
    }
    note = None
    if not w.end_reached:
        note = (
            f"its {int((~safe0).sum())} (tolerant) / {int((~safe0_strict).sum())} (strict) "
            "initially unsafe run(s) count as not satisfied (Definition 2 cannot be checked); "
            "initially safe runs are checked over the simulated part"
        )
    return values, note


def summarise_rollout(red: dict, t: torch.Tensor, schedule) -> dict:
    """Step 2 of :func:`rollout_summary`: its metrics dict from a :func:`reduce_rollout` (of
    all runs, possibly joined from batches) on the time grid ``t (T+1,)``."""
    out = summarise_windows(red["ptsf"], t, schedule)
    keep = red["keep"]
    n_keep = int(keep.sum())
    total = math.fsum(red["sq_err"][keep].tolist())  # exactly rounded: any batching, same sum
    out["tracking_rmse"] = math.sqrt(total / (n_keep * red["sq_numel"])) if n_keep else None
    out["faulted_runs"] = [f.as_dict() for f in red["faults"]]
    count = lambda key: int(red[key].sum()) if red[key] is not None else 0  # noqa: E731
    out["qp_failed_steps"] = count("qp_failed")
    out["qp_infeasible_steps"] = count("infeasible")
    inf = red["infeasible"]
    out["qp_infeasible_runs"] = int((inf > 0).sum()) if inf is not None else 0
    u_max = red["max_abs_u"]
    out["max_abs_u"] = float(u_max[keep].amax()) if n_keep and u_max is not None else None
    numel = red["runs"] * red["cap_numel"]
    cap = red["cap_active"]
    out["phi_cap_active_fraction"] = (
        (count("cap_active") / numel if numel else math.nan) if cap is not None else 0.0
    )
    gv = red["gain_violated"]
    out["gain_condition_violated_runs"] = int(gv.sum()) if gv is not None else 0
    out.update(_torque_limit_activity(red, keep, int(t.numel()) - 1))
    out.update(_window_diagnostics(red["diagnostics"], float(t[1] - t[0])))
    return out


def _torque_limit_activity(red: dict, keep: torch.Tensor, steps: int) -> dict:
    """``torque_limit_active_fraction``: the fraction of control steps (runs not faulted) with
    some input on its bound, ``..._per_joint`` per joint, ``torque_limit_active_runs``: runs
    with at least one such step (absent when the QP has no input bounds)."""
    sat, any_ = red.get("saturated"), red.get("saturated_any")
    if sat is None or any_ is None:
        return {}
    n = int(keep.sum()) * steps
    return {
        "torque_limit_active_fraction": float(any_[keep].sum()) / n if n else None,
        "torque_limit_active_fraction_per_joint": (sat[keep].sum(0).double() / n).tolist()
        if n
        else None,
        "torque_limit_active_runs": int((any_[keep] > 0).sum()),
    }


def _window_diagnostics(diag: list[dict | None], dt: float) -> dict[str, list]:
    """Per window: runs for which the feasible gain policy found no feasible gains (with up to
    three Farkas certificates), the elapsed time from which the phi cap was active (min, median,
    max over runs; None: never), and the worst h at t0 + T_pre of the runs that started strictly
    unsafe (Definition 2; None if the end lies beyond the horizon or no run started unsafe)."""
    out: dict[str, list] = {"no_feasible_gains_runs": [], "farkas_examples": []}
    out["cap_active_from_s"], out["def2_worst_h_at_end"] = [], []
    for d in diag:
        if d is None:
            for key in out:
                out[key].append(None)
            continue
        runs = d["no_feasible"].nonzero().flatten().tolist()
        out["no_feasible_gains_runs"].append(len(runs))
        farkas = d["farkas"]
        out["farkas_examples"].append(
            [{"run": r, "y": farkas[r].tolist()} for r in runs[:3]] if farkas is not None else []
        )
        out["cap_active_from_s"].append(_cap_start(d["cap_hit"], d["cap_first"], dt))
        unsafe, h_end = d["unsafe"], d["h_end_min"]
        worst = None
        if h_end is not None and bool(unsafe.any()):
            worst = float(h_end[unsafe].amin())
        out["def2_worst_h_at_end"].append(worst)
    return out


def _cap_start(hit: torch.Tensor | None, first: torch.Tensor | None, dt: float) -> dict | None:
    """Elapsed window time [s] of the first step with the phi cap active, per barrier (each has
    its own gains, hence its own cap time), from ``hit`` / ``first (R, d_h)`` (cap active in the
    window at all / index of the first such step): min, median and max over the runs whose cap
    became active (None entries: never), and how many runs that was."""
    if hit is None:
        return None
    out: dict[str, list] = {"min": [], "median": [], "max": [], "runs": []}
    for i in range(hit.shape[-1]):
        times = first[:, i][hit[:, i]].double() * dt
        empty = not bool(hit[:, i].any())
        out["min"].append(None if empty else float(times.min()))
        out["median"].append(None if empty else float(times.median()))
        out["max"].append(None if empty else float(times.max()))
        out["runs"].append(int(hit[:, i].sum()))
    return out


# ------------------------------------------------------------------------- the two steps at once
def ptsf_metrics(
    h: torch.Tensor,
    t: torch.Tensor,
    schedule: WindowSchedule,
    tol: float,
    fault_time: torch.Tensor | None = None,
    checks: dict[str, torch.Tensor] | None = None,
) -> dict[str, object]:
    """Metrics from barrier values ``h (R, T+1, d_h)`` at times ``t (T+1,)``; ``fault_time
    (R,)`` (NaN: no fault) marks faulted runs; ``checks`` holds the per-step records of
    Theorem 1's assumptions for the certified rate (``infeasible``, ``qp_failed``,
    ``gain_violated``, ``bound_ok``; missing ones are not checked). See the module docstring.
    :func:`window_reduction` then :func:`summarise_windows`."""
    red = window_reduction(h, t, schedule, tol, fault_time, checks)
    return summarise_windows(red, t, schedule)


def tracking_rmse(q: torch.Tensor, q_ref: torch.Tensor) -> float:
    """RMS joint tracking error over runs, times and joints; ``q (R, T+1, m)``, ``q_ref (T+1, m)``."""
    return math.sqrt(float((q - q_ref).pow(2).mean()))


def rollout_summary(
    ro: Rollout,
    h: torch.Tensor,
    q_ref: torch.Tensor,
    m: int,
    schedule,
    tol,
    bound_ok: torch.Tensor | None = None,
) -> dict:
    """Every metric of one controller's rollout; ``bound_ok (R, T)``: the learned model's error
    bound held at the visited state of each step (None: the controller has no learned bound).
    :func:`reduce_rollout` then :func:`summarise_rollout`."""
    red = reduce_rollout(ro, h, q_ref, m, schedule, tol, bound_ok)
    return summarise_rollout(red, ro.t, schedule)


__all__ += [
    "rollout_summary",
    "window_reduction",
    "summarise_windows",
    "reduce_rollout",
    "summarise_rollout",
    "concat_reductions",
    "with_between_samples",
    "STEP_CHECKS",
]
