"""Learning the unknown dynamics d(x): data, batched GPs, uniform error bound (Lemma 1)."""

from .bound import ErrorBound, beta_constant
from .data import InputMap, TrainingData, grid_points, make_dataset, paper_box
from .gp import MultiOutputGP
from .kernels import KERNELS, kernel_matrix, lipschitz_constant, make_gpytorch_kernel
from .online import OnlineGP, OnlineGPModel

__all__ = [
    "ErrorBound",
    "beta_constant",
    "InputMap",
    "TrainingData",
    "grid_points",
    "make_dataset",
    "paper_box",
    "MultiOutputGP",
    "KERNELS",
    "kernel_matrix",
    "lipschitz_constant",
    "make_gpytorch_kernel",
    "OnlineGP",
    "OnlineGPModel",
]
