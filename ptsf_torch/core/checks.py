"""Small validators shared by the public entry points (messages from ``exceptions.expected``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ptsf_torch.core.exceptions import NonFiniteError, ShapeError, ValueRangeError, expected

__all__ = [
    "check_positive",
    "check_nonnegative",
    "check_last_dim",
    "check_finite",
    "as_vector",
]


def check_positive(
    name: str,
    value: float | Sequence[float] | torch.Tensor | None,
    *,
    elementwise: bool = False,
    allow_none: bool = False,
) -> float | torch.Tensor | None:
    """``value`` as a float if it is a number > 0 (not NaN). With ``elementwise=True`` a number,
    sequence or tensor whose every entry is finite and > 0, returned as a float64 tensor.
    ``None`` is returned as is with ``allow_none=True``."""
    if value is None and allow_none:
        return None
    if elementwise:
        t = torch.as_tensor(value, dtype=torch.float64)
        if not torch.isfinite(t).all() or not (t > 0).all():
            raise ValueRangeError(expected(name, "positive number(s)", value))
        return t
    if not (isinstance(value, (int, float)) and float(value) > 0 and value == value):
        raise ValueRangeError(expected(name, "a number > 0", value))
    return float(value)


def check_nonnegative(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and float(value) >= 0):
        raise ValueRangeError(expected(name, "a number >= 0", value))
    return float(value)


def check_last_dim(name: str, tensor: torch.Tensor, size: int) -> torch.Tensor:
    if not isinstance(tensor, torch.Tensor) or tensor.ndim < 1 or tensor.shape[-1] != size:
        shape = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
        raise ShapeError(expected(name, f"a tensor of shape (..., {size})", shape))
    return tensor


def check_finite(name: str, tensor: torch.Tensor) -> torch.Tensor:
    """``tensor`` if all its values are finite, else a NonFiniteError naming ``name`` and the
    first bad index. A finite sum proves every value finite (NaN and inf propagate) without the
    element-wise temporaries of ``isfinite`` (three buffers the size of a 10000-run data set);
    only a non-finite sum (a bad value or an overflow) takes the element-wise check."""
    if tensor.is_floating_point() and bool(torch.isfinite(tensor.detach().sum())):
        return tensor
    if not torch.isfinite(tensor).all():
        bad = (~torch.isfinite(tensor)).nonzero()[0].tolist()
        raise NonFiniteError(expected(name, "finite values", f"NaN/inf at index {bad}"))
    return tensor


def as_vector(
    name: str,
    value: float | Sequence[float] | torch.Tensor,
    size: int,
    *,
    dtype: torch.dtype,
    device: torch.device | str | None = None,
    positive: bool = False,
) -> torch.Tensor:
    """A scalar or a length-``size`` sequence as a ``(size,)`` tensor (scalars are broadcast)."""
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.ndim == 0:
        t = t.expand(size).clone()
    if t.shape != (size,):
        raise ShapeError(expected(name, f"a scalar or a list of {size} numbers", value))
    if not torch.isfinite(t).all():
        raise NonFiniteError(expected(name, "finite numbers", value))
    if positive and not (t > 0).all():
        raise ValueRangeError(expected(name, "numbers > 0", value))
    return t
