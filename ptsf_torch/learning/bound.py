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
inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..exceptions import ValueRangeError, expected
from ..settings import LIPSCHITZ_SAFETY_FACTOR, LIPSCHITZ_SAMPLES
from .gp import MultiOutputGP
from .kernels import lipschitz_constant

__all__ = ["ErrorBound", "beta_constant"]


def beta_constant(delta: float, tau: float, box: torch.Tensor) -> float:
    """beta_delta(tau) of Lemma 1 for the input ``box (d, 2)``."""
    if not (0 < delta < 1):
        raise ValueRangeError(expected("bound.delta", "a number in (0, 1)", delta))
    if not tau > 0:
        raise ValueRangeError(expected("bound.tau", "a number > 0", tau))
    d = box.shape[0]
    width = (box[:, 1] - box[:, 0]).double()
    return float(2 * torch.log(0.5 * math.sqrt(d) * width / (tau * delta) + 1 / delta).sum())


@dataclass
class ErrorBound:
    """eta_j(x) = sqrt(beta) sigma_j(x) + gamma_j for every run and output.

    ``gamma, L_mu, L_sigma, L_d, L_k`` have shape ``(R, m)``; ``beta`` is a float.
    """

    beta: float
    gamma: torch.Tensor
    L_mu: torch.Tensor
    L_sigma: torch.Tensor
    L_d: torch.Tensor
    L_k: torch.Tensor
    delta: float
    tau: float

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
        m = num_outputs_union or gp.num_outputs
        if not (0 < delta < 1.0 / m):
            raise ValueRangeError(
                expected("bound.delta", f"a number in (0, 1/m) = (0, {1.0 / m:.4g})", delta)
            )
        if not tau > 0:
            raise ValueRangeError(expected("bound.tau", "a number > 0", tau))
        if not safety_factor >= 1:
            raise ValueRangeError(expected("bound.safety_factor", "a number >= 1", safety_factor))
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
        L_d = cls._estimate_L_d(gp, safety_factor, samples, generator)
        gamma = (L_d + math.sqrt(beta) * L_sigma + L_mu) * tau
        return cls(beta, gamma, L_mu, L_sigma, L_d, L_k, delta, tau)

    @staticmethod
    def _estimate_L_d(gp: MultiOutputGP, factor: float, samples: int, generator) -> torch.Tensor:
        box = gp.data.box
        u = torch.rand(samples, box.shape[0], generator=generator, dtype=box.dtype).to(box.device)
        pts = box[:, 0] + u * (box[:, 1] - box[:, 0])
        pts = pts.unsqueeze(0).expand(gp.runs, samples, box.shape[0])
        train = gp.data.inputs.expand(gp.runs, *gp.data.inputs.shape[1:])
        pts = torch.cat([pts, train], dim=1).detach()
        # gradient of the posterior mean by central differences (no autograd graph through the
        # (R, Q, N) kernel rows: ~10x faster, accurate to ~1e-8 relative for a step of 1e-6 l)
        step = 1e-6 * float(gp.lengthscale.detach().min())
        d = box.shape[0]
        norms = torch.zeros(gp.runs, gp.num_outputs, dtype=box.dtype, device=box.device)
        with torch.no_grad():
            for chunk in pts.split(512, dim=1):  # bounded memory: (R, 512, N) kernel rows
                sq = torch.zeros(
                    gp.runs, chunk.shape[1], gp.num_outputs, dtype=box.dtype, device=box.device
                )
                for i in range(d):
                    e = torch.zeros(d, dtype=box.dtype, device=box.device)
                    e[i] = step
                    up, _ = gp.posterior(chunk + e, return_var=False)
                    down, _ = gp.posterior(chunk - e, return_var=False)
                    sq += ((up - down) / (2 * step)) ** 2
                norms = torch.maximum(norms, sq.sqrt().amax(dim=1))
        return factor * norms.detach()

    def subset(self, index) -> ErrorBound:
        """The bound of the runs ``index`` (the per-run ``(R, m)`` fields indexed; beta, delta and
        tau are shared): the partner of ``MultiOutputGP.subset`` for chunked simulation."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.gamma.device).reshape(-1)
        return ErrorBound(
            self.beta,
            *(getattr(self, k)[idx] for k in ("gamma", "L_mu", "L_sigma", "L_d", "L_k")),
            self.delta,
            self.tau,
        )

    def eta(self, sigma: torch.Tensor) -> torch.Tensor:
        """eta ``(R, ..., m)`` from the posterior std ``sigma (R, ..., m)`` (eq. 5)."""
        g = self.gamma.to(sigma)
        g = g.reshape(g.shape[0], *([1] * (sigma.ndim - 2)), g.shape[1])
        return math.sqrt(self.beta) * sigma + g

    def report(self) -> dict[str, object]:
        """The bound's ingredients (for metrics.json): beta and per-output statistics over runs."""

        def stats(t: torch.Tensor) -> dict[str, list[float]]:
            t = t.detach().cpu()
            return {"mean": t.mean(0).tolist(), "max": t.amax(0).tolist()}

        return {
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
