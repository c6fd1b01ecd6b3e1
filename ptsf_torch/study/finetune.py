"""End-to-end fine-tuning of kernel hyperparameters through the differentiable closed loop,
measured as the **excess over the oracle**.

**Cost of a run** (same x0, same d for every controller), over the loss window [a, b) of the
sample times t_k = k dt, as a time average (K = number of steps in the window):

    J = 1/K sum_k [ w_track ||q(t_k) - q_d(t_k)||^2 + w_slack ||s_k||^2
                    + w_safe sum_i max(0, -h_i(x(t_k))) [t_k >= t_0^(1) + T^(1)] ]

s_k is the QP slack (non-zero only on infeasible steps); the safety term penalises every barrier
value below 0 (the strict definition, no tolerance) from the end of the first window on (the
first window may start unsafe by design). **Excess over the oracle** of a run:

    E = J(PTSGPC with the GP's mu, eta) - J(oracle: exact d, eta = 0)

0 means "as good as knowing d"; the oracle is the best any learned filter can do, so what a
kernel changes is the conservatism from eta, the infeasible steps and the violations when eta is
too small. E is reported with its terms and the oracle's cost.

**Tuning.** The hyperparameters (shared by all runs, one set per output) start at the geometric
mean of the marginal-likelihood fits of the training runs and follow Adam on the mean excess of
the training runs. Gradients flow simulator -> QP (polish path: the implicit-function derivative
of the identified active set, safety.filter) -> barrier chain -> eta, mu -> GP posterior ->
hyperparameters over the loss window only: the steps before it are simulated without autograd,
and the window is back-propagated in truncated pieces of ``tbptt_steps`` steps (the state is
detached between pieces). The gains chosen at window starts and the phi cap are constants, and
so is each training run's constant prior mean (its marginal-likelihood estimate); the held-out
and calibration GPs re-estimate theirs at the tuned hyperparameters, as after a fit.

**Calibration-aware scale.** Recalibration after tuning (learning.calibration) rescales eta, so
part of what tuning with a fixed scale gains can be undone: a smaller outputscale shrinks sigma
and the recalibrated scale grows by about the same factor (a longer lengthscale is not undone
that way). With ``scale: calibrated`` (default) the bound inside the loop is
s(theta) sigma + gamma with s(theta) the conformal scale (C2) of the *training* runs' scores on
a coarse grid (clipped to their largest score), differentiated through (the order statistic's
run and point): the loss sees the bound that recalibration keeps. ``scale: lemma1`` tunes with
sqrt(beta) and recalibrates afterwards (the ablation; on the default task it closed about as
much of the excess: README, fine-tuning section).

**Guarantee after tuning.** The held-out calibration runs (neither fitted to nor tuned on) give
the split-conformal scale of learning.calibration: for a new run drawn like them, the bound holds
uniformly over the box for all outputs with probability >= 1 - m delta (C2). This replaces
Lemma 1's assumption (kernel fixed a priori, d - m a GP sample), which tuning breaks.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ptsf_torch.control.controllers import ControllerSpec, DisturbanceModel
from ptsf_torch.core.exceptions import ConfigError, NonFiniteError, expected
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import integrator_step
from ptsf_torch.study.experiment import MonteCarloSetup

__all__ = [
    "TRAINABLE",
    "CostWeights",
    "ExactModel",
    "ClosedLoopCost",
    "SharedHyperparameters",
    "closed_loop_cost",
    "excess_over_oracle",
    "StackedModel",
    "stack_runs",
    "split_cost",
]

TRAINABLE = ("lengthscale", "outputscale", "noise", "c_last", "alpha")
COST_TERMS = ("tracking", "slack", "safety")


@dataclass
class CostWeights:
    """Weights of the run cost J (module docstring)."""

    tracking: float = 1.0
    slack: float = 1.0
    safety: float = 100.0

    def __post_init__(self) -> None:
        for name in COST_TERMS:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(expected(f"weights.{name}", "a number >= 0", value))


class ExactModel(DisturbanceModel):
    """mu = d(x), eta = 0 (as a learned model would report them): the oracle through the GP
    controller's code path (tests: the excess is then exactly 0)."""

    def __init__(self, d_true) -> None:
        self.d_true = d_true

    def __call__(self, x):
        d = self.d_true(x)
        return d, torch.zeros_like(d)


@dataclass
class ClosedLoopCost:
    """Per-run cost ``total (R,)`` and weighted ``terms`` (name -> ``(R,)``), the number of
    infeasible QP steps in the window ``infeasible (R,)``; with ``record``: barrier values ``h
    (R, T+1, d_h)``, the bound ``eta (R, T, m)`` and the times ``t (T+1,)`` of the whole run."""

    total: torch.Tensor
    terms: dict[str, torch.Tensor]
    infeasible: torch.Tensor
    h: torch.Tensor | None = None
    eta: torch.Tensor | None = None
    t: torch.Tensor | None = None
    #: the state at the loss window's start ``(R, m*n)`` (detached): a later call may start there
    x_window: torch.Tensor | None = None


def _steps(setup: MonteCarloSetup, window: Sequence[float]) -> tuple[int, int]:
    """Sample indices [k0, k1) of the loss window [a, b) (validated against the horizon)."""
    a, b = float(window[0]), float(window[1])
    if not (0 <= a < b <= setup.horizon + 1e-9):
        raise ConfigError(
            expected(
                "loss_window",
                f"[start, stop] with 0 <= start < stop <= horizon = {setup.horizon:g}",
                list(window),
            )
        )
    return int(round(a / setup.dt)), int(round(b / setup.dt))


def _step_cost(setup, t: float, x, info, weights: CostWeights, safety_from: float) -> dict:
    """The weighted integrands of J at one sample, each ``(R,)``."""
    m = setup.system.block_dim
    q_ref = setup.reference.derivative(t).to(x)
    out = {
        "tracking": weights.tracking * (x[:, :m] - q_ref).pow(2).sum(-1),
        "slack": weights.slack * info["slack"].pow(2).sum(-1),
    }
    if t >= safety_from - 1e-12:
        out["safety"] = weights.safety * torch.relu(-info["h"]).sum(-1)
    else:
        out["safety"] = torch.zeros_like(out["tracking"])
    return out


def _controller(setup: MonteCarloSetup, model: DisturbanceModel):
    ctrl = setup.controller(ControllerSpec(name="finetune", filter=True, model="oracle"))
    ctrl.model = model  # the filter of every controller, with this model of d
    return ctrl


def _segment(setup, ctrl, plant, x, ks: range, ctx: dict):
    """Simulate the steps ``ks`` from ``x``; adds the window's cost into ``ctx["acc"]`` (graph
    kept) and records h and eta when asked. Returns the next state and this piece's cost sum."""
    k0, k1, scale = ctx["k0"], ctx["k1"], ctx["scale"]
    piece = None
    for k in ks:
        t = k * setup.dt
        u, info = ctrl(t, x)
        if ctx["record"]:
            ctx["h"].append(info["h"].detach())
            ctx["eta"].append(info["eta"].detach())
        if k0 <= k < k1:
            parts = _step_cost(setup, t, x, info, ctx["weights"], ctx["safety_from"])
            for name, value in parts.items():
                ctx["acc"][name] = ctx["acc"][name] + value.detach() / scale
            step = sum(parts.values()) / scale
            piece = step if piece is None else piece + step
            ctx["infeasible"] += info["infeasible"].detach().long()
        x = integrator_step(plant, x, u, setup.dt, setup.method)
    return x, piece


def closed_loop_cost(
    setup: MonteCarloSetup,
    model: DisturbanceModel,
    *,
    weights: CostWeights,
    window: Sequence[float],
    tbptt_steps: int = 100,
    backward: bool = False,
    record: bool = False,
    start: tuple[int, torch.Tensor] | None = None,
) -> ClosedLoopCost:
    """Run cost J of the filter with ``model`` on every run of ``setup`` over ``window`` [a, b).

    With ``backward`` the gradient of the mean over runs of J is accumulated into the leaves
    (autograd over the window only, truncated every ``tbptt_steps`` steps: the state is detached
    between pieces; one backward pass for all pieces, so the graph of the GP cache and of a
    learned scale, which the pieces share, is traversed once). With ``record`` the run
    goes on to the horizon and h, eta are recorded (PTSf metrics, figures). ``start = (k, x)``
    starts at sample k <= k0 from the states ``x (R, m*n)`` (e.g. the ``x_window`` of an earlier
    call: the steps before the window are then not simulated again; the filter starts afresh
    there, which at a window start is what a continuous run does too)."""
    if not (isinstance(tbptt_steps, int) and tbptt_steps >= 1):
        raise ConfigError(expected("tbptt_steps", "an integer >= 1", tbptt_steps))
    k0, k1 = _steps(setup, window)
    stop = int(round(setup.horizon / setup.dt)) if record else k1
    ctx = _context(setup, k0, k1, weights, record)
    ctrl, plant = _controller(setup, model), Plant(setup.system, setup.d_true)
    first_step, x = (0, setup.x0) if start is None else (int(start[0]), start[1].detach())
    if not 0 <= first_step <= k0:
        raise ConfigError(expected("start", f"a step in [0, {k0}] (the window start)", first_step))
    ctrl.reset(first_step * setup.dt, x)
    bounds = [first_step, k0, *range(k0 + tbptt_steps, k1, tbptt_steps), k1, stop]
    x_window = x if first_step == k0 else None
    pieces = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        grad = backward and k0 <= lo < k1
        with torch.enable_grad() if grad else torch.no_grad():
            x, piece = _segment(setup, ctrl, plant, x, range(lo, hi), ctx)
        if grad and piece is not None and piece.requires_grad:
            pieces.append(piece.sum() / x.shape[0])
        x = x.detach()  # truncation: no gradient through the state between pieces
        if hi == k0:
            x_window = x
    if pieces:  # one backward: the shared part (GP cache, learned scale) is traversed once
        torch.stack(pieces).sum().backward()
    return _finish(setup, ctx, x, x_window, first_step, stop)


def _context(setup, k0: int, k1: int, weights: CostWeights, record: bool) -> dict:
    """The loop's accumulators: cost terms and infeasible steps ``(R,)``, records."""
    R = setup.x0.shape[0]
    zeros = torch.zeros(R, dtype=setup.x0.dtype, device=setup.x0.device)
    first = setup.schedule.windows[0]
    return {
        "k0": k0,
        "k1": k1,
        "scale": float(k1 - k0),
        "record": record,
        "h": [],
        "eta": [],
        "weights": weights,
        "safety_from": first[0] + first[1],
        "acc": {name: zeros.clone() for name in COST_TERMS},
        "infeasible": torch.zeros(R, dtype=torch.long, device=zeros.device),
    }


def _finish(setup, ctx: dict, x, x_window, first_step: int, stop: int) -> ClosedLoopCost:
    total = sum(ctx["acc"].values())
    if not bool(torch.isfinite(total).all()):
        raise NonFiniteError(
            expected("closed-loop cost", "finite values for every run", total.tolist())
        )
    out = ClosedLoopCost(total, ctx["acc"], ctx["infeasible"], x_window=x_window)
    if ctx["record"]:
        last = setup.barrier(x[:, : setup.system.block_dim]).detach()
        out.h = torch.stack([*ctx["h"], last], dim=1)
        out.eta = torch.stack(ctx["eta"], dim=1)
        out.t = torch.arange(first_step, stop + 1, dtype=x.dtype) * setup.dt
    return out


def excess_over_oracle(cost: ClosedLoopCost, oracle: ClosedLoopCost) -> dict:
    """Per run ``E (R,)`` and per term excess of ``cost`` over the ``oracle``'s (same runs)."""
    return {
        "total": cost.total - oracle.total,
        "terms": {name: cost.terms[name] - oracle.terms[name] for name in COST_TERMS},
    }


class StackedModel(DisturbanceModel):
    """Models of consecutive blocks of runs (``sizes`` runs each) as one: several GPs (and the
    oracle) simulated in one batch, which costs little more than one (the loop's time is per
    step, not per run). eta of a model without a bound is 0 there."""

    def __init__(self, models: Sequence[DisturbanceModel], sizes: Sequence[int]) -> None:
        self.models, self.sizes = list(models), [int(n) for n in sizes]

    def __call__(self, x):
        mus, etas = [], []
        for model, xi in zip(self.models, x.split(self.sizes)):
            mu, eta = model(xi)
            mus.append(mu)
            etas.append(torch.zeros_like(mu) if eta is None else eta)
        return torch.cat(mus), torch.cat(etas)


class _StackedD:
    """d of consecutive blocks of runs (each block's own d) as one ``(R, ..., m)`` map."""

    def __init__(self, parts: Sequence, sizes: Sequence[int]) -> None:
        self.parts, self.sizes = list(parts), [int(n) for n in sizes]

    def __call__(self, x):
        return torch.cat([d(xi) for d, xi in zip(self.parts, x.split(self.sizes))])


def stack_runs(blocks: Sequence[tuple[MonteCarloSetup, DisturbanceModel]]):
    """One setup and model for ``blocks`` of (setup, model) with the same system, reference,
    barrier and schedule (each block keeps its runs' d and x0); returns (setup, model, sizes)."""
    sizes = [b[0].x0.shape[0] for b in blocks]
    setup = dataclasses.replace(
        blocks[0][0],
        d_true=_StackedD([b[0].d_true for b in blocks], sizes),
        x0=torch.cat([b[0].x0 for b in blocks]),
        gp=None,
        bound=None,
    )
    return setup, StackedModel([b[1] for b in blocks], sizes), sizes


def split_cost(cost: ClosedLoopCost, sizes: Sequence[int]) -> list[ClosedLoopCost]:
    """The per-block costs of a :func:`stack_runs` run."""

    def part(t, i, n):
        return None if t is None else t[i : i + n]

    out, i = [], 0
    for n in sizes:
        out.append(
            ClosedLoopCost(
                cost.total[i : i + n],
                {k: v[i : i + n] for k, v in cost.terms.items()},
                cost.infeasible[i : i + n],
                part(cost.h, i, n),
                part(cost.eta, i, n),
                cost.t,
                part(cost.x_window, i, n),
            )
        )
        i += n
    return out


def _inv_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))


class SharedHyperparameters(torch.nn.Module):
    """Positive (softplus) parameters shared by all runs: lengthscale ``(m, 1, d or 1)``,
    outputscale and noise variance ``(m,)``, optionally c_n (scalar) and alpha (scalar);
    initialised at the geometric mean over runs of ``gp``'s values."""

    def __init__(
        self, gp, setup: MonteCarloSetup, trainable=("lengthscale", "outputscale", "noise")
    ) -> None:
        super().__init__()
        bad = [t for t in trainable if t not in TRAINABLE]
        if bad:
            raise ConfigError(expected("trainable", f"names from {list(TRAINABLE)}", bad))
        self.trainable = tuple(trainable)
        with torch.no_grad():
            init = {
                "lengthscale": gp.lengthscale.detach().log().mean(0).exp(),
                "outputscale": gp.outputscale.detach().log().mean(0).exp(),
                "noise": gp.noise.detach().log().mean(0).exp(),
                "c_last": torch.as_tensor(setup.gains.c_last, dtype=gp.noise.dtype).detach().mean(),
                "alpha": torch.tensor(max(float(setup.schedule.alpha), 1e-6), dtype=gp.noise.dtype),
            }
        for name, value in init.items():
            raw = torch.nn.Parameter(
                _inv_softplus(value.clone()), requires_grad=name in self.trainable
            )
            self.register_parameter(f"raw_{name}", raw)

    def value(self, name: str) -> torch.Tensor:
        return torch.nn.functional.softplus(getattr(self, f"raw_{name}"))

    def apply(self, gp, setup: MonteCarloSetup, detach: bool = False) -> None:
        """Set the GP's hyperparameters (differentiable unless ``detach``) and the gains."""
        R = gp.runs
        vals = {n: self.value(n) for n in TRAINABLE}
        if detach:
            vals = {n: v.detach() for n, v in vals.items()}
        ls = vals["lengthscale"].unsqueeze(0)
        gp.set_hyperparameters(
            ls.expand(R, *ls.shape[1:]),
            vals["outputscale"].expand(R, -1),
            vals["noise"].expand(R, -1),
        )
        if "c_last" in self.trainable:
            setup.gains.c_last = vals["c_last"]
        if "alpha" in self.trainable:
            setup.schedule.alpha = vals["alpha"]

    def report(self) -> dict:
        return {name: self.value(name).detach().cpu().tolist() for name in TRAINABLE}
