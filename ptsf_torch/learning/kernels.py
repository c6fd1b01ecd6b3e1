"""Stationary kernels of the ``kernel/`` config group, as GPyTorch modules (for fitting) and as
plain torch formulas (for the fast posterior in the control loop); tests check both agree.

With the scaled distance r = ||(x - x') / l|| (ARD: one l per input dimension) and signal
variance s^2 (GPyTorch ``outputscale``):

    rbf       s^2 exp(-r^2 / 2)                          (the paper's squared exponential)
    matern32  s^2 (1 + sqrt(3) r) exp(-sqrt(3) r)
    matern52  s^2 (1 + sqrt(5) r + 5 r^2 / 3) exp(-sqrt(5) r)
    rq        s^2 (1 + r^2 / (2 a))^(-a)

``lipschitz_constant`` gives L_k = max_r |dk/dr| / min(l), a Lipschitz constant of k(x, .) in x
(Lederer et al. 2019 need it for L_mu and the modulus of continuity of sigma).
"""

from __future__ import annotations

import math

import gpytorch
import torch

from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = [
    "KERNELS",
    "make_gpytorch_kernel",
    "kernel_matrix",
    "kernel_from_sqdist",
    "lipschitz_constant",
]

KERNELS = ("rbf", "matern32", "matern52", "rq")


def _check(name: str) -> None:
    if name not in KERNELS:
        raise ConfigError(expected("kernel", f"one of {list(KERNELS)}", name))


def make_gpytorch_kernel(
    name: str, batch_shape: torch.Size, ard_num_dims: int | None
) -> gpytorch.kernels.ScaleKernel:
    _check(name)
    kw = dict(batch_shape=batch_shape, ard_num_dims=ard_num_dims)
    if name == "rbf":
        base = gpytorch.kernels.RBFKernel(**kw)
    elif name == "matern32":
        base = gpytorch.kernels.MaternKernel(nu=1.5, **kw)
    elif name == "matern52":
        base = gpytorch.kernels.MaternKernel(nu=2.5, **kw)
    else:
        base = gpytorch.kernels.RQKernel(**kw)
    return gpytorch.kernels.ScaleKernel(base, batch_shape=batch_shape)


def kernel_matrix(
    name: str,
    x1: torch.Tensor,
    x2: torch.Tensor,
    lengthscale: torch.Tensor,
    outputscale: torch.Tensor,
    rq_alpha: torch.Tensor | None = None,
) -> torch.Tensor:
    """k(x1, x2) ``(..., Q, N)`` for ``x1 (..., Q, d)``, ``x2 (..., N, d)``,
    ``lengthscale (..., 1, d or 1)``, ``outputscale (...)``, ``rq_alpha (...)``."""
    _check(name)
    a = x1 / lengthscale
    b = x2 / lengthscale
    sq = (
        a.pow(2).sum(-1, keepdim=True)
        + b.pow(2).sum(-1).unsqueeze(-2)
        - 2 * a @ b.transpose(-1, -2)
    )
    return kernel_from_sqdist(
        name,
        sq,
        outputscale.unsqueeze(-1).unsqueeze(-1),
        None if rq_alpha is None else rq_alpha.unsqueeze(-1).unsqueeze(-1),
    )


def kernel_from_sqdist(
    name: str, sq: torch.Tensor, outputscale: torch.Tensor, rq_alpha: torch.Tensor | None = None
) -> torch.Tensor:
    """k as a function of the squared scaled distance ``sq`` (any shape, broadcast with
    ``outputscale`` and ``rq_alpha``)."""
    sq = sq.clamp_min(0.0)
    if name == "rbf":
        return outputscale * torch.exp(-0.5 * sq)
    if name == "rq":
        return outputscale * (1 + sq / (2 * rq_alpha)).pow(-rq_alpha)
    # Matern: sqrt is not differentiable at 0; the tiny floor keeps gradients finite there.
    r = (sq + 1e-30).sqrt()
    if name == "matern32":
        z = math.sqrt(3) * r
        return outputscale * (1 + z) * torch.exp(-z)
    if name == "matern52":
        z = math.sqrt(5) * r
        return outputscale * (1 + z + z**2 / 3) * torch.exp(-z)
    _check(name)
    raise AssertionError


def lipschitz_constant(
    name: str,
    lengthscale: torch.Tensor,
    outputscale: torch.Tensor,
    rq_alpha: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_k ``(...)``: max over r of |dk/dr| divided by the smallest lengthscale.

    rbf: s^2 e^(-1/2); matern32: s^2 sqrt(3) e^(-1); matern52: s^2 sqrt(5)/3 p (1 + p) e^(-p) with
    p = (1 + sqrt(5))/2; rq: s^2 r* (1 + r*^2/(2a))^(-a-1), r* = sqrt(2a / (2a + 1)).
    ``lengthscale (..., 1, d)``, ``outputscale (...)``.
    """
    _check(name)
    lmin = lengthscale.amin(dim=(-1, -2))
    if name == "rbf":
        c = math.exp(-0.5) * torch.ones_like(lmin)
    elif name == "matern32":
        c = math.sqrt(3) * math.exp(-1.0) * torch.ones_like(lmin)
    elif name == "matern52":
        p = (1 + math.sqrt(5)) / 2
        c = math.sqrt(5) / 3 * p * (1 + p) * math.exp(-p) * torch.ones_like(lmin)
    else:
        r = torch.sqrt(2 * rq_alpha / (2 * rq_alpha + 1))
        c = r * (1 + r**2 / (2 * rq_alpha)).pow(-rq_alpha - 1)
    return outputscale * c / lmin
