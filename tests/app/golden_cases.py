"""The small configs whose metrics must not change across refactors (issue 16): one case per
experiment config (a sweep contributes one of its points), CI-sized. ``python
tests/app/golden_cases.py`` (re)writes ``tests/data/golden/<case>.json`` from the current code: run
it only when a change is *meant* to alter results, and say why in the commit."""

from __future__ import annotations

import json
import sys
from pathlib import Path

GOLDEN_DIR = Path(__file__).resolve().parents[1] / "data" / "golden"

#: shared by every case: two runs, a small GP and check grid, no figures, quiet
_SMALL = [
    "runs=2",
    "output.figures=false",
    "output.save_arrays=false",
    "progress=false",
    "bound.test_points=50",
    "bound.check_resolution=41",
]
#: the two-link family covers both windows (the switch at t = 1 s) in 1.05 s
_TWO_LINK = ["sim.horizon=1.05", "data.num_points=100", *_SMALL]

#: case -> (overrides, slow?)
CASES: dict[str, tuple[list[str], bool]] = {
    "two_link": (["+experiment=two_link", *_TWO_LINK], False),
    "two_link_paper_literal": (["+experiment=two_link_paper_literal", *_TWO_LINK], False),
    "ablation_controllers": (["+experiment=ablation_controllers", "seed=1", *_TWO_LINK], False),
    "sensitivity_alpha": (["+experiment=sensitivity_alpha", "safety.alpha=100", *_TWO_LINK], False),
    "sensitivity_data": (["+experiment=sensitivity_data", *_TWO_LINK, "data.num_points=49"], False),
    "sensitivity_delta": (["+experiment=sensitivity_delta", "bound.delta=0.1", *_TWO_LINK], False),
    "sensitivity_kernel": (
        ["+experiment=sensitivity_kernel", "kernel=matern52", *_TWO_LINK],
        False,
    ),
    "sensitivity_noise": (
        ["+experiment=sensitivity_noise", "data.noise_std=0.1", *_TWO_LINK],
        False,
    ),
    "sensitivity_tpre": (
        ["+experiment=sensitivity_tpre", "safety.windows=[[0.0,0.5],[0.5,3.0]]", *_TWO_LINK],
        False,
    ),
    "integrator3": (
        ["+experiment=integrator3", "sim.horizon=0.3", "data.num_points=100", *_SMALL],
        False,
    ),
    "planar3": (["+experiment=planar3", "sim.horizon=0.02", "data.num_points=27", *_SMALL], False),
    "iiwa7": (["+experiment=iiwa7", "sim.horizon=0.02", *_SMALL], False),
    "panda": (["+experiment=panda", "sim.horizon=0.02", *_SMALL], False),
}

#: the result sections compared (config echo, provenance, timings and memory are not results)
RESULT_KEYS = ("controllers", "gp", "windows", "windows_described", "barrier_names", "tol", "runs")


def results(metrics: dict) -> dict:
    """The part of a metrics.json that a refactor must leave unchanged."""
    return {key: metrics[key] for key in RESULT_KEYS if key in metrics}


def compute(case: str, out_dir: Path) -> dict:
    """Run ``case`` through ``python -m ptsf_torch.train``'s code path into ``out_dir``."""
    import torch
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.config import config_dir
    from ptsf_torch.app.train import run

    torch.set_num_threads(1)
    overrides, _ = CASES[case]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    return results(run(cfg, out_dir))


if __name__ == "__main__":
    import tempfile

    GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
    for case in sys.argv[1:] or CASES:
        with tempfile.TemporaryDirectory() as tmp:
            res = compute(case, Path(tmp))
        (GOLDEN_DIR / f"{case}.json").write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")
        print(case, "written")
