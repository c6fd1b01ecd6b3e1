"""Definitions 1-2 (paper) and the certified rate of ptsf_torch.sim.metrics on one hand-made
barrier history, every expected value counted by hand (issue 16, item 6).

The grid: t_i = i / 4, i = 0..8 (horizon 2 s, 8 control steps, step k holds u on [t_k, t_k+1));
``TOL = 1e-3``. The schedule has three windows:

- W1 = (0.5, 1.0): [0.5, 1.5). Closed (tolerant) samples 2..6, half-open (strict) 2..5, the
  deadline t0 + T = 1.5 is sample 6; control steps 2..5.
- W2 = (1.5, 1.0): [1.5, 2.5), cut by the horizon at t = 2: samples 6..8 (both rules: the
  simulated part), Definition 2 cannot be checked; control steps 6..7.
- W3 = (2.5, 0.5): starts after the horizon: every entry None.

Eight runs, two barriers, h = 1 everywhere except (``_history``):

- r0 safe throughout;
- r1 unsafe (h_0 = -0.5) from t = 0 and enters the safe set *exactly* at the deadline of W1
  (h_0(1.5) = 0, then 1);
- r2 unsafe in W1 and still slightly unsafe at the deadline (h_0(1.5) = -0.01, beyond TOL),
  safe just after it (t = 1.75);
- r3 dips to h_1 = -5e-4 (less than TOL below 0) inside W1;
- r4 initially safe, h_0 = -0.5 exactly at t = 1.5: the end of W1's closed interval (tolerant
  rule) but outside its half-open one (strict rule), and the start of W2;
- r5 unsafe in barrier 1 only (h_1 = -0.2 at t = 0.75);
- r6 faulted at t = 1.75 (after W1's last checked sample, inside W2); its frozen values after
  the fault are garbage (-9);
- r7 unsafe only before the first window (h = -3 at t = 0, 0.25): no window sees it.

Records of Theorem 1's assumptions (``_checks``, steps k = 0..7):

- r0: QP infeasible at step 5 (W1's last step) and error bound violated at step 7 (in W2);
- r1: gain condition violated at step 2 (W1's first step) for barrier 1;
- r3: QP solver failure at step 6 (W2's first step);
- r4: gain condition violated at step 3 (mid-W1: not read, gains are chosen at the start);
- r5: gain condition violated at step 6 (W2's start) for barrier 1; bound violated at step 4
  (W1, where r5 already fails the strict rule: not counted as "removed");
- r7: QP infeasible at step 1 (before W1: no window) and step 6 (W2's first step).
"""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.safety import WindowSchedule
from ptsf_torch.sim.metrics import (
    concat_reductions,
    ptsf_metrics,
    reduce_rollout,
    rollout_summary,
    summarise_rollout,
    summarise_windows,
    window_indices,
    window_reduction,
)
from ptsf_torch.sim.rollout import Fault, Rollout

D = torch.float64
TOL = 1e-3
R, N, STEPS, DH = 8, 9, 8, 2


def _t() -> torch.Tensor:
    return torch.arange(N, dtype=D) / 4


def _schedule() -> WindowSchedule:
    return WindowSchedule([(0.5, 1.0), (1.5, 1.0), (2.5, 0.5)], 0.0)


def _history() -> torch.Tensor:
    h = torch.ones(R, N, DH, dtype=D)
    h[1, 0:6, 0] = -0.5
    h[1, 6, 0] = 0.0  # exactly at the deadline t = 1.5
    h[2, 2:6, 0] = -0.5
    h[2, 6, 0] = -0.01  # still unsafe at the deadline, safe from t = 1.75
    h[3, 4, 1] = -5e-4  # |dip| < TOL
    h[4, 6, 0] = -0.5  # at t = 1.5 only
    h[5, 3, 1] = -0.2  # barrier 1 only
    h[6, 7:, :] = -9.0  # after r6's fault at t = 1.75
    h[7, 0:2, :] = -3.0  # before the first window
    return h


def _fault_time() -> torch.Tensor:
    ft = torch.full((R,), math.nan, dtype=D)
    ft[6] = 1.75
    return ft


def _checks() -> dict[str, torch.Tensor]:
    infeasible = torch.zeros(R, STEPS, dtype=torch.bool)
    qp_failed = torch.zeros(R, STEPS, dtype=torch.bool)
    gain_violated = torch.zeros(R, STEPS, DH, dtype=torch.bool)
    bound_ok = torch.ones(R, STEPS, dtype=torch.bool)
    infeasible[0, 5] = True
    bound_ok[0, 7] = False
    gain_violated[1, 2, 1] = True
    qp_failed[3, 6] = True
    gain_violated[4, 3, 0] = True
    gain_violated[5, 6, 1] = True
    bound_ok[5, 4] = False
    infeasible[7, 1] = infeasible[7, 6] = True
    return {
        "infeasible": infeasible,
        "qp_failed": qp_failed,
        "gain_violated": gain_violated,
        "bound_ok": bound_ok,
    }


@pytest.fixture(scope="module")
def metrics() -> dict:
    return ptsf_metrics(_history(), _t(), _schedule(), TOL, _fault_time(), _checks())


def test_the_windows_on_the_grid():
    """The sample indices the module docstring's hand counts rely on."""
    w1 = window_indices(_t(), 0.5, 1.0)
    assert (w1.start, w1.end, w1.end_reached, w1.open_stop, w1.step_stop) == (2, 6, True, 6, 6)
    w2 = window_indices(_t(), 1.5, 1.0)  # 2.5 > horizon: end at the last sample, not reached
    assert (w2.start, w2.end, w2.end_reached, w2.open_stop, w2.step_stop) == (6, 8, False, 9, 8)


def test_tolerant_rate(metrics):
    # W1 passes: r0; r1 (Def. 2: h(1.5) = 0 >= -tol); r3 (dip -5e-4 >= -tol); r6 (fault after
    # W1's last sample t = 1.5); r7 (unsafe only before t0). Fails: r2 (h(1.5) = -0.01), r4
    # (-0.5 at t = 1.5, in the closed interval), r5 (-0.2 in barrier 1): 5 of 8.
    # W2 passes: r0, r1 (h(1.5) = 0 counts as initially safe, then 1), r3, r5, r7. Fails: r2 and
    # r4 (initially unsafe, end beyond the horizon: not satisfied), r6 (faulted in W2): 5 of 8.
    assert metrics["ptsf_rate"] == [5 / 8, 5 / 8, None]


def test_strict_rate(metrics):
    # W1 passes: r0, r1 (h(1.5) = 0 >= 0), r4 (t = 1.5 is outside the half-open [0.5, 1.5)),
    # r6, r7. Fails: r2 (h(1.5) = -0.01 < 0), r3 (-5e-4 < 0 at t = 1), r5: 5 of 8.
    # W2: the same runs as the tolerant rule (r1 is strictly safe at t0 = 1.5: 0 >= 0).
    assert metrics["ptsf_rate_strict"] == [5 / 8, 5 / 8, None]
    assert metrics["strict_failed_runs"] == [[2, 3, 5], [2, 4, 6], None]


def test_certified_rate_removes_runs_whose_assumptions_failed(metrics):
    # W1: strict {0, 1, 4, 6, 7}; r0 is removed (infeasible at step 5), r1 (gain condition at
    # W1's first step 2); r4's gain flag at step 3 and r7's infeasible step 1 (before the window)
    # are not read; r5's bound violation does not count (r5 already fails strict): {4, 6, 7}.
    # W2: strict {0, 1, 3, 5, 7}; removed r3 (solver failure, step 6) and r7 (infeasible, step
    # 6): "qp_infeasible" = 2; r5 (gain condition at step 6): 1; r0 (bound at step 7): 1: {1}.
    assert metrics["ptsf_rate_certified"] == [3 / 8, 1 / 8, None]
    assert metrics["certified_removed"] == [
        {"qp_infeasible": 1, "gain_condition": 1, "bound_violated": 0},
        {"qp_infeasible": 2, "gain_condition": 1, "bound_violated": 1},
        None,
    ]
    assert metrics["uncertified_runs"] == [[0, 1], [0, 3, 5, 7], None]


def test_without_checks_certified_equals_strict():
    m = ptsf_metrics(_history(), _t(), _schedule(), TOL, _fault_time())
    assert m["ptsf_rate_certified"] == m["ptsf_rate_strict"] == [5 / 8, 5 / 8, None]
    # no bound record given: its key is absent (not "0 removed")
    assert m["certified_removed"][0] == {"qp_infeasible": 0, "gain_condition": 0}


def test_violation_rate_per_barrier(metrics):
    # W1: barrier 0 fails in r2 (h_0(1.5) = -0.01) and r4 (h_0(1.5) = -0.5); barrier 1 in r5;
    # r2's barrier 1 is fine at the deadline (Def. 2 per barrier).
    # W2: r2 and r4 are initially unsafe with the end beyond the horizon, r6 faulted: each of
    # the three counts as violating *both* barriers.
    assert metrics["violation_rate_per_barrier"] == [
        [2 / 8, 1 / 8],
        [3 / 8, 3 / 8],
        [None, None],
    ]


def test_initially_safe_fraction(metrics):
    # W1 (t0 = 0.5): r1 and r2 have h_0 = -0.5; W2 (t0 = 1.5): r2 (-0.01 < -tol), r4 (-0.5);
    # r1 with h = 0 is initially safe under both rules; r6 is still finite at t = 1.5.
    assert metrics["initially_safe_fraction"] == [6 / 8, 6 / 8, None]
    assert metrics["initially_safe_fraction_strict"] == [6 / 8, 6 / 8, None]


def test_initially_safe_fraction_tolerant_and_strict_differ_by_the_tolerance():
    h = torch.ones(2, N, 1, dtype=D)
    h[0, 2, 0] = -5e-4  # at W1's start: tolerant safe, strict unsafe (then Def. 2 at t = 1.5)
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.5, 1.0)], 0.0), TOL)
    assert m["initially_safe_fraction"] == [1.0]
    assert m["initially_safe_fraction_strict"] == [1 / 2]
    assert m["ptsf_rate"] == m["ptsf_rate_strict"] == [1.0]  # both satisfied at t0 + T


def test_min_h_per_window_and_after_the_first_window(metrics):
    # The faulted r6 is excluded everywhere (its -9 after the fault never shows). W1 (samples
    # 2..6): barrier 0 -0.5 (r1, r2, r4), barrier 1 -0.2 (r5). W2 (6..8): barrier 0 -0.5 (r4 at
    # t = 1.5), barrier 1 1. min_h: from W1's end t = 1.5 on: the same as W2; r7's -3 before
    # the first window counts nowhere.
    assert metrics["min_h_per_window"] == [[-0.5, -0.2], [-0.5, 1.0], [None, None]]
    assert metrics["min_h"] == [-0.5, 1.0]


def test_windows_described_and_notes(metrics):
    assert metrics["windows_described"] == [
        "[0.5, 1.5)",
        "[1.5, 2.5) (cut by the horizon at t = 2)",
        "[2.5, 3) (cut by the horizon at t = 2)",
    ]
    notes = metrics["notes"]
    assert len(notes) == 3
    # W2's two initially unsafe runs (r2, r4) under both rules
    assert notes[0].startswith("window 2 [1.5, 2.5) (cut by the horizon at t = 2): its 2 ")
    assert "/ 2 (strict)" in notes[0]
    assert notes[1] == "window 3 starts after the horizon"
    assert notes[2].startswith("1 run(s) faulted")
    assert metrics["runs"] == R


@pytest.mark.parametrize(
    "h_deadline, tolerant, strict",
    [
        (0.0, True, True),  # enters exactly at t0 + T: Def. 2 holds (h >= 0)
        (-5e-4, True, False),  # within the tolerance below 0: tolerant only
        (-0.01, False, False),  # not yet in at t0 + T (safe just after it): both fail
        (0.5, True, True),  # inside before the deadline
    ],
)
def test_definition2_is_checked_at_the_deadline_only(h_deadline, tolerant, strict):
    """An initially unsafe run, h = -1 over [t0, t0 + T) (even much deeper in between), safe
    from the sample after the deadline on: only h(t0 + T) decides (Definition 2)."""
    h = -torch.ones(1, N, 1, dtype=D)
    h[0, 4, 0] = -50.0
    h[0, 6, 0] = h_deadline
    h[0, 7:, 0] = 1.0
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.5, 1.0)], 0.0), TOL)
    assert m["ptsf_rate"] == [float(tolerant)]
    assert m["ptsf_rate_strict"] == [float(strict)]
    assert m["initially_safe_fraction"] == [0.0]


def test_definition1_strict_is_half_open_tolerant_closed():
    """An initially safe run unsafe only at t0 + T: strict (h >= 0 on [t0, t0 + T)) passes, the
    tolerant rule (closed interval) fails; unsafe one sample earlier both fail."""
    h = torch.ones(2, N, 1, dtype=D)
    h[0, 6, 0] = -0.5  # t = 1.5 = t0 + T
    h[1, 5, 0] = -0.5  # t = 1.25 < t0 + T
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.5, 1.0)], 0.0), TOL)
    assert m["ptsf_rate"] == [0.0]
    assert m["ptsf_rate_strict"] == [1 / 2]
    assert m["strict_failed_runs"] == [[1]]


def test_fault_before_a_window_end_loses_that_window_only():
    """A run faulted at t = 1.5 (W1's last checked sample) is lost in W1 too; at 1.75 only in W2:
    W1's min h is then that run's (it completed W1), W2's has no run left."""
    h = torch.ones(2, N, 1, dtype=D)
    ft = torch.tensor([1.5, 1.75], dtype=D)
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.5, 1.0), (1.5, 0.5)], 0.0), TOL, ft)
    assert m["ptsf_rate"] == [1 / 2, 0.0]
    assert m["ptsf_rate_strict"] == [1 / 2, 0.0]
    assert m["violation_rate_per_barrier"] == [[1 / 2], [1.0]]
    assert m["min_h_per_window"] == [[1.0], [None]]  # run 1 completed W1; W2 lost both
    h[1, 4, 0] = -0.25  # run 1 unsafe inside W1 (t = 1.0), before its fault: W1's min h shows it
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.5, 1.0), (1.5, 0.5)], 0.0), TOL, ft)
    assert m["min_h_per_window"] == [[-0.25], [None]]
    assert m["min_h"] == [None]


# ------------------------------------------------------------------ batching: looped == whole
def _reduce(h, ft, checks, rows):
    return window_reduction(
        h[rows], _t(), _schedule(), TOL, ft[rows], {k: v[rows] for k, v in checks.items()}
    )


@pytest.mark.parametrize("sizes", [[1] * R, [3, 5], [2, 2, 4]])
def test_chunked_reductions_equal_the_whole(metrics, sizes):
    """Reducing runs per batch and joining (concat_reductions) gives the same metrics as one
    reduction of all runs (the one-run batches: reduce per run, looped)."""
    h, ft, checks = _history(), _fault_time(), _checks()
    bounds = torch.tensor([0, *sizes]).cumsum(0).tolist()
    parts = [_reduce(h, ft, checks, slice(a, b)) for a, b in zip(bounds[:-1], bounds[1:])]
    joined = summarise_windows(concat_reductions(parts), _t(), _schedule())
    assert joined == metrics


# ----------------------------------------------------------------- rollout_summary on top of it
def _rollout(rows=slice(None)) -> Rollout:
    """q = x[..., 0] against q_ref = 0: r0 at 0.3 on all 9 samples (sum 0.81), r1 0.4 on one
    (0.16), the faulted r6 at 100 (excluded); |u| = 4 at r2, 50 at r6 (excluded)."""
    x = torch.zeros(R, N, 2, dtype=D)
    x[0, :, 0] = 0.3
    x[1, 3, 0] = 0.4
    x[6, :, 0] = 100.0
    u = torch.zeros(R, STEPS, 1, dtype=D)
    u[2, 3, 0] = -4.0
    u[6, 7, 0] = 50.0
    checks = _checks()
    fault = torch.zeros(R, dtype=torch.bool)
    fault[6] = True
    info = {k: checks[k] for k in ("infeasible", "qp_failed", "gain_violated")}
    info.update(fault=fault, fault_time=_fault_time())
    idx = torch.arange(R)[rows]
    sub = {k: v[idx] for k, v in info.items()}
    faults = [Fault(int((idx == 6).nonzero()), 1.75, "x")] if bool((idx == 6).any()) else []
    return Rollout(_t(), x[idx], u[idx], sub, faults)


def test_rollout_summary_counts_by_hand(metrics):
    ro = _rollout()
    q_ref, ok = torch.zeros(N, 1, dtype=D), _checks()["bound_ok"]
    s = rollout_summary(ro, _history(), q_ref, 1, _schedule(), TOL, ok)
    for key in metrics:  # the PTSf part is ptsf_metrics with the rollout's records
        assert s[key] == metrics[key], key
    # 7 kept runs x 9 samples x 1 joint; sums 0.81 (r0) + 0.16 (r1)
    assert s["tracking_rmse"] == pytest.approx(math.sqrt(0.97 / 63), rel=1e-15)
    assert s["max_abs_u"] == 4.0
    assert s["qp_infeasible_steps"] == 3  # r0 step 5, r7 steps 1 and 6
    assert s["qp_infeasible_runs"] == 2
    assert s["qp_failed_steps"] == 1
    assert s["gain_condition_violated_runs"] == 3  # r1, r4, r5 (any step)
    assert s["faulted_runs"] == [{"run": 6, "time": 1.75, "what": "x"}]
    # Def. 2's worst h at the deadline among the strictly unsafe at t0: W1 r1 (0), r2 (-0.01)
    assert s["def2_worst_h_at_end"] == [-0.01, None, None]
    assert s["no_feasible_gains_runs"] == [0, 0, None]


@pytest.mark.parametrize("sizes", [[1] * R, [3, 5]])
def test_chunked_rollout_reductions_equal_the_whole(sizes):
    q_ref, ok = torch.zeros(N, 1, dtype=D), _checks()["bound_ok"]
    whole = rollout_summary(_rollout(), _history(), q_ref, 1, _schedule(), TOL, ok)
    bounds = torch.tensor([0, *sizes]).cumsum(0).tolist()
    parts = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        rows = slice(a, b)
        ro, h = _rollout(rows), _history()[rows]
        parts.append(reduce_rollout(ro, h, q_ref, 1, _schedule(), TOL, ok[rows]))
    joined = concat_reductions(parts)
    assert joined["faults"] == [Fault(6, 1.75, "x")]  # renumbered to the global run index
    assert summarise_rollout(joined, _t(), _schedule()) == whole
