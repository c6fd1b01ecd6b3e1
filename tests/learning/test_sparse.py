"""The scalable GP (learning.sparse.SparseGP, SGPR) and its split-conformal bound
(learning.calibration.point_conformal_bound): exact with M = N inducing points at the data,
batched over runs like the exact GP, and a bound whose held-out coverage meets its level."""

from __future__ import annotations

import math

import pytest
import torch
from learning_helpers import F64, make_data

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.learning import MultiOutputGP
from ptsf_torch.learning.calibration import point_conformal_bound
from ptsf_torch.learning.sparse import GP_MODELS, SparseGP

BOX = [[-2.0, 2.0]] * 3


def _d(X):
    return torch.stack([X[..., 0].sin() + X[..., 1], 2 * X[..., 2].cos() + 3], -1)


def _data(runs=2, n=120, seed=0, noise=0.05):
    g = torch.Generator().manual_seed(seed)
    X = -2 + 4 * torch.rand(runs, n, 3, generator=g, dtype=F64)
    y = _d(X) + noise * torch.randn(runs, n, 2, generator=g, dtype=F64)
    return make_data(X, y, [noise, noise], BOX)


KW = dict(ard=True, lengthscale=[0.5, 0.7, 0.9], prior_mean="constant")


def test_all_data_as_inducing_points_is_the_exact_gp():
    """M = N: the SGPR posterior, ml constant mean and collapsed bound equal the exact GP's
    (up to the relative jitter 1e-8 on K_ZZ: measured 2e-7 mean, 7e-8 variance)."""
    data = _data()
    exact = MultiOutputGP(data, **KW)
    sparse = SparseGP(data, **KW, inducing_points=10**6)
    assert sparse.num_inducing == data.num_points
    torch.testing.assert_close(
        sparse.prior_mean.constant, exact.prior_mean.constant, rtol=0, atol=1e-6
    )
    g = torch.Generator().manual_seed(1)
    xq = -2 + 4 * torch.rand(2, 9, 3, generator=g, dtype=F64)
    with torch.no_grad():
        (m1, v1), (m2, v2) = exact.posterior(xq), sparse.posterior(xq)
    torch.testing.assert_close(m2, m1, rtol=0, atol=1e-5)
    torch.testing.assert_close(v2, v1, rtol=0, atol=1e-6)
    exact.model.train()
    sparse.model.train()
    torch.testing.assert_close(sparse.neg_mll(), exact.neg_mll(), rtol=0, atol=1e-4)


def test_fewer_inducing_points_raise_the_variance_and_fit_lowers_the_bound():
    """SGPR's variance is never below the exact one (Q_XX <= K_XX); fit() (the exact GP's
    optimiser and steps) lowers minus the collapsed bound."""
    data = _data()
    exact = MultiOutputGP(data, **KW)
    sparse = SparseGP(data, **KW, inducing_points=30)
    g = torch.Generator().manual_seed(2)
    xq = -2 + 4 * torch.rand(2, 50, 3, generator=g, dtype=F64)
    with torch.no_grad():
        v_exact, v_sparse = exact.posterior(xq)[1], sparse.posterior(xq)[1]
    assert (v_sparse >= v_exact - 1e-9).all()
    losses = sparse.fit(iterations=10, lr=0.05, progress=False)
    assert losses[-1] < losses[0]


def test_runs_are_independent_batches():
    """Each run's GP (its own inputs and inducing points) is the same batched or alone
    (subset), as for the exact GP's Monte Carlo runs."""
    data = _data(runs=3)
    sparse = SparseGP(data, **KW, inducing_points=40)
    xq = -2 + 4 * torch.rand(3, 5, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    with torch.no_grad():
        mean, var = sparse.posterior(xq)
        one = sparse.subset([1])
        m1, v1 = one.posterior(xq[1:2])
    torch.testing.assert_close(m1, mean[1:2], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(v1, var[1:2], rtol=1e-10, atol=1e-12)


def test_conformal_bound_covers_held_out_points_at_its_level():
    """n = 199 calibration points, delta = 0.1 (rank k = 180): for a new measurement
    exchangeable with them (the same i.i.d. sampling) Pr{|y - mu| <= s sigma} >= 1 - delta,
    = k / (n + 1) = 0.9 exactly in expectation over the calibration set. Measured on 2000 new
    points in each of 40 runs (independent calibration sets), per output: at least 0.9 less 3
    standard errors of that average (the run's coverage has sd sqrt(0.9 * 0.1 / 200) = 0.021
    around 0.9, so 0.0100 for 40 runs) and at most 1 - delta + 1/(n + 1) + 3 standard errors
    (the scale is the quantile, not a trivially wide bound)."""
    runs, n_fit, n_cal, n_new, delta = 40, 150, 199, 2000, 0.1
    data = _data(runs=runs, n=n_fit + n_cal + n_new, seed=4, noise=0.2)
    X, Y = data.inputs, data.targets
    fit = make_data(X[:, :n_fit], Y[:, :n_fit], [0.2, 0.2], BOX)
    gp = SparseGP(fit, **KW, inducing_points=20)
    cal = slice(n_fit, n_fit + n_cal)
    bound = point_conformal_bound(gp, X[:, cal], Y[:, cal], delta)
    assert bound.kind == "conformal" and bound.scale.shape == (runs, 2)
    rep = bound.report()
    assert rep["calibration_points"] == n_cal and rep["rank"] == 180
    assert "exchangeable" in rep["statement"]
    with torch.no_grad():
        mean, var = gp.posterior(X[:, n_fit + n_cal :])
    covered = ((Y[:, n_fit + n_cal :] - mean).abs() <= bound.eta(var.sqrt())).double()
    coverage = covered.mean((0, 1))  # per output, over runs and points
    se = math.sqrt(0.9 * 0.1 / (n_cal + 1) / runs)
    assert (coverage >= 1 - delta - 3 * se).all(), coverage
    assert (coverage <= 1 - delta + 1 / (n_cal + 1) + 3 * se).all(), coverage


def test_too_few_calibration_points_and_bad_inducing_count_are_refused():
    data = _data()
    gp = SparseGP(data, **KW, inducing_points=10)
    with pytest.raises(ValueRangeError, match="at least 99"):
        point_conformal_bound(gp, data.inputs[:, :50], data.targets[:, :50], 0.01)
    for bad in (0, 2.5, "8"):
        with pytest.raises(ConfigError, match=r"inducing_points: expected an integer >= 1"):
            SparseGP(data, **KW, inducing_points=bad)
    assert set(GP_MODELS) == {"exact", "sgpr"}
    assert math.isfinite(float(gp.neg_mll().sum().detach()))


def test_saved_sgpr_reloads_and_predicts_identically(tmp_path):
    """save() / MultiOutputGP.load (torch.load weights_only=True, sealed) rebuild the SparseGP
    with its fitted hyperparameters, ml mean and its own inducing inputs (saved, not redrawn
    from the seed): the reloaded posterior is bit-identical."""
    from ptsf_torch.core.exceptions import ArtifactError

    gp = SparseGP(_data(), **KW, inducing_points=25)
    gp.fit(iterations=3, lr=0.05, progress=False)
    gp.inducing = gp.inducing + 0.01  # not the seeded draw any more: must come from the file
    gp.invalidate()
    gp._stats = None
    path = tmp_path / "gp.pt"
    gp.save(path)
    back = MultiOutputGP.load(path)
    assert type(back) is SparseGP and back.num_inducing == 25
    assert torch.equal(back.inducing, gp.inducing)
    xq = -2 + 4 * torch.rand(2, 7, 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    with torch.no_grad():
        (m1, v1), (m2, v2) = gp.posterior(xq), back.posterior(xq)
    assert torch.equal(m1, m2) and torch.equal(v1, v2)
    assert torch.equal(back.prior_mean.constant, gp.prior_mean.constant)
    assert SparseGP.load(path).num_inducing == 25
    exact_path = tmp_path / "exact.pt"
    MultiOutputGP(_data(), **KW).save(exact_path)
    assert type(MultiOutputGP.load(exact_path)) is MultiOutputGP
    with pytest.raises(ArtifactError, match=r"gp_model: expected one of \['sgpr'\]"):
        SparseGP.load(exact_path)


def test_fit_points_fits_on_a_seeded_subsample_and_predicts_with_all():
    """fit_points = k: the bound fit() maximises is the collapsed bound of k of each run's
    points (equal to that of a model built on just those points, same inducing inputs), the
    inducing inputs are the same draw as without it, and the posterior uses all N points."""
    from ptsf_torch.learning.sparse import _gather

    data = _data(runs=2, n=200)
    full = SparseGP(data, **KW, inducing_points=30)
    sub = SparseGP(data, **KW, inducing_points=30, fit_points=80)
    assert torch.equal(sub.inducing, full.inducing) and sub._fit_index.shape == (2, 80)
    idx = sub._fit_index
    only = SparseGP(
        make_data(_gather(data.inputs, idx), _gather(data.targets, idx), [0.05, 0.05], BOX),
        **KW,
        inducing_points=30,
    )
    only.inducing = sub.inducing
    with torch.no_grad():
        only.prior_mean.constant.copy_(sub.prior_mean.constant)
    torch.testing.assert_close(sub.neg_mll(), only.neg_mll(), rtol=1e-12, atol=0)
    assert not torch.allclose(sub.neg_mll(), full.neg_mll())
    xq = torch.zeros(2, 3, 3, dtype=F64)
    with torch.no_grad():  # same hyperparameters: the posterior sees every point
        torch.testing.assert_close(sub.posterior(xq)[0], full.posterior(xq)[0], rtol=0, atol=0)
    assert SparseGP(data, **KW, inducing_points=30, fit_points=10**6)._fit_index is None
    for bad in (0, 2.5, "8"):
        with pytest.raises(ConfigError, match=r"fit_points: expected an integer >= 1 or null"):
            SparseGP(data, **KW, fit_points=bad)


def test_fit_runs_on_one_thread_and_restores_the_count(monkeypatch):
    """SGPR's fit holds torch at one intra-op thread (M x M and M x block products) and gives
    the caller's thread count back."""
    seen = []
    real = SparseGP.neg_mll
    monkeypatch.setattr(
        SparseGP,
        "neg_mll",
        lambda self, axes=None: seen.append(torch.get_num_threads()) or real(self),
    )
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        SparseGP(_data(), **KW, inducing_points=10).fit(iterations=2, progress=False)
        assert seen == [1, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
