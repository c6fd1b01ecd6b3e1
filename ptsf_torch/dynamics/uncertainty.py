"""Unknown dynamics d(x) and their Monte Carlo families.

The paper's uncertainty (section IV), for joint positions q = x_1:

    d(x) = [5 sin q1 + 3 cos q2,  3 cos q1 + 5 sin q2 + 30]

is the member ``S = diag(5, 5)``, ``C = [[0, 3], [3, 0]]``, ``c = [0, 30]`` of the family

    d(x) = S sin(q) + C cos(q) + c + offset,      sin/cos element-wise, S, C (m, m), c (m,)

and its Monte Carlo runs add an ``offset`` drawn uniformly from ``[-w, w]^m`` per run (paper:
w = 15). ``offset`` has shape ``(R, m)`` (one row per run) or ``(m,)``; states ``x`` must then have
the run dimension leading, ``(R, ..., m*n)`` with the offset broadcast over the middle dims.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.exceptions import ShapeError, ValueRangeError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE

__all__ = ["SinusoidalUncertainty", "sample_offsets"]


class SinusoidalUncertainty:
    """d(x) = S sin(x_1) + C cos(x_1) + c + offset for a system with block size m."""

    def __init__(
        self,
        sin_coeffs: Sequence[Sequence[float]],
        cos_coeffs: Sequence[Sequence[float]],
        constant: Sequence[float],
        state_dim: int | None = None,
        offset: torch.Tensor | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        self.S = torch.as_tensor(sin_coeffs, dtype=dtype, device=device)
        self.C = torch.as_tensor(cos_coeffs, dtype=dtype, device=device)
        self.c = torch.as_tensor(constant, dtype=dtype, device=device)
        m = self.c.shape[0] if self.c.ndim == 1 else -1
        for name, t in (("sin_coeffs", self.S), ("cos_coeffs", self.C)):
            if t.shape != (m, m):
                raise ShapeError(expected(name, f"a {m} x {m} matrix", t.tolist()))
        self.m = m
        self.state_dim = state_dim
        self.offset = as_offset(offset, m, dtype=dtype, device=device)

    def with_offset(self, offset: torch.Tensor) -> SinusoidalUncertainty:
        """Same d plus a per-run ``offset (R, m)``."""
        return SinusoidalUncertainty(
            self.S, self.C, self.c, self.state_dim, offset, self.c.dtype, self.c.device
        )

    def subset(self, index) -> SinusoidalUncertainty:
        """The members of the runs ``index`` (a per-run ``offset (R, m)`` is indexed; a shared
        ``(m,)`` offset or none is kept): for simulating Monte Carlo runs in chunks."""
        if self.offset is None or self.offset.ndim < 2:
            return self
        idx = torch.as_tensor(index, dtype=torch.long, device=self.offset.device).reshape(-1)
        return self.with_offset(self.offset[idx])

    def curvature_bound(self) -> torch.Tensor:
        """``(m,)``: sup over x of |v^T (Hessian of d_j in q) v| / ||v||^2. The Hessian of d_j =
        sum_i S_ji sin q_i + C_ji cos q_i + c_j is diagonal with entries -(S_ji sin q_i + C_ji cos
        q_i), so max_i sqrt(S_ji^2 + C_ji^2) (exact; the offset adds nothing). d depends on q
        only: the same bound holds in the full state's coordinates."""
        return torch.sqrt(self.S.pow(2) + self.C.pow(2)).amax(-1)

    def nominal(self) -> SinusoidalUncertainty:
        """The family's centre (no offset)."""
        return SinusoidalUncertainty(
            self.S, self.C, self.c, self.state_dim, None, self.c.dtype, self.c.device
        )

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``d(x) (..., m)`` for ``x (..., m*n)`` (or ``(..., m)``: joint positions only)."""
        if self.state_dim is not None and x.shape[-1] not in (self.state_dim, self.m):
            check_last_dim("x", x, self.state_dim)
        q = x[..., : self.m]
        d = torch.sin(q) @ self.S.to(q).T + torch.cos(q) @ self.C.to(q).T + self.c.to(q)
        if self.offset is not None:
            off = self.offset.to(q)
            if off.ndim == 2 and d.ndim > 2:
                off = off.reshape(off.shape[0], *([1] * (d.ndim - 2)), off.shape[1])
            d = d + off
        return d


def as_offset(offset, m: int, *, dtype, device) -> torch.Tensor | None:
    """A per-run offset of d as a tensor ``(R, m)`` or ``(m,)`` (None stays None)."""
    if offset is None:
        return None
    out = torch.as_tensor(offset, dtype=dtype, device=device)
    if out.shape[-1] != m:
        raise ShapeError(expected("offset", f"shape (R, {m}) or ({m},)", tuple(out.shape)))
    return out


def sample_offsets(
    runs: int,
    dim: int,
    width: float,
    generator: torch.Generator,
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: str | torch.device = "cpu",
) -> torch.Tensor:
    """Offsets ``(runs, dim)`` uniform on ``[-width, width]`` (paper: width 15)."""
    if width < 0:
        raise ValueRangeError(expected("offset_width", "a number >= 0", width))
    u = torch.rand(runs, dim, generator=generator, dtype=dtype)
    return ((2 * u - 1) * width).to(device)
