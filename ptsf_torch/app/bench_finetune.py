"""Benchmark item 8: the default fine-tuning run, timed end to end in a child
process (``python -m ptsf_torch.train +experiment=two_link_finetune``), against its
target (``bench.finetune.target_s``, 120 s on the 2-core development machine).

What makes it fast (ptsf_torch.study.finetune, finetune_run): every set of runs is one batch (the
held-out evaluation simulates the oracle and all GPs together, stack_runs); the gradient flows
over the 0.3 s loss window only, from cached window-start states, in truncated pieces; the QP's
gradient is the polish path's (the implicit-function derivative of the identified active set,
no interior-point backward); sparse data (64 points) make every posterior and factorisation
small.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from omegaconf import DictConfig

__all__ = ["finetune_item"]


def train_child(overrides: list[str], result: str) -> tuple[dict | None, float, str | None]:
    """``python -m ptsf_torch.train <overrides>`` in a temporary run folder: (its ``result``
    JSON file, wall seconds, None) or (None, wall, the end of stderr) when it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "ptsf_torch.train", *overrides, f"hydra.run.dir={tmp}"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            return None, wall, proc.stderr[-2000:]
        return json.loads((Path(tmp) / result).read_text()), wall, None


def finetune_item(b: DictConfig, quick: bool, targets: list[dict]) -> dict | None:
    """Run the item if ``bench.finetune.enabled``; appends its row to ``targets``."""
    if not b.enabled:
        return None
    if quick:  # a ~1 min child process even on tiny sets (its first window is simulated)
        targets.append(
            {
                "item": "fine-tuning run wall (default two_link_finetune)",
                "measured": "not measured (quick mode)",
                "target": f"<= {float(b.target_s):g} s",
                "met": None,
            }
        )
        return {"skipped": "quick mode; finetune_item(b, quick=False, ...) or the full bench"}
    res, wall, error = train_child(list(b.overrides), "finetune.json")
    out = {"error": error, "wall_s": wall} if error else _summary(res, wall)
    met = "error" not in out and wall <= float(b.target_s)
    targets.append(
        {
            "item": "fine-tuning run wall (default two_link_finetune)",
            "measured": f"{wall:,.1f} s"
            + ("" if met else f" ({wall / float(b.target_s):.2f}x off)"),
            "target": f"<= {float(b.target_s):g} s",
            "met": bool(met),
        }
    )
    return out


def _summary(res: dict, wall: float) -> dict:
    h = res["held_out"]
    return {
        "wall_s": wall,
        "wall_s_inside": res["wall_s"],
        "cpu_s_inside": res.get("cpu_s"),
        "phases_s": res.get("timings_s", {}),
        "runs": {
            "train": res["train"]["runs"],
            "held_out": h["runs"],
            "calibration": res["calibration"]["runs"],
        },
        "epochs": len(res["excess_per_epoch"]["train"]),
        "excess_before": h["before"]["excess_over_oracle"],
        "excess_after": h["after"]["excess_over_oracle"],
        "peak_rss_gib": res.get("peak_rss_gib"),
    }
