"""The RKHS-norm error bound (ErrorBound.from_rkhs, Fiedler, Scherer and Trimpe, AAAI 2021,
Theorem 1): beta_j against an independent dense computation (Kronecker and Cholesky paths of
the model), coverage of functions of known RKHS norm in the uniform check, a planted violation,
the BOUNDS registry and argument validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from learning_helpers import F64, dataset, make_data, ref_kernel, ref_posterior

from ptsf_torch.core.exceptions import ConfigError, ShapeError, ValueRangeError
from ptsf_torch.learning import ErrorBound, MultiOutputGP, grid_points
from ptsf_torch.learning.bound import BOUNDS, build_bound
from ptsf_torch.learning.coverage import uniform_check
from ptsf_torch.learning.data import InputMap

LS, SIGNAL, NOISE = 0.6, 1.3, 0.2
JITTER = 1e-10  # the regulariser lambda = noise variance + 1e-10


def _gp(layout, noise_std=None, runs=3, **kw):
    data = dataset(layout, runs=runs, num_points=36, noise=NOISE)
    return MultiOutputGP(data, lengthscale=LS, signal_std=SIGNAL, noise_std=noise_std, **kw)


def _ref_beta(X, noise_var, B, Rn, delta, ls=LS, signal_var=SIGNAL**2):
    """beta = B + R / sqrt(lam) sqrt(logdet(lbar/lam K + lbar I) - 2 log delta), numpy slogdet."""
    K = ref_kernel("rbf", X, X, ls, signal_var).numpy()
    lam = noise_var + JITTER
    lbar = max(1.0, lam)
    sign, logdet = np.linalg.slogdet(lbar / lam * K + lbar * np.eye(K.shape[0]))
    assert sign > 0
    return B + Rn / math.sqrt(lam) * math.sqrt(logdet - 2.0 * math.log(delta))


def _ref_scale(gp, B, Rn, delta, noise_var):
    R, m = gp.runs, gp.num_outputs
    out = torch.empty(R, m, dtype=F64)
    for r in range(R):
        X = gp.data.inputs[r if gp.data.inputs.shape[0] > 1 else 0]
        for j in range(m):
            out[r, j] = _ref_beta(X, noise_var[j], B[j], Rn[j], delta)
    return out


# ------------------------------------------------------------------------------------ beta
@pytest.mark.parametrize("layout", ["grid", "uniform"])
@pytest.mark.parametrize(
    ("norm_bound", "noise_bound"),
    [(2.0, None), ([0.5, 4.0], None), (2.0, 0.05), ([1.0, 3.0], [0.3, 0.0])],
)
@pytest.mark.parametrize("delta", [0.01, 0.2])
def test_beta_matches_dense_computation(layout, norm_bound, noise_bound, delta):
    gp = _gp(layout)
    with torch.no_grad():
        kron = "kron" in gp.posterior_cache()
    assert kron == (layout == "grid")  # grid: Kronecker eigenvalues; uniform: dense Cholesky
    bound = ErrorBound.from_rkhs(
        gp, norm_bound=norm_bound, noise_bound=noise_bound, delta=delta, check_norm=False
    )
    B = np.broadcast_to(np.asarray(norm_bound, dtype=float), (2,))
    Rn = np.broadcast_to(
        np.asarray(NOISE if noise_bound is None else noise_bound, dtype=float), (2,)
    )
    ref = _ref_scale(gp, B, Rn, delta, [NOISE**2] * 2)
    assert bound.kind == "rkhs" and bound.scale.shape == (3, 2)
    torch.testing.assert_close(bound.scale, ref, rtol=1e-10, atol=1e-10)
    assert bound.beta == pytest.approx(float(ref.max()) ** 2, rel=1e-10)
    assert bound.delta == delta
    for name in ("gamma", "L_mu", "L_sigma", "L_d", "L_k"):
        t = getattr(bound, name)
        assert t.shape == (3, 2) and float(t.abs().max()) == 0.0
    if noise_bound is not None and np.ndim(noise_bound) and noise_bound[1] == 0.0:
        # no noise: beta is the norm bound
        torch.testing.assert_close(bound.scale[:, 1], torch.full((3,), 3.0, dtype=F64))
    report = bound.report()
    assert report["kind"] == "rkhs" and report["delta"] == delta
    assert report["norm_bound"] == pytest.approx(B.tolist())
    assert report["noise_bound"] == pytest.approx(Rn.tolist())
    torch.testing.assert_close(
        torch.tensor(report["scale"]["max"], dtype=F64), ref.amax(0), rtol=1e-10, atol=0
    )


def test_beta_kronecker_equals_dense_structure():
    """The same grid model with structure='dense' gives the same beta (Cholesky log det)."""
    a = ErrorBound.from_rkhs(_gp("grid"), norm_bound=[1.0, 2.0], check_norm=False)
    gp_dense = _gp("grid", structure="dense")
    with torch.no_grad():
        assert "L" in gp_dense.posterior_cache()
    b = ErrorBound.from_rkhs(gp_dense, norm_bound=[1.0, 2.0], check_norm=False)
    torch.testing.assert_close(a.scale, b.scale, rtol=1e-11, atol=0)


@pytest.mark.parametrize("layout", ["grid", "uniform"])
def test_beta_with_gp_noise_above_one_and_per_output_noise(layout):
    """lambda > 1 makes lbar = lambda (the log det term loses its N log(lbar/lambda) part); a GP
    noise different from the data noise: R defaults to the data noise, lambda is the GP's."""
    gp = _gp(layout, noise_std=[1.5, 0.3])
    bound = ErrorBound.from_rkhs(gp, norm_bound=2.0, check_norm=False)
    ref = _ref_scale(gp, [2.0, 2.0], [NOISE, NOISE], 0.01, [1.5**2, 0.3**2])
    torch.testing.assert_close(bound.scale, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("layout", ["grid", "uniform"])
def test_beta_default_noise_bound_is_the_data_noise_per_output(layout):
    """Data noise std (0.1, 0.3) per output: R_j and lambda_j both differ per output (on the
    grid one Cholesky factor per output, no Kronecker path)."""
    base = dataset(layout, runs=3, num_points=36, noise=NOISE)
    data = make_data(base.inputs, base.targets, [0.1, 0.3], base.box)
    gp = MultiOutputGP(data, lengthscale=LS, signal_std=SIGNAL)
    with torch.no_grad():
        assert "kron" not in gp.posterior_cache()
    bound = ErrorBound.from_rkhs(gp, norm_bound=[2.0, 1.0], delta=0.02, check_norm=False)
    ref = _ref_scale(gp, [2.0, 1.0], [0.1, 0.3], 0.02, [0.1**2, 0.3**2])
    torch.testing.assert_close(bound.scale, ref, rtol=1e-10, atol=1e-10)
    assert bound.report()["noise_bound"] == pytest.approx([0.1, 0.3])


def test_beta_after_per_run_hyperparameters():
    """Per-run lengthscales (set_hyperparameters override): a factor per run."""
    gp = _gp("grid")
    ls = torch.tensor([0.4, 0.6, 0.9], dtype=F64).reshape(3, 1, 1, 1).expand(3, 2, 1, 1)
    gp.set_hyperparameters(lengthscale=ls.clone())
    bound = ErrorBound.from_rkhs(gp, norm_bound=1.0, check_norm=False)
    X = gp.data.inputs[0]
    for r, lr in enumerate([0.4, 0.6, 0.9]):
        ref = _ref_beta(X, NOISE**2, 1.0, NOISE, 0.01, ls=lr)
        assert float(bound.scale[r, 0]) == pytest.approx(ref, rel=1e-10)
        assert float(bound.scale[r, 1]) == pytest.approx(ref, rel=1e-10)


# ------------------------------------------------------------------------------------- eta
def test_eta_scales_per_output_and_run():
    gp = _gp("uniform")
    bound = ErrorBound.from_rkhs(gp, norm_bound=[1.0, 5.0], check_norm=False)
    g = torch.Generator().manual_seed(1)
    sigma = torch.rand(3, 4, 5, 2, generator=g, dtype=F64)
    eta = bound.eta(sigma)
    assert eta.shape == sigma.shape
    torch.testing.assert_close(eta, bound.scale[:, None, None, :] * sigma, rtol=0, atol=1e-15)
    # beta_2 - beta_1 = 4 exactly (same noise and log det for both outputs of a run)
    torch.testing.assert_close(
        bound.scale[:, 1] - bound.scale[:, 0], torch.full((3,), 4.0, dtype=F64), rtol=0, atol=1e-12
    )
    ones = torch.ones(3, 7, 2, dtype=F64)
    e1 = bound.eta(ones)
    assert (e1[..., 1] > e1[..., 0]).all()
    # per-run log dets differ for per-run inputs
    assert not torch.allclose(bound.scale[0], bound.scale[1])
    sub = bound.subset([2, 0])
    torch.testing.assert_close(sub.scale, bound.scale[[2, 0]], rtol=0, atol=0)
    assert sub.kind == "rkhs"
    torch.testing.assert_close(sub.eta(sigma[[2, 0]]), eta[[2, 0]], rtol=0, atol=0)


# --------------------------------------------------------------- coverage of RKHS functions
class RKHSFunction:
    """f_r(q) = sum_i a_ri k(q, z_i) with the rbf kernel k of lengthscale ``ls`` and signal
    variance ``s2``; every run's a_r is rescaled to RKHS norm ``norm`` (||f||^2 = a^T K_zz a).
    Called on states ``(R, Q, 2d)`` (positions first)."""

    def __init__(self, runs, centers, ls, s2, norm, gen):
        self.z, self.ls, self.s2 = centers, ls, s2
        a = torch.randn(runs, centers.shape[0], generator=gen, dtype=F64)
        Kzz = ref_kernel("rbf", centers, centers, ls, s2)
        norms = torch.sqrt(torch.einsum("ri,ij,rj->r", a, Kzz, a))
        self.a = a * (norm / norms)[:, None]
        self.norms = torch.sqrt(torch.einsum("ri,ij,rj->r", self.a, Kzz, self.a))
        self.d = centers.shape[1]

    def __call__(self, states):
        q = states[..., : self.d]  # (R, Q, d)
        sq = ((q[:, :, None, :] - self.z[None, None]) / self.ls).pow(2).sum(-1)
        return (self.s2 * torch.exp(-0.5 * sq) * self.a[:, None, :]).sum(-1, keepdim=True)


def _rkhs_setup(d, seed, runs=20, norm=2.0, n_per_axis=None, noise=0.1, layout="uniform"):
    g = torch.Generator().manual_seed(seed)
    box = torch.tensor([[-3.0, 3.0]] * d, dtype=F64)
    centers = box[:, 0] + (box[:, 1] - box[:, 0]) * torch.rand(6 * d, d, generator=g, dtype=F64)
    f = RKHSFunction(runs, centers, LS, SIGNAL**2, norm, g)
    if layout == "grid":
        X = grid_points(box, n_per_axis**d).unsqueeze(0)
    else:
        X = box[:, 0] + (box[:, 1] - box[:, 0]) * torch.rand(runs, 25 * d, d, generator=g)
        X = X.to(F64)
    imap = InputMap("x1", d, 2 * d)
    states = imap.to_state(X).expand(runs, -1, -1)
    y = f(states) + noise * torch.randn(runs, X.shape[1], 1, generator=g, dtype=F64)
    # d = 2 uses one output for an RKHS function of both positions: targets (R, N, 1) need m = 1
    data = make_data(X, y, [noise], box)
    gp = MultiOutputGP(data, lengthscale=LS, signal_std=SIGNAL, ard=False)
    return gp, f, imap


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rkhs_function_of_known_norm_is_covered_1d(seed):
    gp, f, imap = _rkhs_setup(1, seed, norm=2.0)
    torch.testing.assert_close(f.norms, torch.full((20,), 2.0, dtype=F64))
    bound = ErrorBound.from_rkhs(gp, norm_bound=float(f.norms.max()) * 1.0, delta=0.01)
    out = uniform_check(gp, bound, f, imap, resolution=201)
    assert out["check"] == {"method": "grid", "resolution": 201, "points": 201}
    assert out["coverage"] == 1.0
    assert float(out["per_run"].max()) <= 1.0
    # independent recomputation of the per-run worst ratio on the same points
    xq = torch.linspace(-3.0, 3.0, 201, dtype=F64)[:, None]
    per_run = torch.empty(20, dtype=F64)
    for r in range(20):
        X, y = gp.data.inputs[r], gp.data.targets[r, :, 0]
        mu, var = ref_posterior("rbf", X, y, xq, LS, SIGNAL**2, 0.1**2, jitter=JITTER)
        beta = _ref_beta(X, 0.1**2, 2.0, 0.1, 0.01)
        err = (f(imap.to_state(xq[None]).expand(20, -1, -1))[r, :, 0] - mu).abs()
        per_run[r] = (err / (beta * var.clamp_min(0).sqrt())).max()
    torch.testing.assert_close(out["per_run"], per_run, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_rkhs_function_of_known_norm_is_covered_2d_grid(seed):
    """2-D inputs on a full grid (the Kronecker path), resolution 201 x 201."""
    gp, f, imap = _rkhs_setup(2, seed, runs=20, norm=3.0, n_per_axis=8, layout="grid")
    with torch.no_grad():
        assert "kron" in gp.posterior_cache()
    bound = ErrorBound.from_rkhs(gp, norm_bound=3.0)
    out = uniform_check(gp, bound, f, imap, resolution=201)
    assert out["check"]["points"] == 201**2
    assert out["coverage"] == 1.0
    assert 0.0 < float(out["per_run"].max()) <= 1.0


def test_too_small_norm_bound_is_flagged():
    """B = 1e-3 ||f|| for an f of norm 1000 sampled at few points: the bound fails."""
    g = torch.Generator().manual_seed(4)
    runs = 10
    box = torch.tensor([[-3.0, 3.0]], dtype=F64)
    centers = torch.linspace(-2.7, 2.7, 7, dtype=F64)[:, None]
    f = RKHSFunction(runs, centers, LS, SIGNAL**2, 1000.0, g)
    X = torch.linspace(-3.0, 3.0, 6, dtype=F64).reshape(1, 6, 1)
    imap = InputMap("x1", 1, 2)
    y = f(imap.to_state(X).expand(runs, -1, -1)) + 0.1 * torch.randn(runs, 6, 1, generator=g)
    gp = MultiOutputGP(make_data(X, y, [0.1], box), lengthscale=LS, signal_std=SIGNAL)
    small = ErrorBound.from_rkhs(gp, norm_bound=1e-3 * 1000.0, check_norm=False)
    out = uniform_check(gp, small, f, imap, resolution=201)
    assert out["coverage"] < 1.0
    assert out["worst"]["value"] > 1.0
    assert float(out["per_run"].max()) > 1.0
    assert out["worst"]["output"] == 0 and 0 <= out["worst"]["run"] < runs
    # the honest norm covers the same functions
    honest = ErrorBound.from_rkhs(gp, norm_bound=1000.0)
    assert uniform_check(gp, honest, f, imap, resolution=201)["coverage"] == 1.0


# --------------------------------------------------------------------- registry, validation
def test_build_bound_registry():
    assert set(BOUNDS) == {"lederer", "rkhs"}
    gp = _gp("uniform")
    a = build_bound("rkhs", gp, norm_bound=[1.0, 2.0], noise_bound=0.1, delta=0.05)
    b = ErrorBound.from_rkhs(gp, norm_bound=[1.0, 2.0], noise_bound=0.1, delta=0.05)
    assert a.kind == b.kind == "rkhs"
    torch.testing.assert_close(a.scale, b.scale, rtol=0, atol=0)
    assert a.beta == b.beta
    lederer = build_bound(
        "lederer", gp, delta=0.01, samples=16, generator=torch.Generator().manual_seed(0)
    )
    assert lederer.kind == "lederer" and lederer.scale is None
    with pytest.raises(ConfigError, match=r"^kind: expected") as info:
        build_bound("fiedler", gp, norm_bound=1.0)
    assert "rkhs" in str(info.value)


@pytest.mark.parametrize("norm_bound", [0.0, -1.0, [1.0, 0.0]])
def test_norm_bound_must_be_positive(norm_bound):
    gp = _gp("grid")
    with pytest.raises(ValueRangeError, match=r"^norm_bound: expected"):
        ErrorBound.from_rkhs(gp, norm_bound=norm_bound)


def test_bad_norm_and_noise_bound_shapes_and_signs():
    gp = _gp("grid")
    with pytest.raises(ShapeError, match=r"^norm_bound"):
        ErrorBound.from_rkhs(gp, norm_bound=[1.0, 2.0, 3.0])
    with pytest.raises(ValueRangeError, match=r"^noise_bound: expected"):
        ErrorBound.from_rkhs(gp, norm_bound=1.0, noise_bound=-0.1)
    with pytest.raises(TypeError):
        ErrorBound.from_rkhs(gp)  # norm_bound is required (keyword-only)


@pytest.mark.parametrize("delta", [0.5, 0.7, 1.0, 0.0, -0.1])
def test_delta_range(delta):
    gp = _gp("grid")  # m = 2: delta must lie in (0, 1/2)
    with pytest.raises(ValueRangeError, match=r"^delta: expected") as info:
        ErrorBound.from_rkhs(gp, norm_bound=1.0, delta=delta)
    assert "1/m" in str(info.value)


def test_delta_just_below_one_over_m_is_accepted():
    gp = _gp("grid")
    bound = ErrorBound.from_rkhs(gp, norm_bound=1.0, delta=0.49, check_norm=False)
    ref = _ref_scale(gp, [1.0, 1.0], [NOISE, NOISE], 0.49, [NOISE**2] * 2)
    torch.testing.assert_close(bound.scale, ref, rtol=1e-10, atol=1e-10)
    # m = 1 model: delta up to (not incl.) 1
    gp1, _, _ = _rkhs_setup(1, 0, runs=2)
    ErrorBound.from_rkhs(gp1, norm_bound=1.0, delta=0.9, check_norm=False)
    with pytest.raises(ValueRangeError, match=r"^delta"):
        ErrorBound.from_rkhs(gp1, norm_bound=1.0, delta=1.0)


# ------------------------------------------------------------- B from the data (lower bound)
def _tiny_gp(X, y, noise=0.1):
    box = torch.tensor([[-3.0, 3.0]], dtype=F64)
    return MultiOutputGP(make_data(X, y, [noise], box), lengthscale=LS, signal_std=SIGNAL)


@pytest.mark.parametrize("shared", [True, False])
def test_rkhs_norm_lower_bound_closed_form_on_a_tiny_case(shared):
    """Three points, one output: with eps^2 = R^2 (N + 2 sqrt(N t) + 2 t), t = log(1/delta),
    the bound is max over the lambda grid of y^T (K + lambda I)^-1 y - eps^2 / lambda (shared
    inputs: the grid of rkhs_norm_lower_bound) or its value at the GP's lambda (per-run inputs);
    the posterior mean's norm is sqrt(alpha^T K alpha)."""
    from ptsf_torch.learning.bound import RKHS_LAMBDA_GRID, rkhs_norm_lower_bound

    X = torch.tensor([[[-1.0], [0.2], [1.5]]], dtype=F64)
    y = torch.tensor([[[2.0], [-1.0], [3.0]]], dtype=F64)
    if not shared:
        X, y = torch.cat([X, X + 0.1]), torch.cat([y, 2 * y])
    gp = _tiny_gp(X, y)
    delta, R = 0.05, torch.tensor([0.1], dtype=F64)
    out = rkhs_norm_lower_bound(gp, noise_bound=R, delta=delta)
    N, t = 3, math.log(1 / delta)
    eps2 = 0.01 * (N + 2 * math.sqrt(N * t) + 2 * t)
    lam_gp = 0.01 + JITTER
    for r in range(X.shape[0]):
        K = ref_kernel("rbf", X[r], X[r], LS, SIGNAL**2).numpy()
        yr = y[r, :, 0].numpy()

        def value(lam, K=K, yr=yr):
            return float(yr @ np.linalg.solve(K + lam * np.eye(N), yr)) - eps2 / lam

        if shared:
            top = float(np.linalg.eigvalsh(K).max()) + lam_gp
            grid = np.logspace(math.log10(lam_gp * 1e-3), math.log10(top * 1e3), RKHS_LAMBDA_GRID)
            ref = max([value(lam_gp)] + [value(lam) for lam in grid])
        else:
            ref = value(lam_gp)
        assert float(out["lower_bound"][r, 0]) == pytest.approx(math.sqrt(max(ref, 0.0)), rel=1e-8)
        alpha = np.linalg.solve(K + lam_gp * np.eye(N), yr)
        mean_norm = math.sqrt(float(alpha @ K @ alpha))
        assert float(out["posterior_mean_norm"][r, 0]) == pytest.approx(mean_norm, rel=1e-8)


@pytest.mark.parametrize("seed", [0, 1])
def test_rkhs_norm_lower_bound_is_below_the_true_norm_and_not_vacuous(seed):
    """Functions of known RKHS norm 3 on a 12-point grid: the lower bound is <= 3 in every run
    (sound) and above 1 (informative)."""
    gp, f, _ = _rkhs_setup(1, seed, runs=20, norm=3.0, n_per_axis=12, layout="grid", noise=0.05)
    from ptsf_torch.learning.bound import rkhs_norm_lower_bound

    out = rkhs_norm_lower_bound(gp, noise_bound=torch.tensor([0.05], dtype=F64), delta=0.01)
    low = out["lower_bound"][:, 0]
    assert (low <= f.norms + 1e-9).all() and (low > 1.0).all()


def test_a_norm_bound_below_the_data_lower_bound_is_refused():
    """rkhs_norm below what the data need: a ValueRangeError naming rkhs_norm with both
    numbers, before any bound is built; at or above the lower bound it is accepted."""
    from ptsf_torch.learning.bound import rkhs_norm_lower_bound

    gp, f, _ = _rkhs_setup(1, 0, runs=4, norm=3.0, n_per_axis=12, layout="grid", noise=0.05)
    low = rkhs_norm_lower_bound(gp, noise_bound=torch.tensor([0.05], dtype=F64), delta=0.01)
    need = float(low["lower_bound"].max())
    with pytest.raises(ValueRangeError, match=r"^rkhs_norm: expected a norm bound B >= ") as info:
        ErrorBound.from_rkhs(gp, norm_bound=0.5 * need, noise_bound=0.05)
    assert f"{need:.4g}" in str(info.value) and f"(got {0.5 * need!r})" in str(info.value)
    ok = ErrorBound.from_rkhs(gp, norm_bound=need * 1.0001, noise_bound=0.05)
    assert ok.details["norm_needed"]["lower_bound_max"][0] == pytest.approx(need)
