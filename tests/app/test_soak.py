"""Soak test (issue 9): 1,000 Monte Carlo runs of the two-link experiment through the Hydra entry
point, in chunks (``sim.batch_size=250``, ``sim.on_fault=isolate``), with bounded memory and
every infeasible step and fault reported. Minutes: ``pytest -m slow tests/test_soak.py``.

``PTSF_SOAK_RUNS`` / ``PTSF_SOAK_HORIZON`` / ``PTSF_SOAK_BATCH`` shrink it for a sanity check of
the test itself (the memory limit then is the same 4 GiB, trivially met).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys

import numpy as np
import pytest

from ptsf_torch.app.runs import load_arrays

RUNS = int(os.environ.get("PTSF_SOAK_RUNS", 1000))
HORIZON = os.environ.get("PTSF_SOAK_HORIZON", "3.0")
BATCH = os.environ.get("PTSF_SOAK_BATCH", "250")
PEAK_RSS_LIMIT_GIB = 4.0


@pytest.mark.slow
def test_soak_monte_carlo_bounded_memory_and_every_infeasible_step_reported(tmp_path):
    out = tmp_path / "soak"
    cmd = [
        sys.executable,
        "-m",
        "ptsf_torch.app.train",
        "+experiment=two_link",
        f"runs={RUNS}",
        f"sim.horizon={HORIZON}",
        f"sim.batch_size={BATCH}",
        "sim.on_fault=isolate",
        "output.figures=false",
        "progress=false",
        "skip_finished=false",
        f"hydra.run.dir={out}",
    ]
    # a child process: its peak RSS is its own (not this test session's), via resource
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3 * 3600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    child_peak_gib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KiB on Linux
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["peak_rss_gib"] < PEAK_RSS_LIMIT_GIB, metrics["peak_rss_gib"]
    assert child_peak_gib < PEAK_RSS_LIMIT_GIB, child_peak_gib
    assert metrics["runs"] == RUNS and not (out / "error.json").exists()

    arrays = load_arrays(out / "rollouts.npz")
    steps = round(float(HORIZON) / 1e-3)
    for name, c in metrics["controllers"].items():
        assert arrays[f"{name}/x"].shape == (RUNS, steps + 1, 4)
        assert np.isfinite(arrays[f"{name}/x"]).all() and np.isfinite(arrays[f"{name}/u"]).all()
        # no infeasible step left unreported: the metric is the count of flagged steps
        flagged = arrays[f"{name}/infeasible"] if f"{name}/infeasible" in arrays else None
        n_flagged = 0 if flagged is None else int(flagged.sum())
        assert c["qp_infeasible_steps"] == n_flagged, name
        assert c["qp_infeasible_runs"] == (0 if flagged is None else int(flagged.any(1).sum()))
        if flagged is not None:  # a step that used the slack (violated a constraint) is flagged
            assert (arrays[f"{name}/slack"][~flagged] == 0).all(), name
        # every fault (a run frozen on a non-finite input or state) is listed with its time
        fault = arrays[f"{name}/fault"]
        listed = sorted(f["run"] for f in c["faulted_runs"])
        assert listed == np.flatnonzero(fault).tolist(), name
        times = {f["run"]: f["time"] for f in c["faulted_runs"]}
        assert all(times[r] == arrays[f"{name}/fault_time"][r] for r in listed)
        failed = f"{name}/qp_failed"
        if failed in arrays:
            assert c["qp_failed_steps"] == int(arrays[failed].sum())
