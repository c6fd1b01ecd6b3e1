"""Online GP updates (learning.online): block-Cholesky appends equal a full refit on the same data,
the data budget, reset, the bound's gamma and the acceleration-residual measurement."""

from __future__ import annotations

import pytest
import torch
from learning_helpers import F64, dataset, ref_posterior

from ptsf_torch.core.settings import GP_JITTER
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.learning import ErrorBound, MultiOutputGP
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.online import OnlineGP, OnlineGPModel
from ptsf_torch.sim.rollout import integrator_step


def _gp(layout, kernel="rbf", per_output=False, runs=3):
    data = dataset(layout, runs=runs, num_points=36, noise=0.05, seed=1)
    gp = MultiOutputGP(data, kernel=kernel, lengthscale=0.7, signal_std=1.3)
    if per_output:  # different hyperparameters per run and output: no shared factor
        with torch.no_grad():
            base = gp.model.covar_module.base_kernel
            ls = 0.5 + 0.1 * torch.arange(runs * 2, dtype=F64).reshape(runs, 2, 1, 1)
            base.lengthscale = ls
            gp.model.covar_module.outputscale = 1.0 + 0.2 * torch.rand(runs, 2, dtype=F64)
    return gp


def _grow(online: OnlineGP, steps: int, seed: int):
    """Random online points; each run accepts a random subset (different counts per run)."""
    g = torch.Generator().manual_seed(seed)
    R = online.runs
    for _ in range(steps):
        x = 4 * torch.rand(R, 2, generator=g, dtype=F64) - 2
        y = torch.randn(R, 2, generator=g, dtype=F64)
        online.add(x, y, torch.rand(R, generator=g) < 0.7)


@pytest.mark.parametrize(
    "layout, kernel, per_output",
    [
        ("grid", "rbf", False),  # one shared offline factor for all runs and outputs
        ("uniform", "matern52", False),  # per-run inputs
        ("grid", "rbf", True),  # per-run, per-output hyperparameters
        ("grid", "rq", False),
    ],
)
def test_online_updates_equal_full_refit(layout, kernel, per_output):
    gp = _gp(layout, kernel, per_output)
    online = OnlineGP(gp, budget=12)
    _grow(online, steps=15, seed=2)
    counts = online.count.tolist()
    assert max(counts) <= 12 and len(set(counts)) > 1  # runs hold different numbers of points
    xq = 4 * torch.rand(gp.runs, 25, 2, generator=torch.Generator().manual_seed(3), dtype=F64) - 2
    mean, var = online.posterior(xq)
    ls, os_, noise = gp.lengthscale.detach(), gp.outputscale.detach(), gp.noise.detach()
    alpha = None if gp.rq_alpha is None else gp.rq_alpha.detach()
    for r in range(gp.runs):
        X, Y = online.data(r)
        assert X.shape[0] == 36 + counts[r]
        for j in range(2):
            m_ref, v_ref = ref_posterior(
                kernel,
                X,
                Y[:, j],
                xq[r],
                ls[r, j, 0],
                float(os_[r, j]),
                float(noise[r, j]),
                alpha=1.0 if alpha is None else float(alpha[r, j]),
                jitter=GP_JITTER,
            )
            torch.testing.assert_close(mean[r, :, j], m_ref, rtol=0, atol=1e-8)
            torch.testing.assert_close(var[r, :, j], v_ref, rtol=0, atol=1e-8)


def test_online_equals_multioutputgp_refit_on_the_same_data():
    """Against the package's own batched GP fitted from scratch on offline + online points (one
    run, so that the inputs are shared)."""
    gp = _gp("grid", runs=1)
    online = OnlineGP(gp, budget=20)
    _grow(online, steps=20, seed=4)
    X, Y = online.data(0)
    from ptsf_torch.learning import TrainingData

    refit = MultiOutputGP(
        TrainingData(X.unsqueeze(0), Y.unsqueeze(0), gp.data.noise_std, gp.data.box),
        kernel="rbf",
        lengthscale=0.7,
        signal_std=1.3,
        structure="dense",
    )
    xq = torch.linspace(-2, 2, 40, dtype=F64).reshape(1, 20, 2)
    m1, v1 = online.posterior(xq)
    m2, v2 = refit.posterior(xq)
    torch.testing.assert_close(m1, m2, rtol=0, atol=1e-8)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-8)


def test_budget_reset_and_offline_posterior():
    gp = _gp("grid")
    online = OnlineGP(gp, budget=3)
    xq = torch.rand(3, 7, 2, dtype=F64)
    m0, v0 = online.posterior(xq)
    mg, vg = gp.posterior(xq)
    torch.testing.assert_close(m0, mg, rtol=0, atol=1e-9)
    torch.testing.assert_close(v0, vg, rtol=0, atol=1e-9)
    x, y = torch.zeros(3, 2, dtype=F64), torch.ones(3, 2, dtype=F64)
    added = [online.add(x + 0.1 * k, y) for k in range(5)]
    assert added == [3, 3, 3, 0, 0] and online.count.tolist() == [3, 3, 3]
    # measured points shrink the variance there
    _, v_new = online.posterior(torch.zeros(3, 1, 2, dtype=F64))
    _, v_old = gp.posterior(torch.zeros(3, 1, 2, dtype=F64))
    assert bool((v_new < 0.5 * v_old).all())
    online.reset()
    m1, v1 = online.posterior(xq)
    torch.testing.assert_close(m1, m0, rtol=0, atol=0)
    torch.testing.assert_close(v1, v0, rtol=0, atol=0)


def test_gamma_uses_the_grown_data():
    gp = _gp("grid")
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(0))
    online = OnlineGP(gp, budget=10)
    torch.testing.assert_close(online.gamma(bound), bound.gamma)  # no online point yet
    online.add(
        torch.zeros(3, 2, dtype=F64), torch.ones(3, 2, dtype=F64), torch.tensor([1, 0, 1]).bool()
    )
    g = online.gamma(bound)
    torch.testing.assert_close(g[1], bound.gamma[1])
    # hand-computed Lemma 1 gamma of run 0 from its data (N = 37, ||alpha|| by a dense solve)
    X, Y = online.data(0)
    from learning_helpers import ref_kernel

    K = ref_kernel("rbf", X, X, 0.7, 1.3**2) + (gp.noise[0, 0] + GP_JITTER) * torch.eye(
        37, dtype=F64
    )
    a = torch.linalg.solve(K, Y)  # (N, m)
    from ptsf_torch.learning.kernels import lipschitz_constant

    L_k = lipschitz_constant("rbf", gp.lengthscale, gp.outputscale)[0]
    tau = bound.tau
    L_mu = L_k * 37**0.5 * a.norm(dim=0)
    omega = torch.sqrt(2 * tau * L_k * (1 + 37 / (gp.noise[0] + GP_JITTER) * 1.3**2))
    ref = (bound.L_d[0] + bound.beta**0.5 * omega / tau + L_mu) * tau
    torch.testing.assert_close(g[0], ref, rtol=1e-9, atol=0)


def test_midpoint_residual_recovers_d():
    """y = (dq(k+1) - dq(k))/dt - f(xbar) - g(xbar) u at the midpoint equals d(xbar) to O(dt^2);
    the one-sided residual at x_k is off by O(dt)."""
    robot = TwoLinkArm()
    d = SinusoidalUncertainty([[5.0, 0.0], [0.0, 5.0]], [[0.0, 3.0], [3.0, 0.0]], [0.0, 30.0])
    plant = Plant(robot, d)
    g = torch.Generator().manual_seed(5)
    x0 = torch.cat(
        [torch.rand(4, 2, generator=g, dtype=F64), torch.randn(4, 2, generator=g, dtype=F64)], -1
    )
    u = 10 * torch.randn(4, 2, generator=g, dtype=F64)
    dt = 1e-3
    x1 = integrator_step(plant, x0, u, dt, "rk4")
    data = dataset("grid", runs=4, num_points=16, seed=6)
    gp = MultiOutputGP(data)
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(0))
    model = OnlineGPModel(gp, bound, InputMap("x1", 2, 4), robot, noise_std=0.0)
    xbar, y = model.measurement(x0, u, x1, dt)
    err_mid = float((y - d(xbar)).abs().max())
    f, gm = robot.f_and_g(x0)
    y_one = (x1[:, 2:] - x0[:, 2:]) / dt - f - (gm @ u.unsqueeze(-1)).squeeze(-1)
    err_one = float((y_one - d(x0)).abs().max())
    assert err_mid < 2e-3 and err_one > 50 * err_mid, (err_mid, err_one)  # |d| ~ 30
    # second order: halving dt quarters the midpoint error
    x_half = integrator_step(plant, x0, u, dt / 2, "rk4")
    xbar2, y2 = model.measurement(x0, u, x_half, dt / 2)
    ratio = err_mid / float((y2 - d(xbar2)).abs().max())
    assert 3.5 < ratio < 4.5, ratio
    exact = OnlineGPModel(
        gp, bound, InputMap("x1", 2, 4), robot, target="exact", d_true=d, noise_std=0.0
    )
    torch.testing.assert_close(exact.measurement(x0, u, x1, dt)[1], d(xbar))


def test_record_follows_the_update_rule():
    """Every ``every``-th step a point is added where the posterior std exceeds min_std, up to
    the budget; reset drops everything."""
    robot = TwoLinkArm()
    data = dataset("grid", runs=2, num_points=16, seed=7)
    gp = MultiOutputGP(data)
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(0))
    model = OnlineGPModel(gp, bound, InputMap("x1", 2, 4), robot, budget=4, every=2, min_std=0.0)
    x = torch.zeros(2, 4, dtype=F64)
    u = torch.zeros(2, 2, dtype=F64)
    for k in range(12):
        model.record(k * 1e-3, x + 0.01 * k, u)
    assert model.online.count.tolist() == [4, 4]  # 11 pairs -> 5 candidates, budget 4
    mu, eta = model(x)
    assert mu.shape == (2, 2) and eta.shape == (2, 2) and bool((eta > 0).all())
    model.reset()
    assert model.online.count.tolist() == [0, 0]
    strict = OnlineGPModel(gp, bound, InputMap("x1", 2, 4), robot, every=1, min_std=10.0)
    for k in range(5):
        strict.record(k * 1e-3, x + 0.01 * k, u)
    assert strict.online.count.tolist() == [0, 0]  # sigma <= signal std 1 < min_std


def test_online_with_a_prior_mean_equals_a_refit_with_the_same_mean():
    """With a constant prior mean c (learning.means) the online GP fits the residual y - c of
    every appended point: equal to a GP on offline + online data with the same fixed c."""
    data = dataset("grid", runs=2, num_points=36, noise=0.05, seed=1)
    gp = MultiOutputGP(data, lengthscale=0.7, signal_std=1.3, prior_mean="constant")
    c = gp.prior_mean.constant.detach().clone()
    assert (c.abs() > 1e-3).all()  # a real constant, not zero
    online = OnlineGP(gp, budget=10)
    _grow(online, steps=10, seed=5)
    xq = torch.linspace(-2, 2, 30, dtype=F64).reshape(1, 15, 2)
    mean, var = online.posterior(xq)
    from ptsf_torch.learning import TrainingData

    for r in range(2):
        X, Y = online.data(r)
        refit = MultiOutputGP(
            TrainingData(X.unsqueeze(0), Y.unsqueeze(0), gp.data.noise_std, gp.data.box),
            lengthscale=0.7,
            signal_std=1.3,
            structure="dense",
            prior_mean="constant",
            mean_estimate="fixed",
            mean_value=c[r].tolist(),
        )
        m2, v2 = refit.posterior(xq)
        torch.testing.assert_close(mean[r], m2[0], rtol=0, atol=1e-8)
        torch.testing.assert_close(var[r], v2[0], rtol=0, atol=1e-8)
