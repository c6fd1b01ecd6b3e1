"""The fine-tuning experiment (``python -m ptsf_torch.train +experiment=two_link_finetune``).

Three disjoint sets of runs (each run: its own offsets of d, x0 and training data):

    train        (finetune.train_seed, train_runs)    marginal-likelihood fits; the tuning
    held-out     (finetune.eval_seed, eval_runs)       every number of finetune.json's held_out
    calibration  (finetune.calibration_seed, ...)     the split-conformal scale after tuning

and the GPs compared on the held-out runs, each with its own data of that run:

    paper        the paper's fixed hyperparameters (kernel group), Lemma 1's sqrt(beta)
    ml           the marginal-likelihood fit of the run (``before``), Lemma 1's sqrt(beta)
    ml_recalibrated   the same, with the conformal scale of the ml fits of the calibration runs
                      (an ablation: what recalibration alone gives)
    finetuned    the tuned shared hyperparameters with the conformal scale of the calibration
                 runs' GPs under those hyperparameters (``after``)

Results: finetune.json, finetune_excess.png (excess per epoch, train and held-out),
finetune_eta.png (the GPs' eta along one held-out trajectory), finetuned.pt.
"""

from __future__ import annotations

import copy
import math
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from ptsf_torch.app.compose import apply_threads, build_setup, config_path, error_bound, train_gp
from ptsf_torch.control.controllers import GPModel, OracleModel
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.integrity import seal
from ptsf_torch.core.io import atomic_torch_save, atomic_write_json
from ptsf_torch.core.progress import progress as progress_bar
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.calibration import (
    calibrate,
    conformal_rank,
    conformal_scale,
    run_scores,
    scores_at,
    with_scale,
)
from ptsf_torch.learning.coverage import check_points, uniform_check
from ptsf_torch.sim.metrics import ptsf_metrics
from ptsf_torch.study.experiment import MonteCarloSetup
from ptsf_torch.study.finetune import (
    ClosedLoopCost,
    CostWeights,
    SharedHyperparameters,
    closed_loop_cost,
    excess_over_oracle,
    split_cost,
    stack_runs,
)

__all__ = ["FinetuneOptions", "run_finetune"]

SCALES = ("calibrated", "lemma1")


@dataclass
class FinetuneOptions:
    """``finetune.*`` (conf/experiment/two_link_finetune.yaml documents each key)."""

    epochs: int
    lr: float
    lr_decay: float
    tbptt_steps: int
    loss_window: tuple[float, float]
    trainable: tuple[str, ...]
    train_seed: int
    train_runs: int
    eval_seed: int
    eval_runs: int
    calibration_seed: int
    calibration_runs: int
    scale: str
    scale_resolution: int
    eval_every: int
    ablations: bool
    weights: CostWeights

    @classmethod
    def from_config(cls, ft: DictConfig) -> FinetuneOptions:
        for key in ("epochs", "tbptt_steps", "scale_resolution", "eval_every"):
            if not (isinstance(ft[key], int) and ft[key] >= 1):
                raise ConfigError(expected(f"finetune.{key}", "an integer >= 1", ft[key]))
        if not 0 < ft.lr_decay <= 1:
            raise ConfigError(expected("finetune.lr_decay", "a number in (0, 1]", ft.lr_decay))
        if ft.scale not in SCALES:
            raise ConfigError(expected("finetune.scale", f"one of {list(SCALES)}", ft.scale))
        window = OmegaConf.to_container(ft.loss_window)
        if not (isinstance(window, list) and len(window) == 2):
            raise ConfigError(expected("finetune.loss_window", "[start, stop] in seconds", window))
        return cls(
            epochs=ft.epochs,
            lr=float(ft.lr),
            lr_decay=float(ft.lr_decay),
            tbptt_steps=ft.tbptt_steps,
            loss_window=(float(window[0]), float(window[1])),
            trainable=tuple(ft.trainable),
            train_seed=int(ft.train_seed),
            train_runs=int(ft.train_runs),
            eval_seed=int(ft.eval_seed),
            eval_runs=int(ft.eval_runs),
            calibration_seed=int(ft.calibration_seed),
            calibration_runs=int(ft.calibration_runs),
            scale=str(ft.scale),
            scale_resolution=int(ft.scale_resolution),
            eval_every=int(ft.eval_every),
            ablations=bool(ft.ablations),
            weights=CostWeights(**OmegaConf.to_container(ft.weights)),
        )


# ------------------------------------------------------------------------------------- sets
def _make_setup(cfg: DictConfig, seed: int, runs: int) -> tuple[MonteCarloSetup, DictConfig]:
    c = cfg.copy()
    OmegaConf.set_struct(c, False)
    c.seed, c.runs = seed, runs
    setup, _ = build_setup(c)
    setup.progress = False
    return setup, c


def _fit(c: DictConfig, setup: MonteCarloSetup, *, optimize: bool):
    """(gp, Lemma 1 bound) of ``setup``'s runs: the marginal-likelihood fit, or the config's
    fixed hyperparameters (``optimize=False``)."""
    c = c.copy()
    c.gp.optimize = optimize
    c.gp.cache_dir = None
    gp, bound, _, _ = train_gp(c, setup)
    return gp, bound


def _lemma1_bound(c: DictConfig, gp) -> ErrorBound:
    return error_bound(c, gp)


def _with_shared(gp, params: SharedHyperparameters, setup: MonteCarloSetup):
    """A detached copy of ``gp`` with the tuned shared hyperparameters (prior mean re-estimated
    at them, as after a fit)."""
    out = gp.subset(torch.arange(gp.runs))
    params.apply(out, setup, detach=True)
    out.commit_hyperparameters()
    out.estimate_prior_mean()
    return out


# ------------------------------------------------------------------------------- evaluation
def _window_rates(cost: ClosedLoopCost, setup: MonteCarloSetup) -> dict:
    m = ptsf_metrics(cost.h, cost.t, setup.schedule, setup.tol)
    return {"ptsf_rate_strict": m["ptsf_rate_strict"], "ptsf_rate": m["ptsf_rate"]}


# ----------------------------------------------------------------------------------- tuning
def _training_scale(train, base: ErrorBound, grid, opts, miscoverage: float):
    """Scale of the bound inside the loop: sqrt(beta) (``lemma1``) or the clipped conformal
    scale of the training runs' scores on the coarse grid, with its gradient (``calibrated``)."""
    if opts.scale == "lemma1":
        return math.sqrt(base.beta)
    scores = scores_at(train.gp, base, train.d_true, train.input_map, grid)
    return conformal_scale(scores, miscoverage, clip=True)


def _epoch(train, params, base, grid, oracle, opts, miscoverage, start) -> dict:
    """One Adam step's gradient: the training runs' mean excess over the loss window, from the
    cached window-start states ``start = (k0, x)``."""
    params.apply(train.gp, train)
    scale = _training_scale(train, base, grid, opts, miscoverage)
    bound = with_scale(base, scale)
    cost = closed_loop_cost(
        train,
        GPModel(train.gp, bound, train.input_map),
        weights=opts.weights,
        window=opts.loss_window,
        tbptt_steps=opts.tbptt_steps,
        backward=True,
        start=start,
    )
    ex = excess_over_oracle(cost, oracle)
    grads = [p.grad for p in params.parameters() if p.grad is not None]
    return {
        "excess": float(ex["total"].mean()),
        "terms": {k: float(v.mean()) for k, v in ex["terms"].items()},
        "scale": float(torch.as_tensor(scale).detach()),
        "grad_norm": math.sqrt(sum(float(g.pow(2).sum()) for g in grads)),
        "params": params.report(),
    }


def _oracles(train, held, opts) -> tuple[ClosedLoopCost, ClosedLoopCost]:
    """The oracle's cost on the training and held-out runs (one batch)."""
    blocks = [(train, OracleModel(train.d_true)), (held, OracleModel(held.d_true))]
    setup, model, sizes = stack_runs(blocks)
    cost = closed_loop_cost(setup, model, weights=opts.weights, window=opts.loss_window)
    tr, he = split_cost(cost, sizes)
    return tr, he


def _refresh(train, held, params, grid, oracles, opts, miscoverage) -> dict:
    """Training and held-out runs from t = 0 at the current hyperparameters and training scale
    (one batch, no autograd): both excesses and the training runs' window-start states."""
    with torch.no_grad():
        params.apply(train.gp, train, detach=True)
        scale = float(_training_scale(train, train.bound, grid, opts, miscoverage))
        tuned_held = _with_shared(held.gp, params, held)
        blocks = [
            (train, GPModel(train.gp, with_scale(train.bound, scale), train.input_map)),
            (held, GPModel(tuned_held, with_scale(held.bound, scale), held.input_map)),
        ]
        setup, model, sizes = stack_runs(blocks)
        cost = closed_loop_cost(setup, model, weights=opts.weights, window=opts.loss_window)
    tr, he = split_cost(cost, sizes)
    return {
        "train_excess_from_start": float((tr.total - oracles[0].total).mean()),
        "held_out_excess": float((he.total - oracles[1].total).mean()),
        "start": tr.x_window,
    }


def _tune(train, held, params, opts, grid, oracles, show: bool, miscoverage) -> list[dict]:
    """Adam (learning rate times ``lr_decay`` per epoch) on the training runs' mean excess;
    ends at the parameters of the lowest training excess seen (training data only). Every
    ``eval_every`` epochs (and at the end) the held-out excess is measured and the training
    runs' window-start states refreshed."""
    opt = torch.optim.Adam([p for p in params.parameters() if p.requires_grad], lr=opts.lr)
    decay = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=opts.lr_decay)
    k0 = int(round(opts.loss_window[0] / train.dt))
    history, start, best = [], None, (math.inf, None, -1)
    bar = progress_bar(range(opts.epochs), desc="fine-tuning", disable=not show)
    for epoch in bar:
        row = {"epoch": epoch}
        if epoch % opts.eval_every == 0:
            ref = _refresh(train, held, params, grid, oracles, opts, miscoverage)
            start = (k0, ref.pop("start"))
            row.update(ref)
        opt.zero_grad()
        row.update(_epoch(train, params, train.bound, grid, oracles[0], opts, miscoverage, start))
        if row["excess"] < best[0]:
            best = (row["excess"], copy.deepcopy(params.state_dict()), epoch)
        history.append(row)
        bar.set_postfix(excess=f"{row['excess']:.4g}", scale=f"{row['scale']:.3g}")
        opt.step()
        decay.step()
    params.load_state_dict(best[1])
    final = _refresh(train, held, params, grid, oracles, opts, miscoverage)
    final.pop("start")
    history.append({"epoch": opts.epochs, "selected_epoch": best[2], **final})
    return history


# ------------------------------------------------------------------------------ calibration
def _calibrate(cal, gp, bound, miscoverage: float, resolution: int) -> tuple[dict, float]:
    """Split-conformal scale of ``gp`` on the calibration runs and the uniform coverage there
    (learning.coverage.uniform_check at that scale)."""
    scores = run_scores(gp, bound, cal.d_true, cal.input_map, resolution=resolution)
    result = calibrate(scores, miscoverage)
    scaled = with_scale(bound, result.scale)
    uniform = uniform_check(gp, scaled, cal.d_true, cal.input_map, resolution=resolution)
    report = result.report(math.sqrt(bound.beta))
    report["uniform_coverage"] = uniform["coverage"]
    report["uniform_coverage_ok"] = bool(uniform["coverage"] >= 1 - miscoverage)
    return report, result.scale


# ------------------------------------------------------------------------------------ held-out
def _evaluate_all(held, variants: dict, opts, resolution: int) -> tuple[dict, dict]:
    """Every GP variant ``name -> (gp, bound)`` and the oracle on the held-out runs, simulated
    as one batch (stack_runs); returns (reports, eta along the runs per variant)."""
    models = [OracleModel(held.d_true)]
    models += [GPModel(gp, bound, held.input_map) for gp, bound in variants.values()]
    setup, model, sizes = stack_runs([(held, m) for m in models])
    cost = closed_loop_cost(
        setup, model, weights=opts.weights, window=opts.loss_window, record=True
    )
    parts = split_cost(cost, sizes)
    oracle = parts[0]
    reports, etas = {"oracle": _oracle_report(oracle, held)}, {}
    for (name, (gp, bound)), part in zip(variants.items(), parts[1:]):
        reports[name] = _variant_report(part, oracle, held, gp, bound, resolution)
        etas[name] = part.eta
    return reports, etas


def _oracle_report(oracle: ClosedLoopCost, held) -> dict:
    return {
        "cost": float(oracle.total.mean()),
        "cost_terms": {k: float(v.mean()) for k, v in oracle.terms.items()},
        "infeasible_steps": int(oracle.infeasible.sum()),
        **_window_rates(oracle, held),
    }


def _variant_report(cost, oracle, held, gp, bound, resolution: int) -> dict:
    ex = excess_over_oracle(cost, oracle)
    uniform = uniform_check(gp, bound, held.d_true, held.input_map, resolution=resolution)
    oracle_mean = float(oracle.total.mean())
    scale = bound.scale
    return {
        "excess_over_oracle": float(ex["total"].mean()),
        "excess_terms": {k: float(v.mean()) for k, v in ex["terms"].items()},
        "excess_relative": float(ex["total"].mean()) / oracle_mean if oracle_mean > 0 else None,
        "excess_per_run": ex["total"].tolist(),
        "cost": float(cost.total.mean()),
        "infeasible_steps": int(cost.infeasible.sum()),
        **_window_rates(cost, held),
        "uniform_coverage": uniform["coverage"],
        "bound_scale": math.sqrt(bound.beta) if scale is None else float(scale.mean()),
        "mean_eta": float(cost.eta.mean()),
        "hyperparameters_mean": {
            k: torch.tensor(v).reshape(gp.runs, gp.num_outputs, -1).mean((0, 2)).tolist()
            for k, v in gp.hyperparameters().items()
        },
    }


# ------------------------------------------------------------------------------------ main
def _sets(cfg: DictConfig, opts: FinetuneOptions) -> dict:
    """The train, held-out and calibration setups with their fits (GP, Lemma 1 bound)."""
    train, c_train = _make_setup(cfg, opts.train_seed, opts.train_runs)
    m = train.system.block_dim
    conformal_rank(opts.calibration_runs, m * cfg.bound.delta)  # enough runs, before any fit
    held, c_held = _make_setup(cfg, opts.eval_seed, opts.eval_runs)
    cal, c_cal = _make_setup(cfg, opts.calibration_seed, opts.calibration_runs)
    train.gp, train.bound = _fit(c_train, train, optimize=True)
    held.gp, held.bound = _fit(c_held, held, optimize=True)
    paper = _fit(c_held, held, optimize=False)
    cal_fixed = _fit(c_cal, cal, optimize=False)  # data of the calibration runs, kernel untuned
    cal_ml = _fit(c_cal, cal, optimize=True) if opts.ablations else None
    return {
        "train": train,
        "held": held,
        "cal": cal,
        "paper": paper,
        "cal_fixed": cal_fixed,
        "cal_ml": cal_ml,
        "configs": {"held": c_held, "cal": c_cal},
        "miscoverage": m * cfg.bound.delta,
    }


def _tuned_variants(sets: dict, params, resolution: int) -> tuple[dict, dict]:
    """The held-out GP variants (name -> (gp, bound)) and the calibration reports."""
    held, cal, a = sets["held"], sets["cal"], sets["miscoverage"]
    c_held, c_cal = sets["configs"]["held"], sets["configs"]["cal"]
    tuned_cal = _with_shared(sets["cal_fixed"][0], params, cal)
    cal_report, scale = _calibrate(cal, tuned_cal, _lemma1_bound(c_cal, tuned_cal), a, resolution)
    tuned_held = _with_shared(held.gp, params, held)
    variants = {
        "paper": sets["paper"],
        "ml": (held.gp, held.bound),
        "finetuned": (tuned_held, with_scale(_lemma1_bound(c_held, tuned_held), scale)),
    }
    reports = {"finetuned": cal_report}
    if sets["cal_ml"] is not None:
        ml_report, ml_scale = _calibrate(cal, *sets["cal_ml"], a, resolution)
        variants["ml_recalibrated"] = (held.gp, with_scale(held.bound, ml_scale))
        reports["ml_recalibrated"] = ml_report
    return variants, reports


def run_finetune(cfg: DictConfig, out_dir: Path) -> dict:
    """Marginal-likelihood fits, tuning on the training runs, calibration on the calibration
    runs, evaluation of every GP on the held-out runs; writes finetune.json and the figures."""
    apply_threads(cfg)
    # the library names its arguments; these two come from the finetune section
    with config_path(None, loss_window="finetune", weights="finetune"):
        return _run_finetune(cfg, out_dir)


def _run_finetune(cfg: DictConfig, out_dir: Path) -> dict:
    opts = FinetuneOptions.from_config(cfg.finetune)
    start, cpu_start = time.perf_counter(), time.process_time()
    timings = {}
    sets = _sets(cfg, opts)
    timings["fits"] = time.perf_counter() - start
    train, held = sets["train"], sets["held"]
    params = SharedHyperparameters(train.gp, train, opts.trainable).to(train.x0.device)
    grid = check_points(train.gp.data.box, resolution=opts.scale_resolution)[0]
    t0 = time.perf_counter()
    oracles = _oracles(train, held, opts)
    history = _tune(train, held, params, opts, grid, oracles, cfg.progress, sets["miscoverage"])
    timings["tuning"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    resolution = int(cfg.bound.check_resolution)
    variants, calibration = _tuned_variants(sets, params, resolution)
    timings["calibration"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    reports, etas = _evaluate_all(held, variants, opts, resolution)
    timings["evaluation"] = time.perf_counter() - t0
    result = _result(cfg, opts, sets, history, reports, calibration, params)
    result["timings_s"] = timings
    result["wall_s"] = time.perf_counter() - start
    # load-independent cost: this process's CPU time (one thread: = wall on an idle core)
    result["cpu_s"] = time.process_time() - cpu_start
    _write(result, out_dir, params, variants["finetuned"][0], etas, held, cfg)
    print(_summary(result))
    print(f"results: {out_dir}")
    return result


def _acceptance(before: dict, after: dict, calibration: dict) -> dict:
    """The fine-tuning acceptance criteria, measured: half the excess closed, no window's strict PTSf rate
    lower, the calibration runs' uniform coverage >= 1 - m delta."""
    ratio = (
        after["excess_over_oracle"] / before["excess_over_oracle"]
        if before["excess_over_oracle"] > 0
        else None
    )
    not_lower = [
        None if a is None or b is None else a >= b
        for a, b in zip(after["ptsf_rate_strict"], before["ptsf_rate_strict"])
    ]
    return {
        "excess_after_over_before": ratio,
        "half_closed": ratio is not None and ratio <= 0.5,
        "ptsf_rate_strict_not_lower": not_lower,
        "ptsf_rate_strict_not_lower_all": all(v is not False for v in not_lower),
        "calibration_coverage_ok": calibration["uniform_coverage_ok"],
    }


def _result(cfg, opts, sets, history, reports, calibration, params) -> dict:
    held_out = {
        "seed": opts.eval_seed,
        "runs": opts.eval_runs,
        "oracle": reports["oracle"],
        "before": reports["ml"],
        "after": reports["finetuned"],
        "paper": reports["paper"],
    }
    if "ml_recalibrated" in reports:
        held_out["ml_recalibrated"] = reports["ml_recalibrated"]
    epochs = [h for h in history if "excess" in h]
    return {
        "task": cfg.get("experiment_name"),
        "loss_window": list(opts.loss_window),
        "weights": OmegaConf.to_container(cfg.finetune.weights),
        "scale_in_tuning": opts.scale,
        "trainable": list(params.trainable),
        "train": {"seed": opts.train_seed, "runs": opts.train_runs},
        "held_out": held_out,
        "calibration": {
            "seed": opts.calibration_seed,
            "runs": opts.calibration_runs,
            "miscoverage": sets["miscoverage"],
            **calibration["finetuned"],
            "ml_recalibrated": calibration.get("ml_recalibrated"),
        },
        "acceptance": _acceptance(reports["ml"], reports["finetuned"], calibration["finetuned"]),
        "excess_per_epoch": {
            "train": [h["excess"] for h in epochs],
            "held_out": [
                [h["epoch"], h["held_out_excess"]] for h in history if "held_out_excess" in h
            ],
        },
        "history": history,
        "final_hyperparameters": params.report(),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }


def _write(result, out_dir: Path, params, tuned_gp, etas, held, cfg) -> None:
    from ptsf_torch.study.finetune_plots import eta_figure, excess_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "finetune.json", result)
    atomic_torch_save(  # sealed: integrity.load_state(path) verifies it (incl. the GP state)
        seal(
            {
                "format": "ptsf_torch.study.finetune/2",
                "params": {k: v.detach().cpu() for k, v in params.state_dict().items()},
                "calibration_scale": result["calibration"]["scale"],
                "gp": tuned_gp.state(),
            }
        ),
        out_dir / "finetuned.pt",
    )
    if cfg.output.figures:
        formats = tuple(cfg.output.formats)
        excess_figure(result, out_dir, formats)
        eta_figure(etas, dt=held.dt, window=result["loss_window"], out_dir=out_dir, formats=formats)


def _summary(result: dict) -> str:
    h = result["held_out"]
    rows = [("oracle", None, h["oracle"])] + [
        (name, h[key]["excess_over_oracle"], h[key])
        for name, key in (
            ("paper (Lemma 1)", "paper"),
            ("ml fit (Lemma 1): before", "before"),
            ("ml fit, recalibrated", "ml_recalibrated"),
            ("fine-tuned, recalibrated: after", "after"),
        )
        if key in h
    ]
    oracle = h["oracle"]["cost"]
    lines = [f"fine-tuning, {h['runs']} held-out runs, loss window {result['loss_window']} s:"]
    for name, ex, r in rows:
        text = f"  {name:34s} cost {r['cost']:.4g}"
        if ex is not None:
            rel = f"{ex / oracle:+.1%}" if oracle > 0 else "n/a"
            text += f"  excess {ex:.4g} ({rel} of the oracle)"
            text += f"  coverage {r['uniform_coverage']:.2f}"
        text += f"  strict PTSf {r['ptsf_rate_strict']}"
        lines.append(text)
    acc, cal = result["acceptance"], result["calibration"]
    ratio = acc["excess_after_over_before"]
    ratio = "n/a (no excess before)" if ratio is None else f"{ratio:.3g}"
    lines.append(
        f"  calibration: scale {cal['scale']:.3g} (sqrt(beta) {cal['sqrt_beta']:.3g}), coverage "
        f"{cal['uniform_coverage']:.3f} on {cal['runs']} calibration runs (target "
        f"{cal['target_coverage']:.2f}); after/before excess {ratio}; "
        f"wall {result['wall_s']:.1f} s (CPU {result['cpu_s']:.1f} s)"
    )
    return "\n".join(lines)
