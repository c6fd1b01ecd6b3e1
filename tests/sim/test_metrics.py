"""Prescribed-time safety metrics (ptsf_torch.sim.metrics) on hand-designed barrier histories.

Every test uses the grid t = 0, 0.1, ..., 2 (21 samples, 20 control steps; sample i is t = i/10,
step k holds u on [t_k, t_k+1)) and, unless said otherwise, the windows [0, 1) and [1, 2):
window 1 is samples 0..10 (half-open: 0..9, steps 0..9), window 2 samples 10..20 (half-open:
10..19, steps 10..19). Expected values are counted by hand in the comments.
"""

import math

import pytest
import torch

from ptsf_torch.safety import WindowSchedule
from ptsf_torch.sim.metrics import WindowIndices, ptsf_metrics, rollout_summary, window_indices
from ptsf_torch.sim.rollout import Fault, Rollout

D = torch.float64
N = 21  # samples
STEPS = N - 1
TOL = 1e-3


def _t():
    return torch.linspace(0, 2, N, dtype=D)


def _two_windows():
    return WindowSchedule([(0.0, 1.0), (1.0, 1.0)], 1.0)


def _ones(R, d_h=1):
    return torch.ones(R, N, d_h, dtype=D)


def _flags(R, *extra):
    return torch.zeros(R, STEPS, *extra, dtype=torch.bool)


# ----------------------------------------------------------------------------- window indices
@pytest.mark.parametrize(
    "t0, T, expect",
    [
        (0.0, 1.0, WindowIndices(0, 10, True, 10, 10)),
        (1.0, 1.0, WindowIndices(10, 20, True, 20, 20)),
        (1.0, 2.0, WindowIndices(10, 20, False, 21, 20)),  # [1, 3) cut at t = 2
        (2.0, 1.0, WindowIndices(20, 20, False, 21, 20)),  # starts on the last sample
        (0.5, 0.3, WindowIndices(5, 8, True, 8, 8)),
    ],
)
def test_window_indices(t0, T, expect):
    assert window_indices(_t(), t0, T) == expect


# ----------------------------------------------------------------------------- definitions 1-2
def _designed_h():
    """Five runs, one barrier (see test_dip_at_window_end...)."""
    h = _ones(5)
    h[1, 10] = -0.5  # dip exactly at t = 1 = t0 + T of window 1 (= t0 of window 2)
    h[2, 5] = -0.5  # dip inside window 1
    h[3, 10] = -0.5  # dip at t = 1 and again at t = 2 (end of window 2)
    h[3, 20] = -0.5
    h[4, 0] = -0.5  # initially unsafe, dips deeper inside, safe at t = 1
    h[4, 5] = -3.0
    return h


def test_dip_at_window_end_strict_half_open_tolerant_closed():
    m = ptsf_metrics(_designed_h(), _t(), _two_windows(), TOL)
    # window 1: tolerant (closed [0, 1]) run 0 and run 4 (Def 2 at t = 1); runs 1, 3 fail at
    # t = 1, run 2 inside. Strict (half-open [0, 1)): runs 0, 1, 3, 4; run 2 fails.
    # window 2: runs 1 and 3 are initially unsafe at t = 1 -> Def 2 at t = 2: run 1 ok,
    # run 3 not; runs 0, 2, 4 are safe on [1, 2].
    assert m["ptsf_rate"] == [2 / 5, 4 / 5]
    assert m["ptsf_rate_strict"] == [4 / 5, 4 / 5]
    assert m["ptsf_rate_certified"] == [4 / 5, 4 / 5]  # no checks given: certified = strict
    assert m["strict_failed_runs"] == [[2], [3]]
    assert m["uncertified_runs"] == [[], []]
    assert m["initially_safe_fraction"] == [4 / 5, 3 / 5]
    assert m["initially_safe_fraction_strict"] == [4 / 5, 3 / 5]
    assert m["violation_rate_per_barrier"] == [[3 / 5], [1 / 5]]
    assert m["min_h_per_window"] == [[-3.0], [-0.5]]
    assert m["min_h"] == [-0.5]  # from t = 1 on
    assert m["certified_removed"] == [
        {"qp_infeasible": 0, "gain_condition": 0},
        {"qp_infeasible": 0, "gain_condition": 0},
    ]
    assert m["runs"] == 5 and m["notes"] == []
    assert m["windows_described"] == ["[0, 1)", "[1, 2)"]


def test_tolerance_separates_tolerant_and_strict():
    h = _ones(5)
    h[0, 3] = -1e-6  # tiny dip inside window 1: tolerant ok, strict not
    h[1, 3] = -TOL  # exactly -tol: tolerant ok (>= -tol), strict not
    h[2, 3] = -2e-3  # beyond the tolerance: both fail
    h[3, 0] = -1e-6  # tolerant: initially safe and ok; strict: initially unsafe, Def 2 at t = 1 ok
    m = ptsf_metrics(h, _t(), _two_windows(), TOL)
    assert m["ptsf_rate"] == [4 / 5, 1.0]
    assert m["ptsf_rate_strict"] == [2 / 5, 1.0]
    assert m["strict_failed_runs"] == [[0, 1, 2], []]
    assert m["initially_safe_fraction"] == [1.0, 1.0]
    assert m["initially_safe_fraction_strict"] == [4 / 5, 1.0]
    assert m["violation_rate_per_barrier"] == [[1 / 5], [0.0]]


def test_initially_safe_needs_every_barrier():
    h = _ones(3, d_h=2)
    h[0, 0, 1] = -0.5  # barrier 1 unsafe at t = 0, both safe at t = 1: Def 2 ok
    h[1, 0, 1] = -0.5  # barrier 1 unsafe at t = 0 and barrier 0 unsafe at t = 1: Def 2 fails
    h[1, 10, 0] = -0.5
    h[2, 4, 0] = -0.5  # initially safe, barrier 0 dips inside window 1
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.0, 1.0)], 1.0), TOL)
    assert m["initially_safe_fraction"] == [1 / 3]
    assert m["ptsf_rate"] == [1 / 3]
    assert m["ptsf_rate_strict"] == [1 / 3]
    # barrier 0 fails in runs 1 and 2, barrier 1 in none (run 0, 1: fine at t = 1)
    assert m["violation_rate_per_barrier"] == [[2 / 3, 0.0]]
    assert m["min_h_per_window"] == [[-0.5, -0.5]]


# ----------------------------------------------------------------------------- certified rate
def test_infeasible_step_removes_run_from_its_window_only():
    R = 5
    h = _ones(R)
    h[4, 5] = -1.0  # run 4 fails strict window 1 (and is infeasible there: not "removed")
    inf, failed = _flags(R), _flags(R)
    inf[0, 9] = True  # last step of window 1 (t = 0.9)
    inf[1, 10] = True  # step at t0 + T of window 1 = first step of window 2
    failed[2, 0] = True  # solver failure at the first step of window 1
    inf[4, 3] = True
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks={"infeasible": inf, "qp_failed": failed})
    assert m["ptsf_rate_strict"] == [4 / 5, 1.0]
    # window 1: runs 0, 2 removed (run 4 already failed strict); window 2: run 1 removed
    assert m["ptsf_rate_certified"] == [2 / 5, 4 / 5]
    assert m["certified_removed"] == [
        {"qp_infeasible": 2, "gain_condition": 0},
        {"qp_infeasible": 1, "gain_condition": 0},
    ]
    assert m["uncertified_runs"] == [[0, 2], [1]]
    assert m["strict_failed_runs"] == [[4], []]
    assert m["ptsf_rate"] == [4 / 5, 1.0]  # tolerant rate ignores the checks


def test_gain_violated_read_at_window_start():
    R = 3
    h = _ones(R, d_h=2)
    gv = _flags(R, 2)
    gv[0, 10, 1] = True  # barrier 1 ceilinged at the start of window 2
    gv[1, 5, 0] = True  # mid-window: not the window's first step, no effect
    gv[2, 0, 0] = True  # start of window 1
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks={"gain_violated": gv})
    assert m["ptsf_rate_certified"] == [2 / 3, 2 / 3]
    assert m["certified_removed"] == [
        {"qp_infeasible": 0, "gain_condition": 1},
        {"qp_infeasible": 0, "gain_condition": 1},
    ]
    assert m["uncertified_runs"] == [[2], [0]]
    assert m["ptsf_rate_strict"] == [1.0, 1.0]


def test_bound_ok_false_removes_run_and_key_only_when_given():
    R = 3
    h = _ones(R)
    bound_ok = torch.ones(R, STEPS, dtype=torch.bool)
    bound_ok[0, 15] = False  # inside window 2
    bound_ok[1, 9] = False  # last step of window 1
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks={"bound_ok": bound_ok})
    assert m["ptsf_rate_certified"] == [2 / 3, 2 / 3]
    assert m["certified_removed"] == [
        {"qp_infeasible": 0, "gain_condition": 0, "bound_violated": 1},
        {"qp_infeasible": 0, "gain_condition": 0, "bound_violated": 1},
    ]
    assert m["uncertified_runs"] == [[1], [0]]
    for checks in (None, {}, {"bound_ok": None}):
        m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks=checks)
        assert [set(r) for r in m["certified_removed"]] == [{"qp_infeasible", "gain_condition"}] * 2
        assert m["ptsf_rate_certified"] == [1.0, 1.0]


def test_run_failing_several_conditions_counted_once_in_rate():
    R = 3
    h = _ones(R)
    inf, gv = _flags(R), _flags(R, 1)
    inf[0, 2] = True
    gv[0, 0, 0] = True
    bound_ok = torch.ones(R, STEPS, dtype=torch.bool)
    bound_ok[0, 4] = False
    m = ptsf_metrics(
        h, _t(), _two_windows(), TOL,
        checks={"infeasible": inf, "gain_violated": gv, "bound_ok": bound_ok},
    )  # fmt: skip
    assert m["ptsf_rate_certified"] == [2 / 3, 1.0]  # not 1/3 or 0
    assert m["certified_removed"][0] == {
        "qp_infeasible": 1,
        "gain_condition": 1,
        "bound_violated": 1,
    }
    assert m["uncertified_runs"] == [[0], []]


# ----------------------------------------------------------------------------- horizon
def test_window_cut_by_horizon():
    h = _ones(4)
    h[1, 10] = -0.5  # initially unsafe in [1, 3): Def 2 at t = 3 cannot be checked -> not ok
    h[2, 20] = -0.5  # initially safe, dips at the last simulated sample t = 2 < 3
    h[3, 10] = -1e-6  # tolerant: initially safe and checked ok; strict: initially unsafe
    sched = WindowSchedule([(0.0, 1.0), (1.0, 2.0)], 1.0)
    m = ptsf_metrics(h, _t(), sched, TOL)
    # window 1 [0, 1): tolerant fails run 1 (closed, t = 1); strict all ok (half-open)
    assert m["ptsf_rate"] == [3 / 4, 2 / 4]  # window 2: runs 0, 3
    assert m["ptsf_rate_strict"] == [1.0, 1 / 4]  # window 2: run 0
    assert m["ptsf_rate_certified"] == [1.0, 1 / 4]
    assert m["strict_failed_runs"] == [[], [1, 2, 3]]
    assert m["initially_safe_fraction"] == [1.0, 3 / 4]
    assert m["initially_safe_fraction_strict"] == [1.0, 2 / 4]
    assert m["windows_described"] == ["[0, 1)", "[1, 3) (cut by the horizon at t = 2)"]
    assert sched.describe(1, 2.0) == "[1, 3) (cut by the horizon at t = 2)"
    assert sched.describe(1) == "[1, 3)"
    assert len(m["notes"]) == 1
    note = m["notes"][0]
    assert note.startswith("window 2 [1, 3) (cut by the horizon at t = 2): its 1 (tolerant) / ")
    assert "/ 2 (strict) initially unsafe run(s) count as not satisfied" in note


def test_cut_window_initially_unsafe_run_not_satisfied_even_if_recovered():
    h = _ones(1)
    h[0, 10:15] = -0.5  # unsafe at t0 = 1, recovered from t = 1.5 on
    m = ptsf_metrics(h, _t(), WindowSchedule([(0.0, 1.0), (1.0, 2.0)], 1.0), TOL)
    assert m["ptsf_rate"][1] == 0.0 and m["ptsf_rate_strict"][1] == 0.0
    assert m["ptsf_rate_certified"][1] == 0.0
    # the same run in a window [1, 2) that ends within the horizon satisfies Def 2
    m = ptsf_metrics(h, _t(), _two_windows(), TOL)
    assert m["ptsf_rate"][1] == 1.0 and m["ptsf_rate_strict"][1] == 1.0


def test_window_starting_on_last_sample():
    h = _ones(2)
    h[1, 20] = -0.5
    inf = _flags(2)
    inf[:, -1] = True  # step 19 belongs to window 1 [0, 2), not to [2, 3)
    sched = WindowSchedule([(0.0, 2.0), (2.0, 1.0)], 1.0)
    m = ptsf_metrics(h, _t(), sched, TOL, checks={"infeasible": inf})
    # [0, 2): run 1 strict ok (t = 2 excluded), tolerant fails; [2, 3): run 1 initially unsafe
    assert m["ptsf_rate"] == [1 / 2, 1 / 2]
    assert m["ptsf_rate_strict"] == [1.0, 1 / 2]
    assert m["ptsf_rate_certified"] == [0.0, 1 / 2]
    assert m["certified_removed"][0]["qp_infeasible"] == 2
    assert m["certified_removed"][1]["qp_infeasible"] == 0


def test_window_starting_after_horizon_gives_none():
    h = _ones(2, d_h=2)
    sched = WindowSchedule([(0.0, 1.0), (1.0, 1.0), (2.5, 0.5)], 1.0)
    m = ptsf_metrics(h, _t(), sched, TOL)
    for key in (
        "ptsf_rate",
        "ptsf_rate_strict",
        "ptsf_rate_certified",
        "certified_removed",
        "initially_safe_fraction",
        "initially_safe_fraction_strict",
        "strict_failed_runs",
        "uncertified_runs",
    ):
        assert m[key][2] is None, key
    assert m["violation_rate_per_barrier"][2] == [None, None]
    assert m["min_h_per_window"][2] == [None, None]
    assert m["ptsf_rate"][:2] == [1.0, 1.0]
    assert m["notes"] == ["window 3 starts after the horizon"]
    assert m["windows_described"][2] == "[2.5, 3) (cut by the horizon at t = 2)"


# ----------------------------------------------------------------------------- schedule forms
def test_windows_as_mappings_equal_pairs():
    maps = WindowSchedule([{"t0": 0, "duration": 1}, {"duration": 1.0, "t0": 1.0}], 1.0)
    pairs = _two_windows()
    assert maps.windows == pairs.windows == [(0.0, 1.0), (1.0, 1.0)]
    mixed = WindowSchedule([{"t0": 0.0, "duration": 1.0}, [1.0, 2.0]], 1.0)
    assert mixed.windows == [(0.0, 1.0), (1.0, 2.0)]  # [1, 2] is a start and a duration
    h = _designed_h()
    assert ptsf_metrics(h, _t(), maps, TOL) == ptsf_metrics(h, _t(), pairs, TOL)


# ----------------------------------------------------------------------------- faults
def test_faulted_run_not_satisfied_in_all_rates():
    R = 4
    h = _ones(R)
    inf = _flags(R)
    inf[3, 12] = True  # run 3 is lost in window 2 anyway: not counted as removed
    fault_time = torch.tensor([math.nan, 1.0, 0.5, 1.5], dtype=D)
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, fault_time, checks={"infeasible": inf})
    # run 1 faults at t = 1 (window 1's end sample): lost in both; run 2 in both; run 3 in w2
    for key in ("ptsf_rate", "ptsf_rate_strict", "ptsf_rate_certified"):
        assert m[key] == [2 / 4, 1 / 4], key
    assert m["strict_failed_runs"] == [[1, 2], [1, 2, 3]]
    assert m["certified_removed"][1] == {"qp_infeasible": 0, "gain_condition": 0}
    assert m["uncertified_runs"] == [[], []]
    assert m["violation_rate_per_barrier"] == [[2 / 4], [3 / 4]]
    assert m["initially_safe_fraction"] == [1.0, 1.0]  # faults do not change x(t0)
    assert any("3 run(s) faulted" in n for n in m["notes"])


def test_faulted_runs_excluded_from_min_h():
    h = _ones(2)
    h[1, 12:] = -7.0  # frozen junk after the fault
    h[0, 15] = 0.25
    fault_time = torch.tensor([math.nan, 1.2], dtype=D)
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, fault_time)
    assert m["min_h"] == [0.25]
    assert m["min_h_per_window"] == [[1.0], [0.25]]
    assert m["ptsf_rate"] == [1.0, 1 / 2]


# ----------------------------------------------------------------------------- rollout_summary
def _rollout(R=3):
    t = _t()
    x = torch.zeros(R, N, 4, dtype=D)
    x[:, :, :2] = 0.5  # q = 0.5 on both joints, q_ref = 0: RMSE 0.5
    u = torch.zeros(R, STEPS, 2, dtype=D)
    u[1, 5, 0] = -3.0
    inf, failed, gv = _flags(R), _flags(R), _flags(R, 1)
    inf[0, 3] = inf[0, 4] = True  # run 0: two infeasible steps in window 1
    failed[1, 12] = True  # run 1: solver failure in window 2
    gv[2, 10, 0] = True  # run 2: gain violated at the start of window 2
    info = {"infeasible": inf, "qp_failed": failed, "gain_violated": gv}
    return Rollout(t, x, u, info)


def test_rollout_summary_certified_matches_ptsf_metrics():
    ro = _rollout()
    h = _ones(3)
    q_ref = torch.zeros(N, 2, dtype=D)
    s = rollout_summary(ro, h, q_ref, 2, _two_windows(), TOL)
    m = ptsf_metrics(h, ro.t, _two_windows(), TOL, checks=dict(ro.info))
    assert s["ptsf_rate_certified"] == m["ptsf_rate_certified"] == [2 / 3, 1 / 3]
    assert s["certified_removed"] == m["certified_removed"]
    assert s["certified_removed"] == [
        {"qp_infeasible": 1, "gain_condition": 0},
        {"qp_infeasible": 1, "gain_condition": 1},
    ]
    assert s["uncertified_runs"] == [[0], [1, 2]]
    assert s["ptsf_rate_strict"] == [1.0, 1.0]
    assert s["qp_infeasible_steps"] == 2 and s["qp_infeasible_runs"] == 1
    assert s["qp_failed_steps"] == 1
    assert s["gain_condition_violated_runs"] == 1
    assert s["tracking_rmse"] == pytest.approx(0.5, abs=1e-15)
    assert s["max_abs_u"] == 3.0
    assert s["phi_cap_active_fraction"] == 0.0
    assert s["faulted_runs"] == []


def test_rollout_summary_with_bound_ok_and_fault():
    ro = _rollout()
    ro.info["fault"] = torch.tensor([False, False, True])
    ro.info["fault_time"] = torch.tensor([math.nan, math.nan, 0.3], dtype=D)
    ro.faults.append(Fault(2, 0.3, "non-finite state 'x'"))
    ro.x[2] = 100.0  # frozen junk, excluded from the RMSE
    bound_ok = torch.ones(3, STEPS, dtype=torch.bool)
    bound_ok[1, 0] = False
    s = rollout_summary(ro, _ones(3), torch.zeros(N, 2, dtype=D), 2, _two_windows(), TOL, bound_ok)
    # window 1: run 0 infeasible, run 1 bound violated, run 2 faulted -> 0
    # window 2: run 0 ok, run 1 qp_failed, run 2 faulted -> 1/3
    assert s["ptsf_rate_certified"] == [0.0, 1 / 3]
    assert s["ptsf_rate_strict"] == [2 / 3, 2 / 3]
    assert s["certified_removed"] == [
        {"qp_infeasible": 1, "gain_condition": 0, "bound_violated": 1},
        {"qp_infeasible": 1, "gain_condition": 0, "bound_violated": 0},
    ]
    assert s["tracking_rmse"] == pytest.approx(0.5, abs=1e-15)
    assert s["faulted_runs"] == [{"run": 2, "time": 0.3, "what": "non-finite state 'x'"}]


# ----------------------------------------------------------------------------- hand-made PTSf
# Window [0.5, 1.5): start sample 5, end sample 15 (t0 + T), half-open samples 5..14, steps 5..14.
# Barrier histories that are not constant; each run is described by the case it exercises.
def _k():
    return torch.arange(N, dtype=D)


def _ptsf_histories():
    k = _k()
    h = torch.empty(8, N, dtype=D)
    h[0] = (k - 15) / 10  # unsafe at t0 (-1), reaches h = 0 exactly at t0 + T: Def 2 holds
    h[1] = (k - 16) / 10  # unsafe at t0, safe one step too late (h(t0 + T) = -0.1): fails
    h[2] = torch.where(k <= 14, (k - 14) / 10, 0.5)  # unsafe, safe at t = 1.4 (one step early),
    h[2, 15] = -0.25  # ... unsafe again at t0 + T: fails Def 2
    h[3] = (14.5 - k) / 10  # safe, h(1.4) = 0.05, h(t0 + T) = -0.05: strict ok (half-open),
    #                         tolerant fails (closed window)
    h[4] = (15 - k) / 20  # safe, h = 0 exactly at t0 + T (and < 0 only after the window)
    h[5] = 0.3  # h(t0) = -5e-4: tolerant initially safe; strict initially unsafe, Def 2 holds
    h[5, 5] = -5e-4
    h[6] = 0.3  # safe, interior dip -5e-4 at t = 0.9: tolerant ok, strict fails (Def 1)
    h[6, 9] = -5e-4
    h[7] = 0.5  # unsafe at t0, far deeper inside, safe at t0 + T: Def 2 looks at t0 + T only
    h[7, 5], h[7, 10], h[7, 15] = -0.2, -2.0, 0.1
    return h.unsqueeze(-1)


def _one_window(t0=0.5, T=1.0):
    return WindowSchedule([(t0, T)], 1.0)


def test_hand_computed_definitions_1_and_2_tolerant_and_strict():
    m = ptsf_metrics(_ptsf_histories(), _t(), _one_window(), TOL)
    # tolerant: runs 0, 4, 5, 6, 7 satisfied; 1, 2 fail Def 2, 3 fails Def 1 at t = 1.5
    assert m["ptsf_rate"] == [5 / 8]
    assert m["violation_rate_per_barrier"] == [[3 / 8]]
    # strict: runs 0, 3, 4, 5, 7 satisfied; 1, 2 fail Def 2, 6 fails Def 1 at t = 0.9
    assert m["ptsf_rate_strict"] == [5 / 8]
    assert m["strict_failed_runs"] == [[1, 2, 6]]
    assert m["ptsf_rate_certified"] == [5 / 8]  # no checks: certified = strict
    assert m["initially_safe_fraction"] == [4 / 8]  # runs 3, 4, 5, 6
    assert m["initially_safe_fraction_strict"] == [3 / 8]  # runs 3, 4, 6
    assert m["min_h_per_window"] == [[-2.0]]  # run 7 at t = 1.0
    assert m["min_h"] == [pytest.approx(-0.55, abs=1e-15)]  # run 3 at t = 2, after the window
    assert m["notes"] == [] and m["windows_described"] == ["[0.5, 1.5)"]


def test_hand_computed_certified_rate():
    """Strictly satisfied: runs 0, 3, 4, 5, 7. Checks (steps 5..14 belong to the window):"""
    R = 8
    inf, gv = _flags(R), _flags(R, 1)
    bound_ok = torch.ones(R, STEPS, dtype=torch.bool)
    inf[0, 5] = True  # first step of the window: removed
    inf[4, 14] = True  # last step of the window: removed
    inf[5, 15] = True  # step at t0 + T, after the window: kept
    inf[1, 7] = True  # run 1 already fails strict: not counted as removed
    gv[7, 5, 0] = True  # gain condition at the window start: removed
    gv[3, 6, 0] = True  # not the window's first step: kept
    bound_ok[4, 10] = False  # run 4 fails a second condition: removed once
    bound_ok[5, 4] = False  # before the window: kept
    checks = {"infeasible": inf, "gain_violated": gv, "bound_ok": bound_ok}
    m = ptsf_metrics(_ptsf_histories(), _t(), _one_window(), TOL, checks=checks)
    assert m["ptsf_rate_strict"] == [5 / 8]
    assert m["ptsf_rate_certified"] == [2 / 8]  # runs 3 and 5
    assert m["uncertified_runs"] == [[0, 4, 7]]
    assert m["certified_removed"] == [
        {"qp_infeasible": 2, "gain_condition": 1, "bound_violated": 1}
    ]
    assert m["ptsf_rate"] == [5 / 8]  # the tolerant rate ignores the checks


def test_definition_2_is_checked_exactly_at_t0_plus_T():
    """Moving the window by one step moves the Def 2 sample: window [0.4, 1.4) checks t = 1.4
    (run 0: -0.1 fails, run 2: 0 holds), window [0.6, 1.6) checks t = 1.6 (both hold, run 1 too)."""
    h = _ptsf_histories()[:3]
    assert ptsf_metrics(h, _t(), _one_window(0.5), TOL)["ptsf_rate_strict"] == [1 / 3]
    early = ptsf_metrics(h, _t(), _one_window(0.4), TOL)
    assert early["ptsf_rate_strict"] == [1 / 3] and early["strict_failed_runs"] == [[0, 1]]
    late = ptsf_metrics(h, _t(), _one_window(0.6), TOL)
    assert late["ptsf_rate_strict"] == [1.0] and late["ptsf_rate"] == [1.0]


def test_def2_worst_h_at_end_is_read_at_t0_plus_T():
    """rollout_summary's Definition 2 diagnostic: the strictly initially unsafe runs 0, 1, 2, 5, 7
    have h(t0 + T) = 0, -0.1, -0.25, 0.3, 0.1 -> worst -0.25; a cut window gives None."""
    h = _ptsf_histories()
    ro = Rollout(_t(), torch.zeros(8, N, 4, dtype=D), torch.zeros(8, STEPS, 2, dtype=D), {})
    sched = WindowSchedule([(0.5, 1.0), (1.5, 1.0)], 1.0)
    s = rollout_summary(ro, h, torch.zeros(N, 2, dtype=D), 2, sched, TOL)
    assert s["def2_worst_h_at_end"] == [-0.25, None]
    assert s["ptsf_rate_strict"][0] == 5 / 8


# ----------------------------------------------------------------------------- horizon (hand)
def _horizon_histories():
    k = _k()
    h = torch.empty(3, N, 1, dtype=D)
    h[0, :, 0] = (k - 17) / 10  # unsafe until t = 1.7, safe at the horizon t = 2 (h = 0.3)
    h[1] = 0.5  # always safe
    h[2] = 0.5  # safe, dips at the last simulated sample t = 2
    h[2, 20] = -0.5
    return h


@pytest.mark.parametrize(
    "t0, described, tolerant, strict, cut",
    [
        # [1.5, 2.5): run 0 unsafe at t0 with t0 + T beyond the horizon: not satisfied even though
        # h(2) >= 0; run 2 is initially safe and fails at t = 2 (closed and half-open)
        (1.5, "[1.5, 2.5) (cut by the horizon at t = 2)", 1 / 3, 1 / 3, True),
        # [1.1, 2.1): the end is one step past the horizon: the same
        (1.1, "[1.1, 2.1) (cut by the horizon at t = 2)", 1 / 3, 1 / 3, True),
        # [1, 2): the end is the horizon: run 0 satisfies Def 2 at t = 2; run 2 fails the closed
        # window, not the half-open one
        (1.0, "[1, 2)", 2 / 3, 1.0, False),
    ],
)
def test_window_end_beyond_the_horizon_is_not_checked_at_the_horizon(
    t0, described, tolerant, strict, cut
):
    m = ptsf_metrics(_horizon_histories(), _t(), _one_window(t0), TOL)
    assert m["windows_described"] == [described]
    assert m["ptsf_rate"] == [tolerant]
    assert m["ptsf_rate_strict"] == [strict]
    assert m["ptsf_rate_certified"] == [strict]
    assert m["initially_safe_fraction"] == [2 / 3]
    assert len(m["notes"]) == int(cut)
    if cut:
        assert "its 1 (tolerant) / 1 (strict) initially unsafe run(s)" in m["notes"][0]
    assert window_indices(_t(), t0, 1.0).end_reached is not cut


# ------------------------------------------------ the certified conjunction: model and between
def test_model_free_checks_name_their_failure():
    """d != 0 at one visited state of a model-free filter (``known_d_ok``) removes the run as
    ``dynamics_unknown``; a declared bound exceeded as ``declared_bound_violated``; an
    ``unchecked`` assumption removes the run in every window."""
    R = 3
    h = _ones(R)
    known = torch.ones(R, STEPS, dtype=torch.bool)
    known[0, 3] = False  # window 1
    known[2, 12] = False  # window 2
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks={"known_d_ok": known})
    assert m["ptsf_rate_certified"] == [2 / 3, 2 / 3]
    assert [r["dynamics_unknown"] for r in m["certified_removed"]] == [1, 1]
    assert m["uncertified_runs"] == [[0], [2]]
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks={"declared_bound_ok": known})
    assert [r["declared_bound_violated"] for r in m["certified_removed"]] == [1, 1]
    unchecked = {"no_safety_filter": torch.tensor([True, False, True])}
    m = ptsf_metrics(h, _t(), _two_windows(), TOL, checks={"unchecked": unchecked})
    assert m["ptsf_rate_certified"] == [1 / 3, 1 / 3]
    assert [r["no_safety_filter"] for r in m["certified_removed"]] == [2, 2]


def test_between_samples_dip_removes_run_from_certified():
    """A run whose h dips below 0 only between two samples (its fine-grid record, a 10x finer
    grid) is strictly safe on the samples but not certified: ``between_samples`` 1 in that
    window; an initially unsafe run's dips inside the window do not matter (Definition 2)."""
    from ptsf_torch.sim.metrics import summarise_windows, window_reduction, with_between_samples

    R, s = 3, 10
    h = _ones(R)
    h[2, 0] = -0.5  # initially unsafe, safe from t = 0.1 on
    fine_t = torch.linspace(0, 2, STEPS * s + 1, dtype=D)
    fine = torch.ones(R, fine_t.numel(), 1, dtype=D)
    fine[:, ::s] = h  # the samples themselves
    fine[0, 13 * s + 4] = -1e-6  # run 0: dip between t = 1.3 and 1.4 (window 2)
    fine[2, 3] = -0.2  # run 2: between t = 0 and 0.1, while initially unsafe
    sched = _two_windows()
    red = window_reduction(h, _t(), sched, TOL)
    fine_red = window_reduction(fine, fine_t, sched, TOL)
    m = summarise_windows(with_between_samples(red, fine_red), _t(), sched)
    assert m["ptsf_rate_strict"] == [1.0, 1.0]
    assert [r["between_samples"] for r in m["certified_removed"]] == [0, 1]
    assert m["ptsf_rate_certified"] == [1.0, 2 / 3]
    assert m["uncertified_runs"] == [[], [0]]
