"""Composition root: a composed config -> library objects -> :class:`~ptsf_torch.study.Study`.

The only place where config keys become constructor arguments (``hydra.utils.instantiate`` on
``_target_`` nodes, structured values by hand). Everything is validated here, before any
expensive work; a library error is re-raised with the config key it came from. The config is
the caller's own (composed in this process); a config read back from a folder passes
:func:`ptsf_torch.app.targets.check_targets` first (app.runs.load_run does).

    study = build(cfg)            # cheap: builds and checks, trains nothing
    results = study.run(out_dir)  # GP, rollouts, metrics.json, figures
"""

from __future__ import annotations

import contextlib
import logging
import math
import platform
import re
import sys

import hydra
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from ptsf_torch._version import __version__
from ptsf_torch.app.config import plain, validate_top_level
from ptsf_torch.app.jobs import provenance
from ptsf_torch.app.log_source import (
    LOG_KEYS,
    check_log_settings,
    check_log_source,
    log_training_data,
)
from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.core.exceptions import ConfigError, ShapeError, expected
from ptsf_torch.core.seeding import seeded
from ptsf_torch.dynamics.uncertainty import sample_offsets
from ptsf_torch.learning.bound import ErrorBound, build_bound, check_delta
from ptsf_torch.learning.data import InputMap, TrainingData, make_dataset, paper_box
from ptsf_torch.learning.health import HealthError
from ptsf_torch.safety.blowup import PhiCap, WindowSchedule
from ptsf_torch.safety.chain import BarrierChain
from ptsf_torch.safety.gains import GainPolicy
from ptsf_torch.sim.rollout import initial_states
from ptsf_torch.study.experiment import MonteCarloSetup
from ptsf_torch.study.study import LearnedGP, OutputOptions, QualityOptions, Study

__all__ = ["apply_threads", "build", "build_setup", "error_bound", "train_gp"]

log = logging.getLogger("ptsf_torch")


def build(cfg: DictConfig) -> Study:
    """Config -> :class:`Study` (typed; trains nothing). ``study.run(out_dir)`` runs it."""
    setup, specs = build_setup(cfg)
    needs_gp = any(s.model == "gp" for s in specs.values())
    meta = _meta(cfg, setup)
    return Study(
        setup=setup,
        controllers=specs,
        learner=(lambda: train_gp(cfg, setup, record=meta)) if needs_gp else None,
        quality=QualityOptions(
            test_points=cfg.bound.test_points,
            check_resolution=cfg.bound.check_resolution,
            check_points=cfg.bound.check_points,
            seed=cfg.seed,
            certify=_certify_options(cfg),
            on_failure=cfg.health.on_failure,
        ),
        output=OutputOptions(
            save_arrays=cfg.output.save_arrays,
            figures=cfg.output.figures,
            formats=tuple(cfg.output.formats),
            plot_runs=cfg.output.plot_runs,
            animation=cfg.output.animation,
            array_dtype=cfg.output.array_dtype,
        ),
        meta=meta,
    )


def _certify_options(cfg: DictConfig) -> dict | None:
    """``bound.certified_bound`` as keyword arguments of learning.ratio_bound.bracket (None:
    absent, its defaults)."""
    node = cfg.bound.get("certified_bound")
    return None if node is None else dict(OmegaConf.to_container(node, resolve=True))


def apply_threads(cfg: DictConfig) -> None:
    """``threads`` (top-level key): torch intra-op threads for this process; null keeps torch's."""
    if cfg.get("threads") is not None:
        if not (
            isinstance(cfg.threads, int) and not isinstance(cfg.threads, bool) and cfg.threads >= 1
        ):
            raise ConfigError(expected("threads", "an integer >= 1 or null", cfg.threads))
        torch.set_num_threads(cfg.threads)


def _instantiate(node, name: str, **kwargs):
    """``instantiate(node, **kwargs)``; a library error comes back with the config path
    ``name`` in front of the argument it names (``gains: ...`` -> ``nominal.gains: ...``)."""
    try:
        return instantiate(node, **kwargs)
    except hydra.errors.InstantiationException as err:
        cause = err.__cause__ or err
        if isinstance(cause, ConfigError | ShapeError | ValueError):
            raise with_config_path(cause, name) from None
        raise ConfigError(f"{name}: could not be built from its config ({cause})") from None


@contextlib.contextmanager
def config_path(section: str | None, **by_argument: str):
    """Re-raise a library error (ConfigError, ShapeError, ValueError) with the config key in
    front of the argument it names: in ``config_path("safety.gains")``, ``c_last: expected ...``
    becomes ``safety.gains.c_last: expected ...``; ``by_argument`` maps an argument to another
    section (``kappa="safety"``). With ``section=None`` only the arguments in ``by_argument``
    are prefixed and every other error passes unchanged (for a whole run, where most errors
    are not about the config). The library names its arguments; only the app knows keys."""
    try:
        yield
    except (ConfigError, ShapeError, ValueError) as err:
        new = with_config_path(err, section, by_argument)
        if new is err:
            raise
        raise new from None


_ARGUMENT = re.compile(r"^(?P<arg>[A-Za-z_]\w*)(?P<rest>(?:\[[^\]]*\]|\.\w+|/\w+)*): expected ")


def with_config_path(
    err: Exception, section: str | None, by_argument: dict | None = None
) -> Exception:
    """``err`` with the config path of the argument its message starts with (see
    :func:`config_path`): ``c_last: ...`` in section ``safety.gains`` -> ``safety.gains.c_last:
    ...``; an argument mapped to ``""`` is a top-level key and keeps its name. A message that
    names no argument gets ``section: `` in front; one that already starts with its section,
    or is left as it is, comes back as the same object."""
    text = str(err)
    match = _ARGUMENT.match(text)
    where = section if match is None else (by_argument or {}).get(match["arg"], section)
    if not where or text.startswith(f"{where}." if match is not None else where):
        return err
    new = f"{where}.{text}" if match is not None else f"{where}: {text}"
    try:
        return type(err)(new)
    except TypeError:  # an exception type with another signature
        return ConfigError(new)


def build_setup(cfg: DictConfig) -> tuple[MonteCarloSetup, dict[str, ControllerSpec]]:
    """Config -> (setup, controller specs). Cheap: validates everything, trains nothing.

    Phases: the top-level checks (app.config), the models (robot, d, reference, nominal law,
    barrier), the safety filter's parts (windows, gains, chain, QP options), the controllers,
    the learning checks and the memory estimate, then the runs (offsets of d, x0)."""
    validate_top_level(cfg)
    kw = dict(dtype=getattr(torch, cfg.dtype), device=torch.device(cfg.device))
    robot, family, reference, nominal, barrier = _models(cfg, kw)
    m, n = robot.block_dim, robot.order
    schedule, gains, cap = _safety_parts(cfg, barrier, order=n, dof=m)
    specs = _controller_specs(cfg)
    qp_kwargs = _qp_options(cfg, robot, barrier, kw)
    with config_path("data"):
        input_map = InputMap(cfg.data.input, m, robot.state_dim)
    _check_learning_config(cfg, m, input_map.dim)
    _check_data_source(cfg, robot)
    _check_memory(cfg, robot, barrier, specs, input_map.dim)
    d_true, x0 = _runs(cfg, family, reference, order=n, kw=kw)
    setup = MonteCarloSetup(
        system=robot,
        d_true=d_true,
        reference=reference,
        nominal=nominal,
        barrier=barrier,
        schedule=schedule,
        gains=gains,
        qp_kwargs=qp_kwargs,
        x0=x0,
        dt=cfg.sim.dt,
        horizon=cfg.sim.horizon,
        method=cfg.sim.method,
        kappa=cfg.safety.kappa,
        cap=cap,
        input_map=input_map,
        tol=cfg.metrics.tol,
        progress=cfg.progress,
        batch_size=OmegaConf.select(cfg, "sim.batch_size", default=None),
        on_fault=OmegaConf.select(cfg, "sim.on_fault", default="raise"),
        **_sampled_data(cfg),
        fine_substeps=OmegaConf.select(cfg, "metrics.fine_substeps", default=10),
        fused_step=OmegaConf.select(cfg, "sim.fused_step", default=False),
        step_backend=OmegaConf.select(cfg, "sim.step_backend", default="torchscript"),
        workers=OmegaConf.select(cfg, "sim.workers", default=1),
    )
    return setup, specs


#: safety.sampled_data keys of the bound (study.margin); the others are SampledDataMargin's
_MARGIN_BOUND_KEYS = ("kind", "velocity_bound", "input_bound")


def _sampled_data(cfg: DictConfig) -> dict:
    """``safety.sampled_data`` split into the margin's options and the bound's."""
    node = plain(OmegaConf.select(cfg, "safety.sampled_data", default=None))
    if node is None:
        return {"sampled_data": None}
    bound = {k: node.pop(k) for k in _MARGIN_BOUND_KEYS if k in node}
    return {"sampled_data": node, "sampled_data_bound": bound or None}


def _models(cfg: DictConfig, kw: dict) -> tuple:
    """robot, the family of d, reference, nominal law and barrier (``_target_`` nodes), with
    their sizes checked against the robot's dof m."""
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
    nominal = _instantiate(cfg.nominal, "nominal", reference=reference, order=n, **kw)
    barrier = _instantiate(cfg.barrier, "barrier", robot=robot, **kw)
    _probe_barrier(barrier, robot, reference.derivative(0.0)[:m].to(**kw))
    return robot, family, reference, nominal, barrier


def _safety_parts(cfg: DictConfig, barrier, *, order: int, dof: int):
    """Window schedule, gain policy and phi cap; one chain is built now so that gain lengths
    and the like fail before any work (safety.chain)."""
    with config_path("safety"):
        schedule = WindowSchedule(plain(cfg.safety.windows), cfg.safety.alpha)
    with config_path("safety.gains"):
        gains = GainPolicy(**OmegaConf.to_container(cfg.safety.gains))
    cap = _phi_cap(cfg)
    with config_path("safety.gains", kappa="safety", barrier=""):
        BarrierChain(
            barrier, order=order, dof=dof, schedule=schedule, gains=gains, dt=cfg.sim.dt, cap=cap
        )
    if gains.kind == "feasible" and order != 2:  # safety.feasibility: c_1 affine for n = 2
        raise ConfigError(
            expected(
                "safety.gains.kind", f"theorem1 for a system of order n = {order} != 2", "feasible"
            )
        )
    return schedule, gains, cap


def _controller_specs(cfg: DictConfig) -> dict[str, ControllerSpec]:
    """``controllers.<name>``: one ControllerSpec each (null entries are switched off)."""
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
    return specs


def _qp_options(cfg: DictConfig, robot, barrier, kw: dict) -> dict:
    """The QP's options, input limits resolved (``robot.torque_limits=urdf``: the URDF's effort
    limits, dynamics.robots.limits); one QP is built now so that a bad qp config fails first."""
    from ptsf_torch.dynamics.robots.limits import resolve_input_limits
    from ptsf_torch.safety.filter import SafetyQP

    with config_path("qp", torque_limits="robot"):
        u_min, u_max = resolve_input_limits(
            robot, u_min=plain(cfg.qp.u_min), u_max=plain(cfg.qp.u_max)
        )
        options = dict(
            solver=cfg.qp.solver,
            u_min=u_min,
            u_max=u_max,
            slack_weight=cfg.qp.slack_weight,
            polish=cfg.qp.polish,
        )
        SafetyQP(num_inputs=robot.block_dim, num_constraints=barrier.dim, **options, **kw)
    return options


def _runs(cfg: DictConfig, family, reference, *, order: int, kw: dict):
    """Per-run d (the family with seeded offsets; a family with ``sample_runs``, e.g. a GP
    prior sample, first draws its per-run members) and initial states x0 ``(R, m*n)``."""
    with config_path("uncertainty"):
        draw = getattr(family, "sample_runs", None)
        if draw is not None:
            family = draw(cfg.runs, seeded(cfg.seed, 6))
        offsets = sample_offsets(
            cfg.runs, family.m, float(cfg.uncertainty.offset_width), seeded(cfg.seed, 1), **kw
        )
    with config_path("initial_state"):
        x0 = initial_states(
            reference.derivative(0.0),
            cfg.runs,
            order,
            cfg.initial_state.spread,
            seeded(cfg.seed, 2),
            cfg.initial_state.randomize,
        )
    return family.with_offset(offsets), x0.to(kw["device"])


def _check_memory(cfg: DictConfig, robot, barrier, specs: dict, d_in: int) -> None:
    """Refuse a study whose estimated memory exceeds the machine's (ptsf_torch.app.memory)."""
    from ptsf_torch.app.memory import StudySize, check_fits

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
        dense=cfg.data.sampling != "grid" or _data_source(cfg) != "function",
        test_points=cfg.bound.test_points,
        check_points=res**d_in if d_in <= 3 else cfg.bound.check_points,
        inducing=None if _gp_kind(cfg) == "exact" else int(cfg.gp.inducing_points),
    )
    terms = check_fits(size)
    log.debug("memory estimate [GiB]: %s", {k: round(v / 2**30, 3) for k, v in terms.items()})


def _probe_barrier(barrier, robot, q: torch.Tensor) -> None:
    """The barrier must evaluate on this robot's joint coordinates ``(1, m)`` to finite values
    ``(1, d_h)`` (a barrier built for another arm would otherwise fail as a raw IndexError later)."""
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
    """``safety.cap`` (how phi is frozen under sampling; absent: the relative cap)."""
    node = OmegaConf.select(cfg, "safety.cap", default=None)
    with config_path("safety.cap", kappa="safety"):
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
    with config_path("bound"):
        check_delta(cfg.bound.delta, m)
    if _data_source(cfg) == "function" and cfg.data.sampling == "grid":
        k = round(cfg.data.num_points ** (1.0 / d_in))
        if k**d_in != cfg.data.num_points:
            raise ConfigError(
                expected(
                    "data.num_points",
                    f"a perfect {d_in}-th power for a grid (e.g. {k**d_in})",
                    cfg.data.num_points,
                )
            )
    box = plain(cfg.data.box)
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
    _check_gp_model_config(cfg)
    for key, size in (("data.noise_std", m), ("gp.noise_std", m)):
        value = plain(OmegaConf.select(cfg, key, default=None))
        if isinstance(value, list) and len(value) != size:
            raise ConfigError(expected(key, f"a number or {size} numbers (one per output)", value))
    ls = plain(OmegaConf.select(cfg, "kernel.lengthscale", default=None))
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


def _check_gp_model_config(cfg: DictConfig) -> None:
    """``gp.model`` other than exact: i.i.d. data (the conformal bound's exchangeability),
    Lemma 1's bound kind replaced by the conformal one (not rkhs), and enough held-out points
    (conformal rank ceil((n + 1)(1 - delta)) <= n) that leave some to fit."""
    kind = _gp_kind(cfg)
    if kind == "exact":
        return
    selection = OmegaConf.select(cfg, "data.selection", default="random")
    if _data_source(cfg) == "logs" and selection != "random":
        raise ConfigError(
            expected(
                "data.selection",
                f"random with gp.model={kind} and data.source=logs (its split-conformal bound "
                "needs exchangeable measurements)",
                selection,
            )
        )
    if _data_source(cfg) == "function" and cfg.data.sampling != "uniform":
        raise ConfigError(
            expected(
                "data.sampling",
                f"uniform with gp.model={kind} (its split-conformal bound needs i.i.d. "
                "measurements; a grid is fitted exactly by the Kronecker GP, gp.model=exact)",
                cfg.data.sampling,
            )
        )
    if cfg.bound.kind != "lederer":
        raise ConfigError(
            expected(
                "bound.kind",
                f"lederer (the default) with gp.model={kind}: its bound is the split-conformal "
                "calibration on gp.calibration_points held-out points",
                cfg.bound.kind,
            )
        )
    n = int(cfg.gp.calibration_points)
    need = math.ceil(1 / float(cfg.bound.delta) - 1 - 1e-12)
    if not (need <= n < cfg.data.num_points):
        raise ConfigError(
            expected(
                "gp.calibration_points",
                f"an integer in [{need}, data.num_points = {cfg.data.num_points}) (at least "
                f"1/delta - 1 for bound.delta={cfg.bound.delta}, and points left to fit)",
                n,
            )
        )


def _check_bound_config(cfg: DictConfig, m: int) -> None:
    """Keys that only make sense together (bound kind and its parameters, the prior mean and its
    value / function): a value that would be silently ignored is an error too."""
    rkhs = cfg.bound.kind == "rkhs"
    norm = plain(cfg.bound.rkhs_norm)
    if rkhs != (norm is not None):
        raise ConfigError(
            expected(
                "bound.rkhs_norm",
                "a number > 0 (or one per output) with bound.kind=rkhs, null otherwise",
                norm,
            )
        )
    for key in ("bound.rkhs_norm", "bound.noise_bound"):
        value = plain(OmegaConf.select(cfg, key))
        if isinstance(value, list) and len(value) != m:
            raise ConfigError(expected(key, f"a number or {m} numbers (one per output)", value))
    if not rkhs and plain(cfg.bound.noise_bound) is not None:
        raise ConfigError(
            expected(
                "bound.noise_bound", "null unless bound.kind=rkhs", plain(cfg.bound.noise_bound)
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
                plain(mean.value),
            )
        )
    if isinstance(plain(mean.value), list) and len(mean.value) != m:
        raise ConfigError(expected("gp.mean.value", f"a number or {m} numbers", plain(mean.value)))
    if (mean.kind == "function") != (mean.function is not None):
        raise ConfigError(
            expected(
                "gp.mean.function",
                "a node with _target_ (a callable of the GP input) exactly when "
                "gp.mean.kind=function",
                plain(mean.function),
            )
        )


def train_gp(cfg: DictConfig, setup: MonteCarloSetup, *, record: dict | None = None) -> LearnedGP:
    """The GP of ``kernel``/``gp`` on ``data`` (``data.source``: DATA_SOURCES) and its
    ``bound``; a ``gp.cache_dir`` hit skips the fit. Phases: data, model, fit (or cache), bound.
    ``record``: a dict (the study's metrics.json meta) that receives ``data_source``, the
    provenance of data that are not the formula's (logs: files, filter, counts, noise)."""
    log.info(
        "GP: %d run(s) x %d points (%s) x %d outputs",
        cfg.runs,
        cfg.data.num_points,
        cfg.data.sampling,
        setup.system.block_dim,
    )
    data, provenance = DATA_SOURCES[_data_source(cfg)](cfg, setup)
    if record is not None and provenance is not None:
        record["data_source"] = provenance
    if _gp_kind(cfg) != "exact":
        return _train_scalable_gp(cfg, setup, data)
    shared = identical_runs(data)
    fit_data = shared if shared is not None else data
    gp = _gp_model(cfg, fit_data, dtype=setup.x0.dtype, device=setup.x0.device)
    gp, losses, hit = _fit_or_cached(cfg, gp, fit_data)
    fitted = bool(cfg.gp.optimize) and not hit
    bound = error_bound(cfg, gp)
    if shared is not None:
        log.info("GP: the %d runs share one data set: one GP fitted, shared by all", data.runs)
        gp = gp.repeat_runs(data.runs)
        bound = bound.subset(torch.zeros(data.runs, dtype=torch.long))
    return LearnedGP(gp=gp, bound=bound, losses=losses, fitted=fitted)


def identical_runs(data: TrainingData) -> TrainingData | None:
    """The one-run TrainingData when every run of ``data`` has the same inputs and targets
    (data.source=logs: one robot, one log), else None. R fits of identical GPs give R equal
    hyperparameter sets; one fit expanded over the runs (MultiOutputGP.repeat_runs, its error
    bound likewise) gives the same model at 1/R of the marginal-likelihood cost, and its equal
    hyperparameters let the posterior factorise once per output for all runs."""
    if data.runs < 2 or not data.shared_inputs:
        return None
    if not bool((data.targets == data.targets[:1]).all()):
        return None
    return TrainingData(data.inputs, data.targets[:1], data.noise_std, data.box)


def _gp_kind(cfg: DictConfig) -> str:
    return OmegaConf.select(cfg, "gp.model", default="exact")


def _train_scalable_gp(cfg: DictConfig, setup: MonteCarloSetup, data) -> LearnedGP:
    """``gp.model`` other than exact (learning.sparse.GP_MODELS): the last
    ``gp.calibration_points`` measurements of each run are held out, the model is built (and
    with ``gp.optimize`` fitted) on the others, and its error bound is the split-conformal one
    of those held-out points (learning.calibration.point_conformal_bound): Lemma 1 holds for
    the exact posterior only. The GP cache (gp.cache_dir) holds exact GPs only."""
    from ptsf_torch.learning.data import TrainingData

    n_cal = int(cfg.gp.calibration_points)
    if OmegaConf.select(cfg, "gp.cache_dir", default=None) is not None:
        log.info("gp.cache_dir: gp.model=%s is not cached (exact GPs only)", _gp_kind(cfg))
    if OmegaConf.select(cfg, "sim.fused_step", default=False):
        log.info(
            "sim.fused_step: the fused step holds a Kronecker (2-D grid) exact GP only; "
            "gp.model=%s runs the library step",
            _gp_kind(cfg),
        )
    keep = data.num_points - n_cal
    fit_data = TrainingData(data.inputs[:, :keep], data.targets[:, :keep], data.noise_std, data.box)
    gp = _gp_model(cfg, fit_data, dtype=setup.x0.dtype, device=setup.x0.device)
    losses = _fit(gp, cfg) if cfg.gp.optimize else []
    bound = _held_out_bound(cfg, gp, data)
    log.info(
        "GP %s: %d inducing points, %d fit + %d calibration points per run; conformal scale "
        "mean %.4g",
        _gp_kind(cfg),
        gp.num_inducing,
        keep,
        n_cal,
        float(bound.scale.mean()),
    )
    return LearnedGP(gp=gp, bound=bound, losses=losses, fitted=bool(cfg.gp.optimize))


def _held_out_bound(cfg: DictConfig, gp, data) -> ErrorBound:
    """The split-conformal bound of ``gp`` on the last ``gp.calibration_points`` measurements
    of each run of ``data`` (the ones its fit did not see)."""
    from ptsf_torch.learning.calibration import point_conformal_bound

    keep = data.num_points - int(cfg.gp.calibration_points)
    return point_conformal_bound(
        gp, data.inputs[:, keep:], data.targets[:, keep:], float(cfg.bound.delta)
    )


def saved_gp_bound(cfg: DictConfig, setup: MonteCarloSetup, gp) -> ErrorBound:
    """The error bound of a GP read back from a run folder, as the run computed it: for the
    exact GP :func:`error_bound`, for ``gp.model`` other than exact the conformal bound of the
    held-out measurements, drawn again from the config's data seed (the same points)."""
    if _gp_kind(cfg) == "exact":
        return error_bound(cfg, gp)
    data, _ = DATA_SOURCES[_data_source(cfg)](cfg, setup)
    return _held_out_bound(cfg, gp, data)


def default_box(setup: MonteCarloSetup) -> list[list[float]]:
    """The GP input box when ``data.box`` is null: for a robot whose GP input is q (``x1``),
    its joint limits (the URDF's ``<limit lower upper>``; a prismatic joint's in m), the
    paper's [-2 pi, 2 pi] for a joint without finite limits and for every other system."""
    fallback = paper_box(setup.input_map.dim)
    limits = getattr(setup.system, "joint_limits", None)
    if setup.input_map.kind != "x1" or limits is None:
        return fallback
    box = []
    for lo, hi, other in zip(limits[0].tolist(), limits[1].tolist(), fallback):
        finite = math.isfinite(lo) and math.isfinite(hi) and hi > lo
        box.append([float(lo), float(hi)] if finite else other)
    return box


def _function_data(cfg: DictConfig, setup: MonteCarloSetup):
    """``data.source: function``: noisy measurements of d per run on the GP input box
    (learning.data); no provenance beyond the config."""
    box = cfg.data.box if cfg.data.box is not None else default_box(setup)
    box = OmegaConf.to_container(box) if not isinstance(box, list) else box
    with config_path("data"):
        data = make_dataset(
            setup.d_true,
            cfg.runs,
            setup.input_map,
            box,
            cfg.data.num_points,
            cfg.data.sampling,
            plain(cfg.data.noise_std),
            seeded(cfg.seed, 3),
            setup.x0.dtype,
            setup.x0.device,
        )
    return data, None


def _log_data(cfg: DictConfig, setup: MonteCarloSetup):
    """``data.source: logs``: measurements of d from logged trajectories (app.log_source)."""
    with config_path("data", **LOG_KEYS):
        return log_training_data(cfg, setup)


#: ``data.source`` -> (cfg, setup) -> (TrainingData, metrics.json ``data_source`` or None)
DATA_SOURCES = {"function": _function_data, "logs": _log_data}


def _data_source(cfg: DictConfig) -> str:
    return OmegaConf.select(cfg, "data.source", default="function")


def _check_data_source(cfg: DictConfig, robot) -> None:
    """``data.source`` and the keys that belong to one source only: the logs are read and
    validated now (app.log_source), before any work; the formula needs a noise std."""
    source = _data_source(cfg)
    path = plain(OmegaConf.select(cfg, "data.path", default=None))
    if source == "logs":
        check_log_settings(cfg)
        with config_path("data", **LOG_KEYS):
            check_log_source(cfg, robot)
        return
    if path is not None:
        raise ConfigError(expected("data.path", "null unless data.source=logs", path))
    if cfg.data.noise_std is None:
        raise ConfigError(
            expected(
                "data.noise_std",
                "a number >= 0 (or one per output) with data.source=function; null (estimate "
                "it) needs data.source=logs",
                None,
            )
        )


def _gp_model(cfg: DictConfig, data, *, dtype, device):
    """The ``kernel`` node (a partial MultiOutputGP) with the ``gp`` options and prior mean,
    as the ``gp.model`` class (learning.sparse.GP_MODELS)."""
    make_gp = _instantiate(cfg.kernel, "kernel")
    if _gp_kind(cfg) != "exact":
        import functools

        from ptsf_torch.learning.sparse import GP_MODELS

        make_gp = functools.partial(
            GP_MODELS[_gp_kind(cfg)],
            *make_gp.args,
            **make_gp.keywords,
            inducing_points=int(cfg.gp.inducing_points),
            seed=int(cfg.seed),
            fit_points=OmegaConf.select(cfg, "gp.fit_points", default=None),
        )
    mean = cfg.gp.mean
    function = None
    if mean.function is not None:
        function = _instantiate(mean.function, "gp.mean.function", dtype=dtype, device=device)
    gp_keys = {k: "kernel" for k in ("kernel", "lengthscale", "signal_std", "rq_alpha", "ard")}
    with config_path("gp", **gp_keys):
        return make_gp(
            data=data,
            noise_std=cfg.gp.noise_std,
            learn_noise=cfg.gp.learn_noise,
            variance_mode=cfg.gp.variance_mode,
            prior_mean=mean.kind,
            mean_estimate=mean.estimate,
            mean_value=plain(mean.value),
            mean_function=function,
        )


def _fit_or_cached(cfg: DictConfig, gp, data):
    """(gp, losses, cache hit): the cached fit for known data + config (``gp.cache_dir``,
    app.gp_cache), else the marginal-likelihood fit when ``gp.optimize``."""
    from ptsf_torch.app.gp_cache import cache_path, gp_cache_key, load_cached_gp, save_cached_gp

    cache_dir = OmegaConf.select(cfg, "gp.cache_dir", default=None)
    cached, key, device = None, None, data.targets.device
    if cache_dir is not None:
        gp_cfg = {k: v for k, v in plain(cfg.gp).items() if k != "cache_dir"}
        key = gp_cache_key(data, {"kernel": plain(cfg.kernel), "gp": gp_cfg, "device": str(device)})
        cached = load_cached_gp(cache_dir, key, data, device)
    losses: list[float] = []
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
        if cached is None:
            save_cached_gp(cache_dir, key, gp, losses)
        gp.cache_info = {
            "hit": cached is not None,
            "key": key,
            "path": str(cache_path(cache_dir, key)),
        }
    return gp, losses, cached is not None


def _fit(gp, cfg: DictConfig) -> list[float]:
    """The marginal-likelihood fit; a fit that breaks down numerically (NaN or a non-positive
    definite Gram matrix: e.g. gp.lr=1000 diverged) is a HealthError naming the settings."""
    from linear_operator.utils.errors import NanError, NotPSDError

    try:
        with config_path("gp"):
            return gp.fit(cfg.gp.iterations, cfg.gp.lr, cfg.gp.optimizer, progress=cfg.progress)
    except (NanError, NotPSDError, torch.linalg.LinAlgError) as err:
        raise HealthError(
            f"GP health check failed: the marginal-likelihood fit broke down ({type(err).__name__}"
            f": {str(err)[:120]}); it diverged with gp.optimizer={cfg.gp.optimizer}, "
            f"gp.lr={cfg.gp.lr}: lower gp.lr or gp.iterations"
        ) from None


def error_bound(cfg: DictConfig, gp) -> ErrorBound:
    """The ``bound.kind`` error bound of a trained GP (learning.bound.BOUNDS)."""
    b = cfg.bound
    if b.kind == "rkhs":
        options = dict(
            norm_bound=plain(b.rkhs_norm), noise_bound=plain(b.noise_bound), delta=b.delta
        )
    else:
        options = dict(
            delta=b.delta, tau=b.tau, safety_factor=b.safety_factor, generator=seeded(cfg.seed, 4)
        )
    with config_path("bound"):
        bound = build_bound(b.kind, gp, **options)
    scale = b.get("eta_scale", 1.0)
    return bound if scale == 1.0 else bound.scaled(float(scale))


def _meta(cfg: DictConfig, setup: MonteCarloSetup) -> dict:
    prov = provenance()
    return {
        "experiment": cfg.get("experiment_name", None),
        "runs": cfg.runs,
        "seed": cfg.seed,
        "version": __version__,
        "git_revision": prov["git_revision"],
        "code_hash": prov["code_hash"],
        "device": str(setup.x0.device),
        "dtype": cfg.dtype,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "platform": platform.platform(),
        "libraries": prov["libraries"],
    }
