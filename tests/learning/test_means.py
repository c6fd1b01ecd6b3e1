"""Prior means of MultiOutputGP (learning.means): the closed-form (GLS) marginal-likelihood
constant and its posterior std, data mean and fixed constants, a prior mean function, the
posterior mu = m(x) + k^T (K + s_n^2 I)^-1 (y - m(X)) on the dense and the Kronecker path
against independent closed forms and GPyTorch, fit(), subset(), save/load and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from learning_helpers import F64, dataset, make_data, ref_kernel, ref_posterior

from ptsf_torch.core.exceptions import ConfigError, ShapeError
from ptsf_torch.learning import MultiOutputGP
from ptsf_torch.learning.means import MEAN_ESTIMATES, PRIOR_MEANS, PriorMean

LS, SIGNAL, NOISE = 0.6, 1.3, 0.2
JITTER = 1e-10  # the regulariser added to the noise variance (stated by the model's docs)
LAYOUTS = ("grid", "uniform")
OFFSET = 5.0  # a constant planted in the targets, so that the constant mean matters


def _data(layout, runs=3, offset=OFFSET, seed=0):
    data = dataset(layout, runs=runs, num_points=36, noise=NOISE, seed=seed)
    data.targets = data.targets + offset
    return data


def _gp(data, **kw):
    args = dict(lengthscale=LS, signal_std=SIGNAL)
    args.update(kw)
    return MultiOutputGP(data, kernel="rbf", **args)


def _queries(runs=3, q=19, seed=7, lo=-2.5, hi=2.5, d=2):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(runs, q, d, generator=g, dtype=F64)


def _inputs(data, r):
    return data.inputs[r if data.inputs.shape[0] > 1 else 0]


def _gls(X, y, ls, signal_var, noise_var):
    """c = argmin_c (y - c 1)^T A^-1 (y - c 1) by whitening with numpy (A = L L^T), and the
    std (1^T A^-1 1)^-1/2."""
    K = ref_kernel("rbf", X, X, ls, signal_var).numpy()
    A = K + (noise_var + JITTER) * np.eye(K.shape[0])
    L = np.linalg.cholesky(A)
    w = np.linalg.solve(L, np.ones(K.shape[0]))
    z = np.linalg.solve(L, y.numpy())
    c = np.linalg.lstsq(w[:, None], z, rcond=None)[0][0]
    return float(c), float(1.0 / np.sqrt(w @ w))


def _reference(data, xq, mean_fn=None, constant=None, ls=LS, signal_var=SIGNAL**2, noise=None):
    """Plain-torch posterior per run and output: ref_posterior on y - m(X), plus m(x)."""
    R, _, m = data.targets.shape
    noise = data.noise_std**2 if noise is None else noise
    mean = torch.empty(R, xq.shape[1], m, dtype=F64)
    var = torch.empty_like(mean)
    for r in range(R):
        X = _inputs(data, r)
        for j in range(m):
            prior_X = torch.zeros(X.shape[0], dtype=F64)
            prior_q = torch.zeros(xq.shape[1], dtype=F64)
            if constant is not None:
                prior_X = prior_X + constant[r, j]
                prior_q = prior_q + constant[r, j]
            if mean_fn is not None:
                prior_X = prior_X + mean_fn(X[None])[0, :, j]
                prior_q = prior_q + mean_fn(xq[r][None])[0, :, j]
            nv = float(noise[j]) if torch.as_tensor(noise).ndim else float(noise)
            mu, v = ref_posterior(
                "rbf", X, data.targets[r, :, j] - prior_X, xq[r], ls, signal_var, nv, jitter=JITTER
            )
            mean[r, :, j], var[r, :, j] = mu + prior_q, v
    return mean, var


def nominal(x):
    """A prior mean function of the GP input ``(R, ..., 2) -> (R, ..., 2)``."""
    return 2.0 * x[..., :1] + torch.sin(x)


# ----------------------------------------------------------------------------- ml constant
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("noise", [(0.2, 0.2), (0.1, 0.35)])
def test_ml_constant_is_the_gls_estimate(layout, noise):
    """Per run and output, for shared grid inputs and per-run uniform inputs, equal and distinct
    noise levels per output (one factor for all, one per output, one per run)."""
    base = _data(layout)
    data = make_data(base.inputs, base.targets, list(noise), base.box)
    gp = _gp(data, prior_mean="constant", mean_estimate="ml")
    c, std = gp.prior_mean.constant.detach(), gp.prior_mean_std
    assert c.shape == std.shape == (3, 2)
    assert not gp.prior_mean.constant.requires_grad
    for r in range(3):
        for j in range(2):
            ref_c, ref_std = _gls(
                _inputs(data, r), data.targets[r, :, j], LS, SIGNAL**2, noise[j] ** 2
            )
            assert float(c[r, j]) == pytest.approx(ref_c, rel=1e-9, abs=1e-9)
            assert float(std[r, j]) == pytest.approx(ref_std, rel=1e-9)
    # the targets carry a planted offset of 5: the estimate is near it and differs per run
    assert (c - OFFSET).abs().max() < 1.5
    assert not torch.allclose(c[0], c[1])
    # distinct noise per output gives distinct stds (output j's A has its own noise)
    assert (std[:, 0] != std[:, 1]).all() == (noise[0] != noise[1])


def test_ml_constant_maximises_the_marginal_likelihood():
    """The log marginal likelihood (written out) is stationary and maximal in c at the estimate."""
    data = _data("uniform")
    gp = _gp(data, prior_mean="constant")
    for r, j in [(0, 0), (2, 1)]:
        X, y = _inputs(data, r), data.targets[r, :, j]
        A = ref_kernel("rbf", X, X, LS, SIGNAL**2) + (NOISE**2 + JITTER) * torch.eye(36, dtype=F64)

        def lml(c, X=X, y=y, A=A):
            e = y - c
            return -0.5 * e @ torch.linalg.solve(A, e) - 0.5 * torch.logdet(A)

        c = gp.prior_mean.constant[r, j].detach().clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(lml(c), c)
        assert abs(float(grad)) < 1e-8
        for eps in (-0.05, 0.05):
            assert float(lml(c.detach() + eps)) < float(lml(c.detach()))


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("structure", ["dense", "auto"])
def test_constant_mean_posterior_matches_closed_form_and_gpytorch(layout, structure):
    data = _data(layout)
    gp = _gp(data, prior_mean="constant", structure=structure)
    xq = _queries()
    with torch.no_grad():
        mean, var = gp.posterior(xq)
        kron = "kron" in gp.posterior_cache()
    assert kron == (layout == "grid" and structure == "auto")
    c = gp.prior_mean.constant.detach()
    ref_mean, ref_var = _reference(data, xq, constant=c)
    assert mean.shape == var.shape == (3, 19, 2)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)
    # the variance does not depend on the prior mean
    zero_var = _gp(data, structure=structure).posterior(xq)[1].detach()
    torch.testing.assert_close(var, zero_var, rtol=0, atol=1e-10)
    g_mean, g_var = gp.gpytorch_posterior(xq)
    torch.testing.assert_close(mean, g_mean.detach(), rtol=0, atol=1e-8)
    torch.testing.assert_close(var, g_var.detach(), rtol=0, atol=1e-8)


def test_constant_mean_posterior_with_autograd_equals_no_grad():
    """Outside no_grad the grid model takes the dense path; both give the same numbers."""
    data = _data("grid")
    gp = _gp(data, prior_mean="constant")
    xq = _queries()
    with torch.no_grad():
        m0, v0 = gp.posterior(xq)
    m1, v1 = gp.posterior(xq.clone().requires_grad_(True))
    torch.testing.assert_close(m1.detach(), m0, rtol=0, atol=1e-9)
    torch.testing.assert_close(v1.detach(), v0, rtol=0, atol=1e-9)


# -------------------------------------------------------------------- data mean and fixed
@pytest.mark.parametrize("layout", LAYOUTS)
def test_data_mean_constant(layout):
    data = _data(layout)
    gp = _gp(data, prior_mean="constant", mean_estimate="data_mean")
    expected = data.targets.mean(dim=1)  # (R, m)
    torch.testing.assert_close(gp.prior_mean.constant.detach(), expected, rtol=0, atol=1e-12)
    assert gp.prior_mean_std is None
    xq = _queries()
    with torch.no_grad():
        mean, var = gp.posterior(xq)
    ref_mean, ref_var = _reference(data, xq, constant=expected)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)


@pytest.mark.parametrize("value", [2.5, [1.0, -3.0]])
def test_fixed_constant(value):
    data = _data("uniform")
    gp = _gp(data, prior_mean="constant", mean_estimate="fixed", mean_value=value)
    expected = torch.tensor(value, dtype=F64).expand(3, 2)
    torch.testing.assert_close(gp.prior_mean.constant.detach(), expected, rtol=0, atol=0)
    assert gp.prior_mean_std is None
    xq = _queries()
    with torch.no_grad():
        mean, _ = gp.posterior(xq)
    ref_mean, _ = _reference(data, xq, constant=expected)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    # estimate_prior_mean leaves a fixed value alone
    gp.estimate_prior_mean()
    torch.testing.assert_close(gp.prior_mean.constant.detach(), expected, rtol=0, atol=0)


def test_changing_the_constant_invalidates_the_cache():
    data = _data("grid")
    gp = _gp(data, prior_mean="constant", mean_estimate="fixed", mean_value=1.0)
    xq = _queries()
    with torch.no_grad():
        gp.posterior(xq)  # builds the cache with c = 1
        gp.prior_mean.constant.fill_(4.0)
        mean, _ = gp.posterior(xq)
    ref_mean, _ = _reference(data, xq, constant=torch.full((3, 2), 4.0, dtype=F64))
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)


# -------------------------------------------------------------------------- mean function
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("structure", ["dense", "auto"])
def test_function_mean_posterior(layout, structure):
    data = dataset(layout, runs=3, num_points=36, noise=NOISE)
    # targets = the nominal function plus the sinusoidal residual of the helper data set
    data.targets = data.targets + nominal(data.inputs).expand(3, -1, -1)
    gp = _gp(data, prior_mean="function", mean_function=nominal, structure=structure)
    assert gp.prior_mean.kind == "function"
    torch.testing.assert_close(gp.prior_mean.constant.detach(), torch.zeros(3, 2, dtype=F64))
    resid = data.targets - nominal(data.inputs)
    torch.testing.assert_close(gp.residual_targets(), resid, rtol=0, atol=1e-14)
    xq = _queries()
    with torch.no_grad():
        mean, var = gp.posterior(xq)
    ref_mean, ref_var = _reference(data, xq, mean_fn=nominal)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)
    g_mean, g_var = gp.gpytorch_posterior(xq)
    torch.testing.assert_close(mean, g_mean.detach(), rtol=0, atol=1e-8)
    torch.testing.assert_close(var, g_var.detach(), rtol=0, atol=1e-8)
    # far from the data the posterior mean reverts to the function, not to zero
    far = torch.tensor([[[9.0, -8.0]]], dtype=F64).expand(3, 1, 2)
    with torch.no_grad():
        mu_far, _ = gp.posterior(far)
    torch.testing.assert_close(mu_far, nominal(far), rtol=0, atol=1e-8)


def test_function_mean_of_wrong_shape_is_rejected():
    data = _data("grid")
    gp = _gp(data, prior_mean="function", mean_function=lambda x: x[..., :1])  # m = 2 expected
    with pytest.raises(ShapeError, match=r"^mean_function\(x\): expected"):
        gp.posterior(_queries())


# ------------------------------------------------------------------------------ zero mean
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("structure", ["dense", "auto"])
def test_zero_mean_is_the_paper_posterior(layout, structure):
    data = _data(layout)
    gp = _gp(data, structure=structure)
    assert gp.prior_mean.kind == "zero" and gp.prior_mean.is_zero
    assert gp.prior_mean_std is None
    assert float(gp.prior_mean.constant.abs().max()) == 0.0
    assert gp.residual_targets() is data.targets
    xq = _queries()
    with torch.no_grad():
        mean, var = gp.posterior(xq)
    ref_mean, ref_var = _reference(data, xq)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-8)


# --------------------------------------------------------------------- planted constant 30
def test_planted_constant_far_from_data():
    """targets = 30 + 0.5 sin(x): the constant mean reverts to c ~ 30 away from the data (box
    edge and outside), the zero mean reverts to 0 there, which the bound cannot cover."""
    g = torch.Generator().manual_seed(3)
    X = torch.linspace(-2.0, 2.0, 21, dtype=F64).reshape(1, 21, 1)
    y = 30.0 + 0.5 * torch.sin(X) + 0.01 * torch.randn(2, 21, 1, generator=g, dtype=F64)
    data = make_data(X, y, [0.01], [[-4.0, 4.0]])
    const = MultiOutputGP(data, lengthscale=0.5, signal_std=1.0, prior_mean="constant")
    zero = MultiOutputGP(data, lengthscale=0.5, signal_std=1.0)
    c = const.prior_mean.constant.detach()
    assert (c - 30.0).abs().max() < 0.5
    xq = torch.tensor([-4.0, 4.0, 10.0, -25.0], dtype=F64).reshape(1, 4, 1)
    with torch.no_grad():
        mu_c, var_c = const.posterior(xq)
        mu_z, var_z = zero.posterior(xq)
        inside_c, _ = const.posterior(X)
        inside_z, _ = zero.posterior(X)
    # both fit the data
    assert (inside_c - y).abs().max() < 0.05 and (inside_z - y).abs().max() < 0.05
    # far away (10, -25): exactly the prior means; at the box edge (4 lengthscales from the
    # data) close to them
    torch.testing.assert_close(mu_c[:, 2:], c[:, None, :].expand(2, 2, 1), rtol=0, atol=1e-9)
    assert mu_z[:, 2:].abs().max() < 1e-9
    assert (mu_c[:, :2] - c[:, None, :]).abs().max() < 1.0
    assert mu_z[:, :2].abs().max() < 5.0
    torch.testing.assert_close(var_c, var_z, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------ fit
def test_fit_ends_with_the_gls_constant_at_fitted_hyperparameters():
    data = _data("uniform", runs=2)
    gp = _gp(data, prior_mean="constant", mean_estimate="ml")
    c0 = gp.prior_mean.constant.detach().clone()
    losses = gp.fit(iterations=8, lr=0.1, progress=False)
    assert len(losses) == 8 and losses[-1] < losses[0]
    assert not gp.prior_mean.constant.requires_grad
    ls = gp.lengthscale.detach().reshape(2, 2)
    os_ = gp.outputscale.detach()
    noise = gp.noise.detach()
    assert (ls - LS).abs().max() > 0.05  # the kernel was actually fitted
    c = gp.prior_mean.constant.detach()
    for r in range(2):
        for j in range(2):
            ref_c, ref_std = _gls(
                _inputs(data, r),
                data.targets[r, :, j],
                float(ls[r, j]),
                float(os_[r, j]),
                float(noise[r, j]),
            )
            assert float(c[r, j]) == pytest.approx(ref_c, rel=1e-9, abs=1e-9)
            assert float(gp.prior_mean_std[r, j]) == pytest.approx(ref_std, rel=1e-9)
    assert not torch.equal(c, c0)
    # the posterior after fitting uses the new constant and hyperparameters
    xq = _queries(runs=2)
    with torch.no_grad():
        mean, _ = gp.posterior(xq)
    for r in range(2):
        for j in range(2):
            X, y = _inputs(data, r), data.targets[r, :, j]
            mu, _ = ref_posterior(
                "rbf", X, y - c[r, j], xq[r], float(ls[r, j]), float(os_[r, j]),
                float(noise[r, j]), jitter=JITTER,
            )  # fmt: skip
            torch.testing.assert_close(mean[r, :, j], mu + c[r, j], rtol=0, atol=1e-8)


@pytest.mark.parametrize("estimate", ["data_mean", "fixed"])
def test_fit_does_not_learn_a_non_ml_constant(estimate):
    data = _data("grid", runs=2)
    value = 1.5 if estimate == "fixed" else None
    gp = _gp(data, prior_mean="constant", mean_estimate=estimate, mean_value=value)
    c0 = gp.prior_mean.constant.detach().clone()
    gp.fit(iterations=3, lr=0.1, progress=False)
    torch.testing.assert_close(gp.prior_mean.constant.detach(), c0, rtol=0, atol=0)


# --------------------------------------------------------------------- subset, save, load
@pytest.mark.parametrize("layout", LAYOUTS)
def test_subset_keeps_per_run_constants(layout):
    data = _data(layout)
    gp = _gp(data, prior_mean="constant")
    idx = [2, 0]
    sub = gp.subset(idx)
    assert sub.runs == 2
    assert sub.prior_mean.kind == "constant" and sub.prior_mean.estimate == "ml"
    torch.testing.assert_close(
        sub.prior_mean.constant.detach(), gp.prior_mean.constant.detach()[idx], rtol=0, atol=0
    )
    torch.testing.assert_close(sub.prior_mean_std, gp.prior_mean_std[idx], rtol=0, atol=0)
    xq = _queries()
    with torch.no_grad():
        m_all, v_all = gp.posterior(xq)
        m_sub, v_sub = sub.posterior(xq[idx])
    torch.testing.assert_close(m_sub, m_all[idx], rtol=0, atol=1e-12)
    torch.testing.assert_close(v_sub, v_all[idx], rtol=0, atol=1e-12)


def test_subset_of_function_and_fixed_means():
    data = dataset("grid", runs=3, num_points=36, noise=NOISE)
    for kw in (
        dict(prior_mean="function", mean_function=nominal),
        dict(prior_mean="constant", mean_estimate="fixed", mean_value=[0.5, -1.0]),
    ):
        gp = _gp(data, **kw)
        sub = gp.subset([1])
        assert sub.prior_mean.kind == gp.prior_mean.kind
        assert sub.prior_mean.function is gp.prior_mean.function
        xq = _queries()
        with torch.no_grad():
            torch.testing.assert_close(
                sub.posterior(xq[1:2])[0], gp.posterior(xq)[0][1:2], rtol=0, atol=1e-12
            )


@pytest.mark.parametrize(
    "kw",
    [
        dict(prior_mean="constant", mean_estimate="ml"),
        dict(prior_mean="constant", mean_estimate="data_mean"),
        dict(prior_mean="constant", mean_estimate="fixed", mean_value=[2.0, -1.0]),
        dict(prior_mean="zero"),
    ],
)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_save_load_round_trip(tmp_path, kw, layout):
    data = _data(layout)
    gp = _gp(data, **kw)
    path = tmp_path / "gp.pt"
    gp.save(path)
    new = MultiOutputGP.load(path)
    assert new.prior_mean.kind == gp.prior_mean.kind
    assert new.prior_mean.estimate == gp.prior_mean.estimate
    torch.testing.assert_close(
        new.prior_mean.constant.detach(), gp.prior_mean.constant.detach(), rtol=0, atol=0
    )
    xq = _queries()
    with torch.no_grad():
        m0, v0 = gp.posterior(xq)
        m1, v1 = new.posterior(xq)
    torch.testing.assert_close(m1, m0, rtol=0, atol=0)
    torch.testing.assert_close(v1, v0, rtol=0, atol=0)


def test_save_load_keeps_a_changed_constant(tmp_path):
    """The loaded constant comes from the checkpoint, not from a new estimate."""
    data = _data("grid")
    gp = _gp(data, prior_mean="constant")
    with torch.no_grad():
        gp.prior_mean.constant.add_(0.25)
    gp.save(tmp_path / "gp.pt")
    new = MultiOutputGP.load(tmp_path / "gp.pt")
    torch.testing.assert_close(
        new.prior_mean.constant.detach(), gp.prior_mean.constant.detach(), rtol=0, atol=0
    )


def test_save_load_keeps_prior_mean_std(tmp_path):
    data = _data("grid")
    gp = _gp(data, prior_mean="constant", mean_estimate="ml")
    gp.save(tmp_path / "gp.pt")
    new = MultiOutputGP.load(tmp_path / "gp.pt")
    assert new.prior_mean_std is not None
    torch.testing.assert_close(new.prior_mean_std, gp.prior_mean_std, rtol=0, atol=1e-14)
    # a mean without a posterior std keeps None
    other = _gp(data, prior_mean="constant", mean_estimate="data_mean")
    other.save(tmp_path / "other.pt")
    assert MultiOutputGP.load(tmp_path / "other.pt").prior_mean_std is None


def test_save_load_function_mean(tmp_path):
    data = dataset("uniform", runs=3, num_points=36, noise=NOISE)
    gp = _gp(data, prior_mean="function", mean_function=nominal)
    path = tmp_path / "gp.pt"
    gp.save(path)
    with pytest.raises(ConfigError, match=r"^mean_function: expected") as info:
        MultiOutputGP.load(path)
    assert "mean_function" in str(info.value)
    new = MultiOutputGP.load(path, mean_function=nominal)
    assert new.prior_mean.kind == "function" and new.prior_mean.function is nominal
    xq = _queries()
    with torch.no_grad():
        torch.testing.assert_close(new.posterior(xq)[0], gp.posterior(xq)[0], rtol=0, atol=0)
    # a model saved without a function refuses one
    plain = _gp(data, prior_mean="constant")
    plain.save(tmp_path / "plain.pt")
    with pytest.raises(ConfigError, match=r"^mean_function: expected"):
        MultiOutputGP.load(tmp_path / "plain.pt", mean_function=nominal)


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    ("kw", "name"),
    [
        (dict(prior_mean="linear"), "prior_mean"),
        (dict(prior_mean="constant", mean_estimate="map"), "mean_estimate"),
        (dict(prior_mean="constant", mean_estimate="fixed"), "mean_value"),
        (dict(prior_mean="constant", mean_estimate="ml", mean_value=1.0), "mean_value"),
        (dict(prior_mean="zero", mean_value=1.0), "mean_value"),
        (dict(prior_mean="function"), "mean_function"),
        (dict(prior_mean="function", mean_function=3.0), "mean_function"),
        (dict(prior_mean="constant", mean_function=nominal), "mean_function"),
    ],
)
def test_bad_prior_mean_arguments(kw, name):
    data = _data("grid", runs=2)
    with pytest.raises(ConfigError) as info:
        _gp(data, **kw)
    msg = str(info.value)
    assert msg.startswith(f"{name}:") and "expected" in msg


def test_prior_mean_module_registry_and_wrong_length_value():
    assert PRIOR_MEANS == ("zero", "constant", "function")
    assert MEAN_ESTIMATES == ("ml", "data_mean", "fixed")
    mean = PriorMean("constant", torch.Size([3, 2]), estimate="fixed", value=[1.0, 2.0])
    out = mean.values(torch.zeros(1, 4, 5, 7))  # any inner shape; d_in is not used
    assert out.shape == (3, 4, 5, 2)
    torch.testing.assert_close(out[..., 1], torch.full((3, 4, 5), 2.0, dtype=F64))
    with pytest.raises(ShapeError, match=r"^mean_value"):
        PriorMean("constant", torch.Size([3, 2]), estimate="fixed", value=[1.0, 2.0, 3.0])
    assert math.isfinite(float(out.sum()))
