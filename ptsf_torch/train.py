"""Hydra entry point: ``python -m ptsf_torch.train +experiment=two_link``.

Builds library objects from the composed config (``hydra.utils.instantiate`` on ``_target_``
nodes), validates everything before any expensive work, runs the Monte Carlo study of
``ptsf_torch.experiment`` and writes metrics.json, rollouts.npz, figures and gp.pt into the
Hydra run directory.
"""

from __future__ import annotations

import contextlib
import logging
import math
import platform
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from . import __version__
from .config import config_dir, validate_top_level
from .controllers import ControllerSpec
from .exceptions import ConfigError, PTSFError, ShapeError, expected
from .experiment import (
    MonteCarloSetup,
    gp_quality,
    run_controllers,
    seeded,
    summary_table,
    write_results,
)
from .health import HealthError, enforce, gp_health
from .jobs import (
    RunFolderLock,
    clean_stale_temp_files,
    is_finished,
    job_record,
    provenance,
    set_aside_previous,
    write_error,
)
from .learning.bound import ErrorBound, build_bound
from .learning.data import InputMap, make_dataset, paper_box
from .progress import job_scope
from .reference import LinearFeedbackController
from .safety.blowup import PhiCap, WindowSchedule
from .safety.chain import BarrierChain
from .safety.gains import GainPolicy
from .simulate import initial_states
from .uncertainty import sample_offsets

__all__ = ["build_setup", "run", "main"]

log = logging.getLogger("ptsf_torch")


def apply_threads(cfg: DictConfig) -> None:
    """``threads`` (top-level key): torch intra-op threads for this process; null keeps torch's."""
    if cfg.get("threads") is not None:
        if not (
            isinstance(cfg.threads, int) and not isinstance(cfg.threads, bool) and cfg.threads >= 1
        ):
            raise ConfigError(expected("threads", "an integer >= 1 or null", cfg.threads))
        torch.set_num_threads(cfg.threads)


def _plain(value):
    """OmegaConf containers -> Python lists/dicts; anything else unchanged."""
    return OmegaConf.to_container(value) if OmegaConf.is_config(value) else value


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
    device = torch.device(cfg.device)  # config.check_device: valid and available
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
    # nominal.gains (one list per state block, any order n) takes precedence over kp/kd (n = 2)
    gains_cfg = cfg.nominal.get("gains", None)
    gains = (
        [cfg.nominal.kp, cfg.nominal.kd] if gains_cfg is None else OmegaConf.to_container(gains_cfg)
    )
    if len(gains) != n:
        raise ConfigError(
            expected("nominal.gains", f"{n} gain lists (one per state block, order n = {n})", gains)
        )
    nominal = LinearFeedbackController(reference, gains, **kw)
    barrier = _instantiate(cfg.barrier, "barrier", robot=robot, **kw)
    _probe_barrier(barrier, robot, reference.derivative(0.0)[:m].to(**kw))
    schedule = WindowSchedule(_plain(cfg.safety.windows), cfg.safety.alpha)
    gains = GainPolicy(**OmegaConf.to_container(cfg.safety.gains))
    # one chain now so that gain lengths and the like fail before any work (safety.chain)
    BarrierChain(
        barrier, order=n, dof=m, schedule=schedule, gains=gains, dt=cfg.sim.dt, cap=_phi_cap(cfg)
    )
    if gains.kind == "feasible" and n != 2:  # safety.feasibility: c_1 enters affinely for n = 2
        raise ConfigError(
            expected(
                "safety.gains.kind", f"theorem1 for a system of order n = {n} != 2", "feasible"
            )
        )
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
    # robot.torque_limits=urdf: the URDF's effort limits (robots.limits)
    from .robots.limits import resolve_input_limits

    u_min, u_max = resolve_input_limits(
        robot, u_min=_plain(cfg.qp.u_min), u_max=_plain(cfg.qp.u_max)
    )
    qp_kwargs = dict(
        solver=cfg.qp.solver,
        u_min=u_min,
        u_max=u_max,
        slack_weight=cfg.qp.slack_weight,
        polish=cfg.qp.polish,
    )
    # build one QP now so that a bad qp config fails before any work
    from .safety.filter import SafetyQP

    try:
        SafetyQP(num_inputs=m, num_constraints=barrier.dim, **qp_kwargs, **kw)
    except ConfigError as err:  # SafetyQP names its own arguments: add the config path
        raise ConfigError(f"qp.{err}") from err
    input_map = InputMap(cfg.data.input, m, robot.state_dim)
    _check_learning_config(cfg, m, input_map.dim)
    _check_memory(cfg, robot, barrier, specs, input_map.dim)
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
        cap=_phi_cap(cfg),
        input_map=input_map,
        tol=cfg.metrics.tol,
        progress=cfg.progress,
        batch_size=OmegaConf.select(cfg, "sim.batch_size", default=None),
        on_fault=OmegaConf.select(cfg, "sim.on_fault", default="raise"),
        sampled_data=_plain(OmegaConf.select(cfg, "safety.sampled_data", default=None)),
        fine_substeps=OmegaConf.select(cfg, "metrics.fine_substeps", default=10),
    )
    return setup, specs, {"offsets": offsets, "dtype": dtype, "device": device}


def _check_memory(cfg: DictConfig, robot, barrier, specs: dict, d_in: int) -> None:
    """Refuse a study whose estimated memory exceeds the machine's (ptsf_torch.memory)."""
    from .memory import StudySize, check_fits

    batch = OmegaConf.select(cfg, "sim.batch_size", default=None) or cfg.runs
    res = cfg.bound.check_resolution
    size = StudySize(
        runs=cfg.runs,
        batch=min(batch, cfg.runs),
        steps=round(cfg.sim.horizon / cfg.sim.dt),
        controllers=len(specs),
        order=robot.order,
        dof=robot.block_dim,
        rows=barrier.dim,
        gp=any(s.model == "gp" for s in specs.values()),
        d_in=d_in,
        points=cfg.data.num_points,
        dense=cfg.data.sampling != "grid",
        test_points=cfg.bound.test_points,
        check_points=res**d_in if d_in <= 3 else cfg.bound.check_points,
    )
    terms = check_fits(size)
    log.debug("memory estimate [GiB]: %s", {k: round(v / 2**30, 3) for k, v in terms.items()})


def _probe_barrier(barrier, robot, q: torch.Tensor) -> None:
    """The barrier must evaluate on this robot's joint coordinates ``(1, m)`` to finite values
    ``(1, d_h)`` (a barrier built for another arm used to fail as a raw IndexError later)."""
    name = type(robot).__name__
    try:
        with torch.no_grad():
            h = barrier(q.unsqueeze(0))
    except Exception as err:  # noqa: BLE001 - any failure means: not a barrier for this robot
        raise ConfigError(
            expected(
                "barrier",
                f"a barrier for the robot {name} (m = {q.shape[-1]} joint coordinates); "
                f"evaluating it at q_d(0) failed with {type(err).__name__}: {err}",
                type(barrier).__name__,
            )
        ) from None
    if h.shape != (1, barrier.dim) or not bool(torch.isfinite(h).all()):
        raise ConfigError(
            expected(
                "barrier",
                f"finite values of shape (1, {barrier.dim}) at q_d(0) for the robot {name}",
                h.tolist(),
            )
        )


def _phi_cap(cfg: DictConfig) -> PhiCap:
    node = OmegaConf.select(cfg, "safety.cap", default=None)
    if node is None:
        return PhiCap(kappa=cfg.safety.kappa)
    return PhiCap(
        node.kind,
        kappa=cfg.safety.kappa,
        phi_max=node.phi_max,
        dphi_max=node.dphi_max,
        substeps=node.substeps,
    )


def _check_learning_config(cfg: DictConfig, m: int, d_in: int) -> None:
    """The data / kernel / bound checks that need the robot's dof m and the GP input dimension
    d_in (config.validate_values did types and ranges): cheap, before any GP is trained."""
    delta = cfg.bound.delta
    if not 0 < delta < 1 / m:
        raise ConfigError(
            expected("bound.delta", f"a number in (0, 1/m) = (0, {1 / m:.4g}) for m = {m}", delta)
        )
    if cfg.data.sampling == "grid":
        k = round(cfg.data.num_points ** (1.0 / d_in))
        if k**d_in != cfg.data.num_points:
            raise ConfigError(
                expected(
                    "data.num_points",
                    f"a perfect {d_in}-th power for a grid (e.g. {k**d_in})",
                    cfg.data.num_points,
                )
            )
    box = _plain(cfg.data.box)
    if box is not None:
        ok = isinstance(box, list) and len(box) == d_in
        ok = ok and all(
            isinstance(p, list)
            and len(p) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)
            and math.isfinite(p[0])
            and math.isfinite(p[1])
            and p[0] < p[1]
            for p in box
        )
        if not ok:
            raise ConfigError(
                expected("data.box", f"null or {d_in} pairs [lower, upper], lower < upper", box)
            )
    _check_bound_config(cfg, m)
    for key, size in (("data.noise_std", m), ("gp.noise_std", m)):
        value = _plain(OmegaConf.select(cfg, key, default=None))
        if isinstance(value, list) and len(value) != size:
            raise ConfigError(expected(key, f"a number or {size} numbers (one per output)", value))
    ls = _plain(OmegaConf.select(cfg, "kernel.lengthscale", default=None))
    if isinstance(ls, list) and len(ls) != 1:
        ard = bool(OmegaConf.select(cfg, "kernel.ard", default=False))
        if not ard or len(ls) != d_in:
            raise ConfigError(
                expected(
                    "kernel.lengthscale",
                    f"a number, or {d_in} numbers with kernel.ard=true (GP input dim {d_in})",
                    ls,
                )
            )


def _check_bound_config(cfg: DictConfig, m: int) -> None:
    """Keys that only make sense together (bound kind and its parameters, the prior mean and its
    value / function): a value that would be silently ignored is an error too."""
    rkhs = cfg.bound.kind == "rkhs"
    norm = _plain(cfg.bound.rkhs_norm)
    if rkhs != (norm is not None):
        raise ConfigError(
            expected(
                "bound.rkhs_norm",
                "a number > 0 (or one per output) with bound.kind=rkhs, null otherwise",
                norm,
            )
        )
    for key in ("bound.rkhs_norm", "bound.noise_bound"):
        value = _plain(OmegaConf.select(cfg, key))
        if isinstance(value, list) and len(value) != m:
            raise ConfigError(expected(key, f"a number or {m} numbers (one per output)", value))
    if not rkhs and _plain(cfg.bound.noise_bound) is not None:
        raise ConfigError(
            expected(
                "bound.noise_bound", "null unless bound.kind=rkhs", _plain(cfg.bound.noise_bound)
            )
        )
    mean = cfg.gp.mean
    fixed = mean.kind == "constant" and mean.estimate == "fixed"
    if fixed != (mean.value is not None):
        raise ConfigError(
            expected(
                "gp.mean.value",
                "a number (or one per output) exactly when gp.mean.kind=constant and "
                "gp.mean.estimate=fixed",
                _plain(mean.value),
            )
        )
    if isinstance(_plain(mean.value), list) and len(mean.value) != m:
        raise ConfigError(expected("gp.mean.value", f"a number or {m} numbers", _plain(mean.value)))
    if (mean.kind == "function") != (mean.function is not None):
        raise ConfigError(
            expected(
                "gp.mean.function",
                "a node with _target_ (a callable of the GP input) exactly when "
                "gp.mean.kind=function",
                _plain(mean.function),
            )
        )


def _train_gp(cfg: DictConfig, setup: MonteCarloSetup, dtype, device):
    kw = dict(dtype=dtype, device=device)
    box = cfg.data.box if cfg.data.box is not None else paper_box(setup.input_map.dim)
    box = OmegaConf.to_container(box) if not isinstance(box, list) else box
    data = make_dataset(
        setup.d_true,
        cfg.runs,
        setup.input_map,
        box,
        cfg.data.num_points,
        cfg.data.sampling,
        _plain(cfg.data.noise_std),
        seeded(cfg.seed, 3),
        dtype,
        device,
    )
    make_gp = _instantiate(cfg.kernel, "kernel")
    mean = cfg.gp.mean
    gp = make_gp(
        data=data,
        noise_std=cfg.gp.noise_std,
        learn_noise=cfg.gp.learn_noise,
        variance_mode=cfg.gp.variance_mode,
        prior_mean=mean.kind,
        mean_estimate=mean.estimate,
        mean_value=_plain(mean.value),
        mean_function=None
        if mean.function is None
        else _instantiate(mean.function, "gp.mean.function", **kw),
    )
    losses = []
    cache_dir = OmegaConf.select(cfg, "gp.cache_dir", default=None)
    cached, key = None, None
    if cache_dir is not None:  # learning/cache.py: skip the fit for known data + config
        from .learning.cache import gp_cache_key, load_cached_gp

        gp_cfg = {k: v for k, v in _plain(cfg.gp).items() if k != "cache_dir"}
        key = gp_cache_key(
            data, {"kernel": _plain(cfg.kernel), "gp": gp_cfg, "device": str(device)}
        )
        cached = load_cached_gp(cache_dir, key, data, device)
    if cached is not None:
        gp, losses = cached
    elif cfg.gp.optimize:
        losses = _fit(gp, cfg)
        log.info(
            "GP marginal likelihood: final loss %.6g after %d steps",
            losses[-1] if losses else math.nan,
            len(losses),
        )
    if cache_dir is not None:
        from .learning.cache import cache_path, save_cached_gp

        if cached is None:
            save_cached_gp(cache_dir, key, gp, losses)
        gp.cache_info = {
            "hit": cached is not None,
            "key": key,
            "path": str(cache_path(cache_dir, key)),
        }
    return gp, _error_bound(cfg, gp), losses


def _fit(gp, cfg: DictConfig) -> list[float]:
    """The marginal-likelihood fit; a fit that breaks down numerically (NaN or a non-positive
    definite Gram matrix: e.g. gp.lr=1000 diverged) is a HealthError naming the settings."""
    from linear_operator.utils.errors import NanError, NotPSDError

    try:
        return gp.fit(cfg.gp.iterations, cfg.gp.lr, cfg.gp.optimizer, progress=cfg.progress)
    except (NanError, NotPSDError, torch.linalg.LinAlgError) as err:
        raise HealthError(
            f"GP health check failed: the marginal-likelihood fit broke down ({type(err).__name__}"
            f": {str(err)[:120]}); it diverged with gp.optimizer={cfg.gp.optimizer}, "
            f"gp.lr={cfg.gp.lr}: lower gp.lr or gp.iterations"
        ) from None


def _error_bound(cfg: DictConfig, gp) -> ErrorBound:
    """The ``bound.kind`` error bound of a trained GP (learning.bound.BOUNDS)."""
    if cfg.bound.kind == "rkhs":
        return build_bound(
            "rkhs",
            gp,
            norm_bound=_plain(cfg.bound.rkhs_norm),
            noise_bound=_plain(cfg.bound.noise_bound),
            delta=cfg.bound.delta,
        )
    return build_bound(
        "lederer",
        gp,
        delta=cfg.bound.delta,
        tau=cfg.bound.tau,
        safety_factor=cfg.bound.safety_factor,
        generator=seeded(cfg.seed, 4),
    )


def run(cfg: DictConfig, out_dir: Path, *, job: dict | None = None) -> dict:
    """The whole experiment for a composed config; writes metrics.json once, at the end (with
    ``job``, the record of train.main, and ``complete: true``), and returns the metrics dict."""
    start = time.perf_counter()
    apply_threads(cfg)
    setup, specs, extra = build_setup(cfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    needs_gp = any(s.model == "gp" for s in specs.values())
    gp_report, bound_map = None, None
    if needs_gp:
        gp_report, bound_map = _learn(cfg, setup, extra, out_dir)
    rollouts = run_controllers(setup, specs)
    metrics = write_results(
        setup,
        rollouts,
        out_dir,
        _meta(cfg, extra),
        gp_report,
        cfg.output.save_arrays,
        cfg.output.figures,
        tuple(cfg.output.formats),
        cfg.output.plot_runs,
        specs=specs,
        bound_map=bound_map,
        animation=cfg.output.animation,
        array_dtype=cfg.output.array_dtype,
    )
    metrics["timings_s"]["total"] = time.perf_counter() - start
    metrics["peak_rss_gib"] = _peak_rss_gib()
    if job is not None:
        metrics["job"] = job
    metrics["complete"] = True  # written last: report and skip_finished require it
    from .io import atomic_write_json

    atomic_write_json(out_dir / "metrics.json", metrics)
    _show(f"{summary_table(metrics)}\nresults: {out_dir}")
    return metrics


def _show(text: str) -> None:
    """The summary on the console and in the job's log (train.log, Hydra's handlers) in a
    Hydra job; printed otherwise (plain Python use)."""
    if HydraConfig.initialized():
        log.info("summary\n%s", text)
    else:
        print(text)


def _learn(cfg: DictConfig, setup: MonteCarloSetup, extra: dict, out_dir: Path):
    """Train the GP and its bound into ``setup``, check its quality and health (before any
    rollout), save gp.pt; returns (gp report, ratio map or None)."""
    log.info(
        "GP: %d run(s) x %d points (%s) x %d outputs",
        cfg.runs,
        cfg.data.num_points,
        cfg.data.sampling,
        setup.system.block_dim,
    )
    t0 = time.perf_counter()
    gp, bound, losses = _train_gp(cfg, setup, extra["dtype"], extra["device"])
    setup.gp, setup.bound = gp, bound
    setup.timings["gp_training"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = gp_quality(
        gp,
        bound,
        setup.d_true,
        setup.input_map,
        cfg.bound.test_points,
        seeded(cfg.seed, 5),
        check_resolution=cfg.bound.check_resolution,
        check_points=cfg.bound.check_points,
        check_seed=cfg.seed,
        keep_map=bool(cfg.output.figures or cfg.output.save_arrays),
    )
    bound_map = report.pop("uniform_map", None)
    setup.timings["bound_check"] = time.perf_counter() - t0
    report["fit_losses"] = losses
    if getattr(gp, "cache_info", None) is not None:
        report["cache"] = gp.cache_info
    fitted = bool(cfg.gp.optimize) and not report.get("cache", {}).get("hit", False)
    report["health"] = gp_health(gp, report, losses, fitted=fitted or bool(losses))
    enforce(report["health"], on_failure=cfg.health.on_failure)
    gp.save(out_dir / "gp.pt")
    return report, bound_map


def _meta(cfg: DictConfig, extra: dict) -> dict:
    prov = provenance()
    return {
        "experiment": cfg.get("experiment_name", None),
        "runs": cfg.runs,
        "seed": cfg.seed,
        "version": __version__,
        "git_revision": prov["git_revision"],
        "code_hash": prov["code_hash"],
        "device": str(extra["device"]),
        "dtype": cfg.dtype,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "platform": platform.platform(),
        "libraries": prov["libraries"],
    }


def _peak_rss_gib() -> float | None:
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    except ImportError:  # not on Windows
        return None


class StudyError(CompactHydraException):
    """A ptsf_torch error (bad config, failed health check, busy folder, unusable file) as
    Hydra shows it: one line, no traceback (``HYDRA_FULL_ERROR=1`` shows the full one)."""


@contextlib.contextmanager
def _compact_errors():
    """Re-raise the library's own errors (PTSFError) as StudyError so Hydra prints one clear
    line; anything else (a bug) keeps its traceback."""
    try:
        yield
    except PTSFError as err:
        raise StudyError(f"{type(err).__name__}: {err}") from err


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    """One Hydra job (a single run or one job of a ``-m`` sweep), holding the folder's lock
    (ptsf_torch.jobs; the config's Hydra callback takes it before Hydra writes into the folder).

    A job whose directory already holds a complete metrics.json of the same config, code and
    library versions is skipped when ``skip_finished`` is true (default); a failing job writes
    error.json (type, message, traceback, overrides) into its directory and re-raises, so the
    job still counts as failed.
    """
    hc = HydraConfig.get()
    out_dir = Path(hc.runtime.output_dir)
    overrides = [str(o) for o in hc.overrides.task]
    with _compact_errors(), RunFolderLock(out_dir), job_scope(_sweep_label(hc)):
        try:
            job = job_record(cfg, overrides)
            if is_finished(cfg, out_dir, job):
                return
            clean_stale_temp_files(out_dir)
            set_aside_previous(out_dir)
            if isinstance(cfg.get("seed"), int):  # jobs in one process share no global RNG
                torch.manual_seed(cfg.seed)
            if cfg.get("finetune") is not None and cfg.finetune.get("enabled", False):
                from .finetune_run import run_finetune

                run_finetune(cfg, out_dir)
                return
            run(cfg, out_dir, job=job)
        except Exception as err:
            write_error(out_dir, err, overrides)
            raise


def _sweep_label(hc) -> str | None:
    """``job N`` for the N-th job of a ``-m`` sweep (its lines and bars carry it), else None."""
    from hydra.types import RunMode

    return f"job {hc.job.num}" if hc.mode == RunMode.MULTIRUN else None


if __name__ == "__main__":
    main()
