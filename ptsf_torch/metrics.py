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
"""

from __future__ import annotations

import math

import torch

from .safety.blowup import WindowSchedule
from .simulate import Rollout

__all__ = ["ptsf_metrics", "tracking_rmse"]


def _index(t: torch.Tensor, time: float) -> int:
    return int(torch.argmin((t - time).abs()))


def ptsf_metrics(
    h: torch.Tensor, t: torch.Tensor, schedule: WindowSchedule, tol: float
) -> dict[str, object]:
    """Metrics from barrier values ``h (R, T+1, d_h)`` at times ``t (T+1,)``."""
    R = h.shape[0]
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
        rates.append(float(per_barrier_ok.all(-1).double().mean()))
        viol.append((~per_barrier_ok).double().mean(0).tolist())
        min_per_window.append(h[:, i0 : i1 + 1].amin((0, 1)).tolist())
        if not end_reached:
            notes.append(
                f"window {k + 1} ends at t = {end:g} s beyond the horizon {horizon:g} s: its "
                f"{int((~safe0).sum())} initially unsafe run(s) count as not satisfied (Definition 2 "
                "cannot be checked); initially safe runs are checked over the simulated part"
            )
    first_end = schedule.windows[0][0] + schedule.windows[0][1]
    after = h[:, _index(t, min(first_end, horizon)) :]
    return {
        "ptsf_rate": rates,
        "violation_rate_per_barrier": viol,
        "min_h": after.amin((0, 1)).tolist(),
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
    out = ptsf_metrics(h, ro.t, schedule, tol)
    out["tracking_rmse"] = tracking_rmse(ro.x[..., :m], q_ref)
    infeasible = ro.info.get("infeasible")
    out["qp_infeasible_steps"] = int(infeasible.sum()) if infeasible is not None else 0
    out["qp_infeasible_runs"] = int(infeasible.any(1).sum()) if infeasible is not None else 0
    out["max_abs_u"] = float(ro.u.abs().max())
    cap = ro.info.get("cap_active")
    out["phi_cap_active_fraction"] = float(cap.double().mean()) if cap is not None else 0.0
    gv = ro.info.get("gain_violated")
    out["gain_condition_violated_runs"] = int(gv.any(-1).any(-1).sum()) if gv is not None else 0
    return out


__all__.append("rollout_summary")
