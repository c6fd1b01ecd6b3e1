"""Every experiment config's results are unchanged by refactors (issue 16): each case of
golden_cases.py (one per config in conf/experiment, CI-sized) is run through ``train.run`` and its
metrics (controllers, GP report, windows) are compared with the stored run in
tests/data/golden. Integers, strings and booleans must be equal; floats to 1e-9 relative (the
stored files were bit-identical across re-runs; the tolerance leaves room for round-off from a
different BLAS, not for a changed method)."""

from __future__ import annotations

import json
import math

import pytest
from golden_cases import CASES, GOLDEN_DIR, compute

RTOL, ATOL = 1e-9, 1e-12


def _diff(a, b, path="") -> list[str]:
    """Where ``a`` (new) and ``b`` (stored) differ, as 'path: new != stored' lines."""
    if isinstance(b, dict):
        if not isinstance(a, dict) or a.keys() != b.keys():
            keys = set(a) ^ set(b) if isinstance(a, dict) else "type"
            return [f"{path}: keys differ ({keys})"]
        return [d for k in b for d in _diff(a[k], b[k], f"{path}.{k}")]
    if isinstance(b, list):
        if not isinstance(a, list) or len(a) != len(b):
            return [f"{path}: {a!r:.80} != {b!r:.80}"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _diff(x, y, f"{path}[{i}]")
        ]
    if isinstance(b, float) and isinstance(a, int | float) and not isinstance(a, bool):
        if math.isnan(b) and math.isnan(a):
            return []
        return [] if math.isclose(a, b, rel_tol=RTOL, abs_tol=ATOL) else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b and type(a) is type(b) else [f"{path}: {a!r:.80} != {b!r:.80}"]


def test_diff_finds_changes():
    stored = {"a": [1.0, 2, "x"], "b": {"c": True}}
    assert _diff(json.loads(json.dumps(stored)), stored) == []
    assert _diff({"a": [1.0 + 1e-6, 2, "x"], "b": {"c": True}}, stored) == [
        ".a[0]: 1.000001 != 1.0"
    ]
    assert _diff({"a": [1.0, 3, "x"], "b": {"c": True}}, stored) == [".a[1]: 3 != 2"]
    assert _diff({"a": [1.0, 2, "x"], "b": {"c": 1}}, stored) == [".b.c: 1 != True"]
    assert len(_diff({"a": [1.0, 2, "x"]}, stored)) == 1


@pytest.mark.parametrize(
    "case",
    [pytest.param(c, marks=pytest.mark.slow) if slow else c for c, (_, slow) in CASES.items()],
)
def test_metrics_unchanged(case, tmp_path):
    stored = json.loads((GOLDEN_DIR / f"{case}.json").read_text())
    new = json.loads(json.dumps(compute(case, tmp_path)))
    differences = _diff(new, stored)
    assert not differences, f"{case}: {len(differences)} change(s), e.g. " + "; ".join(
        differences[:5]
    )
