"""Posterior of MultiOutputGP against independent closed forms (paper eqs. 3-4), GPyTorch's own
prediction (exact and LOVE), kernel modules, cache invalidation and input gradients."""

from __future__ import annotations

import math

import pytest
import torch
from learning_helpers import F64, KERNEL_NAMES, dataset, ref_kernel, ref_posterior

from ptsf_torch.core.settings import GP_JITTER
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
from ptsf_torch.learning import (
    InputMap,
    MultiOutputGP,
    kernel_matrix,
    make_dataset,
    paper_box,
)

LS, SIGNAL, NOISE, ALPHA = 0.6, 1.3, 0.2, 1.7
#: equal "to round-off" across batch shapes: 1e-12 relative is ~4,500 ulps of float64, far above
#: the few ulps a BLAS kernel change moves a 36-point posterior (6e-15 measured on an AMD EPYC);
#: the formula itself is checked against an independent reference (``_reference``)
ROUNDOFF_RTOL = 1e-12
LAYOUTS = ("grid", "uniform")


def _gp(layout, kernel, mode="exact", **kw):
    data = dataset(layout, runs=3, num_points=36, noise=NOISE)
    args = dict(lengthscale=LS, signal_std=SIGNAL, rq_alpha=ALPHA, variance_mode=mode)
    args.update(kw)
    return data, MultiOutputGP(data, kernel=kernel, **args)


def _queries(runs=3, q=17, seed=7, lo=-2.5, hi=2.5):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(runs, q, 2, generator=g, dtype=F64)


def _reference(data, kernel, xq, ls, signal_var, noise_var, jitter=GP_JITTER):
    """Loop over runs r and outputs j with the plain-torch closed form."""
    R, _, m = data.targets.shape
    mean = torch.empty(R, xq.shape[1], m, dtype=F64)
    var = torch.empty_like(mean)
    for r in range(R):
        X = data.inputs[r if data.inputs.shape[0] > 1 else 0]
        for j in range(m):
            lsr = ls[r][j] if isinstance(ls, list) else ls
            mu, v = ref_posterior(
                kernel, X, data.targets[r, :, j], xq[r], lsr, signal_var, noise_var, ALPHA, jitter
            )
            mean[r, :, j], var[r, :, j] = mu, v
    return mean, var


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_posterior_matches_closed_form(layout, kernel):
    """Eqs. (3)-(4) with K + (sigma_n^2 + GP_JITTER) I, batched over R = 3 runs and m = 2 outputs;
    'uniform' gives every run its own inputs (non-shared factorisation path)."""
    data, gp = _gp(layout, kernel)
    if layout == "uniform":
        assert data.inputs.shape[0] == 3 and not torch.equal(data.inputs[0], data.inputs[1])
    else:
        assert data.inputs.shape[0] == 1
    xq = _queries()
    with torch.no_grad():
        mean, var = gp.posterior(xq)
    ref_mean, ref_var = _reference(data, kernel, xq, LS, SIGNAL**2, NOISE**2)
    assert mean.shape == var.shape == (3, 17, 2)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)
    # The jitter is negligible at this noise level: the pure paper formula agrees as well.
    pure_mean, pure_var = _reference(data, kernel, xq, LS, SIGNAL**2, NOISE**2, jitter=0.0)
    torch.testing.assert_close(mean, pure_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, pure_var, rtol=0, atol=1e-8)


@pytest.mark.parametrize("kernel", ["rbf", "rq"])
def test_posterior_per_output_hyperparameters_shared_inputs(kernel):
    """Shared grid but a different lengthscale per (run, output): no factorisation may be shared."""
    data, gp = _gp("grid", kernel)
    ls = [[0.4 + 0.1 * r + 0.3 * j for j in range(2)] for r in range(3)]
    with torch.no_grad():
        gp.model.covar_module.base_kernel.lengthscale = torch.tensor(ls, dtype=F64)[..., None, None]
    xq = _queries(q=9)
    with torch.no_grad():
        mean, var = gp.posterior(xq)
    ref_mean, ref_var = _reference(data, kernel, xq, ls, SIGNAL**2, NOISE**2)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_exact_and_cached_variance_modes_agree(layout, kernel):
    _, exact = _gp(layout, kernel, mode="exact")
    _, cached = _gp(layout, kernel, mode="cached")
    xq = _queries(q=25)
    with torch.no_grad():
        m1, v1 = exact.posterior(xq)
        m2, v2 = cached.posterior(xq)
    assert "W" in cached.posterior_cache() and "W" not in exact.posterior_cache()
    torch.testing.assert_close(m1, m2, rtol=0, atol=1e-10)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-10)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_posterior_matches_gpytorch_exact(layout, kernel):
    _, gp = _gp(layout, kernel)
    xq = _queries(q=13)
    with torch.no_grad():
        mean, var = gp.posterior(xq)
        g_mean, g_var = gp.gpytorch_posterior(xq)
    torch.testing.assert_close(mean, g_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, g_var, rtol=0, atol=1e-8)


def test_love_matches_exact_at_paper_scale():
    """Paper setting: 900-point grid on [-2 pi, 2 pi]^2, rbf, l = 0.4, sigma_f = 1, noise 0.01.

    Measured (torch 2.13 / gpytorch 1.15.2, float64, 200 random queries, R = 2): LOVE vs GPyTorch
    exact: mean identical, variance max abs error 1.3e-15, max relative 3.3e-12 (posterior
    variances between 1.7e-4 and 3.4e-2), because ptsf_torch runs LOVE under exact Cholesky
    (GP_MAX_CHOLESKY_SIZE). We assert 1e-10 absolute and 1e-6 relative.
    Ours vs GPyTorch exact at this scale: mean 1.7e-9, variance 1.0e-10 absolute (5.8e-7 relative,
    the effect of GP_JITTER = 1e-10 against a noise variance of 1e-4)."""
    g = torch.Generator().manual_seed(0)
    d = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    d = d.with_offset(sample_offsets(2, 2, 15.0, g))
    data = make_dataset(d, 2, InputMap("x1", 2, 4), paper_box(), 900, "grid", 0.01, g)
    gp = MultiOutputGP(data, kernel="rbf", lengthscale=0.4, signal_std=1.0)
    xq = -2 * math.pi + 4 * math.pi * torch.rand(2, 200, 2, generator=g, dtype=F64)
    with torch.no_grad():
        mean, var = gp.posterior(xq)
        e_mean, e_var = gp.gpytorch_posterior(xq)
        l_mean, l_var = gp.gpytorch_posterior(xq, fast_pred_var=True)
    assert (e_var > 0).all()
    assert (l_mean - e_mean).abs().max() < 1e-10
    assert (l_var - e_var).abs().max() < 1e-10
    assert ((l_var - e_var).abs() / e_var).max() < 1e-6
    assert (mean - e_mean).abs().max() < 1e-7
    assert (var - e_var).abs().max() < 1e-8
    assert ((var - e_var).abs() / e_var).max() < 1e-5


@pytest.mark.parametrize("ard", [False, True])
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_kernel_matrix_matches_gpytorch_module(kernel, ard):
    data = dataset("uniform", runs=2, num_points=10)
    gp = MultiOutputGP(
        data,
        kernel=kernel,
        ard=ard,
        lengthscale=[0.5, 1.3] if ard else 0.8,
        signal_std=1.4,
        rq_alpha=0.7,
    )
    with torch.no_grad():
        # Distinct hyperparameters per (run, output) so the batch broadcasting is exercised.
        base = gp.model.covar_module.base_kernel
        scale = torch.tensor([[1.0, 1.5], [0.7, 1.2]], dtype=F64)[..., None, None]
        base.lengthscale = base.lengthscale * scale
        gp.model.covar_module.outputscale = torch.tensor([[1.0, 2.0], [0.5, 3.0]], dtype=F64)
        if kernel == "rq":
            base.alpha = torch.tensor([[0.7, 2.0], [1.0, 5.0]], dtype=F64)[..., None]
    g = torch.Generator().manual_seed(3)
    x1 = 3 * torch.randn(2, 2, 7, 2, generator=g, dtype=F64)
    x2 = 3 * torch.randn(2, 2, 5, 2, generator=g, dtype=F64)
    x2[..., 0, :] = x1[..., 0, :]  # a zero distance (Matern's sqrt at r = 0)
    with torch.no_grad():
        ours = kernel_matrix(kernel, x1, x2, gp.lengthscale, gp.outputscale, gp.rq_alpha)
        theirs = gp.model.covar_module(x1, x2).to_dense()
    assert ours.shape == (2, 2, 7, 5)
    torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=1e-12)
    # and against the textbook formula
    for r in range(2):
        for j in range(2):
            alpha = float(gp.rq_alpha[r, j].detach()) if kernel == "rq" else 1.0
            ref = ref_kernel(
                kernel,
                x1[r, j],
                x2[r, j],
                gp.lengthscale[r, j, 0].detach(),
                float(gp.outputscale[r, j].detach()),
                alpha,
            )
            torch.testing.assert_close(ours[r, j].detach(), ref, rtol=1e-12, atol=1e-12)


def test_posterior_cache_rebuilt_after_hyperparameter_change():
    """Setting hyperparameters through GPyTorch's setters (which write ``.data``) must not leave
    a stale Cholesky factor behind -- neither in our posterior nor in gpytorch_posterior."""
    data, gp = _gp("uniform", "rbf")
    xq = _queries(q=11)
    with torch.no_grad():
        before, _ = gp.posterior(xq)
        gp.gpytorch_posterior(xq)
        assert gp.posterior_cache() is gp.posterior_cache()  # reused when nothing changed
        # a float64 tensor: a Python float would pass through float32 inside GPyTorch's setter
        gp.model.covar_module.base_kernel.lengthscale = torch.tensor(0.9, dtype=F64)
        after, after_var = gp.posterior(xq)
        g_after, g_after_var = gp.gpytorch_posterior(xq)
    fresh = MultiOutputGP(data, kernel="rbf", lengthscale=0.9, signal_std=SIGNAL)
    with torch.no_grad():
        f_mean, f_var = fresh.posterior(xq)
    assert (after - before).abs().max() > 1e-2  # the change matters
    torch.testing.assert_close(after, f_mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(after_var, f_var, rtol=0, atol=1e-12)
    torch.testing.assert_close(g_after, f_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(g_after_var, f_var, rtol=0, atol=1e-8)

    # outputscale and noise setters as well
    with torch.no_grad():
        gp.model.covar_module.outputscale = torch.full((3, 2), 0.5**2, dtype=F64)
        gp.likelihood.noise = torch.full((3, 2, 1), 0.3**2, dtype=F64)
        m2, v2 = gp.posterior(xq)
    fresh2 = MultiOutputGP(data, kernel="rbf", lengthscale=0.9, signal_std=0.5, noise_std=0.3)
    with torch.no_grad():
        f2_mean, f2_var = fresh2.posterior(xq)
    torch.testing.assert_close(m2, f2_mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(v2, f2_var, rtol=0, atol=1e-12)


def test_cache_follows_optimizer_step():
    data, gp = _gp("grid", "matern52")
    xq = _queries(q=5)
    with torch.no_grad():
        gp.posterior(xq)
    gp.fit(iterations=3, lr=0.1, progress=False)
    with torch.no_grad():
        m, v = gp.posterior(xq)
        g_m, g_v = gp.gpytorch_posterior(xq)
    torch.testing.assert_close(m, g_m, rtol=0, atol=1e-8)
    torch.testing.assert_close(v, g_v, rtol=0, atol=1e-8)


@pytest.mark.parametrize("mode", ["exact", "cached"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_posterior_input_gradients_gradcheck(kernel, layout, mode):
    """d mean / dx and d std / dx against central finite differences (torch.autograd.gradcheck)."""
    _, gp = _gp(layout, kernel, mode=mode)
    xq = _queries(q=2, seed=11).requires_grad_(True)

    def f(x):
        mean, var = gp.posterior(x)
        return mean, var.sqrt()

    assert torch.autograd.gradcheck(f, (xq,), eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_posterior_variance_between_zero_and_prior(layout, kernel):
    data, gp = _gp(layout, kernel)
    R = 3
    train = data.inputs.expand(R, *data.inputs.shape[1:])
    far = torch.full((R, 4, 2), 50.0, dtype=F64)
    xq = torch.cat([train, _queries(q=50, lo=-3, hi=3), far], dim=1)
    with torch.no_grad():
        _, var = gp.posterior(xq)
    prior = SIGNAL**2
    # eq. (4) recomputed independently at every query, training inputs included (where the code
    # clamps round-off below zero): a check of var >= 0 after that clamp could not fail
    _, ref_var = _reference(data, kernel, xq, LS, prior, NOISE**2)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-10)
    assert (ref_var[:, : train.shape[1]] > 0.1 * NOISE**2).all()  # far from the clamp at 0
    assert (var <= prior * (1 + 1e-12)).all()
    # at training inputs the variance is below the noise variance, far away it is the prior
    assert (var[:, : train.shape[1]] < NOISE**2).all()
    torch.testing.assert_close(var[:, -4:], torch.full_like(var[:, -4:], prior), rtol=0, atol=1e-10)


@pytest.mark.parametrize("runs, ard", [(1, False), (3, True)])
def test_kronecker_grid_path_equals_dense_cholesky(runs, ard):
    """The exact Kronecker posterior (rbf, full grid) equals the dense Cholesky posterior."""
    import math

    from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
    from ptsf_torch.learning import InputMap, MultiOutputGP, make_dataset, paper_box

    gen = torch.Generator().manual_seed(11)
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    d = unc.with_offset(sample_offsets(runs, 2, 15.0, gen))
    data = make_dataset(d, runs, InputMap("x1", 2, 4), paper_box(), 900, generator=gen)
    ls = [0.4, 0.55] if ard else 0.4
    kron, dense = (
        MultiOutputGP(data, lengthscale=ls, ard=ard),
        MultiOutputGP(data, lengthscale=ls, ard=ard, structure="dense"),
    )
    x = (torch.rand(runs, 7, 2, generator=gen, dtype=torch.float64) - 0.5) * 4.5 * math.pi
    with torch.no_grad():
        assert "kron" in kron.posterior_cache() and "kron" not in dense.posterior_cache()
        (m1, v1), (m2, v2) = kron.posterior(x), dense.posterior(x)
    assert torch.allclose(m1, m2, atol=1e-9, rtol=1e-10)
    assert torch.allclose(v1, v2, atol=1e-11, rtol=1e-8)
    # under autograd the dense path is used (differentiable w.r.t. hyperparameters)
    assert "kron" not in kron.posterior_cache()


@pytest.mark.parametrize("mode", ["exact", "cached"])
@pytest.mark.parametrize("kernel", ["rbf", "rq"])
def test_posterior_in_run_blocks_equals_one_batch(monkeypatch, kernel, mode):
    """Per-run inputs and per-(run, output) lengthscales (one factor per run): the posterior in
    blocks of runs (POSTERIOR_BLOCK_ELEMENTS) equals one batch over all runs to round-off, for
    mean and variance, with the same memory layout, with and without the variance, for blocks of
    1 and 2 of 3 runs. Not bit for bit: each run's operations are the same, but MKL's batched
    products pick their kernel by batch size (on an AMD EPYC the variance moved by 6e-15
    relative, a few ulps; on the Intel machine the golden files came from, not at all)."""
    import ptsf_torch.learning.gp as gp_module

    data, gp = _gp("uniform", kernel, mode=mode)
    ls = [[0.4 + 0.1 * r + 0.3 * j for j in range(2)] for r in range(3)]
    with torch.no_grad():
        gp.model.covar_module.base_kernel.lengthscale = torch.tensor(ls, dtype=F64)[..., None, None]
    xq = _queries(q=25)
    N = data.inputs.shape[1]
    with torch.no_grad():
        assert gp_module._runs_per_block(gp.posterior_cache(), 3, 25) == 3
        mean, var = gp.posterior(xq)
        mean_only, none = gp.posterior(xq, return_var=False)
        for runs in (1, 2):  # 2: blocks of 2 + 1 runs
            monkeypatch.setattr(gp_module, "POSTERIOR_BLOCK_ELEMENTS", runs * 2 * 25 * N)
            assert gp_module._runs_per_block(gp.posterior_cache(), 3, 25) == runs
            m_b, v_b = gp.posterior(xq)
            torch.testing.assert_close(m_b, mean, rtol=ROUNDOFF_RTOL, atol=0)
            torch.testing.assert_close(v_b, var, rtol=ROUNDOFF_RTOL, atol=0)
            # the same memory layout too (reductions over it then add in the same order)
            assert m_b.stride() == mean.stride() and v_b.stride() == var.stride()
            m_b, v_none = gp.posterior(xq, return_var=False)
            torch.testing.assert_close(m_b, mean_only, rtol=ROUNDOFF_RTOL, atol=0)
            assert v_none is None and none is None
    ref_mean, ref_var = _reference(data, kernel, xq, ls, SIGNAL**2, NOISE**2)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)


def test_shared_factor_is_never_blocked(monkeypatch):
    """A factorisation shared by all runs (shared grid, equal hyperparameters) keeps one batch."""
    import ptsf_torch.learning.gp as gp_module

    _, gp = _gp("grid", "rq")
    monkeypatch.setattr(gp_module, "POSTERIOR_BLOCK_ELEMENTS", 1)
    with torch.no_grad():
        c = gp.posterior_cache()
        assert c["shared"] and gp_module._runs_per_block(c, 3, 25) == 3


@pytest.mark.parametrize("kernel", ["rbf", "rq", "matern32"])
def test_cached_scaled_training_inputs_give_identical_posterior(kernel):
    """Per-run factors built without autograd cache b = X / l and |b|^2 (_cache_scaled_inputs);
    the posterior from them is bit-identical to recomputing them per call (kernel_matrix), and
    a cache built under autograd (fine-tuning) does not hold them."""
    _, gp = _gp("uniform", kernel)
    xq = _queries(q=11)
    with torch.no_grad():
        c = gp.posterior_cache()
        assert not c["shared"] and c["X_over_ls"].shape == (3, 2, 36, 2)  # (R, m, N, d)
        mean, var = gp.posterior(xq)
        b, b_sq = c.pop("X_over_ls"), c.pop("X_over_ls_sqnorm")  # the same (valid) cache
        assert gp.posterior_cache() is c
        m_ref, v_ref = gp.posterior(xq)
    assert torch.equal(mean, m_ref) and torch.equal(var, v_ref)
    assert torch.equal(b_sq, b.pow(2).sum(-1))
    gp.invalidate()
    assert "X_over_ls" not in gp.posterior_cache()  # grad mode on: not cached
