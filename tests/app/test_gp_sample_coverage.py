"""uncertainty=gp_sample (experiment two_link_gp_sample): d drawn per run from the GP prior the
GP uses (fixed hyperparameters, prior mean fixed at the family's c), the one setting in which
Lemma 1's hypothesis holds: the uniform coverage is then a Monte Carlo estimate of Lemma 1's
probability and must be >= 1 - m delta."""

import pytest

from ptsf_torch.app.train import run

GP_ONLY = [
    "+experiment=two_link_gp_sample",
    "sim.horizon=0.002",
    "controllers.nominal=null",
    "controllers.ptsc=null",
    "controllers.oracle=null",
    "output.figures=false",
    "output.save_arrays=false",
    "progress=false",
]


def _coverage(compose_cfg, tmp_path, runs):
    cfg = compose_cfg(GP_ONLY + [f"runs={runs}"])
    family = cfg.uncertainty.model
    assert (family.lengthscale, family.signal_std) == (
        cfg.kernel.lengthscale,
        cfg.kernel.signal_std,
    )
    assert cfg.gp.optimize is False and cfg.gp.mean.estimate == "fixed"
    assert list(cfg.gp.mean.value) == list(family.constant)
    gp = run(cfg, tmp_path)["gp"]
    return gp, 1 - 2 * cfg.bound.delta


def test_gp_sample_coverage_is_at_least_one_minus_m_delta(compose_cfg, tmp_path):
    gp, required = _coverage(compose_cfg, tmp_path, runs=10)
    assert required == pytest.approx(0.98)
    assert gp["uniform_coverage"] >= required and gp["uniform_coverage_ok"]
    assert gp["worst_ratio"]["value"] < 1.0
    assert gp["prior_mean"]["estimate"] == "fixed"
    assert min(gp["test_rmse"]) > 0.05  # each run's d is a draw, not the mean c alone


@pytest.mark.slow
def test_gp_sample_coverage_at_100_runs(compose_cfg, tmp_path):
    gp, required = _coverage(compose_cfg, tmp_path, runs=100)
    assert gp["uniform_coverage"] >= required
