"""Uniform error bound of Lemma 1 (ErrorBound): beta, eta, gamma, kernel Lipschitz constants,
empirical coverage on GP-prior draws and argument validation."""

from __future__ import annotations

import math

import pytest
import torch
from learning_helpers import F64, KERNEL_NAMES, dataset, make_data, ref_kernel, ref_posterior

from ptsf_torch.core.exceptions import ValueRangeError
from ptsf_torch.core.settings import GP_JITTER
from ptsf_torch.learning import (
    ErrorBound,
    MultiOutputGP,
    beta_constant,
    lipschitz_constant,
    paper_box,
)

# 2 * sum_{i=1,2} log(0.5 * sqrt(2) * 4 pi / (1e-10 * 0.01) + 100), by hand:
# 0.5 * 1.41421356 * 12.5663706 = 8.88576588; / 1e-12 -> 8.88576588e12 (+ 100 is negligible);
# log(8.88576588e12) = 2.18444 + 27.63102 = 29.81547; times 2 terms times 2 = 119.2619.
PAPER_BETA = 119.26188709051648


def _gp(kernel="rbf", layout="grid", **kw):
    data = dataset(layout, runs=2, num_points=25, noise=0.1)
    return MultiOutputGP(data, kernel=kernel, lengthscale=0.7, signal_std=1.2, rq_alpha=1.5, **kw)


def test_beta_paper_setting():
    box = torch.tensor(paper_box(2), dtype=F64)
    assert beta_constant(0.01, 1e-10, box) == pytest.approx(PAPER_BETA, rel=1e-12)
    assert PAPER_BETA == pytest.approx(119.2619, abs=1e-4)
    # the same number through ErrorBound on a GP over the paper's box
    gp = _gp()
    gp.data.box = box
    bound = ErrorBound.from_gp(
        gp, delta=0.01, tau=1e-10, samples=64, generator=torch.Generator().manual_seed(0)
    )
    assert bound.beta == pytest.approx(PAPER_BETA, rel=1e-12)
    # beta grows as delta or tau shrink
    assert beta_constant(0.001, 1e-10, box) > PAPER_BETA > beta_constant(0.01, 1e-6, box)


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
@pytest.mark.parametrize("layout", ["grid", "uniform"])
def test_eta_gamma_and_lipschitz_ingredients(kernel, layout):
    gp = _gp(kernel, layout)
    bound = ErrorBound.from_gp(
        gp,
        delta=0.01,
        tau=1e-10,
        safety_factor=2.0,
        samples=128,
        generator=torch.Generator().manual_seed(5),
    )
    g = torch.Generator().manual_seed(6)
    R, m = 2, 2
    for t in (bound.gamma, bound.L_mu, bound.L_sigma, bound.L_d, bound.L_k):
        assert t.shape == (R, m) and (t > 0).all() and torch.isfinite(t).all()
    sb = math.sqrt(bound.beta)
    torch.testing.assert_close(
        bound.gamma, (bound.L_d + sb * bound.L_sigma + bound.L_mu) * 1e-10, rtol=1e-14, atol=0
    )
    xq = -2 + 4 * torch.rand(R, 30, 2, generator=g, dtype=F64)
    with torch.no_grad():
        _, var = gp.posterior(xq)
    sigma = var.sqrt()
    eta = bound.eta(sigma)
    assert eta.shape == sigma.shape
    assert (eta >= sb * sigma).all()
    torch.testing.assert_close(eta, sb * sigma + bound.gamma[:, None, :], rtol=1e-14, atol=0)
    # (R, Q1, Q2, m) inputs broadcast too
    eta4 = bound.eta(sigma.reshape(R, 5, 6, m))
    torch.testing.assert_close(eta4.reshape(R, 30, m), eta, rtol=0, atol=0)

    # Independent recomputation of Lederer et al.'s constants with torch.linalg
    L_k = lipschitz_constant(kernel, gp.lengthscale, gp.outputscale, gp.rq_alpha).detach()
    torch.testing.assert_close(bound.L_k, L_k)
    N = gp.data.num_points
    for r in range(R):
        X = gp.data.inputs[r if gp.data.inputs.shape[0] > 1 else 0]
        for j in range(m):
            K = ref_kernel(kernel, X, X, 0.7, 1.44, 1.5) + (0.01 + GP_JITTER) * torch.eye(
                N, dtype=F64
            )
            coef = torch.linalg.solve(K, gp.data.targets[r, :, j])
            assert float(bound.L_mu[r, j]) == pytest.approx(
                float(L_k[r, j]) * math.sqrt(N) * float(coef.norm()), rel=1e-9
            )
            inv_norm = 1.0 / float(torch.linalg.eigvalsh(K)[0])
            omega = math.sqrt(2e-10 * float(L_k[r, j]) * (1 + N * inv_norm * 1.44))
            if layout == "grid":  # one shared factorisation: ||K^-1|| computed exactly
                assert float(bound.L_sigma[r, j]) == pytest.approx(omega / 1e-10, rel=1e-6)
            else:  # conservative lambda_min >= sigma_n^2
                assert float(bound.L_sigma[r, j]) >= omega / 1e-10 * (1 - 1e-9)

    # L_mu bounds the mean's gradient everywhere (here: 400 random points)
    x = (-2 + 4 * torch.rand(R, 400, 2, generator=g, dtype=F64)).requires_grad_(True)
    mean, _ = gp.posterior(x, return_var=False)
    for j in range(m):
        (grad,) = torch.autograd.grad(mean[..., j].sum(), x, retain_graph=True)
        assert (grad.norm(dim=-1).amax(dim=-1) <= bound.L_mu[:, j]).all()
        assert (bound.L_d[:, j] <= 2.0 * bound.L_mu[:, j]).all()
    # L_d = safety_factor * largest mean-gradient norm over the 128 box samples (same generator
    # seed) and the training inputs, recomputed here by finite differences of the mean
    u = torch.rand(128, 2, generator=torch.Generator().manual_seed(5), dtype=F64)
    box = gp.data.box
    pts = torch.cat(
        [
            (box[:, 0] + u * (box[:, 1] - box[:, 0])).expand(R, 128, 2),
            gp.data.inputs.expand(R, N, 2),
        ],
        dim=1,
    )
    h = 1e-6
    with torch.no_grad():
        fd = torch.stack(
            [
                (
                    gp.posterior(pts + h * e, return_var=False)[0]
                    - gp.posterior(pts - h * e, return_var=False)[0]
                )
                / (2 * h)
                for e in torch.eye(2, dtype=F64)
            ],
            dim=-1,
        )  # (R, P, m, 2)
    torch.testing.assert_close(bound.L_d, 2.0 * fd.norm(dim=-1).amax(dim=1), rtol=1e-5, atol=0)

    rep = bound.report()
    assert rep["beta"] == bound.beta and rep["sqrt_beta"] == pytest.approx(sb)
    assert set(rep) >= {"delta", "tau", "gamma", "L_mu", "L_sigma", "L_d", "L_k"}


@pytest.mark.parametrize(
    "kernel,alpha",
    [("rbf", None), ("matern32", None), ("matern52", None), ("rq", 0.5), ("rq", 1.0), ("rq", 3.0)],
)
@pytest.mark.parametrize("ard", [False, True])
def test_lipschitz_constant_is_tight_bound(kernel, alpha, ard):
    """L_k >= max_t |d k(t e, 0) / dt| on a fine grid of t (e along the shortest lengthscale), and
    within 1 % of it."""
    s2 = 1.7
    ls = torch.tensor([0.7, 1.9] if ard else [0.7], dtype=F64)
    a = 1.0 if alpha is None else alpha
    L = lipschitz_constant(
        kernel,
        ls.reshape(1, -1),
        torch.tensor(s2, dtype=F64),
        None if alpha is None else torch.tensor(alpha, dtype=F64),
    )
    t = torch.linspace(0.0, 12.0, 240_001, dtype=F64)
    h = float(t[1] - t[0])
    worst = 0.0
    for axis in range(ls.numel() if ard else 2):
        x1 = torch.zeros(t.numel(), 2, dtype=F64)
        x1[:, axis] = t
        lsx = ls if ard else ls.expand(2)
        k = ref_kernel(kernel, x1, torch.zeros(1, 2, dtype=F64), lsx, s2, a)[:, 0]
        slope = ((k[2:] - k[:-2]) / (2 * h)).abs().max().item()
        assert slope <= float(L) * (1 + 1e-9)
        worst = max(worst, slope)
    assert worst >= 0.99 * float(L)


@pytest.mark.parametrize("seed", [2024, 11, 99])
@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_bound_covers_gp_prior_draws(kernel, seed):
    """Functions drawn from the GP prior (same hyperparameters as the model) on training and test
    points jointly; noisy training targets; 5 runs x 2 outputs = 10 draws per seed, per-run
    inputs. Measured (seed 2024): Lemma 1 held at 100 % of the test points, 99.2 % of the errors
    lay within 2.576 sigma, 94.8-95.5 % within 1.96 sigma, max |z| 3.6; sqrt(beta) = 10.7.
    Lemma 1 must hold at >= 1 - delta of the test points of every draw, and the standardised
    errors must be calibrated (>= 95 % inside 2.576 sigma pooled; nominal 99 %)."""
    R, m, N, Q = 5, 2, 60, 300
    ls, s2, noise = 0.6, 1.0, 0.1
    delta = 0.01
    g = torch.Generator().manual_seed(seed)
    pts = -2 + 4 * torch.rand(R, N + Q, 2, generator=g, dtype=F64)
    f = torch.empty(R, N + Q, m, dtype=F64)
    for r in range(R):
        K = ref_kernel(kernel, pts[r], pts[r], ls, s2) + 1e-9 * torch.eye(N + Q, dtype=F64)
        Lc = torch.linalg.cholesky(K)
        f[r] = Lc @ torch.randn(N + Q, m, generator=g, dtype=F64)
    y = f[:, :N] + noise * torch.randn(R, N, m, generator=g, dtype=F64)
    data = make_data(pts[:, :N], y, [noise, noise], [[-2.0, 2.0], [-2.0, 2.0]])
    gp = MultiOutputGP(data, kernel=kernel, lengthscale=ls, signal_std=math.sqrt(s2))
    bound = ErrorBound.from_gp(gp, delta=delta, samples=256, generator=g)
    xq = pts[:, N:]
    with torch.no_grad():
        mean, var = gp.posterior(xq)
    # sanity: the model is the one we think (paper eqs. 3-4)
    mu0, v0 = ref_posterior(
        kernel, pts[0, :N], y[0, :, 0], xq[0], ls, s2, noise**2, jitter=GP_JITTER
    )
    torch.testing.assert_close(mean[0, :, 0], mu0, rtol=0, atol=1e-8)
    torch.testing.assert_close(var[0, :, 0], v0, rtol=0, atol=1e-8)

    err = (f[:, N:] - mean).abs()
    eta = bound.eta(var.sqrt())
    covered = (err <= eta).to(F64).mean(dim=1)  # (R, m)
    assert (covered >= 1 - delta).all(), covered
    z = err / var.sqrt()
    assert (z <= 2.576).to(F64).mean() >= 0.95
    assert (z <= 5.0).to(F64).mean() >= 0.999


@pytest.mark.parametrize("delta", [0.0, -0.1, 0.5, 0.7, 1.0, float("nan")])
def test_delta_outside_range_raises(delta):
    gp = _gp()
    with pytest.raises(ValueError, match=r"delta") as info:
        ErrorBound.from_gp(gp, delta=delta, samples=8)
    assert isinstance(info.value, ValueRangeError)


@pytest.mark.parametrize("tau", [0.0, -1e-10, float("nan")])
def test_tau_nonpositive_raises(tau):
    gp = _gp()
    with pytest.raises(ValueRangeError, match=r"tau"):
        ErrorBound.from_gp(gp, delta=0.01, tau=tau, samples=8)
    box = torch.tensor(paper_box(2), dtype=F64)
    with pytest.raises(ValueRangeError, match=r"tau"):
        beta_constant(0.01, tau, box)


def test_beta_constant_delta_range():
    box = torch.tensor(paper_box(2), dtype=F64)
    for delta in (0.0, 1.0, 1.5):
        with pytest.raises(ValueRangeError, match=r"delta"):
            beta_constant(delta, 1e-10, box)
    # delta in [1/m, 1) is valid for beta itself, only the m-output bound excludes it
    assert beta_constant(0.6, 1e-10, box) > 0


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
@pytest.mark.parametrize("shared", [False, True])
def test_closed_form_mean_gradient_norm_matches_autograd_and_differences(kernel, shared):
    """L_d's closed form (bound._max_mean_gradient_norm) against autograd of the posterior mean
    (to 1e-12) and against the central differences it replaced (to their ~1e-8 error), with
    per-output (ARD) or shared hyperparameters; Kronecker posteriors keep the differences."""
    from ptsf_torch.learning.bound import _max_gradient_norm, _max_mean_gradient_norm

    # shared: one factorisation for all runs (grid inputs, dense to skip the Kronecker path)
    gp = _gp(kernel, "grid" if shared else "uniform", ard=not shared, structure="dense")
    if not shared:  # distinct per-run/per-output hyperparameters
        f = torch.tensor([[[[0.8, 1.3]], [[1.1, 0.9]]], [[[1.2, 0.7]], [[0.9, 1.0]]]], dtype=F64)
        with torch.no_grad():
            gp.set_hyperparameters(lengthscale=gp.lengthscale.detach() * f)
            gp.commit_hyperparameters()
    pts = -2 + 4 * torch.rand(2, 40, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    with torch.no_grad():  # as in ErrorBound.from_gp
        assert gp._shared() == shared  # both layouts of the posterior cache
        closed = _max_mean_gradient_norm(gp, pts, 1.0)
    assert closed is not None and closed.shape == (2, 2)
    x = pts.clone().requires_grad_(True)
    mean = gp.posterior(x, return_var=False)[0]  # (R, Q, m)
    grads = torch.stack(
        [torch.autograd.grad(mean[..., j].sum(), x, retain_graph=True)[0] for j in range(2)], -1
    )  # (R, Q, d, m)
    ref = grads.norm(dim=-2).amax(dim=1)
    torch.testing.assert_close(closed, ref, rtol=1e-12, atol=1e-13)
    fd = _max_gradient_norm(lambda z: gp.posterior(z, return_var=False)[0], pts, gp, 1.0)
    torch.testing.assert_close(closed, fd, rtol=1e-7, atol=1e-9)
    if kernel == "rbf" and shared:
        grid = _gp(kernel, "grid", ard=False)
        with torch.no_grad():  # the Kronecker posterior is built under no_grad only
            assert "kron" in grid.posterior_cache()
            assert _max_mean_gradient_norm(grid, pts, 1.0) is None


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
@pytest.mark.parametrize("shared", [False, True])
def test_mean_gradient_norm_in_run_blocks_equals_one_block(monkeypatch, kernel, shared):
    """L_d's maximisation in blocks of one run (POSTERIOR_BLOCK_ELEMENTS; the point chunks of
    MEAN_GRADIENT_CHUNK_POINTS // R unchanged) is bit-identical to one block of both runs."""
    import ptsf_torch.learning.bound as bound_module

    gp = _gp(kernel, "grid" if shared else "uniform", ard=not shared, structure="dense")
    pts = -2 + 4 * torch.rand(2, 40, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    N = gp.data.num_points
    with torch.no_grad():
        one = bound_module._max_mean_gradient_norm(gp, pts, 2.0)
        monkeypatch.setattr(bound_module, "POSTERIOR_BLOCK_ELEMENTS", 2 * 40 * N)  # < 1 run
        blocked = bound_module._max_mean_gradient_norm(gp, pts, 2.0)
    assert one.shape == (2, 2) and bool((one > 0).all())
    assert torch.equal(one, blocked)


def test_bound_of_a_kronecker_gp_factorises_nothing_densely(monkeypatch):
    """ErrorBound.from_gp is called with autograd on (app.compose): building L_d must not turn the
    Kronecker posterior of a grid GP into a dense Cholesky (it did: ~18 s of the default
    experiment's 900-point GP). The bound equals the one built under no_grad."""
    grid = _gp("rbf", "grid", ard=False)
    gen = torch.Generator
    with torch.no_grad():
        ref = ErrorBound.from_gp(grid, samples=32, generator=gen().manual_seed(1))
    fresh = _gp("rbf", "grid", ard=False)

    def no_dense(*args, **kwargs):
        raise AssertionError("dense Cholesky of a Kronecker GP")

    monkeypatch.setattr(torch.linalg, "cholesky", no_dense)
    assert torch.is_grad_enabled()
    bound = ErrorBound.from_gp(fresh, samples=32, generator=gen().manual_seed(1))
    assert "kron" in fresh._cache
    for name in ("gamma", "L_mu", "L_sigma", "L_d"):
        torch.testing.assert_close(getattr(bound, name), getattr(ref, name), rtol=0, atol=0)


def test_scaled_bound_multiplies_eta_and_rejects_nonpositive():
    gp = _gp()
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(0))
    sigma = torch.rand(
        gp.runs, 5, gp.num_outputs, dtype=F64, generator=torch.Generator().manual_seed(1)
    )
    half = bound.scaled(0.35)
    torch.testing.assert_close(half.eta(sigma), 0.35 * bound.eta(sigma), rtol=1e-14, atol=0)
    assert half.details["eta_scale"] == 0.35 and bound.scale is None  # the original unchanged
    with pytest.raises(ValueRangeError, match="eta_scale"):
        bound.scaled(0.0)
