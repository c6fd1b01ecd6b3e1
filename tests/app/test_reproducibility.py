"""Reproducibility (issue 9): same config and seed -> bit-identical metrics and arrays on CPU,
whether the runs are simulated in one batch or in chunks (``sim.batch_size``); run metadata."""

from __future__ import annotations

import json
from importlib import metadata

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.runs import load_arrays
from ptsf_torch.app.train import run
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
from ptsf_torch.learning import InputMap, MultiOutputGP, make_dataset, paper_box
from ptsf_torch.study.experiment import run_controllers

TINY = [
    "+experiment=two_link",
    "runs=3",
    "sim.horizon=0.05",
    "output.figures=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
]
#: metrics that legitimately differ between identical runs (wall-clock, memory, paths)
VOLATILE = ("timings_s", "peak_rss_gib", "platform")


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=TINY + list(overrides))


def _stable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in VOLATILE}


def _assert_same_arrays(dir_a, dir_b):
    a, b = load_arrays(dir_a / "rollouts.npz"), load_arrays(dir_b / "rollouts.npz")
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        same = np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f")
        assert same, f"{key}: max |diff| {np.nanmax(np.abs(a[key] - b[key]))}"


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline")
    run(_cfg(), out)
    return out


def test_same_config_and_seed_are_bit_identical(baseline, tmp_path):
    run(_cfg(), tmp_path)
    a = json.loads((baseline / "metrics.json").read_text())
    b = json.loads((tmp_path / "metrics.json").read_text())
    assert _stable(a) == _stable(b)
    _assert_same_arrays(baseline, tmp_path)


@pytest.mark.parametrize("batch_size", [1, 2])
def test_chunked_simulation_is_bit_identical_to_one_batch(baseline, tmp_path, batch_size):
    """runs=3: batch_size 1 (three chunks) and 2 (chunks of 2 and 1) against one batch of 3."""
    run(_cfg(f"sim.batch_size={batch_size}"), tmp_path)
    a = json.loads((baseline / "metrics.json").read_text())
    b = json.loads((tmp_path / "metrics.json").read_text())
    assert _stable(a) == _stable(b)
    _assert_same_arrays(baseline, tmp_path)


def test_chunked_simulation_dense_gp_path_bit_identical():
    """The dense shared-factor GP posterior (matern52 on a grid) chunked as well; only the
    filter with the GP model is simulated (the other controllers need no GP)."""
    cfg = _cfg("kernel=matern52", "runs=3")
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    specs = {"ptsgpc": specs["ptsgpc"]}
    one = run_controllers(setup, specs)["ptsgpc"]
    setup.batch_size = 2
    chunked = run_controllers(setup, specs)["ptsgpc"]
    assert torch.equal(one.x, chunked.x) and torch.equal(one.u, chunked.u)
    assert one.info.keys() == chunked.info.keys()
    for key, value in one.info.items():
        assert torch.equal(value, chunked.info[key]), key


@pytest.mark.parametrize(
    "kernel, sampling, variance_mode, structure",
    [
        ("rbf", "grid", "exact", "auto"),  # Kronecker posterior
        ("rbf", "grid", "exact", "dense"),  # one shared Cholesky factor
        ("rbf", "grid", "cached", "dense"),  # shared factor, cached inverse
        ("matern52", "grid", "exact", "auto"),
        ("rq", "uniform", "exact", "auto"),  # a factor per run
        ("rbf", "uniform", "cached", "auto"),
    ],
)
def test_gp_subset_posterior_is_bit_identical(kernel, sampling, variance_mode, structure):
    """MultiOutputGP.subset(index).posterior(x[index]) == posterior(x)[index] exactly, on
    every posterior code path (each run's arithmetic is independent of the batch)."""
    D = torch.float64
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    R = 7
    d = unc.with_offset(sample_offsets(R, 2, 15.0, torch.Generator().manual_seed(0)))
    gen = torch.Generator().manual_seed(1)
    data = make_dataset(d, R, InputMap("x1", 2, 4), paper_box(), 144, sampling, generator=gen)
    gp = MultiOutputGP(data, kernel=kernel, variance_mode=variance_mode, structure=structure)
    x = torch.randn(R, 3, 2, dtype=D, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        mean, var = gp.posterior(x)
        for idx in ([0], [6], [0, 1], [3, 4, 5], [1, 2, 3, 4, 5, 6]):
            index = torch.tensor(idx)
            m_s, v_s = gp.subset(index).posterior(x[index])
            assert torch.equal(m_s, mean[index]) and torch.equal(v_s, var[index]), idx


def test_gp_subset_keeps_fitted_per_run_hyperparameters():
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    d = unc.with_offset(sample_offsets(3, 2, 15.0, torch.Generator().manual_seed(0)))
    data = make_dataset(d, 3, InputMap("x1", 2, 4), paper_box(), 49)
    gp = MultiOutputGP(data, learn_noise=True)
    gp.fit(3, 0.1, progress=False)
    sub = gp.subset(torch.tensor([2, 0]))
    assert torch.equal(sub.lengthscale, gp.lengthscale[[2, 0]])
    assert torch.equal(sub.noise, gp.noise[[2, 0]])
    x = torch.zeros(3, 1, 2, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(sub.posterior(x[[2, 0]])[1], gp.posterior(x)[1][[2, 0]])


def test_metrics_record_library_versions(baseline):
    meta = json.loads((baseline / "metrics.json").read_text())
    libs = meta["libraries"]
    for name in (
        "gpytorch",
        "linear_operator",
        "cvxpy",
        "cvxpylayers",
        "moreau",
        "pytorch_kinematics",
        "hydra-core",
        "numpy",
    ):
        assert libs[name] == metadata.version(name), name
    assert meta["torch"] == torch.__version__ and meta["dtype"] == "float64"
    assert meta["device"] == "cpu" and "version" in meta and "git_revision" in meta
