"""GPSampleUncertainty (dynamics.uncertainty): a per-run draw of d from the GP prior GP(c, k)
realised on a grid (values and slopes drawn jointly) with cubic Hermite interpolation. The
empirical covariance of many draws at off-grid points equals the rbf kernel k; the closed-form
covariance of the realisation is within covariance_error of k; outputs are independent."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError, ShapeError
from ptsf_torch.dynamics.uncertainty import GPSampleUncertainty

D = torch.float64
LS, SIGNAL = 0.4, 1.5
POINTS = torch.tensor([[0.13, 0.21], [0.5, 0.33], [0.9, 0.71], [0.131, 0.6]], dtype=D)


def _k(p, q):
    r2 = ((p[:, None] - q[None]) ** 2).sum(-1) / LS**2
    return SIGNAL**2 * torch.exp(-0.5 * r2)


def _family(**kw):
    opts = dict(lengthscale=LS, signal_std=SIGNAL, box=[[0.0, 1.2], [0.0, 0.8]])
    opts.update(kw)
    return GPSampleUncertainty([2.0, -1.0], **opts)


def test_empirical_covariance_of_draws_is_the_kernel():
    """20000 draws: the sample mean is c and the sample covariance at four off-grid points is
    k to within 5 standard errors of the estimator (sqrt((k_pp k_qq + k_pq^2) / N)), for
    each output; the two outputs are uncorrelated."""
    runs = 20000
    d = _family().sample_runs(runs, torch.Generator().manual_seed(1))
    v = d(POINTS.expand(runs, *POINTS.shape))  # (R, 4, 2)
    K = _k(POINTS, POINTS)
    se = torch.sqrt((K.diag()[:, None] * K.diag()[None] + K**2) / runs)
    for j, c in enumerate((2.0, -1.0)):
        assert (v[..., j].mean(0) - c).abs().max() < 5 * SIGNAL / math.sqrt(runs)
        emp = torch.cov(v[..., j].T)
        assert ((emp - K).abs() / se).max() < 5.0
    cross = ((v[..., 0] - 2.0) * (v[..., 1] + 1.0)).mean(0)
    assert cross.abs().max() < 5 * SIGNAL**2 / math.sqrt(runs)


def test_realisation_covariance_error_is_small_and_shrinks_with_the_grid():
    """The interpolated process's exact covariance (w^T M w per dimension) departs from k by
    ~1e-4 s^2 at 4 nodes per lengthscale and by less on a finer grid; at the nodes it is k."""
    coarse, fine = _family(points_per_lengthscale=2.0), _family(points_per_lengthscale=8.0)
    err_c = coarse.covariance_error(POINTS)
    err_f = fine.covariance_error(POINTS)
    assert err_f < 1e-4 < err_c and err_f < err_c / 10
    assert _family().covariance_error(POINTS) < 1e-3
    nodes = torch.tensor([[0.0, 0.0], [0.6, 0.4], [1.2, 0.8]], dtype=D)
    assert _family().covariance_error(nodes) < 1e-10


def test_members_subset_offset_nominal_and_shapes():
    fam = _family()
    assert torch.equal(fam(torch.zeros(3, 4, dtype=D)), torch.tensor([[2.0, -1.0]] * 3, dtype=D))
    d = fam.sample_runs(5, torch.Generator().manual_seed(0))
    x = torch.rand(5, 7, 4, dtype=D)  # states (R, Q, m n): velocities ignored
    out = d(x)
    assert out.shape == (5, 7, 2)
    torch.testing.assert_close(d.subset([3, 1])(x[[3, 1]]), out[[3, 1]])
    off = torch.arange(10, dtype=D).reshape(5, 2)
    torch.testing.assert_close(d.with_offset(off)(x), out + off[:, None])
    assert torch.equal(d.nominal()(x), fam(x))
    # the same seed draws the same members
    again = fam.sample_runs(5, torch.Generator().manual_seed(0))
    assert torch.equal(again(x), out)


def test_bad_arguments_are_refused():
    with pytest.raises(ConfigError, match="^kernel"):
        _family(kernel="matern32")
    with pytest.raises(ShapeError, match="^box"):
        _family(box=[[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ShapeError, match="^x"):
        _family().sample_runs(2, torch.Generator().manual_seed(0))(torch.zeros(3, 2, dtype=D))
