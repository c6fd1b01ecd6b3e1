"""Exact GP posterior on a full grid with a product (rbf) kernel, by Kronecker algebra
(Saatci 2011, "Scalable inference for structured Gaussian process models").

On a grid X = u_1 x ... x u_d (n_i points per axis, N = prod n_i) the squared-exponential kernel
factorises, K = s^2 K_1 (x) ... (x) K_d with K_i = exp(-(u_i - u_i')^2 / (2 l_i^2)). With the
eigendecompositions K_i = Q_i diag(lam_i) Q_i^T:

    (K + sigma_n^2 I)^-1 = (Q_1 (x) ... (x) Q_d) diag(1 / (s^2 lam_1 (x) ... (x) lam_d + sigma_n^2)) (.)^T

so, with k(x) = s^2 k_1(x) (x) ... (x) k_d(x) and v_i = Q_i^T k_i(x):

    mu(x)      = s^2 sum_{a..} alpha[a, b, ..] k_1(x)[a] k_2(x)[b] ...          (eq. 3)
    sigma^2(x) = s^2 - s^4 sum_{a..} D[a, b, ..] v_1[a]^2 v_2[b]^2 ...          (eq. 4)

This is the same posterior as the dense Cholesky path (agreement to ~1e-10 is tested), at
O(sum n_i^2 + N) per query instead of O(N^2): 300x fewer operations for the paper's 30 x 30 grid.
It applies when the inputs are a full grid shared by all runs and outputs and the kernel is rbf;
``KroneckerPosterior`` serves hyperparameters shared by every run and output (one
eigendecomposition per axis), ``BatchedKroneckerPosterior`` one set per (run, output), e.g.
after a marginal-likelihood fit (one per axis and GP). ``MultiOutputGP`` selects them
automatically outside autograd.
"""

from __future__ import annotations

import torch

__all__ = ["grid_axes", "KroneckerPosterior", "BatchedKroneckerPosterior"]


def grid_axes(X: torch.Tensor) -> list[torch.Tensor] | None:
    """The per-axis values if ``X (N, d)`` is a full 'ij'-ordered grid (as ``grid_points``
    builds it), else None."""
    axes = [torch.unique(X[:, i]) for i in range(X.shape[1])]
    if int(torch.prod(torch.tensor([len(a) for a in axes]))) != X.shape[0]:
        return None
    full = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, X.shape[1])
    return axes if torch.equal(full, X) else None


class KroneckerPosterior:
    """Posterior of R x m GPs sharing grid inputs and rbf hyperparameters.

    ``axes``: d tensors (n_i,); ``lengthscale (d,)``; ``outputscale``, ``noise``: scalars;
    ``targets (R, m, N)``.
    """

    def __init__(self, axes, lengthscale, outputscale, noise, targets, jitter: float) -> None:
        self.axes = axes
        self.ls = lengthscale
        self.s2 = outputscale
        self.d = len(axes)
        self.shape = tuple(len(a) for a in axes)
        Qs, lams = [], []
        for u, l in zip(axes, lengthscale):
            Ki = torch.exp(-0.5 * ((u[:, None] - u[None, :]) / l) ** 2)
            lam, Q = torch.linalg.eigh(Ki)
            Qs.append(Q)
            lams.append(lam.clamp_min(0.0))
        self.Q = Qs
        lam_full = self._outer(lams) * outputscale
        self.D = 1.0 / (lam_full + noise + jitter)  # (n_1, ..., n_d)
        self.lambda_min = float((lam_full + noise + jitter).min())
        R, m, _ = targets.shape
        Y = targets.reshape(R, m, *self.shape)
        Y = self._modes(Y, [Q.T for Q in Qs])
        self.alpha = self._modes(self.D * Y, Qs)  # (R, m, n_1, ..., n_d)

    @staticmethod
    def _outer(vectors: list[torch.Tensor]) -> torch.Tensor:
        out = vectors[0]
        for v in vectors[1:]:
            out = out.unsqueeze(-1) * v
        return out

    def _modes(self, T: torch.Tensor, mats: list[torch.Tensor]) -> torch.Tensor:
        """Multiply the last d axes of ``T`` by ``mats[i]`` (n_i, n_i) along axis i."""
        lead = T.ndim - self.d
        for i, M in enumerate(mats):
            T = torch.movedim(torch.movedim(T, lead + i, -1) @ M.T, -1, lead + i)
        return T

    def _factors(self, x: torch.Tensor) -> list[torch.Tensor]:
        """k_i(x) ``(R, Q, n_i)`` for queries ``x (R, Q, d)``."""
        return [
            torch.exp(-0.5 * ((x[..., i : i + 1] - u) / self.ls[i]) ** 2)
            for i, u in enumerate(self.axes)
        ]

    def __call__(self, x: torch.Tensor, return_var: bool = True):
        """Mean ``(R, Q, m)`` and variance ``(R, Q)`` at ``x (R, Q, d)``."""
        ks = self._factors(x)
        R, nq = x.shape[0], x.shape[1]
        # Products batched over the runs rather than einsum (its contraction path changes with
        # the number of runs, e.g. for one run) or one GEMM over all R * Q rows (MKL's result
        # for a row depends on the number of rows): each run's arithmetic is independent of
        # how many runs are evaluated together (bit-identical chunked simulation,
        # sim.batch_size). mean = s^2 sum_{a, b, ..} k_1[a] k_2[b] .. alpha[j, a, b, ..]: the
        # last axis by bmm, every further one by a product and a sum.
        m = self.alpha.shape[1]
        t = torch.bmm(self.alpha.reshape(R, -1, self.shape[-1]), ks[-1].mT)  # (R, m*.., Q)
        for i in range(self.d - 2, -1, -1):
            t = (t.reshape(R, -1, self.shape[i], nq) * ks[i].mT.unsqueeze(1)).sum(-2)
        mean = self.s2 * t.reshape(R, m, nq).transpose(1, 2)
        if not return_var:
            return mean, None
        # quad = sum_{a, b, ..} v_1[a] v_2[b] .. D[a, b, ..], batched over the runs as above
        # (matmul / einsum with the run-free Q_i and D would fold the runs into GEMM rows): the
        # first axis by bmm, every further one by a product and a sum.
        vs = [torch.bmm(k, Q.expand(R, *Q.shape)).pow(2) for k, Q in zip(ks, self.Q)]
        D1 = self.D.reshape(self.shape[0], -1)
        quad = torch.bmm(vs[0], D1.expand(R, *D1.shape))  # (R, Q, n_2 * .. * n_d)
        for i in range(1, self.d):
            quad = (quad.reshape(R, nq, self.shape[i], -1) * vs[i].unsqueeze(-1)).sum(-2)
        quad = quad.reshape(R, nq)
        return mean, (self.s2 - self.s2**2 * quad).clamp_min(0.0)

    def on_grid(self, query_axes: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``(R, m, q_1, ..., q_d)`` and variance ``(q_1, ..., q_d)`` (the same for every run
        and output) on the full query grid ``query_axes[0] x ... x query_axes[d-1]``.

        Separable on a grid: with the cross-kernel matrices C_i = k_i(query_axis_i, u_i)
        ``(q_i, n_i)`` and V_i = C_i Q_i,

            mean     = s^2 alpha x_1 C_1 x_2 C_2 ...        (mode products, eq. 3)
            sigma^2  = s^2 - s^4 D x_1 (V_1 o V_1) x_2 ...  (eq. 4, o: elementwise square)

        O(prod q_i * n_1) per run instead of O(prod q_i * N): the uniform bound check
        (learning.coverage) on a 301 x 301 grid costs ~0.1 s for 100 runs instead of ~10 s.
        """
        C = [
            torch.exp(-0.5 * ((qa[:, None] - u[None, :]) / l) ** 2)
            for qa, u, l in zip(query_axes, self.axes, self.ls)
        ]
        mean = self.s2 * self._modes(self.alpha, C)
        quad = self._modes(self.D, [(Ci @ Qi).pow(2) for Ci, Qi in zip(C, self.Q)])
        return mean, (self.s2 - self.s2**2 * quad).clamp_min(0.0)


class BatchedKroneckerPosterior:
    """Posterior of R x m rbf GPs on one shared grid, each with its own hyperparameters.

    ``axes``: d tensors (n_i,); ``lengthscale (R, m, d)``; ``outputscale``, ``noise`` ``(R, m)``;
    ``targets (R, m, N)``. The same eqs. (3)-(4) as :class:`KroneckerPosterior`, with
    the eigendecompositions K_i = Q_i diag(lam_i) Q_i^T batched over the R m GPs
    (``Q[i] (R m, n_i, n_i)``, ``D (R m, n_1, ..., n_d)``); the products are batched over the
    GPs (bmm), so each GP's arithmetic does not depend on how many are evaluated together.
    ``lambda_min (R, m)``: the smallest eigenvalue of K + (sigma_n^2 + jitter) I per GP.
    """

    def __init__(self, axes, lengthscale, outputscale, noise, targets, jitter: float) -> None:
        self.axes = axes
        self.R, self.m = outputscale.shape
        B = self.R * self.m
        self.d = len(axes)
        self.shape = tuple(len(a) for a in axes)
        self.ls = lengthscale.reshape(B, self.d)
        self.s2 = outputscale.reshape(B)
        Qs, lams = [], []
        for i, u in enumerate(axes):
            Ki = torch.exp(-0.5 * ((u[:, None] - u[None, :]) / self.ls[:, i, None, None]) ** 2)
            lam, Q = torch.linalg.eigh(Ki)
            Qs.append(Q)
            lams.append(lam.clamp_min(0.0))
        self.Q = Qs
        lam_full = lams[0]
        for lam in lams[1:]:
            lam_full = lam_full.unsqueeze(-1) * lam.reshape(B, *([1] * (lam_full.ndim - 1)), -1)
        grid = (B, *([1] * self.d))
        S = lam_full * self.s2.reshape(grid) + (noise.reshape(B) + jitter).reshape(grid)
        self.D = 1.0 / S  # (B, n_1, ..., n_d)
        self.lambda_min = S.flatten(1).amin(-1).reshape(self.R, self.m)
        Y = targets.reshape(B, *self.shape)
        self.alpha = self._modes(self.D * self._modes(Y, [Q.mT for Q in Qs]), Qs)

    def _modes(self, T: torch.Tensor, mats: list[torch.Tensor]) -> torch.Tensor:
        """Axis 1 + i of ``T (B, n_1, ..., n_d)`` times ``mats[i] (B, q_i, n_i)``, every i."""
        for i, M in enumerate(mats):
            moved = torch.movedim(T, 1 + i, -1)
            shape = moved.shape
            out = torch.bmm(moved.reshape(shape[0], -1, shape[-1]), M.mT)
            T = torch.movedim(out.reshape(*shape[:-1], -1), -1, 1 + i)
        return T

    def _factors(self, x: torch.Tensor) -> list[torch.Tensor]:
        """k_i(x) ``(B, Q, n_i)`` for queries ``x (R, Q, d)``."""
        xb = x.unsqueeze(1).expand(self.R, self.m, *x.shape[1:]).reshape(-1, *x.shape[1:])
        return [
            torch.exp(-0.5 * ((xb[..., i : i + 1] - u) / self.ls[:, i, None, None]) ** 2)
            for i, u in enumerate(self.axes)
        ]

    def __call__(self, x: torch.Tensor, return_var: bool = True):
        """Mean and variance ``(R, Q, m)`` each at ``x (R, Q, d)``."""
        ks = self._factors(x)
        B, nq = self.R * self.m, x.shape[1]
        t = torch.bmm(self.alpha.reshape(B, -1, self.shape[-1]), ks[-1].mT)  # (B, .., Q)
        for i in range(self.d - 2, -1, -1):
            t = (t.reshape(B, -1, self.shape[i], nq) * ks[i].mT.unsqueeze(1)).sum(-2)
        mean = (self.s2.unsqueeze(-1) * t.reshape(B, nq)).reshape(self.R, self.m, nq)
        if not return_var:
            return mean.transpose(1, 2), None
        vs = [torch.bmm(k, Q).pow(2) for k, Q in zip(ks, self.Q)]  # (B, Q, n_i)
        quad = torch.bmm(vs[0], self.D.reshape(B, self.shape[0], -1))  # (B, Q, n_2 .. n_d)
        for i in range(1, self.d):
            quad = (quad.reshape(B, nq, self.shape[i], -1) * vs[i].unsqueeze(-1)).sum(-2)
        s2 = self.s2.unsqueeze(-1)
        var = (s2 - s2.pow(2) * quad.reshape(B, nq)).clamp_min(0.0)
        return mean.transpose(1, 2), var.reshape(self.R, self.m, nq).transpose(1, 2)

    def on_grid(self, query_axes: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance ``(R, m, q_1, ..., q_d)`` on the full query grid (the separable
        mode products of :meth:`KroneckerPosterior.on_grid`, per GP)."""
        C = [
            torch.exp(-0.5 * ((qa[:, None] - u[None, :]) / self.ls[:, i, None, None]) ** 2)
            for i, (qa, u) in enumerate(zip(query_axes, self.axes))
        ]
        grid = (-1, *([1] * self.d))
        mean = self.s2.reshape(grid) * self._modes(self.alpha, C)
        quad = self._modes(self.D, [torch.bmm(Ci, Qi).pow(2) for Ci, Qi in zip(C, self.Q)])
        var = (self.s2.reshape(grid) - self.s2.pow(2).reshape(grid) * quad).clamp_min(0.0)
        out = (self.R, self.m, *var.shape[1:])
        return mean.reshape(out), var.reshape(out)
