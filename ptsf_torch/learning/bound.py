"""Uniform error bound of the GP model (paper Lemma 1, after Lederer, Umlauft and Hirche,
"Uniform Error Bounds for Gaussian Process Regression with Application to Safe Control",
NeurIPS 2019, Theorem 3.1 and Corollary 3.1):

    Pr{ |d_j(x) - mu_j(x)| <= eta_j(x)  for all x in X } >= 1 - delta                (5)
    eta_j(x)   = sqrt(beta) sigma_j(x) + gamma_j
    beta       = 2 sum_{i=1..d} log( 0.5 sqrt(d) (xbar_i - xlow_i) / (tau delta) + 1/delta )
    gamma_j    = (L_d,j + sqrt(beta) L_sigma,j + L_mu,j) tau

over the GP input box [xlow, xbar] of dimension d (the paper writes d = mn because its GP input is
the whole state; with input x_1 the box is that of the joint positions). Lederer et al. give

    L_mu,j     = L_k sqrt(N) || (K_j + sigma_n^2 I)^-1 y_j ||                 (Lipschitz const. of mu)
    omega_j(t) = sqrt( 2 t L_k (1 + N ||(K_j + sigma_n^2 I)^-1|| max k) )     (modulus of continuity
                                                                              of sigma_j)
and gamma = (L_mu + L_d) tau + sqrt(beta) omega(tau). sigma is not Lipschitz in general (it is a
square root), so ptsf_torch reports L_sigma,j := omega_j(tau) / tau, which makes the paper's
formula for gamma identical to Lederer's. ||(K + sigma_n^2 I)^-1|| = 1 / lambda_min is computed
exactly when one factorisation is shared; otherwise the bound lambda_min >= sigma_n^2 is used
(conservative). L_k is the kernel's Lipschitz constant (kernels.lipschitz_constant).

L_d,j (the unknown function's Lipschitz constant) cannot be computed from the model; as Lederer
et al. suggest it is estimated from data: ``safety_factor`` times the largest posterior-mean
gradient norm (central differences) over ``samples`` uniform points of the box and the training
inputs. With a prior mean function m (learning.means) the posterior mean is m + k^T alpha and
L_mu,j gains the Lipschitz constant of m_j (its ``lipschitz`` attribute, else estimated the same
way); a constant mean adds nothing.

Lemma 1 assumes d_j - m_j is a *sample of the GP prior*. **Alternative (``kind="rkhs"``)** for a
deterministic d of bounded RKHS norm, ||d_j - m_j||_{k_j} <= B_j, with R-sub-Gaussian
measurement noise (Fiedler, Scherer and Trimpe, AAAI 2021, Theorem 1, a sharpening of Chowdhury
and Gopalan 2017, Theorem 2): with probability >= 1 - delta, for all x,

    |d_j(x) - mu_j(x)| <= beta_j sigma_j(x),
    beta_j = B_j + R_j / sqrt(lambda_j) sqrt( log det(lbar_j / lambda_j K_j + lbar_j I) - 2 log delta )

where lambda_j is the GP noise variance used in the posterior (the regulariser of K + lambda I),
lbar_j = max(1, lambda_j), and sigma_j the posterior std (eq. 4). Gaussian noise of std s is
s-sub-Gaussian, so R defaults to the data's noise std. There is no discretisation term (gamma =
0). ``BOUNDS`` maps the two kinds to their constructors.

**B from the data** (:func:`rkhs_norm_lower_bound`). B is the user's claim; the data refute a B
that is too small. For any f in the RKHS and any lambda > 0, ||y - f(X)||^2 + lambda ||f||_k^2 >=
lambda y^T (K + lambda I)^-1 y (the minimum of kernel ridge regression). With f = d_j - m_j and
y - f(X) = eps the noise, and ||eps||^2 <= R^2 (N + 2 sqrt(N t) + 2 t), t = log(1/delta), with
probability >= 1 - delta for R-sub-Gaussian noise (Hsu, Kakade and Zhang 2012, Theorem 1):

    ||d_j - m_j||_k^2 >= max_lambda  y^T (K + lambda I)^-1 y - R^2 (N + 2 sqrt(N t) + 2 t) / lambda

(y the targets minus the prior mean; maximised over a log grid of lambda where one
eigendecomposition of K serves all runs and outputs, else taken at the GP's lambda). This is a
lower bound on the B that d needs, at the same delta as the bound; ``from_rkhs`` refuses a
``norm_bound`` below it. It also reports the posterior mean's own norm ||mu_j - m_j||_k =
sqrt(alpha^T K alpha) (not a bound on ||d_j - m_j||: it includes fitted noise). See docs
(concepts, "When the RKHS bound applies") for why a Gaussian RKHS cannot hold a constant.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ptsf_torch.core.checks import as_vector
from ptsf_torch.core.exceptions import ConfigError, ValueRangeError, expected
from ptsf_torch.core.settings import (
    FLOAT64_ONLY,
    GP_JITTER,
    LIPSCHITZ_SAFETY_FACTOR,
    LIPSCHITZ_SAMPLES,
)
from ptsf_torch.learning.gp import POSTERIOR_BLOCK_ELEMENTS, MultiOutputGP, cache_of_runs
from ptsf_torch.learning.kernels import kernel_from_sqdist, kernel_matrix, lipschitz_constant

__all__ = [
    "ErrorBound",
    "beta_constant",
    "check_delta",
    "rkhs_norm_lower_bound",
    "BOUNDS",
    "build_bound",
]


def check_delta(delta: float, num_outputs: int) -> float:
    """``delta`` in (0, 1/m) (Theorem 1: the union bound over the m outputs gives probability
    1 - m delta); the one owner of this rule (the app checks it before training a GP)."""
    if not (0 < delta < 1.0 / num_outputs):
        raise ValueRangeError(
            expected(
                "delta",
                f"a number in (0, 1/m) = (0, {1.0 / num_outputs:.4g}) for m = {num_outputs}",
                delta,
            )
        )
    return float(delta)


def beta_constant(delta: float, tau: float, box: torch.Tensor) -> float:
    """beta_delta(tau) of Lemma 1 for the input ``box (d, 2)``."""
    if not (0 < delta < 1):
        raise ValueRangeError(expected("delta", "a number in (0, 1)", delta))
    if not tau > 0:
        raise ValueRangeError(expected("tau", "a number > 0", tau))
    d = box.shape[0]
    width = (box[:, 1] - box[:, 0]).double()
    return float(2 * torch.log(0.5 * math.sqrt(d) * width / (tau * delta) + 1 / delta).sum())


@dataclass
class ErrorBound:
    """eta_j(x) = s_j sigma_j(x) + gamma_j for every run and output, with s_j = sqrt(beta)
    (``kind="lederer"``, Lemma 1) or s_j = beta_j of the RKHS bound (``kind="rkhs"``, ``scale``).

    ``gamma, L_mu, L_sigma, L_d, L_k`` and ``scale`` have shape ``(R, m)``; ``beta`` is a float
    (for ``rkhs`` the largest beta_j^2, for reports).
    """

    beta: float
    gamma: torch.Tensor
    L_mu: torch.Tensor
    L_sigma: torch.Tensor
    L_d: torch.Tensor
    L_k: torch.Tensor
    delta: float
    tau: float
    kind: str = "lederer"
    #: per-run, per-output factor on sigma; None: sqrt(beta) for all
    scale: torch.Tensor | None = None
    #: kind-specific ingredients for the report (rkhs: B, R, log det)
    details: dict | None = None

    @classmethod
    def from_gp(
        cls,
        gp: MultiOutputGP,
        delta: float = 0.01,
        tau: float = 1e-10,
        safety_factor: float = LIPSCHITZ_SAFETY_FACTOR,
        samples: int = LIPSCHITZ_SAMPLES,
        generator: torch.Generator | None = None,
        num_outputs_union: int | None = None,
    ) -> ErrorBound:
        """Build the bound of a trained model. ``delta`` must lie in (0, 1/m) (Theorem 1: the
        union bound over the m outputs gives probability 1 - m delta)."""
        check_delta(delta, num_outputs_union or gp.num_outputs)
        if not tau > 0:
            raise ValueRangeError(expected("tau", "a number > 0", tau))
        if not safety_factor >= 1:
            raise ValueRangeError(expected("safety_factor", "a number >= 1", safety_factor))
        beta = beta_constant(delta, tau, gp.data.box)
        with torch.no_grad():
            cache = gp.posterior_cache()
            N = gp.data.num_points
            R, mo = gp.runs, gp.num_outputs
            L_k = lipschitz_constant(
                gp.kernel_name, gp.lengthscale, gp.outputscale, gp.rq_alpha
            )  # (R, m)
            L_mu = L_k * math.sqrt(N) * cache["alpha"].norm(dim=-1)
            if "lambda_min" in cache:
                inv_norm = torch.full(
                    (R, mo), 1.0 / cache["lambda_min"], dtype=L_k.dtype, device=L_k.device
                )
            elif cache["shared"]:
                L = cache["L"][0, 0]
                K = L @ L.T
                inv_norm = 1.0 / torch.linalg.eigvalsh(K)[0]
                inv_norm = inv_norm.expand(R, mo)
            else:
                inv_norm = 1.0 / gp.noise
            kmax = gp.outputscale
            omega = torch.sqrt(2 * tau * L_k * (1 + N * inv_norm * kmax))
            L_sigma = omega / tau
        pts = _gradient_points(gp, samples, generator)
        mean_fn = gp.prior_mean.function
        if mean_fn is not None:  # mu = m + k^T alpha: L_mu gains the mean function's constant
            L_m = getattr(mean_fn, "lipschitz", None)
            if L_m is None:
                L_m = _max_gradient_norm(gp.prior_mean.values, pts, gp, safety_factor)
            L_mu = L_mu + torch.as_tensor(L_m, dtype=L_mu.dtype, device=L_mu.device)
        L_d = _max_mean_gradient_norm(gp, pts, safety_factor)
        if L_d is None:  # a Kronecker posterior or a mean function: central differences
            L_d = _max_gradient_norm(
                lambda x: gp.posterior(x, return_var=False)[0], pts, gp, safety_factor
            )
        gamma = (L_d + math.sqrt(beta) * L_sigma + L_mu) * tau
        return cls(beta, gamma, L_mu, L_sigma, L_d, L_k, delta, tau)

    @classmethod
    def from_rkhs(
        cls,
        gp: MultiOutputGP,
        *,
        norm_bound: float | Sequence[float],
        noise_bound: float | Sequence[float] | None = None,
        delta: float = 0.01,
        num_outputs_union: int | None = None,
        check_norm: bool = True,
    ) -> ErrorBound:
        """The RKHS-norm bound (module docstring) for ||d_j - m_j||_k <= ``norm_bound`` (one
        number or one per output) and ``noise_bound``-sub-Gaussian noise (None: the data's
        noise std). ``delta`` in (0, 1/m) as for Lemma 1. ``check_norm``: refuse a
        ``norm_bound`` below the data's lower bound (:func:`rkhs_norm_lower_bound`; False only
        to study a deliberately wrong B)."""
        check_delta(delta, num_outputs_union or gp.num_outputs)
        dtype, device = gp.data.targets.dtype, gp.data.targets.device
        B = as_vector("norm_bound", norm_bound, gp.num_outputs, dtype=dtype, positive=True)
        if noise_bound is None:
            Rn = gp.data.noise_std.to(dtype)
        else:
            Rn = as_vector("noise_bound", noise_bound, gp.num_outputs, dtype=dtype)
            if not (Rn >= 0).all():
                raise ValueRangeError(expected("noise_bound", "numbers >= 0", noise_bound))
        B, Rn = B.to(device), Rn.to(device)
        needed = rkhs_norm_lower_bound(gp, noise_bound=Rn, delta=delta)
        if check_norm:
            _check_norm_bound(B, needed["lower_bound"], norm_bound)
        with torch.no_grad():
            lam = gp.noise.detach() + GP_JITTER  # (R, m): the regulariser of K + lambda I
            log_det = _log_det_regularised(gp).expand_as(lam)  # log det(K + lambda I)
            lbar = lam.clamp_min(1.0)
            N = gp.data.num_points
            info = N * torch.log(lbar / lam) + log_det  # log det(lbar/lambda K + lbar I)
            scale = B + Rn / lam.sqrt() * torch.sqrt(info - 2 * math.log(delta))
        zeros = torch.zeros_like(scale)
        details = {
            "norm_bound": B.tolist(),
            "noise_bound": Rn.tolist(),
            "log_det": {"mean": info.mean(0).tolist(), "max": info.amax(0).tolist()},
            "norm_needed": {
                "lower_bound_max": needed["lower_bound"].amax(0).tolist(),
                "posterior_mean_norm_max": needed["posterior_mean_norm"].amax(0).tolist(),
                "how": needed["how"],
            },
        }
        beta = float(scale.amax() ** 2)
        return cls(beta, zeros, zeros, zeros, zeros, zeros, delta, math.nan, "rkhs", scale, details)

    def subset(self, index) -> ErrorBound:
        """The bound of the runs ``index`` (the per-run ``(R, m)`` fields indexed; beta, delta and
        tau are shared): the partner of ``MultiOutputGP.subset`` for chunked simulation."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.gamma.device).reshape(-1)
        return ErrorBound(
            self.beta,
            *(getattr(self, k)[idx] for k in ("gamma", "L_mu", "L_sigma", "L_d", "L_k")),
            self.delta,
            self.tau,
            self.kind,
            None if self.scale is None else self.scale[idx],
            self.details,
        )

    def scaled(self, factor: float) -> ErrorBound:
        """The bound with eta multiplied by ``factor`` > 0 (s_j and gamma_j scaled): a
        measurement of the bound's conservatism (``bound.eta_scale``, e.g. the inverse of the
        measured worst ratio), not a bound with Lemma 1's probability unless ``factor`` >= 1."""
        if not factor > 0:
            raise ValueRangeError(expected("eta_scale", "a number > 0", factor))
        base = (
            self.scale
            if self.scale is not None
            else torch.full_like(self.gamma, math.sqrt(self.beta))
        )
        details = {**(self.details or {}), "eta_scale": float(factor)}
        return dataclasses.replace(
            self, scale=base * factor, gamma=self.gamma * factor, details=details
        )

    def eta(self, sigma: torch.Tensor) -> torch.Tensor:
        """eta ``(R, ..., m)`` from the posterior std ``sigma (R, ..., m)`` (eq. 5)."""
        g = self.gamma.to(sigma)
        g = g.reshape(g.shape[0], *([1] * (sigma.ndim - 2)), g.shape[1])
        if self.scale is None:
            return math.sqrt(self.beta) * sigma + g
        s = self.scale.to(sigma)
        return s.reshape(s.shape[0], *([1] * (sigma.ndim - 2)), s.shape[1]) * sigma + g

    def report(self) -> dict[str, object]:
        """The bound's ingredients (for metrics.json): beta and per-output statistics over runs."""

        def stats(t: torch.Tensor) -> dict[str, list[float]]:
            t = t.detach().cpu()
            return {"mean": t.mean(0).tolist(), "max": t.amax(0).tolist()}

        if self.kind in ("rkhs", "conformal"):
            return {
                "kind": self.kind,
                "delta": self.delta,
                "scale": stats(self.scale),
                **(self.details or {}),
            }
        return {
            "kind": self.kind,
            "delta": self.delta,
            "tau": self.tau,
            "beta": self.beta,
            "sqrt_beta": math.sqrt(self.beta),
            "gamma": stats(self.gamma),
            "L_mu": stats(self.L_mu),
            "L_sigma": stats(self.L_sigma),
            "L_d": stats(self.L_d),
            "L_k": stats(self.L_k),
        }


#: lambda grid of the RKHS-norm lower bound: this many log-spaced values per eigenvalue decade
RKHS_LAMBDA_GRID = 241


def rkhs_norm_lower_bound(
    gp: MultiOutputGP, *, noise_bound: torch.Tensor, delta: float
) -> dict[str, object]:
    """The smallest RKHS norm ||d_j - m_j||_k the data allow (module docstring, "B from the
    data"), ``(R, m)``, with probability >= 1 - ``delta``; and the posterior mean's norm
    sqrt(alpha^T K alpha) ``(R, m)``. ``noise_bound (m,)``: R of the R-sub-Gaussian noise."""
    with torch.no_grad():
        y = gp.residual_targets().detach().permute(0, 2, 1)  # (R, m, N)
        N = y.shape[-1]
        lam_gp = (gp.noise.detach() + GP_JITTER).to(y)  # (R, m)
        t = math.log(1.0 / delta)
        eps2 = noise_bound.to(y) ** 2 * (N + 2 * math.sqrt(N * t) + 2 * t)  # (m,)
        alpha = gp.posterior_cache()["alpha"].to(y).expand_as(y)
        fit = (alpha * y).sum(-1)  # y^T (K + lambda I)^-1 y at the GP's lambda
        mean_norm = (fit - lam_gp * alpha.pow(2).sum(-1)).clamp_min(0.0).sqrt()
        best = fit - eps2 / lam_gp
        how = "kernel ridge bound at the GP's noise variance"
        spectrum = _shared_spectrum(gp, y)
        if spectrum is not None:
            e, y_rot = spectrum  # (N,), (R, m, N)
            top = float(e.max()) + float(lam_gp.max())
            lams = torch.logspace(
                math.log10(float(lam_gp.min()) * 1e-3), math.log10(top * 1e3), RKHS_LAMBDA_GRID
            ).to(y)
            for lam in lams:  # (R, m) per lambda: bounded memory
                value = (y_rot.pow(2) / (e + lam)).sum(-1) - eps2 / lam
                best = torch.maximum(best, value)
            how = "kernel ridge bound maximised over the regulariser (eigendecomposition of K)"
    return {
        "lower_bound": best.clamp_min(0.0).sqrt(),
        "posterior_mean_norm": mean_norm,
        "how": how + f"; noise norm bound at delta = {delta:g} (Hsu-Kakade-Zhang)",
    }


#: largest N for which a dense shared K is eigendecomposed for the RKHS-norm lower bound
RKHS_DENSE_EIGH_POINTS = 4096


def _shared_spectrum(gp: MultiOutputGP, y: torch.Tensor):
    """Eigenvalues ``(N,)`` of the kernel matrix K shared by all runs and outputs and the
    targets ``y (R, m, N)`` in its eigenbasis, or None where K is not shared (per-run inputs
    or hyperparameters) or too large to decompose densely."""
    hyper = [gp.lengthscale, gp.outputscale] + ([] if gp.rq_alpha is None else [gp.rq_alpha])
    if not gp.data.shared_inputs or not all(bool((h == h[:1, :1]).all()) for h in hyper):
        return None
    cache = gp.posterior_cache()
    kron = cache.get("kron")
    if kron is not None:
        lams = []
        for u, ls in zip(kron.axes, kron.ls, strict=True):
            lams.append(
                torch.linalg.eigvalsh(torch.exp(-0.5 * ((u[:, None] - u[None, :]) / ls) ** 2))
            )
        e = (kron._outer([lam.clamp_min(0.0) for lam in lams]) * kron.s2).reshape(-1)
        Y = y.reshape(*y.shape[:2], *kron.shape)
        return e.to(y), kron._modes(Y, [Q.T for Q in kron.Q]).flatten(2)
    if y.shape[-1] > RKHS_DENSE_EIGH_POINTS:
        return None
    X = gp.data.inputs[0]
    ls = gp.lengthscale.detach()[0, 0]
    rq = None if gp.rq_alpha is None else gp.rq_alpha.detach()[0, 0]
    K = kernel_matrix(gp.kernel_name, X, X, ls, gp.outputscale.detach()[0, 0], rq)
    e, V = torch.linalg.eigh(K.to(y))
    return e.clamp_min(0.0), y @ V


def _check_norm_bound(B: torch.Tensor, needed: torch.Tensor, given) -> None:
    """A ValueRangeError naming ``rkhs_norm`` where ``B (m,)`` is below the data's lower bound
    ``needed (R, m)`` in some run: the bound would rest on an assumption the data refute."""
    worst = needed.amax(0)
    if bool((B >= worst).all()):
        return
    j = int(torch.argmax(worst - B))
    run = int(torch.argmax(needed[:, j]))
    raise ValueRangeError(
        expected(
            "rkhs_norm",
            f"a norm bound B >= {float(worst[j]):.4g} for output {j} (the smallest "
            f"||d_{j} - m_{j}||_k consistent with the data of run {run} at the bound's delta; "
            "a constant part of d is not in a Gaussian RKHS: give the GP a prior mean "
            "(gp.mean) that absorbs it, or a larger B)",
            given,
        )
    )


def _gradient_points(gp: MultiOutputGP, samples: int, generator) -> torch.Tensor:
    """``samples`` uniform points of the input box plus the training inputs, ``(R, Q, d_in)``."""
    box = gp.data.box
    u = torch.rand(samples, box.shape[0], generator=generator, dtype=box.dtype).to(box.device)
    pts = box[:, 0] + u * (box[:, 1] - box[:, 0])
    pts = pts.unsqueeze(0).expand(gp.runs, samples, box.shape[0])
    train = gp.data.inputs.expand(gp.runs, *gp.data.inputs.shape[1:])
    return torch.cat([pts, train], dim=1).detach()


#: (run, point) pairs per chunk of the gradient-norm maximisation (memory ~ this x N x 8 bytes)
GRADIENT_CHUNK_POINTS = 512 * 250


def _max_gradient_norm(fn, pts: torch.Tensor, gp: MultiOutputGP, factor: float) -> torch.Tensor:
    """``factor`` times the largest gradient norm of ``fn: (R, Q, d_in) -> (R, Q, m)`` over
    ``pts (R, Q, d_in)``, per run and output ``(R, m)``, by central differences (no autograd
    graph through the (R, Q, N) kernel rows: ~10x faster, accurate to ~1e-8 relative for a
    step of 1e-6 l)."""
    step = 1e-6 * float(gp.lengthscale.detach().min())
    d = pts.shape[-1]
    norms = torch.zeros(gp.runs, gp.num_outputs, dtype=pts.dtype, device=pts.device)
    # bounded memory: at most GRADIENT_CHUNK_POINTS (run, point) pairs of (.., N) kernel rows at
    # once (512 points per run up to R = 250: unchanged there; 8.7 GiB at R = 10000 before)
    size = min(512, max(1, GRADIENT_CHUNK_POINTS // gp.runs))
    with torch.no_grad():
        for chunk in pts.split(size, dim=1):
            sq = torch.zeros(
                gp.runs, chunk.shape[1], gp.num_outputs, dtype=pts.dtype, device=pts.device
            )
            for i in range(d):
                e = torch.zeros(d, dtype=pts.dtype, device=pts.device)
                e[i] = step
                sq += ((fn(chunk + e) - fn(chunk - e)) / (2 * step)) ** 2
            norms = torch.maximum(norms, sq.sqrt().amax(dim=1))
    return factor * norms.detach()


#: (run, point) pairs per chunk of the closed-form mean-gradient maximisation (memory ~ this x
#: m x N x 8 bytes per temporary; the maximum does not depend on the chunking)
MEAN_GRADIENT_CHUNK_POINTS = 100 * 64


def _max_mean_gradient_norm(gp: MultiOutputGP, pts: torch.Tensor, factor: float):
    """``factor`` times max over ``pts (R, Q, d_in)`` of ||grad_x mu_j(x)|| per run and output
    ``(R, m)``, in closed form from the posterior cache (one kernel evaluation per point instead
    of the 2 d_in of central differences), or None where it does not apply (Kronecker posterior,
    a prior mean function: :func:`_max_gradient_norm` then).

    With mu_j(x) = m_j + sum_n alpha_jn kappa_j(sq_jn), sq_jn = sum_d (x_d - X_nd)^2 / l_jd^2
    (a constant prior mean m_j has no gradient) and kappa'_j = dkappa_j/dsq (autograd of the
    kernel profile, elementwise, exact):

        grad_x mu_j(x) = 2 / l_j^2 * (x sum_n w_jn - sum_n w_jn X_n),   w_jn = alpha_jn kappa'_j(sq_jn)

    This is the derivative of the function the central differences approximated (their error
    ~1e-8 relative); L_d enters gamma only as L_d tau (tau = 1e-10 by default).
    """
    with torch.no_grad():  # under autograd the cache would be a dense Cholesky: never Kronecker
        c = gp.posterior_cache()  # (the default experiment built it densely: +~18 s, measured)
    if "kron" in c or "kron_batch" in c or gp.prior_mean.function is not None:
        return None
    size = max(1, MEAN_GRADIENT_CHUNK_POINTS // gp.runs)
    # blocks of runs (each run's arithmetic unchanged: the products are batched over runs) whose
    # (runs, m, size, N) temporaries stay ~16 MB (cache-sized, no fresh pages per chunk)
    per_run = gp.num_outputs * size * c["alpha"].shape[-1]
    step = max(1, min(gp.runs, POSTERIOR_BLOCK_ELEMENTS // per_run))
    norms = [
        _mean_gradient_norms(gp.kernel_name, cache_of_runs(c, gp.runs, sl), pts[sl], size)
        for sl in (slice(i, i + step) for i in range(0, gp.runs, step))
    ]
    return factor * torch.cat(norms)


def _mean_gradient_norms(kernel: str, c: dict, pts: torch.Tensor, size: int) -> torch.Tensor:
    """max over ``pts (Rb, Q, d_in)`` of ||grad_x mu_j(x)|| ``(Rb, m)`` from the dense posterior
    cache ``c`` of those ``Rb`` runs (:func:`_max_mean_gradient_norm`), ``size`` points at once."""
    ls, X, alpha = c["ls"], c["X"], c["alpha"]  # (Rk, mk, 1, d|1), (Ri, 1, N, d), (R, m, N)
    scale = c["outputscale"].unsqueeze(-1).unsqueeze(-1)  # (Rk, mk, 1, 1)
    rq = None if c["rq_alpha"] is None else c["rq_alpha"].unsqueeze(-1).unsqueeze(-1)
    b = X / ls
    b_sq = b.pow(2).sum(-1).unsqueeze(-2)  # (., mk, 1, N)
    inv_l2 = 2 / ls.pow(2)
    norms = torch.zeros(*alpha.shape[:2], dtype=pts.dtype, device=pts.device)
    for chunk in pts.split(size, dim=1):
        xq = chunk.unsqueeze(1)  # (R, 1, Q, d)
        if kernel == "rbf":  # kappa' = -kappa / 2 (kappa = s^2 exp(-sq / 2))
            with torch.no_grad():
                dk = kernel_matrix("rbf", xq, X, ls, c["outputscale"]).mul_(-0.5)
        else:
            a = xq / ls
            sq = a.pow(2).sum(-1, keepdim=True) + b_sq - 2 * a @ b.transpose(-1, -2)
            with torch.enable_grad():  # (R, mk, Q, N)
                sq = sq.detach().requires_grad_(True)
                k = kernel_from_sqdist(kernel, sq, scale, rq)
                dk = torch.autograd.grad(k.sum(), sq)[0]
        with torch.no_grad():
            w = dk * alpha.unsqueeze(-2)  # (R, m, Q, N)
            grad = inv_l2 * (xq * w.sum(-1, keepdim=True) - w @ X)  # (R, m, Q, d)
            norms = torch.maximum(norms, grad.norm(dim=-1).amax(dim=-1))
    return norms


def _log_det_regularised(gp: MultiOutputGP) -> torch.Tensor:
    """log det(K_j + lambda_j I) ``(Rk, mk)`` (broadcast to ``(R, m)``) from the posterior
    factorisation: the Kronecker eigenvalues or the Cholesky factor."""
    cache = gp.posterior_cache()
    if "kron" in cache:
        return (-torch.log(cache["kron"].D).sum()).reshape(1, 1)
    if "kron_batch" in cache:
        kron = cache["kron_batch"]
        return -torch.log(kron.D).flatten(1).sum(-1).reshape(kron.R, kron.m)
    L = cache["L"]
    return 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


#: error-bound kinds (``bound.kind``) and their constructors: ``lederer`` (Lemma 1, d - m a GP
#: sample) and ``rkhs`` (||d - m||_k <= B); each takes the GP and keyword arguments
BOUNDS = {"lederer": ErrorBound.from_gp, "rkhs": ErrorBound.from_rkhs}


def build_bound(kind: str, gp: MultiOutputGP, **kwargs) -> ErrorBound:
    """The error bound ``kind`` (one of ``BOUNDS``) of a trained GP."""
    if kind not in BOUNDS:
        raise ConfigError(expected("kind", f"one of {list(BOUNDS)}", kind))
    if gp.data.targets.dtype != torch.float64:
        raise ConfigError(expected("gp dtype", FLOAT64_ONLY, gp.data.targets.dtype))
    return BOUNDS[kind](gp, **kwargs)
