"""Hydra entry point: ``python -m ptsf_torch.train +experiment=two_link``.

Builds library objects from the composed config (``hydra.utils.instantiate`` on ``_target_``
nodes), validates everything before any expensive work, runs the Monte Carlo study of
``ptsf_torch.experiment`` and writes metrics.json, rollouts.npz, figures and gp.pt into the
Hydra run directory.
"""

from __future__ import annotations

import logging
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from . import __version__
from .config import config_dir, validate_top_level
from .controllers import ControllerSpec
from .exceptions import ConfigError, ShapeError, expected
from .experiment import (
    MonteCarloSetup,
    gp_quality,
    run_controllers,
    seeded,
    summary_table,
    write_results,
)
from .learning.bound import ErrorBound
from .learning.data import InputMap, make_dataset, paper_box
from .reference import LinearFeedbackController
from .safety.blowup import WindowSchedule
from .safety.gains import GainPolicy
from .simulate import initial_states
from .uncertainty import sample_offsets

__all__ = ["build_setup", "run", "main"]

log = logging.getLogger("ptsf_torch")


def _instantiate(node, name: str, **kwargs):
    try:
        return instantiate(node, **kwargs)
    except hydra.errors.InstantiationException as err:
        cause = err.__cause__ or err
        if isinstance(cause, ConfigError | ShapeError | ValueError):
            raise cause from None
        raise ConfigError(f"{name}: could not be built from its config ({cause})") from None


def build_setup(cfg: DictConfig) -> tuple[MonteCarloSetup, dict, dict]:
    """Config -> (setup, controller specs, extra). Cheap: validates everything, trains nothing."""
    validate_top_level(cfg)
    dtype = getattr(torch, cfg.dtype)
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(expected("device", "an available device (no CUDA here)", cfg.device))
    kw = dict(dtype=dtype, device=device)
    robot = _instantiate(cfg.robot, "robot", **kw)
    m, n = robot.block_dim, robot.order
    family = _instantiate(cfg.uncertainty.model, "uncertainty.model", **kw)
    if family.m != m:
        raise ConfigError(
            expected("uncertainty.model.constant", f"{m} components (robot dof)", family.m)
        )
    reference = _instantiate(cfg.reference, "reference", **kw)
    if reference.dim != m:
        raise ConfigError(expected("reference.amplitude", f"{m} values (robot dof)", reference.dim))
    nominal = LinearFeedbackController(reference, [cfg.nominal.kp, cfg.nominal.kd], **kw)
    barrier = _instantiate(cfg.barrier, "barrier", robot=robot, **kw)
    schedule = WindowSchedule(OmegaConf.to_container(cfg.safety.windows), cfg.safety.alpha)
    gains = GainPolicy(**OmegaConf.to_container(cfg.safety.gains))
    specs = {}
    for name, node in cfg.controllers.items():
        if node is None:
            continue
        spec = _instantiate(node, f"controllers.{name}")
        if not isinstance(spec, ControllerSpec):
            raise ConfigError(
                expected(f"controllers.{name}", "a ControllerSpec", type(spec).__name__)
            )
        specs[name] = spec
    if not specs:
        raise ConfigError(expected("controllers", "at least one controller", {}))
    qp_kwargs = dict(
        solver=cfg.qp.solver,
        u_min=cfg.qp.u_min,
        u_max=cfg.qp.u_max,
        slack_weight=cfg.qp.slack_weight,
        polish=cfg.qp.polish,
    )
    # build one QP now so that a bad qp config fails before any work
    from .safety.filter import SafetyQP

    SafetyQP(m, barrier.dim, **qp_kwargs, **kw)
    width = float(cfg.uncertainty.offset_width)
    offsets = sample_offsets(cfg.runs, m, width, seeded(cfg.seed, 1), **kw)
    d_true = family.with_offset(offsets)
    x0 = initial_states(
        reference.derivative(0.0),
        cfg.runs,
        n,
        cfg.initial_state.spread,
        seeded(cfg.seed, 2),
        cfg.initial_state.randomize,
    )
    input_map = InputMap(cfg.data.input, m, robot.state_dim)
    setup = MonteCarloSetup(
        system=robot,
        d_true=d_true,
        reference=reference,
        nominal=nominal,
        barrier=barrier,
        schedule=schedule,
        gains=gains,
        qp_kwargs=qp_kwargs,
        x0=x0.to(device),
        dt=cfg.sim.dt,
        horizon=cfg.sim.horizon,
        method=cfg.sim.method,
        kappa=cfg.safety.kappa,
        input_map=input_map,
        tol=cfg.metrics.tol,
        progress=cfg.progress,
    )
    return setup, specs, {"offsets": offsets, "dtype": dtype, "device": device}


def _train_gp(cfg: DictConfig, setup: MonteCarloSetup, dtype, device):
    box = cfg.data.box if cfg.data.box is not None else paper_box(setup.input_map.dim)
    box = OmegaConf.to_container(box) if not isinstance(box, list) else box
    data = make_dataset(
        setup.d_true,
        cfg.runs,
        setup.input_map,
        box,
        cfg.data.num_points,
        cfg.data.sampling,
        OmegaConf.to_container(cfg.data.noise_std)
        if OmegaConf.is_config(cfg.data.noise_std)
        else cfg.data.noise_std,
        seeded(cfg.seed, 3),
        dtype,
        device,
    )
    make_gp = _instantiate(cfg.kernel, "kernel")
    gp = make_gp(
        data=data,
        noise_std=cfg.gp.noise_std,
        learn_noise=cfg.gp.learn_noise,
        variance_mode=cfg.gp.variance_mode,
    )
    losses = []
    if cfg.gp.optimize:
        losses = gp.fit(cfg.gp.iterations, cfg.gp.lr, cfg.gp.optimizer, progress=cfg.progress)
        log.info(
            "GP marginal likelihood: final loss %.6g after %d steps",
            losses[-1] if losses else math.nan,
            len(losses),
        )
    bound = ErrorBound.from_gp(
        gp, cfg.bound.delta, cfg.bound.tau, cfg.bound.safety_factor, generator=seeded(cfg.seed, 4)
    )
    return gp, bound, losses


def _git_revision() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def run(cfg: DictConfig, out_dir: Path) -> dict:
    """The whole experiment for a composed config; returns the metrics dict."""
    start = time.perf_counter()
    setup, specs, extra = build_setup(cfg)
    if cfg.bound.delta * setup.system.block_dim >= 1 or cfg.bound.delta <= 0:
        raise ConfigError(
            expected(
                "bound.delta",
                f"a number in (0, 1/m) = (0, {1 / setup.system.block_dim:.3g})",
                cfg.bound.delta,
            )
        )
    if cfg.bound.tau <= 0:
        raise ConfigError(expected("bound.tau", "a number > 0", cfg.bound.tau))
    out_dir.mkdir(parents=True, exist_ok=True)
    needs_gp = any(s.model == "gp" for s in specs.values())
    gp_report = None
    if needs_gp:
        t0 = time.perf_counter()
        gp, bound, losses = _train_gp(cfg, setup, extra["dtype"], extra["device"])
        setup.gp, setup.bound = gp, bound
        setup.timings["gp_training"] = time.perf_counter() - t0
        gp_report = gp_quality(
            gp, bound, setup.d_true, setup.input_map, cfg.bound.test_points, seeded(cfg.seed, 5)
        )
        gp_report["fit_losses"] = losses
        gp.save(out_dir / "gp.pt")
    rollouts = run_controllers(setup, specs)
    meta = {
        "experiment": cfg.get("experiment_name", None),
        "runs": cfg.runs,
        "seed": cfg.seed,
        "version": __version__,
        "git_revision": _git_revision(),
        "device": str(extra["device"]),
        "dtype": cfg.dtype,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "platform": platform.platform(),
    }
    metrics = write_results(
        setup,
        rollouts,
        out_dir,
        meta,
        gp_report,
        cfg.output.save_arrays,
        cfg.output.figures,
        tuple(cfg.output.formats),
        cfg.output.plot_runs,
    )
    metrics["timings_s"]["total"] = time.perf_counter() - start
    from .io import atomic_write_json

    atomic_write_json(out_dir / "metrics.json", metrics)
    print(summary_table(metrics))
    print(f"results: {out_dir}")
    return metrics


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    run(cfg, out_dir)


if __name__ == "__main__":
    main()
