"""Every experiment config's results are unchanged by refactors: each case of golden_cases.py (one
per config in conf/experiment, CI-sized) is run through ``train.run`` and its metrics
(controllers, GP report, windows) are compared with the stored run in tests/data/golden.

What "unchanged" means on another CPU (docs/reproducibility.md): torch picks ATen's vector
kernels and MKL's code path from the CPU at run time, so the same code gives results that differ
in the last bits between machines. Most results carry such a difference through unchanged (a few
ulps: 1e-9 relative is ample). A few are chaotic in round-off: where a window starts on the
boundary (h(t0) ~ 1e-16), Theorem 1's gain c ~ 1/h(t0) turns a last-bit difference into
milliseconds of cap activation (``cap_active_from_s``: 43 vs 48 ms measured,
``phi_cap_active_fraction``), and a closed loop at its phi cap amplifies it along the trajectory
(PTSC's window-2 ``min_h`` in ablation_controllers: 9.8e-8 absolute, 9e-6 relative). Their tolerance is
measured, not guessed: ``python tests/app/golden_cases.py --spread`` recomputes every case under
four CPU code paths (golden_cases.VARIANTS) and writes, per leaf that moved, the largest change
seen against the stored file (tests/data/golden/spread.json; the stored files came from another
CPU, so that is a fifth code path). A leaf is compared with

    |new - stored| <= max(RTOL * |stored|, ATOL, SPREAD_FACTOR * measured change)

Booleans, strings and None must be equal, and the rates (RATE_KEYS: tolerant / strict /
certified rates, coverages, initially safe fractions, violation rates) exactly equal whatever the
spread: a rate that moves with the CPU would be a defect to fix, not a tolerance to widen
(test_no_rate_moved_across_cpus)."""

from __future__ import annotations

import json
import math
import re

import pytest
from golden_cases import CASES, GOLDEN_DIR, SPREAD_FILE, _leaves, compute

#: round-off of an ordinary BLAS change: apart from the chaotic leaves below, no leaf of magnitude
#: above 1e-3 moved by more than 3.9e-10 relative across the measured code paths, and none below it
#: by more than 1e-12 (spread.json, AMD EPYC against the stored Intel run)
RTOL, ATOL = 1e-9, 1e-12

#: headroom over the largest change seen across the 5 measured code paths, for CPUs not sampled
SPREAD_FACTOR = 10.0

#: result keys that are rates of runs or points: compared exactly (a k / R value either is the
#: same or a run's verdict changed)
RATE_KEYS = re.compile(
    r"\.(ptsf_rate\w*|initially_safe_fraction\w*|violation_rate_per_barrier|"
    r"uniform_coverage\w*|pointwise_coverage\w*|trajectory_\w*coverage\w*|required_coverage)"
    r"(\[|\.|$)"
)


def _spread() -> dict[str, dict[str, float]]:
    """case -> {leaf path: largest measured change} (numbers only)."""
    moved = json.loads(SPREAD_FILE.read_text())["moved"]
    return {
        case: {p: e["max_abs_change"] for p, e in leaves.items() if "max_abs_change" in e}
        for case, leaves in moved.items()
    }


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _diff(new: dict, stored: dict, spread: dict[str, float] | None = None) -> list[str]:
    """Where ``new`` and ``stored`` differ beyond the tolerance above, as 'path: new != stored'
    lines (a key present in one only is a difference)."""
    spread = spread or {}
    a, b = _leaves(new), _leaves(stored)
    out = [f"{p}: missing in the new results" for p in b.keys() - a.keys()]
    out += [f"{p}: not in the stored results" for p in a.keys() - b.keys()]
    for path in sorted(a.keys() & b.keys()):
        x, y = a[path], b[path]
        if _number(x) and _number(y) and type(x) is type(y) or isinstance(y, float) and _number(x):
            if isinstance(x, float) and math.isnan(x) and isinstance(y, float) and math.isnan(y):
                continue
            if RATE_KEYS.search(path):
                ok = x == y
            else:
                tol = max(RTOL * abs(y), ATOL, SPREAD_FACTOR * spread.get(path, 0.0))
                ok = abs(x - y) <= tol
        else:
            ok = x == y and type(x) is type(y)
        if not ok:
            out.append(f"{path}: {x!r:.80} != {y!r:.80}")
    return out


def test_diff_finds_changes():
    stored = {"a": [1.0, 2, "x"], "b": {"c": True}, "ptsf_rate": [0.5]}
    assert _diff(json.loads(json.dumps(stored)), stored) == []
    assert _diff({**stored, "a": [1.0 + 1e-6, 2, "x"]}, stored) == [".a[0]: 1.000001 != 1.0"]
    assert _diff({**stored, "a": [1.0, 3, "x"]}, stored) == [".a[1]: 3 != 2"]
    assert _diff({**stored, "b": {"c": 1}}, stored) == [".b.c: 1 != True"]
    assert len(_diff({"a": [1.0, 2, "x"], "ptsf_rate": [0.5]}, stored)) == 1
    # a measured spread widens that leaf only, by SPREAD_FACTOR
    assert _diff({**stored, "a": [1.004, 2, "x"]}, stored, {".a[0]": 1e-3}) == []
    assert _diff({**stored, "a": [1.02, 2, "x"]}, stored, {".a[0]": 1e-3}) != []
    assert _diff({**stored, "a": [1.0, 3, "x"]}, stored, {".a[1]": 1.0}) == []
    assert _diff({**stored, "a": [1.004, 2.0004, "x"]}, stored, {".a[0]": 1e-3}) != []
    # rates are exact whatever the spread; None / str / bool exact
    assert _diff({**stored, "ptsf_rate": [0.5 + 1e-12]}, stored, {".ptsf_rate[0]": 1.0}) != []
    assert _diff({**stored, "a": [None, 2, "x"]}, stored, {".a[0]": 1.0}) != []


def test_spread_file_matches_the_cases():
    """spread.json was measured for every case, and every leaf it names exists in the stored file
    (re-run ``golden_cases.py --spread`` after rewriting a golden file)."""
    report = json.loads(SPREAD_FILE.read_text())
    assert sorted(report["cases"]) == sorted(CASES)
    assert len(report["variants"]) >= 4
    for case, leaves in report["moved"].items():
        stored = _leaves(json.loads((GOLDEN_DIR / f"{case}.json").read_text()))
        assert leaves.keys() <= stored.keys(), f"{case}: spread.json names leaves not stored"
        for path, entry in leaves.items():
            assert entry["stored"] == stored[path], f"{case}{path}: spread.json is stale"


def test_no_rate_moved_across_cpus():
    """No rate, count of runs that satisfied a definition, or flag changed under any measured
    CPU code path (those are compared exactly: a CPU must not change a verdict)."""
    moved = json.loads(SPREAD_FILE.read_text())["moved"]
    verdicts = [
        f"{case}{path}"
        for case, leaves in moved.items()
        for path, entry in leaves.items()
        if RATE_KEYS.search(path) or isinstance(entry["stored"], bool | str)
    ]
    assert not verdicts, f"rates or flags moved with the CPU: {verdicts[:5]}"


@pytest.mark.parametrize(
    "case",
    [pytest.param(c, marks=pytest.mark.slow) if slow else c for c, (_, slow) in CASES.items()],
)
def test_metrics_unchanged(case, tmp_path):
    stored = json.loads((GOLDEN_DIR / f"{case}.json").read_text())
    new = json.loads(json.dumps(compute(case, tmp_path)))
    differences = _diff(new, stored, _spread().get(case))
    assert not differences, f"{case}: {len(differences)} change(s), e.g. " + "; ".join(
        differences[:5]
    )
