"""Split-conformal calibration of the error bound's scale (after closed-loop fine-tuning).

Tuning the kernel on closed-loop data breaks Lemma 1's assumption of a kernel fixed
independently of the data; so does any tuning. What still holds, whatever the kernel, is a
*split conformal* statement over exchangeable runs (Vovk et al. 2005; Angelopoulos and Bates,
"A Gentle Introduction to Conformal Prediction", 2021, section 1). For a run r (its d, its data,
its GP) the smallest scale s with which the bound of eq. (5),

    |d_j(x) - mu_j(x)| <= s sigma_j(x) + gamma_j     for all x in X and all j,

holds is the run's *score*

    s_r = max_j max_x (|d_j(x) - mu_j(x)| - gamma_j) / sigma_j(x)                  (C1)

(over the dense check set of learning.coverage; the bound at scale s covers run r iff s >= s_r).
With n calibration runs that were used neither to fit nor to tune the kernel, and
k = ceil((n + 1)(1 - a)), the k-th smallest score s_(k) gives, for a new run exchangeable with
them,

    Pr{ the bound at scale s_(k) covers the new run } >= 1 - a                       (C2)

(marginally over runs), and covers at least k of the n calibration runs: >= 1 - a of them.
With a = m delta, (C2) is Theorem 1's probability 1 - m delta, now as a statement about the
distribution of runs (d and data drawn as in the calibration set) instead of Lemma 1's GP-sample
assumption. It needs n >= 1/a - 1 runs (49 for a = 0.02); fewer raise an error.

The check set is finite, so (C1) is a lower estimate of the true score (as
``uniform_check``'s coverage is an upper estimate) and exact as its resolution grows.

Shapes: GP inputs ``(Q, d_in)``, scores ``(R,)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ptsf_torch.core.exceptions import ValueRangeError, expected
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.coverage import _chunk_plan, _posterior_chunks, check_points
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.gp import MultiOutputGP

__all__ = [
    "Calibration",
    "calibrate",
    "conformal_rank",
    "conformal_scale",
    "run_scores",
    "scores_at",
    "with_scale",
    "SCALE_ROUNDING",
    "POINT_CONFORMAL_STATEMENT",
    "point_conformal_bound",
]

#: relative margin on the calibrated scale: the run whose score is s_(k) lies exactly on the
#: bound, where s_(k) sigma + gamma reproduces |d - mu| only to rounding (~1e-16 relative); the
#: margin keeps it covered in uniform_check, as (C2) counts it
SCALE_ROUNDING = 1e-9

#: sigma below this is treated as this (the posterior std at a training input is ~ the noise std,
#: never 0 with GP_JITTER; the floor only guards the division)
SIGMA_FLOOR = 1e-12


def _score(err: torch.Tensor, var: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """(|d - mu| - gamma) / sigma ``(R, Q, m)`` from ``err, var (R, Q, m)``, ``gamma (R, m)``."""
    sigma = var.clamp_min(SIGMA_FLOOR**2).sqrt()
    return (err - gamma.unsqueeze(1).to(err)) / sigma


def scores_at(
    gp: MultiOutputGP,
    bound: ErrorBound,
    d_true: Callable[[torch.Tensor], torch.Tensor],
    input_map: InputMap,
    x: torch.Tensor,
) -> torch.Tensor:
    """Score (C1) of every run ``(R,)`` over the GP inputs ``x (Q, d_in)``, at once and
    differentiable w.r.t. the GP's hyperparameters (fine-tuning's calibration-aware scale on a
    coarse set: memory ~ R Q N)."""
    R = gp.runs
    mean, var = gp.posterior(x.unsqueeze(0))
    xi = x.unsqueeze(0).expand(R, -1, -1)
    err = (d_true(input_map.to_state(xi)) - mean).abs()
    return _score(err, var, bound.gamma.detach()).amax(-1).amax(-1).clamp_min(0.0)


def run_scores(
    gp: MultiOutputGP,
    bound: ErrorBound,
    d_true: Callable[[torch.Tensor], torch.Tensor],
    input_map: InputMap,
    *,
    resolution: int = 301,
    points: int = 65536,
    seed: int = 0,
) -> torch.Tensor:
    """Score (C1) of every run ``(R,)`` over the dense check set of ``uniform_check``
    (learning.coverage.check_points of the GP's box), in chunks, without autograd."""
    x, description = check_points(gp.data.box, resolution=resolution, points=points, seed=seed)
    best = torch.zeros(gp.runs, dtype=x.dtype, device=x.device)
    with torch.no_grad():
        for start, mean, var in _posterior_chunks(gp, x, _chunk_plan(x, description)):
            xi = x[start : start + mean.shape[1]].unsqueeze(0).expand(gp.runs, -1, -1)
            err = (d_true(input_map.to_state(xi)) - mean).abs()
            best = torch.maximum(best, _score(err, var, bound.gamma).amax(-1).amax(-1))
    return best


def conformal_rank(n: int, miscoverage: float) -> int:
    """k = ceil((n + 1)(1 - a)) of (C2); an error if k > n (too few calibration runs)."""
    if not (0 < miscoverage < 1):
        raise ValueRangeError(expected("miscoverage", "a number in (0, 1)", miscoverage))
    k = math.ceil((n + 1) * (1 - miscoverage) - 1e-12)
    if k > n:
        need = math.ceil(1 / miscoverage - 1 - 1e-12)
        raise ValueRangeError(
            expected(
                "calibration runs",
                f"at least {need} for a miscoverage of {miscoverage:g} (conformal rank "
                f"ceil((n + 1)(1 - a)) <= n)",
                n,
            )
        )
    return max(k, 1)


def conformal_scale(
    scores: torch.Tensor, miscoverage: float, *, clip: bool = False
) -> torch.Tensor:
    """The k-th smallest of ``scores (n,)`` (C2); differentiable (the gradient of that order
    statistic). Raises for too few scores (:func:`conformal_rank`) unless ``clip``: then k is
    at most n (the largest score; no finite-sample guarantee, e.g. a training-set estimate)."""
    if scores.ndim != 1 or scores.numel() == 0:
        raise ValueRangeError(expected("scores", "a non-empty 1-D tensor", tuple(scores.shape)))
    n = scores.numel()
    if clip:
        if not (0 < miscoverage < 1):
            raise ValueRangeError(expected("miscoverage", "a number in (0, 1)", miscoverage))
        k = min(n, max(1, math.ceil((n + 1) * (1 - miscoverage) - 1e-12)))
    else:
        k = conformal_rank(n, miscoverage)
    return torch.sort(scores).values[k - 1]


def with_scale(bound: ErrorBound, scale: float | torch.Tensor) -> ErrorBound:
    """The bound with eta_j = ``scale`` sigma_j + gamma_j for every run and output (a scalar or
    a tensor broadcasting to ``(R, m)``; may carry autograd history)."""
    s = torch.as_tensor(scale, dtype=bound.gamma.dtype, device=bound.gamma.device)
    return dataclasses.replace(bound, scale=s.expand(bound.gamma.shape))


@dataclass
class Calibration:
    """Result of :func:`calibrate`: the scale s_(k), the scores ``(n,)``, the rank k, the target
    1 - a and the coverage of the calibration runs at that scale (>= k / n)."""

    scale: float
    scores: torch.Tensor
    rank: int
    target: float
    coverage: float

    def report(self, sqrt_beta: float | None = None) -> dict:
        s = self.scores
        out = {
            "scale": self.scale,
            "rank": self.rank,
            "runs": int(s.numel()),
            "target_coverage": self.target,
            "coverage": self.coverage,
            "scores": {"median": float(s.median()), "max": float(s.max())},
        }
        if sqrt_beta is not None:
            out["sqrt_beta"] = sqrt_beta
            out["scale_over_sqrt_beta"] = self.scale / sqrt_beta
        return out


def calibrate(scores: torch.Tensor, miscoverage: float) -> Calibration:
    """Split-conformal scale (C2) from the calibration runs' ``scores (n,)``."""
    s = scores.detach()
    scale = float(conformal_scale(s, miscoverage)) * (1 + SCALE_ROUNDING)
    return Calibration(
        scale=scale,
        scores=s,
        rank=conformal_rank(s.numel(), miscoverage),
        target=1 - miscoverage,
        coverage=float((s <= scale).double().mean()),
    )


#: the statement of :func:`point_conformal_bound` (metrics.json ``gp.bound.statement``)
POINT_CONFORMAL_STATEMENT = (
    "split conformal over held-out data points (Vovk et al. 2005): for each run and output j, "
    "with the k-th smallest score s_j of n calibration points, k = ceil((n + 1)(1 - delta)), "
    "Pr{|y_j - mu_j(x)| <= s_j sigma_j(x)} >= 1 - delta for a new measurement (x, y) "
    "exchangeable with the calibration points (i.i.d. data: data.sampling=uniform), and "
    ">= 1 - m delta for all outputs at once (union bound); marginal over x, not uniform in x "
    "(Lemma 1's 'for all x' claim needs the exact GP posterior)"
)


def point_conformal_bound(
    gp: MultiOutputGP, inputs: torch.Tensor, targets: torch.Tensor, delta: float
) -> ErrorBound:
    """Split-conformal error bound eta_j(x) = s_j sigma_j(x) from held-out measurements.

    ``inputs (1 or R, n, d_in)``, ``targets (R, n, m)``: n calibration points per run that the
    GP was not fitted on. The score of a point is |y_j - mu_j(x)| / sigma_j(x) (C1 at one
    point, gamma = 0) and s_j its conformal quantile (C2) per run and output with
    miscoverage ``delta`` (:data:`POINT_CONFORMAL_STATEMENT`). Raises a ValueRangeError for
    fewer than 1/delta - 1 points."""
    n = targets.shape[1]
    k = conformal_rank(n, delta)
    with torch.no_grad():
        mean, var = gp.posterior(inputs)
        scores = _score((targets - mean).abs(), var, torch.zeros_like(gp.noise))  # (R, n, m)
        scale = torch.sort(scores, dim=1).values[:, k - 1] * (1 + SCALE_ROUNDING)  # (R, m)
    zeros = torch.zeros_like(scale)
    details = {
        "statement": POINT_CONFORMAL_STATEMENT,
        "calibration_points": n,
        "rank": k,
        "target_coverage_per_output": 1 - delta,
        "calibration_coverage": float((scores <= scale.unsqueeze(1)).double().mean()),
    }
    beta = float(scale.amax() ** 2)
    return ErrorBound(
        beta, zeros, zeros, zeros, zeros, zeros, delta, math.nan, "conformal", scale, details
    )
