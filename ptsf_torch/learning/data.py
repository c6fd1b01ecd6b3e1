"""Noisy measurements of the unknown dynamics (Assumption 2): y = d(x) + eps, eps ~ N(0, Sigma_o).

The paper's data set: 900 pairs on an equally spaced 30 x 30 grid over q1, q2 in [-2 pi, 2 pi],
GP input = joint positions x_1, noise std 0.01 per output. Each Monte Carlo run has its own d and
therefore its own targets; the inputs are shared by all runs on a grid and per run when sampled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from ptsf_torch.core.checks import as_vector, check_finite
from ptsf_torch.core.exceptions import ConfigError, ShapeError, ValueRangeError, expected
from ptsf_torch.core.settings import DATA_CHUNK_RUNS, DEFAULT_DTYPE

__all__ = ["TrainingData", "InputMap", "make_dataset", "grid_points"]


class InputMap:
    """Which part of the state is the GP input: ``"x1"`` (joint positions, ``(..., m)``) or
    ``"state"`` (full ``(..., m*n)``)."""

    def __init__(self, kind: str, block_dim: int, state_dim: int) -> None:
        if kind not in ("x1", "state"):
            raise ConfigError(expected("input", "'x1' or 'state'", kind))
        self.kind = kind
        self.block_dim = block_dim
        self.state_dim = state_dim
        self.dim = block_dim if kind == "x1" else state_dim

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., : self.block_dim] if self.kind == "x1" else x

    def to_state(self, z: torch.Tensor) -> torch.Tensor:
        """GP inputs ``(..., dim)`` as states ``(..., state_dim)``: for ``x1`` the other state
        blocks (velocities, ...) are zero, as in the training data."""
        if self.kind == "state":
            return z
        pad = z.new_zeros(*z.shape[:-1], self.state_dim - self.block_dim)
        return torch.cat([z, pad], -1)


@dataclass
class TrainingData:
    """``inputs (Ri, N, d_in)`` with Ri in {1, R} (shared or per run), ``targets (R, N, m)``,
    ``noise_std (m,)``, ``box (d_in, 2)`` (lower, upper) of the input domain."""

    inputs: torch.Tensor
    targets: torch.Tensor
    noise_std: torch.Tensor
    box: torch.Tensor

    def __post_init__(self) -> None:
        validate_training_data(self.inputs, self.targets)
        if (
            self.box.shape != (self.inputs.shape[-1], 2)
            or not (self.box[:, 1] > self.box[:, 0]).all()
        ):
            raise ShapeError(
                expected(
                    "box",
                    f"({self.inputs.shape[-1]}, 2) with lower < upper",
                    self.box.tolist(),
                )
            )

    @property
    def runs(self) -> int:
        return self.targets.shape[0]

    @property
    def num_points(self) -> int:
        return self.targets.shape[1]

    @property
    def shared_inputs(self) -> bool:
        return self.inputs.shape[0] == 1

    def sha256(self) -> str:
        """Hex SHA-256 of the data's canonical bytes: for ``inputs``, ``targets``, ``noise_std``
        and ``box`` in this order, the name, the shape and the float64 values (C order, little
        endian). The same data give the same hash on any device and in any dtype that holds
        them exactly (metrics.json ``artifacts.training_data``)."""
        import hashlib

        h = hashlib.sha256(b"ptsf_torch.learning.data.TrainingData/1")
        for name in ("inputs", "targets", "noise_std", "box"):
            t = getattr(self, name).detach().to("cpu", torch.float64).contiguous()
            h.update(f"\n{name}:{tuple(t.shape)}:".encode())
            h.update(t.numpy().astype("<f8", copy=False).tobytes())
        return h.hexdigest()


def validate_training_data(inputs: torch.Tensor, targets: torch.Tensor) -> None:
    if inputs.ndim != 3:
        raise ShapeError(
            expected("inputs", "a tensor of shape (R or 1, N, d_in)", tuple(inputs.shape))
        )
    if targets.ndim != 3:
        raise ShapeError(expected("targets", "a tensor of shape (R, N, m)", tuple(targets.shape)))
    if inputs.shape[1] != targets.shape[1]:
        raise ShapeError(
            expected(
                "targets", f"as many points as inputs ({inputs.shape[1]})", tuple(targets.shape)
            )
        )
    if inputs.shape[0] not in (1, targets.shape[0]):
        raise ShapeError(
            expected("inputs", f"leading dim 1 or R = {targets.shape[0]}", tuple(inputs.shape))
        )
    check_finite("inputs", inputs)
    check_finite("targets", targets)


def grid_points(box: torch.Tensor, num_points: int) -> torch.Tensor:
    """Equally spaced grid ``(k^d, d)`` over ``box (d, 2)`` with ``k = num_points^(1/d)``."""
    d = box.shape[0]
    k = round(num_points ** (1.0 / d))
    if k**d != num_points:
        raise ConfigError(expected("num_points", f"a perfect {d}-th power for a grid", num_points))
    axes = [
        torch.linspace(float(lo), float(hi), k, dtype=box.dtype, device=box.device)
        for lo, hi in box
    ]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, d)


def make_dataset(
    d_true: Callable[[torch.Tensor], torch.Tensor],
    runs: int,
    input_map: InputMap,
    box: Sequence[Sequence[float]] | torch.Tensor,
    num_points: int = 900,
    sampling: str = "grid",
    noise_std: float | Sequence[float] = 0.01,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: str | torch.device = "cpu",
) -> TrainingData:
    """Measurements of ``d_true`` (which maps ``(R, N, m*n)`` states to ``(R, N, m)``).

    ``box``: ``(d_in, 2)`` input domain; for ``input = "x1"`` the other state blocks are zero.
    """
    box_t = torch.as_tensor(box, dtype=dtype)
    if box_t.shape != (input_map.dim, 2):
        raise ShapeError(expected("box", f"{input_map.dim} pairs [lower, upper]", box_t.tolist()))
    if not (isinstance(num_points, int) and num_points >= 1):
        raise ValueRangeError(expected("num_points", "an integer >= 1", num_points))
    m = input_map.block_dim
    sigma = as_vector("noise_std", noise_std, m, dtype=dtype)
    if (sigma < 0).any():
        raise ValueRangeError(expected("noise_std", "numbers >= 0", noise_std))
    if sampling == "grid":
        inputs = grid_points(box_t, num_points).unsqueeze(0)
    elif sampling == "uniform":
        u = torch.rand(runs, num_points, input_map.dim, generator=generator, dtype=dtype)
        inputs = box_t[:, 0] + u * (box_t[:, 1] - box_t[:, 0])
    else:
        raise ConfigError(expected("sampling", "'grid' or 'uniform'", sampling))
    states = input_map.to_state(inputs)
    states = states.expand(runs, *states.shape[1:]).to(device)
    shape = (runs, states.shape[1], m)
    targets = torch.randn(shape, generator=generator, dtype=dtype).to(device)
    targets.mul_(sigma.to(device))  # the noise; d is added in place, chunk by chunk of runs
    for index, d_chunk in _run_chunks(d_true, runs):
        targets[index].add_(d_chunk(states[index]))
    return TrainingData(inputs.to(device), targets, sigma.to(device), box_t.to(device))


def _run_chunks(d_true: Callable, runs: int):
    """``(slice, d restricted to it)`` over chunks of DATA_CHUNK_RUNS runs when d can be
    restricted (``d.subset``), else the whole study: d's intermediates are one chunk's, and
    each run's arithmetic is unchanged."""
    subset = getattr(d_true, "subset", None)
    if subset is None or runs <= DATA_CHUNK_RUNS:
        yield slice(0, runs), d_true
        return
    for i in range(0, runs, DATA_CHUNK_RUNS):
        j = min(i + DATA_CHUNK_RUNS, runs)
        yield slice(i, j), subset(torch.arange(i, j))


def paper_box(block_dim: int = 2) -> list[list[float]]:
    """The paper's input domain [-2 pi, 2 pi] per joint."""
    return [[-2 * math.pi, 2 * math.pi]] * block_dim


__all__.append("paper_box")
