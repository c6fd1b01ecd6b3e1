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

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import gpytorch
import torch

from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = [
    "KERNELS",
    "Kernel",
    "check_kernel",
    "make_gpytorch_kernel",
    "kernel_matrix",
    "kernel_of_scaled",
    "kernel_from_sqdist",
    "lipschitz_constant",
]


def _rbf(sq, s, a):
    return s * torch.exp(-0.5 * sq)


def _rq(sq, s, a):
    return s * (1 + sq / (2 * a)).pow(-a)


def _matern(nu: float):
    """Matern 3/2 or 5/2 of the squared distance; sqrt is not differentiable at 0, the tiny
    floor keeps gradients finite there."""

    def k(sq, s, a):
        r = (sq + 1e-30).sqrt()
        if nu == 1.5:
            z = math.sqrt(3) * r
            return s * (1 + z) * torch.exp(-z)
        z = math.sqrt(5) * r
        return s * (1 + z + z**2 / 3) * torch.exp(-z)

    return k


def _rq_slope(a):
    r = torch.sqrt(2 * a / (2 * a + 1))
    return r * (1 + r**2 / (2 * a)).pow(-a - 1)


_P = (1 + math.sqrt(5)) / 2  # where the Matern 5/2 profile is steepest


@dataclass(frozen=True)
class Kernel:
    """One stationary kernel: its GPyTorch base kernel, k(sq) with outputscale s (and the rq
    alpha a), and the max slope max_r |dk/dr| / s (for L_k)."""

    gpytorch: Callable[..., gpytorch.kernels.Kernel]
    of_sqdist: Callable[..., torch.Tensor]
    max_slope: Callable[[torch.Tensor | None], float | torch.Tensor]


#: kernel name -> Kernel (a new kernel is one entry; the config's ``kernel.kernel`` choices and
#: every check come from here)
KERNELS: dict[str, Kernel] = {
    "rbf": Kernel(gpytorch.kernels.RBFKernel, _rbf, lambda a: math.exp(-0.5)),
    "matern32": Kernel(
        functools.partial(gpytorch.kernels.MaternKernel, nu=1.5),
        _matern(1.5),
        lambda a: math.sqrt(3) * math.exp(-1.0),
    ),
    "matern52": Kernel(
        functools.partial(gpytorch.kernels.MaternKernel, nu=2.5),
        _matern(2.5),
        lambda a: math.sqrt(5) / 3 * _P * (1 + _P) * math.exp(-_P),
    ),
    "rq": Kernel(gpytorch.kernels.RQKernel, _rq, _rq_slope),
}


def check_kernel(name: str) -> Kernel:
    """The registry entry of ``name`` (the one check of a kernel name)."""
    if name not in KERNELS:
        raise ConfigError(expected("kernel", f"one of {list(KERNELS)}", name))
    return KERNELS[name]


def make_gpytorch_kernel(
    name: str, batch_shape: torch.Size, ard_num_dims: int | None
) -> gpytorch.kernels.ScaleKernel:
    base = check_kernel(name).gpytorch(batch_shape=batch_shape, ard_num_dims=ard_num_dims)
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
    check_kernel(name)
    return kernel_of_scaled(name, x1 / lengthscale, x2 / lengthscale, outputscale, rq_alpha)


def kernel_of_scaled(
    name: str,
    a: torch.Tensor,
    b: torch.Tensor,
    outputscale: torch.Tensor,
    rq_alpha: torch.Tensor | None = None,
    b_sqnorm: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`kernel_matrix` ``(..., Q, N)`` from the scaled inputs ``a = x1 / l (..., Q, d)``,
    ``b = x2 / l (..., N, d)`` and optionally ``b_sqnorm = b.pow(2).sum(-1) (..., N)``
    computed once (e.g. the posterior cache's training inputs): the same operations as
    kernel_matrix, bit-identical."""
    b_sq = b.pow(2).sum(-1) if b_sqnorm is None else b_sqnorm
    if name == "rbf" and not _needs_graph(a, b, outputscale):
        return _rbf_in_place(a, b, b_sq, outputscale)
    sq = a.pow(2).sum(-1, keepdim=True) + b_sq.unsqueeze(-2) - 2 * a @ b.transpose(-1, -2)
    return kernel_from_sqdist(
        name,
        sq,
        outputscale.unsqueeze(-1).unsqueeze(-1),
        None if rq_alpha is None else rq_alpha.unsqueeze(-1).unsqueeze(-1),
    )


def _needs_graph(*tensors: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _rbf_in_place(
    a: torch.Tensor, b: torch.Tensor, b_sq: torch.Tensor, outputscale: torch.Tensor
) -> torch.Tensor:
    """The rbf branch of :func:`kernel_matrix` without an autograd graph, bit-identical to it
    (the same IEEE operations in the same order: ((|a|^2 + |b|^2) - 2 a b^T) clamped at 0,
    times -1/2, exp, times s^2) but in two (..., Q, N) buffers instead of eight: the kernel
    rows of the uniform check and the error bound (R = 100 runs x 7 outputs x 512 points x N)
    are memory-bound. ``b_sq = |b|^2 (..., N)``."""
    cross = a @ b.transpose(-1, -2)
    sq = a.pow(2).sum(-1, keepdim=True) + b_sq.unsqueeze(-2)
    if sq.shape != cross.shape:  # broadcast the norms to the full (..., Q, N) block
        sq = sq.expand(cross.shape).clone()
    sq.sub_(cross.mul_(2))
    del cross
    k = sq.clamp_min_(0.0).mul_(-0.5).exp_()
    return k.mul_(outputscale.unsqueeze(-1).unsqueeze(-1))


def kernel_from_sqdist(
    name: str, sq: torch.Tensor, outputscale: torch.Tensor, rq_alpha: torch.Tensor | None = None
) -> torch.Tensor:
    """k as a function of the squared scaled distance ``sq`` (any shape, broadcast with
    ``outputscale`` and ``rq_alpha``)."""
    return check_kernel(name).of_sqdist(sq.clamp_min(0.0), outputscale, rq_alpha)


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
    kernel = check_kernel(name)
    lmin = lengthscale.amin(dim=(-1, -2))
    c = kernel.max_slope(rq_alpha) * torch.ones_like(lmin)
    return outputscale * c / lmin
