"""Marginal-likelihood fitting of MultiOutputGP: hyperparameter recovery, batch independence,
loss history and argument validation."""

from __future__ import annotations

import pytest
import torch
from learning_helpers import F64, make_data, ref_kernel

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.learning import MultiOutputGP

TRUE_LS, TRUE_SIGNAL, NOISE = 0.7, 1.0, 0.1


def _prior_data(runs=2, m=2, n=200, seed=42):
    """1-D inputs on [-5, 5] (about 14 lengthscales), targets drawn from the rbf GP prior with
    lengthscale 0.7 and signal std 1, plus N(0, 0.1^2) noise; every run has its own inputs."""
    g = torch.Generator().manual_seed(seed)
    X = -5 + 10 * torch.rand(runs, n, 1, generator=g, dtype=F64)
    f = torch.empty(runs, n, m, dtype=F64)
    for r in range(runs):
        K = ref_kernel("rbf", X[r], X[r], TRUE_LS, TRUE_SIGNAL**2) + 1e-9 * torch.eye(n, dtype=F64)
        f[r] = torch.linalg.cholesky(K) @ torch.randn(n, m, generator=g, dtype=F64)
    y = f + NOISE * torch.randn(runs, n, m, generator=g, dtype=F64)
    return make_data(X, y, [NOISE] * m, [[-5.0, 5.0]])


@pytest.fixture(scope="module")
def prior_data():
    return _prior_data()


@pytest.fixture(scope="module")
def adam_fit(prior_data):
    gp = MultiOutputGP(prior_data, kernel="rbf", lengthscale=0.3, signal_std=1.0)
    losses = gp.fit(iterations=150, lr=0.05, optimizer="adam", progress=False)
    return gp, losses


def test_fit_recovers_lengthscale(adam_fit):
    """Start 0.3, truth 0.7. Measured (seed 42, 2 runs x 2 outputs): 0.762, 0.649, 0.662, 0.705
    (adam 150 steps; lbfgs reaches the same optimum). Each within 25 %, the mean within 10 %."""
    gp, _ = adam_fit
    ls = gp.lengthscale.detach().reshape(-1)
    assert ls.shape == (4,)
    assert ((ls - TRUE_LS).abs() <= 0.25 * TRUE_LS).all(), ls
    assert abs(float(ls.mean()) - TRUE_LS) <= 0.10 * TRUE_LS, ls
    sig = gp.outputscale.detach().sqrt().reshape(-1)
    assert ((sig > 0.5) & (sig < 2.0)).all(), sig
    # noise was not learnt: it stays at the data's noise std
    torch.testing.assert_close(gp.noise.detach(), torch.full((2, 2), NOISE**2, dtype=F64))
    assert not gp.model.training


@pytest.fixture(scope="module")
def lbfgs_fit(prior_data):
    gp = MultiOutputGP(prior_data, kernel="rbf", lengthscale=0.3, signal_std=1.0)
    losses = gp.fit(iterations=10, lr=1.0, optimizer="lbfgs", progress=False)
    return gp, losses


def test_lbfgs_reaches_same_optimum(lbfgs_fit, adam_fit):
    gp_adam, _ = adam_fit
    gp, losses = lbfgs_fit
    assert losses[-1] < losses[0]
    torch.testing.assert_close(gp.lengthscale, gp_adam.lengthscale, rtol=1e-2, atol=0)
    torch.testing.assert_close(gp.outputscale, gp_adam.outputscale, rtol=1e-2, atol=0)


def test_fit_learns_noise_when_asked(prior_data):
    gp = MultiOutputGP(
        prior_data, kernel="rbf", lengthscale=0.3, signal_std=1.0, noise_std=0.3, learn_noise=True
    )
    gp.fit(iterations=10, lr=1.0, optimizer="lbfgs", progress=False)
    noise_std = gp.noise.detach().sqrt()
    assert ((noise_std - NOISE).abs() <= 0.25 * NOISE).all(), noise_std


def assert_adam_converged(losses: list[float], reference: list[float]) -> None:
    """Adam (lr 0.05, 150 steps) against the L-BFGS optimum of the same loss (strong Wolfe line
    search, 10 x 20 iterations: its last losses agree to 1e-12, a converged local optimum):

    - the final loss is within 2e-6 of that optimum (measured 0.4e-7 .. 6.3e-7 on the data
      seeds 42 and 0-6) and not materially below it;
    - the loss decreases strictly while far from the optimum (first 20 steps; the first rise
      was measured at steps 21-24: Adam's momentum then overshoots);
    - no rise exceeds 2 % of the total decrease (measured at most 0.6 %: the overshoots are
      small), and the last 30 losses lie within 1e-5 of the optimum (measured <= 4e-6 on
      seeds 42, 0-3)."""
    best = reference[-1]
    assert max(reference[-3:]) - min(reference[-3:]) <= 1e-12
    assert -1e-9 <= losses[-1] - best <= 2e-6, (losses[-1], best)
    assert all(b < a for a, b in zip(losses[:20], losses[1:21]))
    drop = losses[0] - best
    assert drop > 0.5  # the fit has work to do (measured 0.69 .. 0.74)
    assert max(b - a for a, b in zip(losses[:-1], losses[1:])) <= 0.02 * drop
    assert max(losses[-30:]) - best <= 1e-5


def test_fit_losses_decrease(adam_fit, lbfgs_fit):
    _, losses = adam_fit
    assert len(losses) == 150 and all(isinstance(v, float) for v in losses)
    assert losses[-1] <= min(losses) + 1e-6 * abs(min(losses))
    assert_adam_converged(losses, lbfgs_fit[1])


@pytest.mark.parametrize("ard", [False, True])
def test_batched_fit_equals_separate_fits(ard):
    """Runs are independent GPs: fitting R = 2 runs (different inputs and targets) as one batch
    gives the same hyperparameters as fitting each run alone (Adam is element-wise)."""
    data = _prior_data(runs=2, m=2, n=60, seed=7)
    if ard:  # 2-D inputs so ARD has two lengthscales
        g = torch.Generator().manual_seed(8)
        extra = -5 + 10 * torch.rand(2, 60, 1, generator=g, dtype=F64)
        data = make_data(
            torch.cat([data.inputs, extra], -1),
            data.targets,
            data.noise_std,
            [[-5.0, 5.0], [-5.0, 5.0]],
        )
    kw = dict(kernel="matern52", lengthscale=0.4, signal_std=1.0, ard=ard)
    batched = MultiOutputGP(data, **kw)
    batched_losses = batched.fit(iterations=40, lr=0.05, progress=False)
    xq = -4 + 8 * torch.rand(
        2, 9, data.inputs.shape[-1], generator=torch.Generator().manual_seed(9), dtype=F64
    )
    with torch.no_grad():
        b_mean, b_var = batched.posterior(xq)
    sep_losses = 0.0
    for r in range(2):
        sub = make_data(data.inputs[r : r + 1], data.targets[r : r + 1], data.noise_std, data.box)
        single = MultiOutputGP(sub, **kw)
        losses = single.fit(iterations=40, lr=0.05, progress=False)
        sep_losses += losses[-1]
        torch.testing.assert_close(
            batched.lengthscale[r : r + 1], single.lengthscale, rtol=1e-6, atol=1e-9
        )
        torch.testing.assert_close(
            batched.outputscale[r : r + 1], single.outputscale, rtol=1e-6, atol=1e-9
        )
        with torch.no_grad():
            s_mean, s_var = single.posterior(xq[r : r + 1])
        torch.testing.assert_close(b_mean[r : r + 1], s_mean, rtol=0, atol=1e-6)
        torch.testing.assert_close(b_var[r : r + 1], s_var, rtol=0, atol=1e-6)
    # the batch loss is the sum of the per-run losses
    assert batched_losses[-1] == pytest.approx(sep_losses, rel=1e-9)
    assert not torch.equal(batched.lengthscale[0], batched.lengthscale[1])


def test_fit_zero_iterations_changes_nothing(prior_data):
    gp = MultiOutputGP(prior_data, lengthscale=0.3)
    before = gp.hyperparameters()
    assert gp.fit(iterations=0, progress=False) == []
    assert gp.hyperparameters() == before


def test_fit_argument_errors(prior_data):
    gp = MultiOutputGP(prior_data)
    with pytest.raises(ConfigError, match=r"^optimizer: expected"):
        gp.fit(iterations=1, optimizer="sgd", progress=False)
    with pytest.raises(ValueRangeError, match=r"^iterations: expected"):
        gp.fit(iterations=-1, progress=False)
    with pytest.raises(ValueRangeError, match=r"^lr: expected"):
        gp.fit(iterations=1, lr=0.0, progress=False)
