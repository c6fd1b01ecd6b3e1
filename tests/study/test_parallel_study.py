"""A study simulated by forked worker processes (sim.workers, core.parallel): the same metrics,
arrays and figures as in one process, bit for bit; a worker's fault stops the study."""

import json
import multiprocessing

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from ptsf_torch.app import train
from ptsf_torch.app.config import config_dir
from ptsf_torch.core.exceptions import SimulationError


def _run(tmp_path, workers: int, figures: bool = True):
    overrides = [
        "+experiment=two_link",
        "runs=3",
        "sim.horizon=1.05",
        "bound.test_points=50",
        "bound.check_resolution=41",
        "data.num_points=100",
        "progress=false",
        f"output.figures={str(figures).lower()}",
        "output.formats=[png]",
        f"sim.workers={workers}",
    ]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    out = tmp_path / f"w{workers}"
    train.run(cfg, out)
    return out


def _strip(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in ("timings_s", "peak_rss_gib")}


def test_a_study_in_worker_processes_equals_one_process_bit_for_bit(tmp_path):
    """Four controllers in two forked workers (rollouts and between-samples re-checks there, the
    figures drawn by two workers while rollouts.npz is written) against one process: metrics,
    every array of rollouts.npz and every PNG byte for byte."""
    one, two = _run(tmp_path, 1), _run(tmp_path, 2)
    m1 = json.loads((one / "metrics.json").read_text())
    m2 = json.loads((two / "metrics.json").read_text())
    assert _strip(m1) == _strip(m2)
    assert m2["figures"] == m1["figures"] and m1["figures"]
    assert m1["controllers"]["ptsgpc"]["between_samples"] is not None
    a1, a2 = np.load(one / "rollouts.npz"), np.load(two / "rollouts.npz")
    assert sorted(a1.files) == sorted(a2.files)
    for key in a1.files:
        assert np.array_equal(a1[key], a2[key], equal_nan=a1[key].dtype.kind == "f"), key
    for name in m1["figures"]:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
    timings = m2["timings_s"]
    assert timings["simulation_wall"] > 0 and timings["between_samples"] > 0
    assert not multiprocessing.active_children()


def test_a_fault_in_a_worker_stops_the_study_with_the_simulation_error():
    """sim.on_fault=raise: a run turning non-finite inside a worker's rollout raises the same
    SimulationError (run, time, quantity) from run_controllers, and no worker is left."""
    import dataclasses
    import math

    from ptsf_torch.app.compose import build_setup
    from ptsf_torch.study.experiment import run_controllers

    overrides = [
        "+experiment=two_link",
        "runs=2",
        "sim.horizon=0.05",
        "progress=false",
        "sim.fused_step=false",
        "controllers.ptsgpc=null",
        "controllers.nominal=null",
    ]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        setup, specs = build_setup(compose(config_name="config", overrides=overrides))
    d_true, calls = setup.d_true, {"n": 0}

    def faulty(x):  # run 1's d turns NaN from the 11th step on (4 RK4 evaluations per step)
        d = d_true(x)
        calls["n"] += 1
        if calls["n"] > 40:
            d = d.clone()
            d[1] = math.nan
        return d

    setup = dataclasses.replace(setup, d_true=faulty, workers=2)
    assert sorted(specs) == ["oracle", "ptsc"]
    with pytest.raises(SimulationError, match="run 1"):
        run_controllers(setup, specs)
    assert not multiprocessing.active_children()
