"""Unknown dynamics d(x) and their Monte Carlo families.

The paper's uncertainty (section IV), for joint positions q = x_1:

    d(x) = [5 sin q1 + 3 cos q2,  3 cos q1 + 5 sin q2 + 30]

is the member ``S = diag(5, 5)``, ``C = [[0, 3], [3, 0]]``, ``c = [0, 30]`` of the family

    d(x) = S sin(q) + C cos(q) + c + offset,      sin/cos element-wise, S, C (m, m), c (m,)

and its Monte Carlo runs add an ``offset`` drawn uniformly from ``[-w, w]^m`` per run (paper:
w = 15). ``offset`` has shape ``(R, m)`` (one row per run) or ``(m,)``; states ``x`` must then have
the run dimension leading, ``(R, ..., m*n)`` with the offset broadcast over the middle dims.

``GPSampleUncertainty`` is the family Lemma 1 is about: per run, each output d_j = c_j + f_j
with f_j an independent sample of the GP prior GP(0, k) (the rbf kernel the GP regression uses,
with fixed hyperparameters), so that Monte Carlo coverage of the bound estimates Lemma 1's
probability.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.exceptions import ConfigError, ShapeError, ValueRangeError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE

__all__ = ["SinusoidalUncertainty", "GPSampleUncertainty", "sample_offsets"]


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


class GPSampleUncertainty:
    """d(x) = c + offset + f(q), f_j ~ GP(0, k) independent per output j and per run, for the
    rbf kernel k(q, q') = s^2 exp(-sum_i (q_i - q'_i)^2 / (2 l_i^2)) of the joint positions
    q = x_1 (the GP input ``data.input=x1``), on the box ``box (d_in, 2)``.

    Realisation (exact at the nodes, cubic Hermite in between): f and its mixed first
    derivatives d^a f / dq^a (a in {0, 1}^d_in) are drawn *jointly* on a tensor grid with
    ``points_per_lengthscale`` nodes per lengthscale. The rbf kernel is a product over input
    dimensions, so the joint covariance of (f, f') on the grid is the Kronecker product of
    1-D matrices M_i (2 n_i x 2 n_i: k_1, dk_1/dq', dk_1/dq, d^2 k_1/dq dq'); each is
    factorised by a symmetric eigendecomposition (no jitter; round-off eigenvalues below 0
    clamped), so the grid values are a GP sample to round-off. Between nodes f is the
    tensor-product cubic Hermite interpolant of these values and slopes: a Gaussian process
    whose covariance differs from k by at most ``covariance_error`` (closed form over the
    interpolation weights; ~1e-5 s^2 at 4 nodes per lengthscale), and whose samples differ
    from the smooth GP sample by ~h^4/384 sup|d^4 f| per dimension (h = l/4: ~4e-4 s). Outside
    the box q is clamped to it (Lemma 1 speaks of the box only).

    Before :meth:`sample_runs` (or for :meth:`nominal`) d is the mean c (+ offset). The per-run
    field has shape ``(R, m, 2 n_1, ..., 2 n_d)`` (float64: ~127 MB for R = 100, m = 2 and
    141 x 141 nodes).
    """

    def __init__(
        self,
        constant: Sequence[float],
        *,
        lengthscale: float | Sequence[float],
        signal_std: float,
        box: Sequence[Sequence[float]],
        points_per_lengthscale: float = 4.0,
        kernel: str = "rbf",
        state_dim: int | None = None,
        offset: torch.Tensor | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        if kernel != "rbf":
            raise ConfigError(expected("kernel", "'rbf' (a smooth product kernel)", kernel))
        self.c = torch.as_tensor(constant, dtype=dtype, device=device)
        if self.c.ndim != 1:
            raise ShapeError(expected("constant", "a list of m numbers", self.c.tolist()))
        self.m = self.c.shape[0]
        self.box = torch.as_tensor(box, dtype=torch.float64)
        if (
            self.box.ndim != 2
            or self.box.shape[1] != 2
            or not (self.box[:, 1] > self.box[:, 0]).all()
        ):
            raise ShapeError(expected("box", "pairs [lower, upper] with lower < upper", box))
        d_in = self.box.shape[0]
        ls = torch.as_tensor(lengthscale, dtype=torch.float64).reshape(-1)
        if ls.numel() == 1:
            ls = ls.expand(d_in)
        if ls.shape != (d_in,) or not (ls > 0).all():
            raise ValueRangeError(
                expected("lengthscale", f"a number > 0 or {d_in} such numbers", lengthscale)
            )
        for name, value in (
            ("signal_std", signal_std),
            ("points_per_lengthscale", points_per_lengthscale),
        ):
            if not (isinstance(value, int | float) and value > 0):
                raise ValueRangeError(expected(name, "a number > 0", value))
        self.lengthscale, self.signal_std = ls.clone(), float(signal_std)
        width = self.box[:, 1] - self.box[:, 0]
        self.nodes = [
            max(2, math.ceil(float(w / (l_ / points_per_lengthscale))) + 1)
            for w, l_ in zip(width, ls, strict=True)
        ]
        self.points_per_lengthscale = float(points_per_lengthscale)
        self.state_dim = state_dim
        self.dtype, self.device = dtype, torch.device(device)
        self.field: torch.Tensor | None = None
        self.offset = as_offset(offset, self.m, dtype=dtype, device=device)

    @property
    def spacing(self) -> torch.Tensor:
        """Node spacing per input dimension ``(d_in,)``."""
        n = torch.as_tensor(self.nodes, dtype=torch.float64)
        return (self.box[:, 1] - self.box[:, 0]) / (n - 1)

    def factors(self) -> list[torch.Tensor]:
        """Per input dimension i, ``(M_i, L_i)``: the joint covariance ``(2 n_i, 2 n_i)`` of
        (values, slopes) of the unit-variance 1-D rbf factor on the nodes, and L_i with
        L_i L_i^T = M_i."""
        out = []
        for i, n in enumerate(self.nodes):
            x = torch.linspace(float(self.box[i, 0]), float(self.box[i, 1]), n, dtype=torch.float64)
            M = _joint_covariance_1d(x, x, float(self.lengthscale[i]))
            lam, V = torch.linalg.eigh(M)
            out.append((M, V * lam.clamp_min(0.0).sqrt()))
        return out

    def sample_runs(self, runs: int, generator: torch.Generator) -> GPSampleUncertainty:
        """``runs`` independent draws (each of the m outputs independent): the same family
        with a per-run field."""
        if not (isinstance(runs, int) and runs >= 1):
            raise ValueRangeError(expected("runs", "an integer >= 1", runs))
        shape = [2 * n for n in self.nodes]
        field = torch.randn(runs, self.m, *shape, generator=generator, dtype=torch.float64)
        for axis, (_, L) in enumerate(self.factors()):
            dim = 2 + axis
            field = torch.movedim(torch.tensordot(L, field, dims=([1], [dim])), 0, dim)
        new = self._copy(self.offset)
        new.field = (self.signal_std * field).to(self.dtype).to(self.device)
        return new

    def _copy(self, offset, field=None) -> GPSampleUncertainty:
        new = object.__new__(GPSampleUncertainty)
        new.__dict__.update(self.__dict__)
        new.offset = offset
        if field is not None:
            new.field = field
        return new

    def with_offset(self, offset: torch.Tensor) -> GPSampleUncertainty:
        """Same d plus a per-run ``offset (R, m)`` (the mean becomes c + offset)."""
        return self._copy(as_offset(offset, self.m, dtype=self.dtype, device=self.device))

    def subset(self, index) -> GPSampleUncertainty:
        """The members of the runs ``index`` (field and per-run offset indexed)."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.device).reshape(-1)
        offset = self.offset
        if offset is not None and offset.ndim == 2:
            offset = offset[idx]
        new = self._copy(offset)
        if self.field is not None:
            new.field = self.field[idx]
        return new

    def nominal(self) -> GPSampleUncertainty:
        """The family's mean c (no sample, no offset)."""
        new = self._copy(None)
        new.field = None
        return new

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``d(x) (R, ..., m)`` for states ``x (R, ..., m*n)`` (or joint positions ``(R, ...,
        m)``), runs leading once sampled."""
        if self.state_dim is not None and x.shape[-1] not in (self.state_dim, self.m):
            check_last_dim("x", x, self.state_dim)
        d_in = self.box.shape[0]
        c = self.c.to(x)
        if self.field is None:
            d = c.expand(*x.shape[:-1], self.m)
        else:
            d = self._interpolate(x[..., :d_in]) + c
        if self.offset is not None:
            off = self.offset.to(x)
            if off.ndim == 2 and d.ndim > 2:
                off = off.reshape(off.shape[0], *([1] * (d.ndim - 2)), off.shape[1])
            d = d + off
        return d

    def _interpolate(self, q: torch.Tensor) -> torch.Tensor:
        """The Hermite interpolant of the sampled field at ``q (R, ..., d_in)``, ``(R, ..., m)``."""
        field = self.field
        R, d_in = field.shape[0], q.shape[-1]
        if q.shape[0] != R:
            raise ShapeError(expected("x", f"runs leading ({R} runs)", tuple(q.shape)))
        flat = q.reshape(R, -1, d_in).to(field)
        Q = flat.shape[1]
        box, h = self.box.to(flat), self.spacing.to(flat)
        sizes = [2 * n for n in self.nodes]
        strides = [math.prod(sizes[i + 1 :]) for i in range(d_in)]
        # per axis: four (flat-index offset, weight) terms (value/slope at nodes i, i+1)
        terms = []
        for i, n in enumerate(self.nodes):
            s = (flat[..., i].clamp(box[i, 0], box[i, 1]) - box[i, 0]) / h[i]
            k = s.floor().clamp(0, n - 2)
            t = s - k
            w = _hermite_weights(t, h[i])  # (4, R, Q): v_i, v_i+1, slope_i, slope_i+1
            base = k.long()
            idx = [base, base + 1, base + n, base + n + 1]
            terms.append([(idx[j] * strides[i], w[j]) for j in range(4)])
        out = torch.zeros(R, self.m, Q, dtype=field.dtype, device=field.device)
        values = field.reshape(R, self.m, -1)
        combos = [[]]
        for axis_terms in terms:
            combos = [c + [t] for c in combos for t in axis_terms]
        for combo in combos:
            idx = sum(t[0] for t in combo)
            weight = math.prod(t[1] for t in combo)
            gathered = values.gather(2, idx.unsqueeze(1).expand(R, self.m, Q))
            out += weight.unsqueeze(1) * gathered
        return out.transpose(1, 2).reshape(*q.shape[:-1], self.m)

    def covariance_error(self, points: torch.Tensor) -> float:
        """max over pairs of ``points (P, d_in)`` of |Cov(f(p), f(p')) - k(p, p')| for the
        interpolated process (closed form: w(p)^T M w(p') per dimension, multiplied), in units
        of s^2: the realisation's departure from GP(0, k)."""
        pts = points.to(torch.float64)
        exact = torch.ones(pts.shape[0], pts.shape[0], dtype=torch.float64)
        approx = torch.ones_like(exact)
        for i, (M, _) in enumerate(self.factors()):
            W = self._weight_matrix(pts[:, i], i)  # (P, 2 n_i)
            approx = approx * (W @ M @ W.T)
            r = pts[:, i, None] - pts[None, :, i]
            exact = exact * torch.exp(-0.5 * (r / self.lengthscale[i]) ** 2)
        return float((approx - exact).abs().max())

    def _weight_matrix(self, x: torch.Tensor, axis: int) -> torch.Tensor:
        """Interpolation weights ``(P, 2 n)`` of 1-D points ``x (P,)`` on axis ``axis`` over the
        (values, slopes) vector."""
        n, lo, hi = self.nodes[axis], float(self.box[axis, 0]), float(self.box[axis, 1])
        h = float(self.spacing[axis])
        s = (x.clamp(lo, hi) - lo) / h
        k = s.floor().clamp(0, n - 2)
        w = _hermite_weights(s - k, torch.tensor(h, dtype=torch.float64))
        W = torch.zeros(x.shape[0], 2 * n, dtype=torch.float64)
        rows = torch.arange(x.shape[0])
        base = k.long()
        for j, col in enumerate((base, base + 1, base + n, base + n + 1)):
            W[rows, col] += w[j]
        return W


def _hermite_weights(t: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """Cubic Hermite weights ``(4, ...)`` at ``t in [0, 1]`` for (value at 0, value at 1,
    slope at 0, slope at 1), slopes in the physical units (times the spacing ``h``)."""
    t2, t3 = t * t, t * t * t
    return torch.stack(
        [2 * t3 - 3 * t2 + 1, -2 * t3 + 3 * t2, h * (t3 - 2 * t2 + t), h * (t3 - t2)]
    )


def _joint_covariance_1d(x: torch.Tensor, y: torch.Tensor, lengthscale: float) -> torch.Tensor:
    """Covariance ``(2 P, 2 Q)`` of (f(x), f'(x)) with (f(y), f'(y)) for f ~ GP(0, k_1),
    k_1(r) = exp(-r^2 / (2 l^2)), r = x - y: blocks k_1, dk_1/dy = r/l^2 k_1, dk_1/dx =
    -r/l^2 k_1 and d^2 k_1/dx dy = (1/l^2 - r^2/l^4) k_1."""
    r = x[:, None] - y[None, :]
    inv = 1.0 / lengthscale**2
    k = torch.exp(-0.5 * r * r * inv)
    top = torch.cat([k, r * inv * k], dim=1)
    bottom = torch.cat([-r * inv * k, (inv - r * r * inv * inv) * k], dim=1)
    return torch.cat([top, bottom], dim=0)
