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


#: CPU code paths under which ``--spread`` re-computes every case: ATen's kernel dispatch and
#: MKL's code path are chosen at run time from the CPU, so each variant stands in for another
#: machine (an AMD vs an Intel CPU, AVX-512 vs AVX2 vs none). ``native`` is this machine's own.
VARIANTS: dict[str, dict[str, str]] = {
    "native": {},
    "aten-default": {"ATEN_CPU_CAPABILITY": "default"},
    "mkl-compatible": {"MKL_CBWR": "COMPATIBLE"},
    "aten-default+mkl-compatible": {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"},
}

#: where ``--spread`` writes the measured sensitivity (read by test_golden_metrics)
SPREAD_FILE = GOLDEN_DIR / "spread.json"


def _leaves(tree, path: str = "") -> dict[str, object]:
    """Every scalar of a results tree by its dotted path (``.a.b[0]``)."""
    if isinstance(tree, dict):
        return {p: v for k, sub in tree.items() for p, v in _leaves(sub, f"{path}.{k}").items()}
    if isinstance(tree, list):
        return {p: v for i, sub in enumerate(tree) for p, v in _leaves(sub, f"{path}[{i}]").items()}
    return {path: tree}


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _dump(cases: list[str], out: Path) -> None:
    """Compute ``cases`` in this process (its environment picks the CPU code path) into ``out``."""
    import tempfile

    results_by_case = {}
    for case in cases:
        with tempfile.TemporaryDirectory() as tmp:
            results_by_case[case] = json.loads(json.dumps(compute(case, Path(tmp))))
        print(case, "computed", flush=True)
    out.write_text(json.dumps(results_by_case))


def _spread(cases: list[str]) -> dict:
    """Every case under every VARIANTS entry (one subprocess each, since the variables act at
    import), compared leaf by leaf with the stored golden file: for each leaf that moved, the
    largest change over the variants (numbers: absolute; anything else: the values seen)."""
    import os
    import subprocess
    import tempfile

    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, env in VARIANTS.items():
            out = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, __file__, "--dump", str(out), *cases]
            subprocess.run(cmd, check=True, env={**os.environ, **env})
            runs[name] = json.loads(out.read_text())
    return _compare(runs, cases)


def _compare(runs: dict[str, dict], cases: list[str]) -> dict:
    """The spread report of ``runs`` (variant -> case -> results) against the stored files."""
    import platform

    moved: dict[str, dict] = {}
    for case in cases:
        stored = _leaves(json.loads((GOLDEN_DIR / f"{case}.json").read_text()))
        for name, by_case in runs.items():
            for path, value in _leaves(by_case[case]).items():
                ref = stored.get(path)
                if value == ref or (value != value and ref != ref):  # equal, or both NaN
                    continue
                entry = moved.setdefault(case, {}).setdefault(path, {"stored": ref, "seen": {}})
                entry["seen"][name] = value
                if _is_number(value) and _is_number(ref):
                    change = abs(value - ref)
                    entry["max_abs_change"] = max(entry.get("max_abs_change", 0.0), change)
    return {
        "machine": platform.processor() or platform.machine(),
        "cpu": _cpu_model(),
        "variants": VARIANTS,
        "cases": sorted(cases),
        "moved": moved,
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"


if __name__ == "__main__":
    import tempfile

    args = sys.argv[1:]
    if args[:1] == ["--dump"]:
        _dump(args[2:] or list(CASES), Path(args[1]))
    elif args[:1] == ["--spread"]:
        report = _spread(args[1:] or list(CASES))
        SPREAD_FILE.write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
        print(f"{SPREAD_FILE} written ({sum(map(len, report['moved'].values()))} leaves moved)")
    else:
        GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
        for case in args or CASES:
            with tempfile.TemporaryDirectory() as tmp:
                res = compute(case, Path(tmp))
            text = json.dumps(res, indent=1, sort_keys=True) + "\n"
            (GOLDEN_DIR / f"{case}.json").write_text(text)
            print(case, "written")
