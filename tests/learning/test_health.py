"""GP health checks (issue 18): a GP that breaks its own assumptions fails loudly before any
rollout (or is marked under health.on_failure=warn); each case used to pass with exit 0."""

from __future__ import annotations

import json
import logging

import pytest
import torch

import ptsf_torch.app.train as train
import ptsf_torch.study.study as study_module
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.learning import MultiOutputGP
from ptsf_torch.learning.data import InputMap, make_dataset, paper_box
from ptsf_torch.learning.health import HealthError, enforce, gp_health
from ptsf_torch.study.experiment import summary_table

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=0.02",
    "output.figures=false",
    "output.save_arrays=false",
    "progress=false",
    "bound.test_points=50",
    "bound.check_resolution=41",
]


def _report(coverage=1.0, required=0.98, rmse=0.05):
    return {
        "uniform_coverage": coverage,
        "required_coverage": required,
        "test_rmse": [rmse, rmse],
        "mean_eta": [0.1, 0.1],
        "max_abs_error": [0.2, 0.2],
    }


@pytest.fixture
def small_gp():
    d = SinusoidalUncertainty([[5.0, 0.0], [0.0, 5.0]], [[0.0, 3.0], [3.0, 0.0]], [0.0, 30.0])
    data = make_dataset(d.with_offset(torch.zeros(1, 2, dtype=torch.float64)), 1,
                        InputMap("x1", 2, 4), paper_box(), 25)  # fmt: skip
    return MultiOutputGP(data, learn_noise=True)


def test_coverage_below_one_minus_m_delta_fails(small_gp):
    ok = gp_health(small_gp, _report(coverage=0.98), [], fitted=False)
    assert ok["failed"] == []
    bad = gp_health(small_gp, _report(coverage=0.97), [], fitted=False)
    assert bad["failed"] == ["uniform_coverage"]
    assert bad["checks"]["uniform_coverage"]["value"] == 0.97
    assert "0.97 < 1 - m delta = 0.98" in bad["checks"]["uniform_coverage"]["message"]


def test_conformal_bound_is_checked_by_its_held_out_pointwise_coverage(small_gp):
    """A split-conformal bound (gp.model=sgpr) promises coverage at random points, not for all
    x: its check is the pointwise coverage against 1 - m delta less 3 standard errors of the
    estimate (2000 pairs at 0.98: limit 0.9706); the uniform coverage is not checked."""
    report = {**_report(coverage=0.0), "bound": {"kind": "conformal"}}
    ok = gp_health(small_gp, {**report, "pointwise_coverage": 0.975}, [], fitted=False,
                   pointwise_pairs=2000)  # fmt: skip
    assert ok["failed"] == [] and "uniform_coverage" not in ok["checks"]
    assert abs(ok["checks"]["pointwise_coverage"]["limit"] - 0.9706) < 1e-4
    bad = gp_health(small_gp, {**report, "pointwise_coverage": 0.97}, [], fitted=False,
                    pointwise_pairs=2000)  # fmt: skip
    assert bad["failed"] == ["pointwise_coverage"]
    assert (
        "held-out pointwise bound coverage 0.97" in bad["checks"]["pointwise_coverage"]["message"]
    )


def test_a_fit_whose_loss_rose_or_became_nan_fails(small_gp):
    assert gp_health(small_gp, _report(), [3.0, 2.0, 1.5], fitted=True)["failed"] == []
    rose = gp_health(small_gp, _report(), [3.0, 2.0, 3.5], fitted=True)
    assert rose["failed"] == ["fit_loss"]
    assert "rose from 3 to 3.5" in rose["checks"]["fit_loss"]["message"]
    nan = gp_health(small_gp, _report(), [3.0, float("nan")], fitted=True)
    assert nan["failed"] == ["fit_loss"] and "non-finite" in nan["checks"]["fit_loss"]["message"]
    # without a fit (the paper's fixed hyperparameters) the losses are not judged
    assert gp_health(small_gp, _report(), [], fitted=False)["failed"] == []


def test_hyperparameters_on_their_constraint_bound_fail(small_gp):
    assert gp_health(small_gp, _report(), [2.0, 1.0], fitted=True)["failed"] == []
    name, raw, constraint = next(
        (n, p, c) for n, p, c in small_gp.model.named_parameters_and_constraints() if "noise" in n
    )
    lower = float(torch.as_tensor(constraint.lower_bound).max())
    with torch.no_grad():
        raw.copy_(constraint.inverse_transform(torch.full_like(raw, lower)))  # on the bound
    out = gp_health(small_gp, _report(), [2.0, 1.0], fitted=True)
    assert out["failed"] == ["fit_limits"]
    assert f"noise at its lower bound {lower:.3g}" in out["checks"]["fit_limits"]["message"]
    assert gp_health(small_gp, _report(), [], fitted=False)["failed"] == []  # not fitted


def test_non_finite_posterior_fails(small_gp):
    out = gp_health(small_gp, _report(rmse=float("nan")), [], fitted=False)
    assert out["failed"] == ["finite"]


def test_enforce_raises_or_warns(small_gp, caplog):
    bad = gp_health(small_gp, _report(coverage=0.5), [], fitted=False)
    with pytest.raises(
        HealthError,
        match=r"uniform_coverage: fraction of runs with \|d - mu\| <= eta on the whole box 0.5 < ",
    ):
        enforce(bad, on_failure="raise")
    with caplog.at_level(logging.WARNING, logger="ptsf_torch"):
        enforce(bad, on_failure="warn")
    assert "running anyway" in caplog.text
    enforce(gp_health(small_gp, _report(), [], fitted=False))  # all ok: no error


def test_one_data_point_stops_the_study_before_the_rollouts(compose_cfg, tmp_path, monkeypatch):
    """Before: data.num_points=1 gave a bound coverage of 0.001 while PTSGPC was reported
    1.00/1.00 with exit 0."""

    def forbidden(*args, **kwargs):
        raise AssertionError("rollouts started with an unhealthy GP")

    monkeypatch.setattr(study_module, "run_controllers", forbidden)
    cfg = compose_cfg([*TINY, "data.num_points=1"])
    with pytest.raises(
        HealthError,
        match=r"uniform_coverage: fraction of runs with \|d - mu\| <= eta on the whole box 0 < ",
    ):
        train.run(cfg, tmp_path)
    assert not (tmp_path / "metrics.json").exists()


def test_warn_mode_runs_and_marks_the_failed_check(compose_cfg, tmp_path):
    cfg = compose_cfg([*TINY, "data.num_points=1", "health.on_failure=warn"])
    metrics = train.run(cfg, tmp_path)
    health = json.loads((tmp_path / "metrics.json").read_text())["gp"]["health"]
    assert (
        health["failed"] == ["uniform_coverage"] and not health["checks"]["uniform_coverage"]["ok"]
    )
    assert "GP health: FAILED, results kept under health.on_failure=warn: uniform_coverage" in (
        summary_table(metrics)
    )


def test_a_diverging_fit_is_a_health_error(compose_cfg, tmp_path, monkeypatch):
    """Before: gp.optimize=true gp.lr=1000 diverged (NaN Gram matrix) and the run died with a raw
    linear_operator NanError (or, for smaller rates, a risen loss went unnoticed)."""
    monkeypatch.setattr(
        study_module, "run_controllers", lambda *a, **k: pytest.fail("rollouts ran")
    )
    cfg = compose_cfg([*TINY, "gp.optimize=true", "gp.lr=1000", "gp.iterations=5"])
    with pytest.raises(HealthError, match="fit_loss: marginal-likelihood loss rose from"):
        train.run(cfg, tmp_path)


def test_a_fit_that_breaks_down_numerically_is_a_health_error(compose_cfg, tmp_path, monkeypatch):
    """gp.lr=1000 with 30 steps: a NaN Gram matrix (linear_operator NanError) used to end the run
    with a raw traceback."""
    from linear_operator.utils.errors import NanError

    def nan_fit(self, *args, **kwargs):
        raise NanError("cholesky_cpu: 12 of 81 elements of the tensor are NaN.")

    monkeypatch.setattr(MultiOutputGP, "fit", nan_fit)
    cfg = compose_cfg([*TINY, "gp.optimize=true", "gp.lr=1000"])
    with pytest.raises(HealthError, match=r"fit broke down \(NanError: .*gp.lr=1000: lower gp.lr"):
        train.run(cfg, tmp_path)


def test_coverage_check_fails_on_attained_violations_not_on_an_inconclusive_upper_bound():
    """The certified coverage (upper bound <= 1) below the pass mark with no attained
    violation is reported, not fatal; attained violations (lower bound > 1) are."""
    from ptsf_torch.learning.health import _coverage

    report = {"uniform_coverage": 0.0, "required_coverage": 0.98}
    assert not _coverage(report)["ok"]  # no bracket: the check set's verdict
    report["uniform_check"] = {"coverage_attained": 1.0}
    assert _coverage(report)["ok"]
    report["uniform_check"] = {"coverage_attained": 0.5}
    check = _coverage(report)
    assert not check["ok"] and check["value"] == 0.5
