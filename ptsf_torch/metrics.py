"""Prescribed-time safety metrics of recorded rollouts (paper Definitions 1 and 2).

For each window (t0, T_pre) and run, with tolerance tol (barriers >= -tol count as satisfied):

- the run is *initially safe* if every barrier h^(i)(x(t0)) >= -tol;
- Definition 1 (initially safe): satisfied if every barrier >= -tol at every recorded time of the
  simulated part of [t0, t0 + T_pre];
- Definition 2 (initially unsafe): satisfied if every barrier >= -tol at t0 + T_pre; a window end
  beyond the horizon cannot be checked and counts as *not* satisfied.

``ptsf_rate[k]`` is the fraction of runs that satisfy the applicable definition in window k;
``violation_rate_per_barrier[k][i]`` the fraction of runs in which barrier i fails the applicable
definition. ``min_h`` is the minimum of each barrier over all runs and recorded times after the
first window's end (the first window may start unsafe by design); ``min_h_per_window`` within each
window's checked times.

**Faulted runs** (``sim.on_fault=isolate``: a run whose input or state turned non-finite is frozen,
see simulate.rollout): such a run counts as *not satisfied* (every barrier violated) in every
window whose checked interval reaches its fault time (windows completed before the fault keep
their result), so rates keep the denominator R and stay comparable across controllers. Its
frozen trajectory is excluded from ``min_h``, ``min_h_per_window``, ``tracking_rmse`` and
``max_abs_u`` (None when every run faulted). ``faulted_runs`` lists run index, time and cause;
``qp_infeasible_steps`` counts every flagged step of the recorded arrays (faulted runs too).
"""

from __future__ import annotations

import math

import torch

from .safety.blowup import WindowSchedule
from .simulate import Rollout

__all__ = ["ptsf_metrics", "tracking_rmse"]


def _index(t: torch.Tensor, time: float) -> int:
    return int(torch.argmin((t - time).abs()))


def _amin(h: torch.Tensor) -> list:
    """Minimum per barrier over runs and times of ``h (R', T', d_h)``; None entries if R' = 0."""
    return h.amin((0, 1)).tolist() if h.shape[0] and h.shape[1] else [None] * h.shape[-1]


def ptsf_metrics(
    h: torch.Tensor,
    t: torch.Tensor,
    schedule: WindowSchedule,
    tol: float,
    fault_time: torch.Tensor | None = None,
) -> dict[str, object]:
    """Metrics from barrier values ``h (R, T+1, d_h)`` at times ``t (T+1,)``; ``fault_time
    (R,)`` (NaN: no fault) marks faulted runs (module docstring)."""
    R = h.shape[0]
    if fault_time is None:
        faulted = torch.zeros(R, dtype=torch.bool, device=h.device)
    else:
        fault_time = fault_time.to(h.device)
        faulted = ~torch.isnan(fault_time)
    keep = ~faulted
    dt = float(t[1] - t[0]) if t.numel() > 1 else 0.0
    horizon = float(t[-1])
    rates, viol, min_per_window, notes = [], [], [], []
    ok_h = h >= -tol
    for k, (t0, T) in enumerate(schedule.windows):
        if t0 > horizon + 1e-9:
            rates.append(None)
            viol.append([None] * h.shape[-1])
            min_per_window.append([None] * h.shape[-1])
            notes.append(f"window {k + 1} starts after the horizon")
            continue
        i0 = _index(t, t0)
        end = t0 + T
        i1 = _index(t, min(end, horizon))
        safe0 = ok_h[:, i0].all(-1)  # (R,)
        in_window_ok = ok_h[:, i0 : i1 + 1].all(1)  # (R, d_h)
        end_reached = end <= horizon + 0.5 * dt
        end_ok = ok_h[:, i1] if end_reached else torch.zeros_like(ok_h[:, i1])
        per_barrier_ok = torch.where(safe0.unsqueeze(-1), in_window_ok, end_ok)
        if bool(faulted.any()):
            lost = faulted & (fault_time <= float(t[i1]) + 1e-12)
            per_barrier_ok = per_barrier_ok & ~lost.unsqueeze(-1)
        rates.append(float(per_barrier_ok.all(-1).double().mean()))
        viol.append((~per_barrier_ok).double().mean(0).tolist())
        min_per_window.append(_amin(h[keep, i0 : i1 + 1]))
        if not end_reached:
            notes.append(
                f"window {k + 1} ends at t = {end:g} s beyond the horizon {horizon:g} s: its "
                f"{int((~safe0).sum())} initially unsafe run(s) count as not satisfied (Definition 2 "
                "cannot be checked); initially safe runs are checked over the simulated part"
            )
    if bool(faulted.any()):
        notes.append(
            f"{int(faulted.sum())} run(s) faulted (non-finite input or state, frozen): not "
            "satisfied in every window not completed before the fault; excluded from min_h, "
            "tracking_rmse and max_abs_u"
        )
    first_end = schedule.windows[0][0] + schedule.windows[0][1]
    after = h[keep, _index(t, min(first_end, horizon)) :]
    return {
        "ptsf_rate": rates,
        "violation_rate_per_barrier": viol,
        "min_h": _amin(after),
        "min_h_per_window": min_per_window,
        "initially_safe_fraction": [
            None if r is None else float(ok_h[:, _index(t, w[0])].all(-1).double().mean())
            for r, w in zip(rates, schedule.windows)
        ],
        "notes": notes,
        "runs": R,
    }


def tracking_rmse(q: torch.Tensor, q_ref: torch.Tensor) -> float:
    """RMS joint tracking error over runs, times and joints; ``q (R, T+1, m)``, ``q_ref (T+1, m)``."""
    return math.sqrt(float((q - q_ref).pow(2).mean()))


def rollout_summary(
    ro: Rollout, h: torch.Tensor, q_ref: torch.Tensor, m: int, schedule, tol
) -> dict:
    fault_time = ro.info.get("fault_time")
    out = ptsf_metrics(h, ro.t, schedule, tol, fault_time)
    fault = ro.info.get("fault")
    keep = ~fault if fault is not None else torch.ones(ro.runs, dtype=torch.bool)
    keep = keep.to(ro.x.device)
    n_keep = int(keep.sum())
    out["tracking_rmse"] = tracking_rmse(ro.x[keep][..., :m], q_ref) if n_keep else None
    out["faulted_runs"] = [f.as_dict() for f in ro.faults]
    qp_failed = ro.info.get("qp_failed")
    out["qp_failed_steps"] = int(qp_failed.sum()) if qp_failed is not None else 0
    infeasible = ro.info.get("infeasible")
    out["qp_infeasible_steps"] = int(infeasible.sum()) if infeasible is not None else 0
    out["qp_infeasible_runs"] = int(infeasible.any(1).sum()) if infeasible is not None else 0
    out["max_abs_u"] = float(ro.u[keep].abs().max()) if n_keep and ro.u.shape[1] else None
    cap = ro.info.get("cap_active")
    out["phi_cap_active_fraction"] = float(cap.double().mean()) if cap is not None else 0.0
    gv = ro.info.get("gain_violated")
    out["gain_condition_violated_runs"] = int(gv.any(-1).any(-1).sum()) if gv is not None else 0
    return out


__all__.append("rollout_summary")
