"""A certified upper bound and an attained lower bound on the worst ratio |d_j - mu_j| / eta_j
over the GP's input box (d_in <= 3), per run.

A grid maximum is a *lower* estimate of sup_x rho(x), rho = max_j |d_j - mu_j| / eta_j. This
module brackets the supremum:

- ``lower`` (attained): the largest ratio at a point actually evaluated: the grid, the points
  of the refinement below, and a multi-start local maximisation (scipy L-BFGS-B on autograd
  gradients) from the grid's best local maxima of the worst runs;
- ``upper`` (certified): on every cell C of a grid with cell widths h (d_in,) and vertices V,

      sup_C rho_j <= ( max_V |e_j| + sum_i h_i^2 M_ij / 8 )
                     / ( s_j max( min_V sigma_j - omega_j(|| h / (2 l_j) ||), sigma_floor_j ) + gamma_j )

  with e_j = d_j - mu_j, eta_j = s_j sigma_j + gamma_j (learning.bound; s_j = sqrt(beta) or the
  RKHS beta_j). Its three ingredients, for the rbf kernel k = s_f^2 exp(-||(x - x')/l||^2 / 2)
  and a zero or constant prior mean c:

  1. *Curvature of e* (multilinear interpolation error: |f - I f| <= sum_i h_i^2 sup|d_ii f| / 8
     on a box, I f <= max_V f): M_ij >= sup |d_ii e_j| = M_d,ij + M_mu,ij. The posterior mean
     mu_j - c = sum_n alpha_jn k(., x_n) has |d_ii mu_j| <= min(sqrt(3) s_f ||mu_j - c||_k,
     s_f^2 ||alpha_j||_1) / l_ji^2 (||d_ii k(., x)||_k^2 = 3 s_f^2 / l_i^4 and |d_ii k| <= s_f^2 /
     l_i^2 for the rbf), with ||mu_j - c||_k^2 = alpha_j^T K_j alpha_j = alpha_j^T (y_j - c) -
     lambda_j ||alpha_j||^2 (lambda_j: the regulariser of the posterior). M_d,ij is the curvature
     bound the uncertainty family declares (``d_true.curvature_bound()``: sup over the box of
     |v^T (Hessian of d_j) v| / ||v||^2 in the GP input coordinates). Without it there is no
     certified bound (``upper`` None, the reason given).
  2. *Modulus of sigma*: sigma_j(x) is the distance of the feature (k(., x), 0) to the subspace
     {(sum_n w_n k(., x_n), sqrt(lambda_j) w)} of H_k x R^N, so |sigma_j(x) - sigma_j(x')| <=
     ||k(., x) - k(., x')||_k = omega_j(||(x - x') / l_j||), omega(r) = s_f sqrt(2 (1 - e^{-r^2/2})).
     Every point of a cell lies within h / 2 per coordinate of one vertex.
     Second order: sigma_j^2 = ||Q (k(., x), 0)||^2 (Q the projection off that subspace) has
     -d_ii sigma_j^2 <= 2 sqrt(3) s_f sigma_j / l_ji^2, so on a cell sigma_j^2 >= min_V sigma_j^2
     - sum_i (h_i / l_ji)^2 2 sqrt(3) s_f sigma_up / 8 (sigma_up: max_V sigma_j + omega_j, <= s_f).
     The larger of the two bounds is used.
  3. *Floor of sigma*: sigma_j^2(x) >= s_f^2 lambda_j / (N s_f^2 + lambda_j) at every x (from
     sigma^2 = min_w E(f(x) - w^T f(X))^2 + lambda ||w||^2 >= s_f^2 (1 - ||w||_1)_+^2 +
     lambda ||w||_1^2 / N).

  Cells whose bound exceeds the run's target (1, which decides coverage; or, for a tight
  bracket, the attained worst ratio of all runs times 1 + ``rtol``, at most 1) are refined:
  the flagged cells are grouped into tiles of ``tile`` cells per axis and each such tile gets a
  ``factor`` times finer grid (branch and bound, at most ``max_depth`` levels and
  ``max_points`` evaluated points). A cell left unrefined keeps its (valid, looser) bound:
  ``upper`` is always an upper bound.

Everything is float64 and per run, evaluated on shared points for all runs (one posterior call
per grid); the bound is for the box the GP's data declares (``gp.data.box``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ptsf_torch.core.exceptions import ValueRangeError, expected
from ptsf_torch.core.settings import COVERAGE_CHUNK, GP_JITTER
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.gp import MultiOutputGP

__all__ = ["RatioBoundConstants", "ratio_bound_constants", "cell_upper_bounds", "bracket"]


@dataclass
class RatioBoundConstants:
    """The per-run, per-output constants of the cell bound (module docstring), shapes
    ``(R, m)`` unless said: ``scale`` s_j, ``gamma``, ``curvature (R, m, d_in)`` M_ij,
    ``outputscale`` s_f, ``lengthscale (R, m, d_in)``, ``sigma_floor``."""

    scale: torch.Tensor
    gamma: torch.Tensor
    curvature: torch.Tensor
    outputscale: torch.Tensor
    lengthscale: torch.Tensor
    sigma_floor: torch.Tensor
    #: for the per-cell constants (None: global ones only): shared training inputs ``(N, d_in)``,
    #: |alpha| ``(R, m, N)``, the regulariser lambda ``(R, m)`` and the curvature of d ``(R, m)``
    inputs: torch.Tensor | None = None
    abs_alpha: torch.Tensor | None = None
    lam: torch.Tensor | None = None
    d_curvature: torch.Tensor | None = None

    def local(self, axes: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per-cell constants of the grid ``axes`` (module docstring, ingredients 1 and 3 made
        local): with dist_ni the scaled distance of training input n to the cell along axis i,
        sup_C |d_ii mu_j| <= s_f^2 / l_i^2 * 1.889 sum_n |alpha_jn| prod_i exp(-dist_ni^2 / 4)
        ((1 + r^2) e^{-r^2/2} <= 4 e^{-3/4} e^{-r^2/4}) and sigma_j^2 >= s_f^4 lambda_j /
        (sup_C ||k_x||^2 + lambda_j s_f^2) (Cauchy-Schwarz on Cov(f(x), f(x) - w^T f(X))) with
        sup_C ||k_x||^2 <= s_f^4 sum_n prod_i exp(-dist_ni^2). Separable: one product per axis.
        Returns (curvature ``(R, c..., m, d_in)``, sigma floor ``(R, c..., m)``) or None (inputs
        not shared by the runs, or lengthscales that differ between runs)."""
        if self.inputs is None:
            return None
        R, m, d = self.lengthscale.shape
        curv, floor = [], []
        for j in range(m):
            ls = self.lengthscale[0, j]
            f4, f2 = [], []
            for i, a in enumerate(axes):
                x = self.inputs[:, i : i + 1]  # (N, 1)
                dist = torch.clamp(torch.maximum(a[:-1] - x, x - a[1:]), min=0) / ls[i]  # (N, c_i)
                f4.append(torch.exp(-dist.pow(2) / 4))
                f2.append(torch.exp(-dist.pow(2)))
            weighted = _separable_sum(self.abs_alpha[:, j], f4)  # (R, c_0, ..., c_{d-1})
            near2 = _separable_sum(torch.ones_like(self.abs_alpha[:1, j]), f2)  # (1, c...)
            s2 = self.outputscale[:, j].pow(2).reshape(R, *([1] * d))
            curv.append(
                (1.889 * s2 * weighted).unsqueeze(-1) / ls.pow(2)
                + self.d_curvature[:, j].reshape(R, *([1] * (d + 1)))
            )
            lam = self.lam[:, j].reshape(R, *([1] * d))
            floor.append(torch.sqrt(s2.pow(2) * lam / (s2.pow(2) * near2 + lam * s2)))
        return torch.stack(curv, -2), torch.stack(floor, -1)

    def omega(self, half_width: torch.Tensor) -> torch.Tensor:
        """omega_j(|| h / (2 l_j) ||) ``(R, m)`` for half cell widths ``half_width (d_in,)``."""
        r2 = (half_width / self.lengthscale).pow(2).sum(-1)
        return self.outputscale * torch.sqrt(2 * (1 - torch.exp(-0.5 * r2)))

    def slack(self, width: torch.Tensor) -> torch.Tensor:
        """sum_i h_i^2 M_ij / 8 ``(R, m)`` for cell widths ``width (d_in,)``."""
        return (width.pow(2) * self.curvature).sum(-1) / 8


def ratio_bound_constants(
    gp: MultiOutputGP, bound: ErrorBound, d_true: Callable
) -> RatioBoundConstants | str:
    """The constants of the certified bound, or the reason (a sentence) why there is none: an
    other kernel than rbf, a prior mean function, a bound not of the form s sigma + gamma, or an
    uncertainty without ``curvature_bound()``."""
    if gp.kernel_name != "rbf":
        return f"the certified bound is derived for the rbf kernel, not {gp.kernel_name}"
    if gp.prior_mean.function is not None:
        return "a prior mean function has no curvature bound here"
    if bound.kind not in ("lederer", "rkhs"):
        return f"the {bound.kind} bound is not of the form s sigma + gamma"
    declared = getattr(d_true, "curvature_bound", None)
    if declared is None:
        return "the uncertainty family declares no curvature bound (curvature_bound())"
    R, m, d = gp.runs, gp.num_outputs, gp.input_dim
    with torch.no_grad():
        c = gp.posterior_cache()
        alpha = c["alpha"].detach()  # (R, m, N)
        y = gp.residual_targets().detach().permute(0, 2, 1)  # (R, m, N)
        lam = gp.noise.detach().expand(R, m) + GP_JITTER
        norm_h = ((alpha * y).sum(-1) - lam * alpha.pow(2).sum(-1)).clamp_min(0).sqrt()
        s_f = gp.outputscale.detach().expand(R, m).sqrt()
        ls = gp.lengthscale.detach().reshape(*gp.lengthscale.shape[:2], -1)
        ls = ls.expand(R, m, d) if ls.shape[-1] == d else ls.expand(R, m, 1).expand(R, m, d)
        mu_curv = torch.minimum(math.sqrt(3) * s_f * norm_h, s_f.pow(2) * alpha.abs().sum(-1))
        d_curv = torch.as_tensor(declared(), dtype=alpha.dtype).to(alpha.device).expand(R, m)
        curvature = d_curv.unsqueeze(-1) + mu_curv.unsqueeze(-1) / ls.pow(2)
        N = gp.data.num_points
        floor = torch.sqrt(s_f.pow(2) * lam / (N * s_f.pow(2) + lam))
        scale = (
            torch.full((R, m), math.sqrt(bound.beta), dtype=alpha.dtype, device=alpha.device)
            if bound.scale is None
            else bound.scale.detach().to(alpha)
        )
    out = RatioBoundConstants(scale, bound.gamma.detach().to(alpha), curvature, s_f, ls, floor)
    shared_ls = bool((ls == ls[:1]).all())
    if gp.data.inputs.shape[0] == 1 and shared_ls:
        out.inputs = gp.data.inputs[0].detach().to(alpha)
        out.abs_alpha, out.lam, out.d_curvature = alpha.abs(), lam, d_curv
    return out


def cell_upper_bounds(
    err: torch.Tensor,
    sigma: torch.Tensor,
    width: torch.Tensor,
    k: RatioBoundConstants,
    local: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Upper bounds ``(R, c_0, ..., c_{d-1})`` of max_j sup rho_j on each cell of a grid from
    ``|e|`` and ``sigma (R, n_0, ..., n_{d-1}, m)`` at its vertices (c_i = n_i - 1 cells of
    width ``width[i]``); ``local``: per-cell (curvature (R, c..., m, d_in), sigma floor (R, c...,
    m)) of :meth:`RatioBoundConstants.local` (None: the global constants)."""
    d = width.shape[0]
    e_max, s_min, s_max = err, sigma, sigma
    for axis in range(1, d + 1):  # corner max / min, axis by axis
        n = e_max.shape[axis]
        e_max = torch.maximum(e_max.narrow(axis, 0, n - 1), e_max.narrow(axis, 1, n - 1))
        s_min = torch.minimum(s_min.narrow(axis, 0, n - 1), s_min.narrow(axis, 1, n - 1))
        s_max = torch.maximum(s_max.narrow(axis, 0, n - 1), s_max.narrow(axis, 1, n - 1))
    view = (k.scale.shape[0],) + (1,) * d + (k.scale.shape[1],)
    omega = k.omega(width / 2).reshape(view)
    floor = k.sigma_floor.reshape(view)
    slack = k.slack(width).reshape(view)
    if local is not None:
        curvature, local_floor = local
        slack = torch.minimum(slack, (width.pow(2) * curvature).sum(-1) / 8)
        floor = torch.maximum(floor, local_floor)
    # second order: -d_ii sigma^2 <= 2 sqrt(3) s_f sigma / l_i^2 (sigma^2 = ||Q (k(., x), 0)||^2)
    s_f = k.outputscale.reshape(view)
    sigma_up = torch.minimum(s_max + omega, s_f)
    scaled = (width / k.lengthscale).pow(2).sum(-1).reshape(view)
    var_lb = s_min.pow(2) - scaled * 2 * math.sqrt(3) * s_f * sigma_up / 8
    sigma_lb = torch.maximum(torch.maximum(s_min - omega, var_lb.clamp_min(0).sqrt()), floor)
    eta_lb = k.scale.reshape(view) * sigma_lb + k.gamma.reshape(view)
    return ((e_max + slack) / eta_lb).amax(-1)


class _Evaluator:
    """|e|, sigma and rho ``(R, Q, m)`` at shared GP inputs ``(Q, d_in)``; counts the points
    and keeps each run's best attained ratio and where."""

    def __init__(self, gp, bound, d_true, input_map: InputMap) -> None:
        self.gp, self.bound, self.d_true, self.input_map = gp, bound, d_true, input_map
        R, d = gp.runs, gp.input_dim
        dtype, device = gp.data.box.dtype, gp.data.box.device
        self.points = 0
        self.best = torch.full((R,), -math.inf, dtype=dtype, device=device)
        self.best_x = torch.zeros(R, d, dtype=dtype, device=device)

    def __call__(self, axes: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """|e| and sigma ``(R, Q, m)`` on the grid ``axes`` ('ij' order), in slabs of the first
        axis (MultiOutputGP.posterior_grid: separable products where they apply)."""
        errs, sigmas = [], []
        R = self.gp.runs
        rest = math.prod(len(a) for a in axes[1:])
        slab = max(1, COVERAGE_CHUNK // rest)
        with torch.no_grad():
            for i in range(0, len(axes[0]), slab):
                sub = [axes[0][i : i + slab], *axes[1:]]
                mean, var = self.gp.posterior_grid(sub)
                xi = torch.stack(torch.meshgrid(*sub, indexing="ij"), -1).reshape(-1, len(axes))
                state = self.input_map.to_state(xi.unsqueeze(0).expand(R, -1, -1))
                err = (self.d_true(state) - mean).abs()
                sigma = var.clamp_min(0).sqrt()
                ratio = (err / self.bound.eta(sigma)).amax(-1)  # (R, Q')
                value, index = ratio.max(1)
                better = value > self.best
                self.best = torch.where(better, value, self.best)
                self.best_x = torch.where(better.unsqueeze(-1), xi[index], self.best_x)
                errs.append(err)
                sigmas.append(sigma)
                self.points += xi.shape[0]
        return torch.cat(errs, 1), torch.cat(sigmas, 1)


def _separable_sum(weights: torch.Tensor, factors: list[torch.Tensor]) -> torch.Tensor:
    """sum_n weights[r, n] prod_i factors[i][n, c_i] ``(R, c_0, ..., c_{d-1})`` for ``weights
    (R, N)`` and ``factors[i] (N, c_i)``, without the ``(N, c_0, ..., c_{d-1})`` product: the
    first factor is folded into the weights, the others (their outer product, ``(N, c_1 ...)``)
    contracted by one matrix product."""
    first = weights.unsqueeze(1) * factors[0].T.unsqueeze(0)  # (R, c_0, N)
    if len(factors) == 1:
        return first.sum(-1)
    rest = factors[1]
    for f in factors[2:]:
        rest = (rest.unsqueeze(-1) * f.unsqueeze(1)).reshape(rest.shape[0], -1)
    out = first @ rest  # (R, c_0, c_1 ... c_{d-1})
    return out.reshape(weights.shape[0], factors[0].shape[1], *(f.shape[1] for f in factors[1:]))


def _grid(lo: torch.Tensor, hi: torch.Tensor, cells: int) -> tuple[torch.Tensor, list]:
    axes = [torch.linspace(float(a), float(b), cells + 1, dtype=lo.dtype) for a, b in zip(lo, hi)]
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, lo.shape[0])
    return x.to(lo.device), axes


@dataclass
class _Refinement:
    constants: RatioBoundConstants
    evaluate: _Evaluator
    targets: torch.Tensor  # (R,)
    tile: int
    factor: int
    max_depth: int
    max_points: int


def _box_upper(ref: _Refinement, lo, hi, cells: int, depth: int, values=None) -> torch.Tensor:
    """Per-run upper bound ``(R,)`` of rho on the box [lo, hi] from a grid of ``cells`` cells
    per axis (``values``: its (|e|, sigma), already evaluated), refining tiles of flagged
    cells (module docstring)."""
    _, axes = _grid(lo, hi, cells)
    err, sigma = ref.evaluate(axes) if values is None else values
    R, m, d = err.shape[0], err.shape[-1], lo.shape[0]
    shape = (R, *([cells + 1] * d), m)
    width = (hi - lo) / cells
    local = ref.constants.local(axes)
    U = cell_upper_bounds(err.reshape(shape), sigma.reshape(shape), width, ref.constants, local)
    del err, sigma, local
    flagged = (U > ref.targets.reshape(R, *([1] * d))).any(0)  # (cells,) * d
    if depth >= ref.max_depth or not bool(flagged.any()) or ref.evaluate.points > ref.max_points:
        return U.reshape(R, -1).amax(1)
    upper = U.masked_fill(flagged.unsqueeze(0), -math.inf).reshape(R, -1).amax(1)
    t = min(ref.tile, cells)
    for index in _tiles(flagged, t).nonzero().tolist():
        start = torch.tensor(index, dtype=lo.dtype, device=lo.device) * t
        stop = torch.clamp(start + t, max=cells)
        if ref.evaluate.points > ref.max_points:  # out of budget: the tile keeps its bound
            tile_U = U[(slice(None), *(slice(int(a), int(b)) for a, b in zip(start, stop)))]
            upper = torch.maximum(upper, tile_U.reshape(R, -1).amax(1))
            continue
        n = int((stop - start).max()) * ref.factor
        sub = _box_upper(ref, lo + start * width, lo + stop * width, n, depth + 1)
        upper = torch.maximum(upper, sub)
    return upper


def _tiles(flagged: torch.Tensor, t: int) -> torch.Tensor:
    """Which tiles of ``t`` cells per axis hold a flagged cell (``flagged (c,) * d``)."""
    tiles = flagged
    for axis in range(flagged.ndim):
        pad = (-tiles.shape[axis]) % t
        if pad:
            shape = list(tiles.shape)
            shape[axis] = pad
            tiles = torch.cat([tiles, tiles.new_zeros(shape)], axis)
        tiles = tiles.unflatten(axis, (-1, t)).any(axis + 1)
    return tiles


def _local_maxima(ratio: torch.Tensor, resolution: int, d: int, count: int) -> torch.Tensor:
    """Indices ``(<= count,)`` of the largest local maxima (3^d neighbourhood) of one run's
    ratio map ``ratio (resolution^d,)``."""
    grid = ratio.reshape(1, 1, *([resolution] * d))
    pool = getattr(torch.nn.functional, f"max_pool{d}d")
    peak = (grid >= pool(grid, 3, stride=1, padding=1)).reshape(-1)
    values = torch.where(peak, ratio, torch.full_like(ratio, -math.inf))
    top = values.topk(min(count, int(peak.sum()))).indices
    return top


def _member(d_true: Callable, run: int, runs: int) -> Callable:
    """Run ``run``'s member of the family ``d_true`` (``subset`` where the family has it; a
    user's family without one is evaluated for all ``runs`` runs and row ``run`` kept)."""
    subset = getattr(d_true, "subset", None)
    if subset is not None:
        return subset(torch.tensor([run]))
    return lambda x: d_true(x.expand(runs, *x.shape[1:]))[run : run + 1]


def _maximise(gp, bound, d_true, input_map, run: int, starts: torch.Tensor) -> tuple:
    """Multi-start L-BFGS-B of rho for one run from ``starts (S, d_in)``: (best value, point)."""
    from scipy.optimize import minimize

    idx = torch.tensor([run])
    gp1, b1, d1 = gp.subset(idx), bound.subset(idx), _member(d_true, run, gp.runs)
    box = gp.data.box.detach().cpu().numpy()

    def negative(z: np.ndarray) -> tuple[float, np.ndarray]:
        x = torch.tensor(z, dtype=gp.data.box.dtype).reshape(1, 1, -1).requires_grad_(True)
        mean, var = gp1.posterior(x)
        err = (d1(input_map.to_state(x)) - mean).abs()
        ratio = (err / b1.eta(var.clamp_min(1e-300).sqrt())).amax()
        (grad,) = torch.autograd.grad(ratio, x)
        return -float(ratio.detach()), -grad.reshape(-1).double().numpy()

    best, where = -math.inf, None
    for z0 in starts.detach().cpu().numpy():
        res = minimize(negative, z0, jac=True, method="L-BFGS-B", bounds=box)
        if -res.fun > best:
            best, where = float(-res.fun), res.x
    return best, where


def bracket(
    gp: MultiOutputGP,
    bound: ErrorBound,
    d_true: Callable,
    input_map: InputMap,
    *,
    resolution: int,
    rtol: float | None = None,
    tile: int = 10,
    factor: int = 4,
    max_depth: int = 3,
    max_points: int = 2_000_000,
    lower_runs: int = 3,
    starts: int = 6,
) -> dict:
    """``lower`` (attained) and ``upper`` (certified) of the worst ratio per run ``(R,)`` and
    over runs, from a grid of ``resolution`` points per axis refined as the module docstring
    says (targets: the attained worst ratio times 1 + ``rtol``, at most 1; ``rtol=None``
    refines only cells whose bound exceeds 1, which decides coverage at a fraction of the
    cost: ``upper`` is then valid but may be loose). ``upper`` is None
    (with ``reason``) where :func:`ratio_bound_constants` gives none. The multi-start
    maximisation runs for the ``lower_runs`` runs with the largest grid maxima, from their
    ``starts`` best grid local maxima. ``max_points``: evaluated points (shared by the runs)
    beyond which no cell is refined further (the bound stays valid, looser). ``quantiles``:
    median, 90 % and 99 % of the ratio per output on the grid, pooled over the runs."""
    if rtol is not None and not (isinstance(rtol, (int, float)) and rtol > 0):
        raise ValueRangeError(expected("rtol", "a number > 0 or None", rtol))
    box = gp.data.box
    d = box.shape[0]
    ev = _Evaluator(gp, bound, d_true, input_map)
    x, axes = _grid(box[:, 0], box[:, 1], resolution - 1)
    err, sigma = ev(axes)
    per_output = err / bound.eta(sigma)  # (R, Q, m)
    flat = per_output.transpose(0, 1).reshape(-1, per_output.shape[-1]).cpu().numpy()
    quantiles = {
        key: np.quantile(flat, q, axis=0).tolist()
        for key, q in (("median", 0.5), ("q90", 0.9), ("q99", 0.99))
    }
    grid_ratio = per_output.amax(-1)  # (R, Q)
    del per_output, flat
    lower = grid_ratio.amax(1)
    lower_x = x[grid_ratio.argmax(1)]
    out: dict = {"grid_per_run": lower.tolist(), "quantiles": quantiles}
    for run in lower.topk(min(lower_runs, gp.runs)).indices.tolist():
        top = _local_maxima(grid_ratio[run], resolution, d, starts)
        value, where = _maximise(gp, bound, d_true, input_map, run, x[top])
        if value > float(lower[run]):
            lower[run] = value
            lower_x[run] = torch.as_tensor(where, dtype=box.dtype, device=box.device)
    del grid_ratio
    constants = ratio_bound_constants(gp, bound, d_true)
    if isinstance(constants, str):
        out.update(_summary(lower, lower_x, None), reason=constants, evaluated_points=ev.points)
        return out
    worst = float(lower.max())
    if rtol is None:  # decide coverage only: a run covers iff its bound is <= 1
        targets = torch.ones_like(lower)
    else:
        targets = torch.maximum(
            torch.full_like(lower, min(1.0, worst * (1 + rtol))), lower * (1 + rtol)
        )
    ref = _Refinement(constants, ev, targets, tile, factor, max_depth, max_points)
    upper = _box_upper(ref, box[:, 0], box[:, 1], resolution - 1, 0, (err, sigma))
    better = ev.best > lower
    lower = torch.where(better, ev.best, lower)
    lower_x = torch.where(better.unsqueeze(-1), ev.best_x, lower_x)
    out.update(_summary(lower, lower_x, upper), evaluated_points=ev.points)
    return out


def _summary(lower: torch.Tensor, lower_x: torch.Tensor, upper: torch.Tensor | None) -> dict:
    run = int(lower.argmax())
    return {
        "lower": float(lower[run]),
        "lower_run": run,
        "lower_input": lower_x[run].tolist(),
        "upper": None if upper is None else float(upper.max()),
        "upper_run": None if upper is None else int(upper.argmax()),
        "lower_per_run": lower.tolist(),
        "upper_per_run": None if upper is None else upper.tolist(),
    }
