"""End-to-end fine-tuning of kernel hyperparameters (and optionally c_n, alpha) through the
differentiable closed loop: simulator -> QP filter (polish gradients) -> barrier chain -> error
bound -> GP posterior -> hyperparameters.

Loss per step, averaged over runs and steps (weights from config):

    tracking      ||q - q_d(t)||^2
    safety        s * softplus(-h_i / s), summed over barriers, for t >= the end of the first
                  window (the first window may start unsafe by design)
    slack         ||slack||^2 of the QP (non-zero only on infeasible steps)
    conservatism  ||u_safe - u_nom||^2

Gradients are kept through time in truncated windows of ``tbptt_steps`` steps (the state is
detached between windows, each window's loss is back-propagated at once), so memory is bounded by
one window. The gains chosen at window starts (Theorem 1 rule) and the phi cap are treated as
constants.

The hyperparameters are shared by all runs (one set per output of d), so that a set tuned on
training seeds can be evaluated on held-out seeds, whose GPs have their own data.

**Caveat.** Hyperparameters tuned on closed-loop data are no longer chosen independently of the
data the bound is evaluated on; Lemma 1's probability statement assumes the kernel is fixed a
priori (or at least not tuned to the bound's outcome). Report the bound coverage after tuning
(``finetune.json`` does) and treat the guarantee as empirical.
"""

from __future__ import annotations

import math
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from .controllers import ControllerSpec
from .exceptions import ConfigError, expected
from .experiment import MonteCarloSetup, gp_quality, run_controllers, seeded
from .integrity import seal
from .io import atomic_torch_save, atomic_write_json
from .learning.bound import ErrorBound
from .metrics import rollout_summary
from .simulate import integrator_step
from .systems import Plant

__all__ = ["LossWeights", "SharedHyperparameters", "closed_loop_loss", "run_finetune"]

TRAINABLE = ("lengthscale", "outputscale", "noise", "c_last", "alpha")


@dataclass
class LossWeights:
    tracking: float = 1.0
    safety: float = 100.0
    safety_scale: float = 0.01
    slack: float = 10.0
    conservatism: float = 1e-4


def _inv_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))


class SharedHyperparameters(torch.nn.Module):
    """Positive (softplus) parameters shared by all runs: lengthscale ``(m, 1, d or 1)``,
    outputscale and noise variance ``(m,)``, optionally c_n (scalar) and alpha (scalar)."""

    def __init__(
        self, gp, setup: MonteCarloSetup, trainable=("lengthscale", "outputscale", "noise")
    ) -> None:
        super().__init__()
        bad = [t for t in trainable if t not in TRAINABLE]
        if bad:
            raise ConfigError(expected("finetune.trainable", f"names from {list(TRAINABLE)}", bad))
        self.trainable = tuple(trainable)
        with torch.no_grad():  # geometric mean over runs of the per-run values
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

    def apply(self, gp, setup: MonteCarloSetup) -> None:
        R = gp.runs
        ls = self.value("lengthscale").unsqueeze(0)
        gp.set_hyperparameters(
            ls.expand(R, *ls.shape[1:]),
            self.value("outputscale").expand(R, -1),
            self.value("noise").expand(R, -1),
        )
        if "c_last" in self.trainable:
            setup.gains.c_last = self.value("c_last")
        if "alpha" in self.trainable:
            setup.schedule.alpha = self.value("alpha")

    def report(self) -> dict:
        return {name: self.value(name).detach().cpu().tolist() for name in TRAINABLE}


def closed_loop_loss(
    setup: MonteCarloSetup,
    horizon: float,
    weights: LossWeights,
    tbptt_steps: int = 100,
    backward: bool = True,
    progress: bool = False,
) -> tuple[float, dict]:
    """Closed-loop loss of the PTSGPC controller over ``horizon`` (gradients accumulated into
    the leaves when ``backward``). Returns the loss and its terms."""
    ctrl = setup.controller(ControllerSpec("ptsgpc", True, "gp"))
    plant = Plant(setup.system, setup.d_true)
    steps = int(round(horizon / setup.dt))
    m = setup.system.block_dim
    safety_from = setup.schedule.windows[0][0] + setup.schedule.windows[0][1]
    x = setup.x0
    ctrl.reset(0.0, x)
    terms = {"tracking": 0.0, "safety": 0.0, "slack": 0.0, "conservatism": 0.0}
    total = 0.0
    grad = torch.enable_grad() if backward else torch.no_grad()
    s = weights.safety_scale
    for start in tqdm(
        range(0, steps, tbptt_steps), desc="closed loop", disable=not progress, leave=False
    ):
        with grad:
            chunk = 0.0
            for k in range(start, min(start + tbptt_steps, steps)):
                t = k * setup.dt
                u, info = ctrl(t, x)
                q_ref = setup.reference.derivative(t).to(x)
                parts = {
                    "tracking": (x[:, :m] - q_ref).pow(2).sum(-1).mean(),
                    "slack": info["slack"].pow(2).sum(-1).mean(),
                    "conservatism": (u - info["u_nom"]).pow(2).sum(-1).mean(),
                    "safety": (s * torch.nn.functional.softplus(-info["h"] / s)).sum(-1).mean()
                    if t >= safety_from - 1e-12
                    else torch.zeros((), dtype=x.dtype),
                }
                step_loss = (
                    sum(getattr(weights, name) * value for name, value in parts.items()) / steps
                )
                chunk = chunk + step_loss
                for name, value in parts.items():
                    terms[name] += float(value.detach()) / steps
                x = integrator_step(plant, x, u, setup.dt, setup.method)
            if backward and isinstance(chunk, torch.Tensor) and chunk.requires_grad:
                chunk.backward(retain_graph=True)  # the GP cache's graph is shared by all windows
        total += float(chunk.detach()) if isinstance(chunk, torch.Tensor) else float(chunk)
        x = x.detach()
    return total, terms


def _evaluate(setup, params, weights, horizon, quality_points, seed) -> dict:
    """Held-out closed-loop loss, PTSf metrics (full horizon) and bound coverage."""
    params.apply(setup.gp, setup)
    with torch.no_grad():
        loss, terms = closed_loop_loss(setup, horizon, weights, backward=False)
        setup.bound = ErrorBound.from_gp(
            setup.gp, setup.bound.delta, setup.bound.tau, generator=seeded(seed, 4)
        )
        ro = run_controllers(setup, {"ptsgpc": ControllerSpec("ptsgpc", True, "gp")})["ptsgpc"]
        h = setup.barrier(ro.x[..., : setup.system.block_dim])
        q_ref = setup.reference.derivative(ro.t).to(ro.x)
        summary = rollout_summary(ro, h, q_ref, setup.system.block_dim, setup.schedule, setup.tol)
        quality = gp_quality(
            setup.gp, setup.bound, setup.d_true, setup.input_map, quality_points, seeded(seed, 5)
        )
    return {
        "closed_loop_loss": loss,
        "loss_terms": terms,
        "ptsf_rate": summary["ptsf_rate"],
        "qp_infeasible_steps": summary["qp_infeasible_steps"],
        "tracking_rmse": summary["tracking_rmse"],
        "pointwise_coverage": quality["pointwise_coverage"],
        "uniform_coverage": quality["uniform_coverage"],
        "test_rmse": quality["test_rmse"],
    }


def run_finetune(cfg: DictConfig, out_dir: Path) -> dict:
    """``python -m ptsf_torch.train +experiment=two_link_finetune``: marginal-likelihood fit,
    fine-tuning on training seeds, evaluation on held-out seeds before and after."""
    from .train import _train_gp, apply_threads, build_setup

    apply_threads(cfg)
    ft = cfg.finetune
    if not (isinstance(ft.epochs, int) and ft.epochs >= 1):
        raise ConfigError(expected("finetune.epochs", "an integer >= 1", ft.epochs))
    if not (isinstance(ft.tbptt_steps, int) and ft.tbptt_steps >= 1):
        raise ConfigError(expected("finetune.tbptt_steps", "an integer >= 1", ft.tbptt_steps))
    weights = LossWeights(**OmegaConf.to_container(ft.weights))
    start = time.perf_counter()

    def make(seed: int, runs: int):
        c = cfg.copy()
        OmegaConf.set_struct(c, False)
        c.seed, c.runs = seed, runs
        setup, _, extra = build_setup(c)
        setup.gp, setup.bound, losses = _train_gp(c, setup, extra["dtype"], extra["device"])
        return setup, losses

    train, ml_losses = make(int(ft.train_seed), int(ft.train_runs))
    held, _ = make(int(ft.eval_seed), int(ft.eval_runs))
    params = SharedHyperparameters(train.gp, train, tuple(ft.trainable)).to(train.x0.device)
    before = _evaluate(held, params, weights, ft.horizon, ft.quality_points, int(ft.eval_seed))
    opt = torch.optim.Adam([p for p in params.parameters() if p.requires_grad], lr=ft.lr)
    history = []
    bar = tqdm(range(ft.epochs), desc="fine-tuning", disable=not cfg.progress)
    for epoch in bar:
        opt.zero_grad()
        params.apply(train.gp, train)
        loss, terms = closed_loop_loss(train, ft.horizon, weights, ft.tbptt_steps, backward=True)
        grad_norm = math.sqrt(
            sum(float(p.grad.pow(2).sum()) for p in params.parameters() if p.grad is not None)
        )
        history.append(
            {
                "epoch": epoch,
                "loss": loss,
                "terms": terms,
                "grad_norm": grad_norm,
                "params": params.report(),
            }
        )
        bar.set_postfix(loss=f"{loss:.4g}")
        opt.step()
    after = _evaluate(held, params, weights, ft.horizon, ft.quality_points, int(ft.eval_seed))
    result = {
        "trainable": list(params.trainable),
        "weights": OmegaConf.to_container(ft.weights),
        "train": {"seed": int(ft.train_seed), "runs": int(ft.train_runs)},
        "held_out": {"seed": int(ft.eval_seed), "runs": int(ft.eval_runs)},
        "ml_fit_final_loss": ml_losses[-1] if ml_losses else None,
        "loss_per_epoch": [h["loss"] for h in history],
        "history": history,
        "before": before,
        "after": after,
        "held_out_loss_improved": after["closed_loop_loss"] < before["closed_loop_loss"],
        "held_out_ptsf_not_lower": all(
            a >= b
            for a, b in zip(after["ptsf_rate"], before["ptsf_rate"])
            if a is not None and b is not None
        ),
        "final_hyperparameters": params.report(),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "wall_s": time.perf_counter() - start,
        "caveat": "hyperparameters tuned on closed-loop data: Lemma 1 assumes a kernel fixed a priori; the coverage after tuning is reported, the guarantee is empirical",
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "finetune.json", result)
    held.gp.commit_hyperparameters()
    atomic_torch_save(  # sealed: integrity.load_state(path) verifies it (incl. the GP state)
        seal(
            {
                "format": "ptsf_torch.finetune/1",
                "params": {k: v.detach().cpu() for k, v in params.state_dict().items()},
                "gp": held.gp.state(),
            }
        ),
        out_dir / "finetuned.pt",
    )
    _loss_figure(result, out_dir, tuple(cfg.output.formats))
    print(
        f"fine-tuning: held-out loss {before['closed_loop_loss']:.5g} -> {after['closed_loop_loss']:.5g}; "
        f"ptsf_rate {before['ptsf_rate']} -> {after['ptsf_rate']}; uniform coverage {before['uniform_coverage']:.2f} -> {after['uniform_coverage']:.2f}"
    )
    print(f"results: {out_dir}")
    return result


def _loss_figure(result: dict, out_dir: Path, formats) -> None:
    from .plots import plt, save_figure

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(result["loss_per_epoch"], "o-", label="training seeds")
    ax.axhline(
        result["before"]["closed_loop_loss"], color="tab:gray", ls="--", label="held-out before"
    )
    ax.axhline(
        result["after"]["closed_loop_loss"], color="tab:green", ls="--", label="held-out after"
    )
    ax.set_xlabel("epoch")
    ax.set_ylabel("closed-loop loss")
    ax.legend(fontsize=8)
    save_figure(fig, out_dir, "finetune_loss", formats)
