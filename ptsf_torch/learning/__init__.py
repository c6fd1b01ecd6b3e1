"""Learning the unknown dynamics d(x): data, batched GPs, uniform error bound (Lemma 1)."""

from ptsf_torch.learning.bound import ErrorBound, beta_constant
from ptsf_torch.learning.data import InputMap, TrainingData, grid_points, make_dataset, paper_box
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.learning.kernels import (
    KERNELS,
    kernel_matrix,
    lipschitz_constant,
    make_gpytorch_kernel,
)
from ptsf_torch.learning.log_data import training_data_from_logs
from ptsf_torch.learning.logs import TrajectoryLog, read_logs, write_log
from ptsf_torch.learning.online import OnlineGP, OnlineGPModel
from ptsf_torch.learning.sparse import SparseGP  # registers gp_model 'sgpr' for loading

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
    "SparseGP",
    "TrajectoryLog",
    "read_logs",
    "write_log",
    "training_data_from_logs",
]
