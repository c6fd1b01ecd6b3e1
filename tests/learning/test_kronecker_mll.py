"""Exact Kronecker marginal likelihood (learning.kronecker_mll): value and gradient equal to
GPyTorch's dense ExactMarginalLogLikelihood, and chosen by MultiOutputGP.fit exactly for grid
data with the rbf kernel."""

from __future__ import annotations

import math

import pytest
import torch
from learning_helpers import F64, make_data

from ptsf_torch.learning import MultiOutputGP
from ptsf_torch.learning.data import grid_points

BOX = [[-2 * math.pi, 2 * math.pi]] * 2


def _grid_gp(n=900, runs=2, *, kernel="rbf", ard=True, prior_mean="constant", seed=0):
    """A 2-D grid GP (n points) with hyperparameters drawn per (run, output)."""
    g = torch.Generator().manual_seed(seed)
    X = grid_points(torch.tensor(BOX, dtype=F64), n).unsqueeze(0)
    y = torch.stack([X[..., 0].sin() + X[..., 1].cos() + 3, 2 * X[..., 0].cos()], -1)
    y = y.expand(runs, -1, -1) + 0.01 * torch.randn(runs, n, 2, generator=g, dtype=F64)
    gp = MultiOutputGP(
        make_data(X, y, [0.01, 0.01], BOX),
        kernel=kernel,
        ard=ard,
        learn_noise=True,
        prior_mean=prior_mean,
    )
    base = gp.model.covar_module.base_kernel
    with torch.no_grad():
        base.lengthscale = 0.4 + 0.5 * torch.rand(base.lengthscale.shape, generator=g, dtype=F64)
        gp.likelihood.noise = 1e-4 + 1e-3 * torch.rand(
            gp.likelihood.noise.shape, generator=g, dtype=F64
        )
        gp.model.covar_module.outputscale = 0.5 + torch.rand(runs, 2, generator=g, dtype=F64)
    return gp


def _value_and_grads(gp, axes):
    gp.model.train()
    gp.model.mean_module.constant.requires_grad_(gp.prior_mean.learnable)
    params = [p for p in gp.model.parameters() if p.requires_grad]
    loss = gp.neg_mll(axes)
    return loss.detach(), torch.autograd.grad(loss.sum(), params), len(params)


@pytest.mark.parametrize("ard", [True, False])
def test_kronecker_mll_equals_dense_value_and_gradient(ard):
    """N = 900 (30 x 30), 2 runs x 2 outputs, every hyperparameter (raw lengthscales, outputscale,
    noise, the ml constant mean) different per GP: value and gradient to 1e-8 relative of the
    dense GPyTorch marginal likelihood (measured ~3e-13)."""
    gp = _grid_gp(ard=ard)
    axes = gp.ml_grid_axes()
    assert axes is not None
    value_k, grads_k, n = _value_and_grads(gp, axes)
    value_d, grads_d, _ = _value_and_grads(gp, None)
    assert n == 4  # noise, outputscale, lengthscale, constant mean
    torch.testing.assert_close(value_k, value_d, rtol=1e-8, atol=0)
    for gk, gd in zip(grads_k, grads_d):
        torch.testing.assert_close(gk, gd, rtol=1e-8, atol=1e-8 * float(gd.abs().max()))


def test_kronecker_mll_three_axes_uneven_grid():
    """A 3-D grid with different axis lengths (4 x 5 x 6): the mode products per axis."""
    box = torch.tensor([[0.0, 1.0], [0.0, 2.0], [-1.0, 1.0]], dtype=F64)
    axes = [
        torch.linspace(float(lo), float(hi), k, dtype=F64) for (lo, hi), k in zip(box, (4, 5, 6))
    ]
    X = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(1, -1, 3)
    g = torch.Generator().manual_seed(3)
    y = X.sum(-1, keepdim=True).sin() + 0.05 * torch.randn(1, X.shape[1], 1, generator=g, dtype=F64)
    gp = MultiOutputGP(
        make_data(X, y, [0.05], box.tolist()),
        ard=True,
        learn_noise=True,
        lengthscale=[0.3, 0.5, 0.7],
    )
    found = gp.ml_grid_axes()
    assert found is not None and [len(a) for a in found] == [4, 5, 6]
    value_k, grads_k, _ = _value_and_grads(gp, found)
    value_d, grads_d, _ = _value_and_grads(gp, None)
    torch.testing.assert_close(value_k, value_d, rtol=1e-10, atol=0)
    for gk, gd in zip(grads_k, grads_d):
        torch.testing.assert_close(gk, gd, rtol=1e-9, atol=1e-9 * float(gd.abs().max()))


def test_fit_uses_kronecker_for_grid_and_dense_otherwise(monkeypatch):
    """fit() takes the Kronecker path for rbf on a shared grid, the dense one for scattered
    inputs, a non-separable kernel or structure='dense'; both fits end at the same loss."""
    import ptsf_torch.learning.kronecker_mll as km

    calls = []
    real = km.kronecker_neg_mll
    monkeypatch.setattr(km, "kronecker_neg_mll", lambda *a, **k: calls.append(1) or real(*a, **k))
    grid = _grid_gp(n=100, runs=1)
    losses_k = grid.fit(iterations=5, lr=0.05, progress=False)
    assert len(calls) == 5
    calls.clear()
    dense = _grid_gp(n=100, runs=1)
    dense.structure = "dense"
    assert dense.ml_grid_axes() is None
    losses_d = dense.fit(iterations=5, lr=0.05, progress=False)
    assert not calls
    torch.testing.assert_close(torch.tensor(losses_k), torch.tensor(losses_d), rtol=1e-9, atol=0)
    assert _grid_gp(n=100, runs=1, kernel="matern52").ml_grid_axes() is None
    g = torch.Generator().manual_seed(1)
    X = -2 + 4 * torch.rand(1, 50, 2, generator=g, dtype=F64)
    scattered = MultiOutputGP(make_data(X, X[..., :1].sin(), [0.01], [[-2, 2]] * 2))
    assert scattered.ml_grid_axes() is None
    scattered.fit(iterations=2, progress=False)
    assert not calls


def test_batched_kronecker_posterior_equals_dense_per_gp_hyperparameters():
    """After a fit each (run, output) has its own hyperparameters: the batched Kronecker
    posterior (eqs. 3-4), its grid evaluation, the ml constant mean (A^-1 1) and the bound's
    ingredients (lambda_min, log det) equal the dense Cholesky ones."""
    from ptsf_torch.learning.bound import _log_det_regularised

    kron = _grid_gp(n=400, runs=3)
    dense = _grid_gp(n=400, runs=3)
    dense.structure = "dense"
    kron.estimate_prior_mean()
    dense.estimate_prior_mean()
    torch.testing.assert_close(
        kron.prior_mean.constant, dense.prior_mean.constant, rtol=1e-9, atol=0
    )
    torch.testing.assert_close(kron.prior_mean_std, dense.prior_mean_std, rtol=1e-8, atol=0)
    g = torch.Generator().manual_seed(5)
    x = (torch.rand(3, 9, 2, generator=g, dtype=F64) - 0.5) * 4.5 * math.pi
    with torch.no_grad():
        ck, cd = kron.posterior_cache(), dense.posterior_cache()
        assert "kron_batch" in ck and "L" in cd
        (m1, v1), (m2, v2) = kron.posterior(x), dense.posterior(x)
        torch.testing.assert_close(m1, m2, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(v1, v2, rtol=1e-7, atol=1e-11)
        axes = [torch.linspace(-5, 5, 4, dtype=F64), torch.linspace(-6, 6, 3, dtype=F64)]
        (g1, w1), (g2, w2) = kron.posterior_grid(axes), dense.posterior_grid(axes)
        torch.testing.assert_close(g1, g2, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(w1, w2, rtol=1e-7, atol=1e-11)
        lam_dense = torch.linalg.eigvalsh(cd["L"] @ cd["L"].mT)[..., 0]
        torch.testing.assert_close(ck["kron_batch"].lambda_min, lam_dense, rtol=1e-6, atol=0)
        torch.testing.assert_close(
            _log_det_regularised(kron), _log_det_regularised(dense), rtol=1e-10, atol=0
        )


def test_mirror_split_eigh_is_an_eigendecomposition_and_keeps_the_loss():
    """An evenly spaced axis is centrosymmetric: axis_eigh's two half-size problems give an
    orthonormal Q and eigenvalues with Q diag(lam) Q^T = K, and the loss and its gradient equal
    the full eigh's (the mirror flag off) to round-off; an uneven or odd axis is not split."""
    import ptsf_torch.learning.kronecker_mll as km

    u = torch.linspace(-2 * math.pi, 2 * math.pi, 40, dtype=F64)
    assert km.is_centrosymmetric(u) and km.is_centrosymmetric(torch.linspace(0.0, 1.0, 30))
    assert not km.is_centrosymmetric(torch.linspace(0.0, 1.0, 31, dtype=F64))
    assert not km.is_centrosymmetric(torch.cat([u[:-1], u[-1:] + 0.1]))
    K = km.rbf_axis_kernels([u], torch.tensor([[0.3], [0.9], [2.0]], dtype=F64))[0]
    lam, Q = km.axis_eigh(K, True)
    eye = torch.eye(40, dtype=F64).expand(3, -1, -1)
    torch.testing.assert_close(Q.mT @ Q, eye, rtol=0, atol=1e-12)
    torch.testing.assert_close(Q @ torch.diag_embed(lam) @ Q.mT, K, rtol=0, atol=1e-12)
    gp = _grid_gp(n=1600, runs=2)
    axes = gp.ml_grid_axes()
    split_value, split_grads, _ = _value_and_grads(gp, axes)
    real = km.is_centrosymmetric
    try:
        km.is_centrosymmetric = lambda u: False
        full_value, full_grads, _ = _value_and_grads(gp, axes)
    finally:
        km.is_centrosymmetric = real
    torch.testing.assert_close(split_value, full_value, rtol=1e-12, atol=0)
    for a, b in zip(split_grads, full_grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10 * float(b.abs().max()))


def test_grid_fit_runs_on_one_thread_and_restores_the_count():
    """fit() on the Kronecker path holds torch at one intra-op thread (n_i x n_i work) and
    gives the caller's thread count back."""
    import ptsf_torch.learning.kronecker_mll as km

    seen = []
    real = km.kronecker_neg_mll
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        km.kronecker_neg_mll = lambda *a, **k: seen.append(torch.get_num_threads()) or real(*a, **k)
        _grid_gp(n=100, runs=1).fit(iterations=2, progress=False)
        assert seen == [1, 1] and torch.get_num_threads() == 2
    finally:
        km.kronecker_neg_mll = real
        torch.set_num_threads(before)
