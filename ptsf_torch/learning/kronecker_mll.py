"""Exact negative log marginal likelihood of GPs on a full grid, by Kronecker algebra
(Saatci 2011, ch. 5), with its gradient in closed form.

On a grid X = u_1 x ... x u_d (N = prod n_i points, 'ij' order) a product-separable stationary
kernel (rbf with one lengthscale per axis) gives A = s^2 K_1 (x) ... (x) K_d + sigma_n^2 I. With
K_i = Q_i diag(lam_i) Q_i^T, Q = (x)_i Q_i and S = s^2 lam_1 (x) ... (x) lam_d + sigma_n^2 (the
eigenvalues of A, a grid-shaped tensor):

    log det A    = sum_grid log S
    r^T A^-1 r   = sum_grid (Q^T r)^2 / S          (Q^T r: one n_i x n_i product per axis)
    loss         = (r^T A^-1 r + log det A + N log 2 pi) / (2 N)

which is GPyTorch's ``ExactMarginalLogLikelihood`` (negated, divided by N) for the residual
r = y - m(X). O(sum n_i^3 + N sum n_i) per GP instead of the dense Cholesky's O(N^3).

The gradient is written out rather than taken through ``torch.linalg.eigh``: the 1-D kernel
matrices of a fine grid have many eigenvalues equal to round-off, where the eigenvector
derivative 1 / (lam_a - lam_b) is not finite, while the loss is smooth in K_i. With
alpha = A^-1 r and G = dloss/dA = (A^-1 - alpha alpha^T) / (2 N):

    dloss/dr       = alpha / N
    dloss/dsigma^2 = tr G                    = (sum 1/S - |alpha|^2) / (2N)
    dloss/ds^2     = <G, (x)K_i>             = (sum lam/S - alpha^T ((x)K_i) alpha) / (2N)
    dloss/dK_i     = s^2 (Q_i diag(w_i) Q_i^T - T_(i) ((x)_{j != i} K_j) T_(i)^T) / (2N)

with w_i[a] = sum over the other axes of prod_{j != i} lam_j / S, and T_(i) the mode-i unfolding
of alpha reshaped to the grid. The kernel matrices K_i(l_i) and the constraint transforms of the
hyperparameters are ordinary autograd.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch

__all__ = ["kronecker_neg_mll", "rbf_axis_kernels", "is_centrosymmetric", "axis_eigh", "one_thread"]

#: an axis counts as mirror-symmetric (u_a + u_{n-1-a} the same for every a) to this many
#: units of round-off of its largest coordinate
_MIRROR_ULPS = 8


def _outer(vectors: list[torch.Tensor]) -> torch.Tensor:
    """(B, n_1, ..., n_d) from d tensors (B, n_i)."""
    out = vectors[0]
    for v in vectors[1:]:
        out = out.unsqueeze(-1) * v.reshape(v.shape[0], *([1] * (out.ndim - 1)), v.shape[-1])
    return out


def _mode(T: torch.Tensor, M: torch.Tensor, i: int) -> torch.Tensor:
    """T x_i M: axis ``1 + i`` of ``T (B, n_1, ..., n_d)`` multiplied by ``M (B, n_i, n_i)``."""
    moved = torch.movedim(T, 1 + i, -1)
    shape = moved.shape
    out = torch.bmm(moved.reshape(shape[0], -1, shape[-1]), M.mT).reshape(shape)
    return torch.movedim(out, -1, 1 + i)


def _modes(T: torch.Tensor, mats: list[torch.Tensor], skip: int | None = None) -> torch.Tensor:
    for i, M in enumerate(mats):
        if i != skip:
            T = _mode(T, M, i)
    return T


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """torch's intra-op threads set to 1 inside the block (restored after). The fit's work is
    eigendecompositions and products of n_i x n_i matrices (n_i ~ 100), too small for a second
    thread to pay for its synchronisation: with another process on the second core a two-thread
    LAPACK call waits on it (a 100-step fit at N = 10,000 measured 2.8-5.7 s on one thread, 26-138
    s on two, load 3-7, docs/performance.md)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def is_centrosymmetric(u: torch.Tensor) -> bool:
    """True for an axis ``u (n,)`` of even length that is its own mirror image about its
    midpoint (u_a + u_{n-1-a} constant to round-off: an evenly spaced grid): then every
    stationary 1-D kernel matrix on it is centrosymmetric (K = J K J, J the exchange matrix)."""
    n = u.shape[-1]
    if n < 2 or n % 2:
        return False
    pair = u + u.flip(-1)
    tol = _MIRROR_ULPS * torch.finfo(u.dtype).eps * float(u.abs().max().clamp_min(1.0))
    return bool((pair - pair[0]).abs().max() <= tol)


def axis_eigh(K: torch.Tensor, mirror: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenvalues ``(B, n)`` and orthonormal eigenvectors ``(B, n, n)`` of the symmetric
    ``K (B, n, n)``. With ``mirror`` (K centrosymmetric, n = 2h, :func:`is_centrosymmetric`)
    K = [[A, C], [J C J, J A J]] splits into A + C J (eigenvectors [x; J x] / sqrt 2) and
    A - C J ([x; -J x] / sqrt 2): two h x h eigenproblems in one batched call, a quarter of
    the flops of the full one (the order of the eigenvalues is not ascending)."""
    if not mirror:
        return torch.linalg.eigh(K)
    h = K.shape[-1] // 2
    A, CJ = K[..., :h, :h], K[..., :h, h:].flip(-1)
    lam, V = torch.linalg.eigh(torch.cat([A + CJ, A - CJ]))
    B = K.shape[0]
    Vp, Vm = V[:B] * math.sqrt(0.5), V[B:] * math.sqrt(0.5)
    Q = torch.cat([torch.cat([Vp, Vm], -1), torch.cat([Vp.flip(-2), -Vm.flip(-2)], -1)], -2)
    return torch.cat([lam[:B], lam[B:]], -1), Q


class _KroneckerNegMLL(torch.autograd.Function):
    """loss (B,) from r (B, n_1..n_d), s2 (B,), noise (B,), the axes' mirror flags (a tuple
    of bools, :func:`axis_eigh`) and K_1..K_d (B, n_i, n_i)."""

    @staticmethod
    def forward(ctx, r, s2, noise, mirrors, *Ks):
        lams, Qs = zip(*(axis_eigh(K, m) for K, m in zip(Ks, mirrors)))
        lam = _outer(list(lams))
        grid = (-1, *([1] * len(Ks)))
        S = s2.reshape(grid) * lam + noise.reshape(grid)
        rt = _modes(r, [Q.mT for Q in Qs])  # Q^T r
        at = rt / S  # Q^T alpha
        N = r[0].numel()
        dims = tuple(range(1, r.ndim))
        loss = ((rt * at).sum(dims) + torch.log(S).sum(dims) + N * math.log(2 * math.pi)) / (2 * N)
        ctx.save_for_backward(at, S, s2, *lams, *Qs)
        ctx.d = len(Ks)
        return loss

    @staticmethod
    def backward(ctx, g):
        """The module docstring's gradient, evaluated in the eigenbasis: with
        a~ = Q^T alpha, alpha^T ((x)K_i) alpha = sum lam a~^2 and
        dloss/dK_i = s^2 Q_i (diag(w_i) - P_i) Q_i^T / (2N), P_i the mode-i contraction of
        a~ (x)_{j != i} lam_j with a~."""
        d = ctx.d
        at, S, s2, *rest = ctx.saved_tensors
        lams, Qs = rest[:d], rest[d:]
        N = at[0].numel()
        dims = tuple(range(1, at.ndim))
        grid = (-1, *([1] * d))
        c = g / (2 * N)
        inv_S = 1.0 / S
        alpha = _modes(at, list(Qs)) if ctx.needs_input_grad[0] else None
        grad_r = (g / N).reshape(grid) * alpha if ctx.needs_input_grad[0] else None
        at2 = at.pow(2)
        grad_noise = c * (inv_S.sum(dims) - at2.sum(dims))
        lam = _outer(list(lams))
        grad_s2 = c * (lam * (inv_S - at2)).sum(dims)
        grads_K = []
        for i in range(d):
            others = _outer([torch.ones_like(v) if j == i else v for j, v in enumerate(lams)])
            w = (others * inv_S).sum(tuple(1 + j for j in range(d) if j != i))  # (B, n_i)
            n_i = at.shape[1 + i]
            Ti = torch.movedim(at, 1 + i, 1).reshape(at.shape[0], n_i, -1)
            Wi = torch.movedim(at * others, 1 + i, 1).reshape(at.shape[0], n_i, -1)
            M = torch.diag_embed(w) - Wi @ Ti.mT
            grads_K.append((c * s2).reshape(-1, 1, 1) * (Qs[i] @ M @ Qs[i].mT))
        return grad_r, grad_s2, grad_noise, None, *grads_K


def rbf_axis_kernels(axes: list[torch.Tensor], lengthscale: torch.Tensor) -> list[torch.Tensor]:
    """The unit-variance rbf matrices K_i ``(B, n_i, n_i)`` of the grid ``axes`` (n_i,) for
    ``lengthscale (B, d)`` (differentiable)."""
    out = []
    for i, u in enumerate(axes):
        diff = (u[:, None] - u[None, :]).unsqueeze(0) / lengthscale[:, i].reshape(-1, 1, 1)
        out.append(torch.exp(-0.5 * diff.pow(2)))
    return out


def kronecker_neg_mll(
    axes: list[torch.Tensor],
    residual: torch.Tensor,
    lengthscale: torch.Tensor,
    outputscale: torch.Tensor,
    noise: torch.Tensor,
) -> torch.Tensor:
    """Negative log marginal likelihood per data point ``(B,)`` of B rbf GPs on the grid
    ``axes`` (d tensors (n_i,)): ``residual (B, N)`` (y - m(X), N = prod n_i, 'ij' order),
    ``lengthscale (B, d)``, ``outputscale``, ``noise`` (B,) (variances). Equal to
    ``-ExactMarginalLogLikelihood(...)`` of the dense GP; differentiable in every argument."""
    shape = tuple(len(a) for a in axes)
    B = residual.shape[0]
    Ks = rbf_axis_kernels(axes, lengthscale)
    mirrors = tuple(is_centrosymmetric(u) for u in axes)
    return _KroneckerNegMLL.apply(residual.reshape(B, *shape), outputscale, noise, mirrors, *Ks)
