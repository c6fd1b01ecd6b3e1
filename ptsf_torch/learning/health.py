"""Health checks of a trained GP, before any rollout: a GP that broke its own assumptions must
not pass as success.

Measured before these checks: ``data.num_points=1`` gave a uniform bound coverage of 0.001 and
``uncertainty.offset_width=3000`` one of 0.42 while PTSGPC was reported 1.00/1.00 with exit 0;
``gp.optimize=true gp.lr=1000`` diverged (loss up to 3e5, test RMSE 3.9) and was used anyway.

Checks (each ``{"ok", "value", "limit", "message"}`` in metrics.json ``health``):

- ``uniform_coverage``: the fraction of runs whose bound |d - mu| <= eta was shown to hold on
  the whole input box (d_in <= 3: the certified upper bound of the worst ratio <= 1,
  learning.ratio_bound; above: at every point of a spot check, which is no proof for all x) is
  at least 1 - m delta. This is a check of the bound on the study's d family with the margin
  that ``worst_ratio`` gives, *not* an estimate of Lemma 1's probability: Lemma 1's
  probability is over d drawn from the GP prior, and the study's d (e.g. the paper's sinusoids
  with random offsets, ~8 sigma_f in amplitude, prior mean estimated from the same data) is
  not such a draw. 1 - m delta is used as the pass mark. For a split-conformal bound
  (a scalable GP, learning.sparse) ``pointwise_coverage`` instead: the fraction of held-out
  (run, point) pairs covered for all outputs is at least 1 - m delta (its promise is marginal
  over x, not uniform);
- ``fit_loss``: a marginal-likelihood fit ended with a finite loss no higher than it started;
- ``fit_limits``: no learned hyperparameter sits on a bound of its constraint;
- ``finite``: the held-out RMSE, the bound eta and the errors are finite numbers.

``enforce`` raises :class:`HealthError` listing every failed check (``on_failure="raise"``,
the default), or logs a warning (``"warn"``); the console table marks failed checks either way.
"""

from __future__ import annotations

import logging
import math

import torch

from ptsf_torch.core.exceptions import ConfigError, PTSFError, expected

__all__ = ["HealthError", "ON_FAILURE", "gp_health", "enforce", "failed_checks"]

log = logging.getLogger("ptsf_torch")

ON_FAILURE = ("raise", "warn")
#: relative distance to a constraint bound counted as "on the bound"
LIMIT_RTOL = 1e-6


class HealthError(PTSFError, RuntimeError):
    """A trained GP failed a health check (the study stops before the rollouts)."""


def _check(ok: bool, value, limit, message: str) -> dict:
    return {"ok": bool(ok), "value": value, "limit": limit, "message": "ok" if ok else message}


def _pointwise_coverage(report: dict, pairs: int) -> dict:
    """The held-out coverage estimate from ``pairs`` (run, point) pairs against 1 - m delta,
    less 3 binomial standard errors of that estimate (its sampling noise: 0.003 for 2000
    pairs at 0.98)."""
    value, required = report["pointwise_coverage"], report["required_coverage"]
    limit = required - 3 * math.sqrt(required * (1 - required) / max(pairs, 1))
    return _check(
        value >= limit,
        value,
        limit,
        f"held-out pointwise bound coverage {value:.3g} < {limit:.3g} (1 - m delta = "
        f"{required:.3g} less 3 standard errors of {pairs} pairs; the conformal bound's promise)",
    )


def _coverage(report: dict) -> dict:
    """The coverage check fails where the bound was *shown* to fail: the fraction of runs with
    no attained violation (``uniform_check.coverage_attained``: the bracket's lower bound <= 1;
    without a bracket the check set's verdict) below the pass mark. A run whose certified
    upper bound exceeds 1 without an attained violation is reported (``uniform_coverage``,
    the console's NOT CERTIFIED) but does not stop the study."""
    value = (report.get("uniform_check") or {}).get("coverage_attained")
    value = report["uniform_coverage"] if value is None else value
    limit = report["required_coverage"]
    return _check(
        value >= limit,
        value,
        limit,
        f"fraction of runs with |d - mu| <= eta on the whole box {value:.3g} < 1 - m delta = "
        f"{limit:.3g} (pass mark; not Lemma 1's probability: d is not a GP prior sample)",
    )


def _fit_loss(losses: list[float]) -> dict:
    if not losses:
        return _check(True, None, None, "no marginal-likelihood fit")
    first, last = losses[0], losses[-1]
    finite = all(math.isfinite(v) for v in losses)
    ok = finite and last <= first + 1e-9 * abs(first)
    return _check(
        ok,
        last,
        first,
        f"marginal-likelihood loss rose from {first:.4g} to {last:.4g} (diverged; lower gp.lr)"
        if finite
        else "marginal-likelihood loss became non-finite",
    )


def _fit_limits(gp, fitted: bool) -> dict:
    """Learned hyperparameters (requires_grad) whose constrained value lies on a finite bound
    of its GPyTorch constraint, as 'name (value at bound)'."""
    if not fitted:
        return _check(True, [], None, "no marginal-likelihood fit")
    hits = []
    for name, raw, constraint in gp.model.named_parameters_and_constraints():
        if constraint is None or not raw.requires_grad:
            continue
        value = constraint.transform(raw.detach())
        for side, bound in (("lower", constraint.lower_bound), ("upper", constraint.upper_bound)):
            bound = torch.as_tensor(bound, dtype=value.dtype)
            if not bool(torch.isfinite(bound).all()):
                continue
            near = (value - bound).abs() <= LIMIT_RTOL * (1 + bound.abs())
            if bool(near.any()):
                hits.append(
                    f"{name.replace('raw_', '')} at its {side} bound {float(bound.max()):.3g}"
                )
    return _check(
        not hits, hits, None, "hyperparameters on their constraint bounds: " + "; ".join(hits)
    )


def _finite(report: dict) -> dict:
    values = [*report["test_rmse"], *report["mean_eta"], *report["max_abs_error"]]
    ok = all(isinstance(v, float | int) and math.isfinite(v) for v in values)
    return _check(ok, None, None, "non-finite GP posterior (RMSE, eta or error)")


def gp_health(
    gp, report: dict, losses: list[float], *, fitted: bool, pointwise_pairs: int = 1
) -> dict:
    """The checks above from ``experiment.gp_quality``'s report, the fit's losses and the GP;
    ``pointwise_pairs``: the (run, point) pairs of the report's pointwise coverage."""
    conformal = report.get("bound", {}).get("kind") == "conformal"
    checks = {
        # a conformal bound promises coverage at a random point, not uniformly in x
        **(
            {"pointwise_coverage": _pointwise_coverage(report, pointwise_pairs)}
            if conformal
            else {"uniform_coverage": _coverage(report)}
        ),
        "fit_loss": _fit_loss(losses if fitted else []),
        "fit_limits": _fit_limits(gp, fitted),
        "finite": _finite(report),
    }
    return {"checks": checks, "failed": failed_checks(checks)}


def failed_checks(checks: dict) -> list[str]:
    return [name for name, c in checks.items() if not c["ok"]]


def enforce(health: dict, *, on_failure: str = "raise") -> None:
    """Raise HealthError (``"raise"``) or warn (``"warn"``) if any check failed."""
    if on_failure not in ON_FAILURE:
        raise ConfigError(expected("on_failure", f"one of {list(ON_FAILURE)}", on_failure))
    failed = health["failed"]
    if not failed:
        return
    text = "; ".join(f"{name}: {health['checks'][name]['message']}" for name in failed)
    if on_failure == "raise":
        raise HealthError(
            f"GP health check failed before the rollouts ({text}); the guarantees would not "
            "hold. Fix the data / fit, or set health.on_failure=warn to run anyway (failed "
            "checks are then marked in the results)"
        )
    log.warning("GP health check failed (%s); running anyway (health.on_failure=warn)", text)
