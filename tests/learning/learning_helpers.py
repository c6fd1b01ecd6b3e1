"""Shared helpers for the learning tests (imported by the test modules): an independent kernel
formula and the closed-form GP posterior of paper eqs. (3)-(4), written with plain torch.linalg
(no ptsf_torch or GPyTorch code)."""

from __future__ import annotations

import math

import torch

from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
from ptsf_torch.learning import TrainingData, make_dataset
from ptsf_torch.learning.data import InputMap

F64 = torch.float64
KERNEL_NAMES = ("rbf", "matern32", "matern52", "rq")


def ref_kernel(name, x1, x2, lengthscale, signal_var, alpha=1.0):
    """k(x1, x2) for ``x1 (Q, d)``, ``x2 (N, d)``; ``lengthscale`` a float or ``(d,)``; written
    from the textbook formulas with explicit pairwise differences."""
    ls = torch.as_tensor(lengthscale, dtype=F64)
    diff = (x1[:, None, :] - x2[None, :, :]) / ls
    r2 = diff.pow(2).sum(-1)
    if name == "rbf":
        return signal_var * torch.exp(-0.5 * r2)
    if name == "rq":
        return signal_var * (1.0 + r2 / (2.0 * alpha)) ** (-alpha)
    r = torch.sqrt(r2 + 1e-300)
    if name == "matern32":
        return signal_var * (1.0 + math.sqrt(3.0) * r) * torch.exp(-math.sqrt(3.0) * r)
    if name == "matern52":
        z = math.sqrt(5.0) * r
        return signal_var * (1.0 + z + z * z / 3.0) * torch.exp(-z)
    raise ValueError(name)


def ref_posterior(name, X, y, xq, lengthscale, signal_var, noise_var, alpha=1.0, jitter=0.0):
    """Paper eqs. (3)-(4) for one GP: ``X (N, d)``, ``y (N,)``, ``xq (Q, d)`` -> mean, var (Q,)."""
    N = X.shape[0]
    K = ref_kernel(name, X, X, lengthscale, signal_var, alpha)
    A = K + (noise_var + jitter) * torch.eye(N, dtype=F64)
    ks = ref_kernel(name, X, xq, lengthscale, signal_var, alpha)  # (N, Q)
    mean = ks.T @ torch.linalg.solve(A, y)
    var = signal_var - (ks * torch.linalg.solve(A, ks)).sum(0)
    return mean, var


def small_uncertainty(runs: int, gen: torch.Generator):
    """An O(1) member of the paper's sinusoidal family with per-run offsets."""
    d = SinusoidalUncertainty([[1.0, 0.0], [0.0, 0.8]], [[0.0, 0.5], [0.5, 0.0]], [0.0, 0.3])
    return d.with_offset(sample_offsets(runs, 2, 0.5, gen))


def dataset(layout: str, runs: int = 3, num_points: int = 36, noise: float = 0.2, seed: int = 0):
    """``layout = 'grid'`` (shared inputs) or ``'uniform'`` (different inputs per run), d = 2."""
    g = torch.Generator().manual_seed(seed)
    return make_dataset(
        small_uncertainty(runs, g),
        runs,
        InputMap("x1", 2, 4),
        [[-2.0, 2.0], [-2.0, 2.0]],
        num_points=num_points,
        sampling=layout,
        noise_std=noise,
        generator=g,
    )


def make_data(inputs, targets, noise_std, box):
    return TrainingData(
        inputs.to(F64),
        targets.to(F64),
        torch.as_tensor(noise_std, dtype=F64),
        torch.as_tensor(box, dtype=F64),
    )
