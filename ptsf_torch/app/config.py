"""Locating and validating the Hydra configuration (the only Hydra-aware module besides train.py).

The ``conf/`` directory sits at the top of a source checkout; a built wheel carries a copy inside
the package (``ptsf_torch/conf``, see pyproject.toml). ``config_dir()`` finds whichever exists.
"""

from __future__ import annotations

import difflib
import functools
import inspect
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.sim.rollout import INTEGRATORS

__all__ = [
    "compose_config",
    "plain",
    "config_dir",
    "validate_top_level",
    "validate_values",
    "check_device",
    "TORCH_DTYPES",
]

TORCH_DTYPES = ("float64", "float32")


def config_dir() -> Path:
    """Absolute path of the configuration directory (``PTSF_CONFIG_DIR`` overrides)."""
    env = os.environ.get("PTSF_CONFIG_DIR")
    candidates = [Path(env)] if env else []
    here = Path(__file__).resolve().parents[1]  # the package folder (this file is in app/)
    candidates += [here / "conf", here.parent / "conf"]
    for path in candidates:
        if (path / "config.yaml").is_file():
            return path
    raise ConfigError(
        expected("config directory", "a folder with config.yaml", [str(p) for p in candidates])
    )


_MISSING = object()


def _select(cfg, key: str):
    from omegaconf import OmegaConf

    return OmegaConf.select(cfg, key, default=_MISSING)


def plain(value):
    """OmegaConf containers -> Python lists/dicts (interpolations resolved); else unchanged."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def compose_config(overrides: Sequence[str] = (), *, config_name: str = "config"):
    """The packaged config composed with ``overrides`` (Hydra's command-line syntax), without
    Hydra's decorator: ``build(compose_config(["+experiment=two_link", "runs=10"]))``."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides))


def _finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class _Range:
    """A numeric key: bounds (open or closed), integer, null allowed, list of numbers allowed."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    nullable: bool = False
    listable: bool = False

    def _scalar_ok(self, v) -> bool:
        if not _finite_number(v) or (self.integer and not isinstance(v, int)):
            return False
        if self.lo is not None and not (v > self.lo if self.lo_open else v >= self.lo):
            return False
        return self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)

    def ok(self, v) -> bool:
        if v is None:
            return self.nullable
        if self.listable and isinstance(v, (list, tuple)):
            return len(v) > 0 and all(self._scalar_ok(x) for x in v)
        return self._scalar_ok(v)

    def form(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        if self.lo is not None and self.hi is not None:
            rng = f" in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        elif self.lo is not None:
            rng = f" {'>' if self.lo_open else '>='} {self.lo:g}"
        elif self.hi is not None:
            rng = f" {'<' if self.hi_open else '<='} {self.hi:g}"
        else:
            rng = ""
        text = kind + rng
        if self.listable:
            text += " (or a non-empty list of such numbers)"
        return ("null or " + text) if self.nullable else text


_POS = _Range(lo=0, lo_open=True)
_NONNEG = _Range(lo=0)
#: numeric keys checked before any work (more specific checks, e.g. bound.delta < 1/m, follow in
#: compose.build_setup once the robot is known); a key missing from a config is skipped
RANGES: dict[str, _Range] = {
    "runs": _Range(lo=1, integer=True),
    "seed": _Range(integer=True),
    "sim.dt": _POS,
    "sim.horizon": _POS,
    "sim.batch_size": _Range(lo=1, integer=True, nullable=True),
    "sim.workers": _Range(lo=1, integer=True, nullable=True),
    "initial_state.spread": _NONNEG,
    "data.num_points": _Range(lo=1, integer=True),
    "data.noise_std": _Range(lo=0, listable=True, nullable=True),  # null: data.source=logs
    "data.acceleration.window": _Range(lo=3, integer=True),
    "data.acceleration.order": _Range(lo=1, integer=True),
    "data.acceleration.gap_factor": _Range(lo=1, lo_open=True),
    "gp.iterations": _Range(lo=0, integer=True),
    "gp.lr": _POS,
    "gp.noise_std": _Range(lo=0, lo_open=True, listable=True, nullable=True),
    "gp.inducing_points": _Range(lo=1, integer=True),
    "gp.calibration_points": _Range(lo=1, integer=True),
    "gp.fit_points": _Range(lo=1, integer=True, nullable=True),
    "bound.delta": _Range(lo=0, hi=1, lo_open=True, hi_open=True),
    "bound.tau": _POS,
    "bound.safety_factor": _Range(lo=1),
    "bound.test_points": _Range(lo=1, integer=True),
    "bound.check_resolution": _Range(lo=2, integer=True),
    "bound.check_points": _Range(lo=1, integer=True),
    "bound.eta_scale": _Range(lo=0, lo_open=True),
    "bound.rkhs_norm": _Range(lo=0, lo_open=True, listable=True, nullable=True),
    "bound.noise_bound": _Range(lo=0, listable=True, nullable=True),
    "gp.mean.value": _Range(listable=True, nullable=True),
    "safety.alpha": _NONNEG,
    "safety.kappa": _POS,
    "safety.gains.c_last": _Range(lo=0, lo_open=True, listable=True),
    "safety.gains.floor": _POS,
    "safety.gains.margin": _POS,
    "safety.gains.ceiling": _Range(lo=0, lo_open=True, nullable=True),
    "safety.gains.fixed": _Range(lo=0, lo_open=True, listable=True, nullable=True),
    "safety.gains.feasibility_margin": _NONNEG,
    "safety.sampled_data.constant": _NONNEG,
    "safety.cap.phi_max": _POS,
    "safety.cap.dphi_max": _POS,
    "safety.cap.substeps": _Range(lo=1, integer=True),
    "safety.sampled_data.drift_factor": _NONNEG,
    "safety.sampled_data.velocity_bound": _Range(lo=0, lo_open=True, listable=True, nullable=True),
    "safety.sampled_data.input_bound": _Range(lo=0, lo_open=True, listable=True, nullable=True),
    "qp.slack_weight": _POS,
    "qp.u_min": _Range(listable=True, nullable=True),
    "qp.u_max": _Range(listable=True, nullable=True),
    "metrics.tol": _NONNEG,
    "metrics.fine_substeps": _Range(lo=0, integer=True),
    "output.plot_runs": _Range(lo=1, integer=True),
    "kernel.lengthscale": _Range(lo=0, lo_open=True, listable=True),
    "kernel.signal_std": _POS,
    "kernel.rq_alpha": _POS,
    "uncertainty.offset_width": _NONNEG,
    "nominal.kp": _Range(lo=0, listable=True),
    "nominal.kd": _Range(lo=0, listable=True),
    # python -m ptsf_torch.bench (conf/bench.yaml)
    "bench.threads": _Range(lo=1, integer=True, nullable=True),
    "bench.latency_steps": _Range(lo=1, integer=True),
    "bench.batch_sizes": _Range(lo=1, integer=True, listable=True),
    "bench.throughput_steps": _Range(lo=1, integer=True),
    "bench.gp_sizes": _Range(lo=1, integer=True, listable=True),
    "bench.gp_fit_iterations": _Range(lo=1, integer=True),
    "bench.baseline_steps": _Range(lo=1, integer=True),
    "bench.finetune.target_s": _POS,
    "bench.numba_step.calls": _Range(lo=2, integer=True),
    "bench.numba_step.big_runs": _Range(lo=1, integer=True),
    "bench.numba_step.big_steps": _Range(lo=2, integer=True),
    # fine-tuning (conf/experiment/two_link_finetune.yaml)
    "finetune.epochs": _Range(lo=1, integer=True),
    "finetune.lr": _POS,
    "finetune.lr_decay": _Range(lo=0, hi=1, lo_open=True),
    "finetune.tbptt_steps": _Range(lo=1, integer=True),
    "finetune.loss_window": _Range(lo=0, listable=True),
    "finetune.train_seed": _Range(integer=True),
    "finetune.train_runs": _Range(lo=1, integer=True),
    "finetune.eval_seed": _Range(integer=True),
    "finetune.eval_runs": _Range(lo=1, integer=True),
    "finetune.calibration_seed": _Range(integer=True),
    "finetune.calibration_runs": _Range(lo=1, integer=True),
    "finetune.scale_resolution": _Range(lo=2, integer=True),
    "finetune.eval_every": _Range(lo=1, integer=True),
    "finetune.weights.tracking": _NONNEG,
    "finetune.weights.slack": _NONNEG,
    "finetune.weights.safety": _NONNEG,
}

CHOICES: dict[str, tuple] = {
    "dtype": TORCH_DTYPES,
    "sim.method": tuple(INTEGRATORS),
    "sim.on_fault": ("raise", "isolate"),
    "data.source": ("function", "logs"),  # app.compose.DATA_SOURCES
    "sim.step_backend": ("torchscript", "numba"),  # control.fused.STEP_BACKENDS
    "data.sampling": ("grid", "uniform"),
    "data.selection": ("random", "farthest"),  # learning.log_data.SELECTIONS
    "data.acceleration.method": ("savgol",),
    "data.input": ("x1", "state"),
    "gp.optimizer": ("adam", "lbfgs"),
    "gp.variance_mode": ("exact", "cached"),
    "gp.model": ("exact", "sgpr"),  # learning.sparse.GP_MODELS
    "safety.sampled_data.kind": ("estimate", "bound"),  # safety.sampled_data.MARGIN_KINDS
    "gp.mean.kind": ("zero", "constant", "function"),  # learning.means.PRIOR_MEANS
    "gp.mean.estimate": ("ml", "data_mean", "fixed"),  # learning.means.MEAN_ESTIMATES
    "bound.kind": ("lederer", "rkhs"),  # learning.bound.BOUNDS
    "safety.gains.kind": ("theorem1", "feasible"),  # safety.gains.GAIN_POLICIES
    "safety.cap.kind": ("relative", "absolute"),  # safety.blowup.CAP_KINDS
    "health.on_failure": ("raise", "warn"),  # health.ON_FAILURE
    "output.array_dtype": ("float32", "float64"),  # experiment.ARRAY_DTYPES
    "finetune.scale": ("calibrated", "lemma1"),  # finetune_run.SCALES
}

BOOLS = (
    "progress",
    "skip_finished",
    "initial_state.randomize",
    "gp.optimize",
    "gp.learn_noise",
    "qp.polish",
    "output.save_arrays",
    "output.figures",
    "output.animation",
    "kernel.ard",
    "finetune.ablations",
    "bench.finetune.enabled",
    "bench.numba_step.enabled",
    "bench.numba_step.parity",
)

#: node keys that Hydra interprets (not constructor arguments)
_HYDRA_NODE_KEYS = frozenset({"_target_", "_partial_", "_convert_", "_recursive_", "_args_"})
#: sections whose keys are names chosen by the user (each value a ``_target_`` node or null)
_NAMED_SECTIONS = frozenset({"controllers"})


def _yaml_contents(base: Path) -> dict[Path, dict]:
    """Every packaged yaml file's content (sorted by path), parsed once with PyYAML's safe
    loader (C version where available): only the keys are used, which are those of
    ``OmegaConf.load`` (the values' types may differ, e.g. ``1e-3``); 42 files in 0.01 s
    against 0.32 s with OmegaConf, loading each twice (measured)."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    return {f: yaml.load(f.read_text(), Loader=loader) or {} for f in sorted(base.rglob("*.yaml"))}


def _placements(contents: dict[Path, dict]) -> dict[str, set[str]]:
    """Group folder -> the packages its files are composed into by a ``group@package`` entry
    of some defaults list (``controller@controllers.nominal``); other groups land at their name."""
    out: dict[str, set[str]] = {}
    for content in contents.values():
        defaults = content.get("defaults") or []
        for entry in defaults:
            for key in entry if isinstance(entry, dict) else ():
                group, _, package = str(key).removeprefix("override ").lstrip("/").partition("@")
                if package:
                    out.setdefault(group, set()).add(package)
    return out


def _packages_of(path: Path, root: Path, placements: dict[str, set[str]]) -> set[str]:
    """Where a packaged yaml file's content lands in the composed config: the root for
    config.yaml, bench.yaml and ``# @package _global_`` files, else its group's package(s)."""
    rel = path.relative_to(root)
    head = path.read_text().splitlines()[:3]
    if len(rel.parts) == 1 or any(line.strip() == "# @package _global_" for line in head):
        return {""}
    group = "/".join(rel.parts[:-1])
    return placements.get(group, {group.replace("/", ".")})


@functools.lru_cache(maxsize=4)
def _known_keys(root: str) -> dict[str, frozenset[str]]:
    """Section path -> the keys any packaged config file defines there (the schema of the
    plain sections; ``_target_`` nodes are checked against their target's signature instead)."""
    known: dict[str, set[str]] = {}

    def add(node, path: str) -> None:
        if not isinstance(node, dict) or "_target_" in node or path == "hydra":
            return
        known.setdefault(path, set()).update(k for k in node if k != "defaults")
        for key, value in node.items():
            if key != "defaults":
                add(value, f"{path}.{key}" if path else key)

    base = Path(root)
    contents = _yaml_contents(base)
    placements = _placements(contents)
    for file, content in contents.items():
        for package in _packages_of(file, base, placements):
            node = content
            for part in reversed(package.split(".") if package else []):
                node = {part: node}
            add(node, "")
    return {path: frozenset(keys) for path, keys in known.items()}


def _unknown_key_error(path: str, key: str, allowed, value) -> ConfigError:
    full = f"{path}.{key}" if path else key
    where = f"'{path}'" if path else "the top level"
    allowed = sorted(k for k in allowed if not k.startswith("_") and k != "hydra")
    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    hint = f"did you mean '{close[0]}'? " if close else ""
    return ConfigError(expected(full, f"a known key of {where} ({hint}one of {allowed})", value))


def _target_parameters(target: str) -> set[str] | None:
    """Keyword names a ``_target_`` accepts (None: it takes ``**kwargs`` or cannot be found;
    instantiate reports the latter)."""
    try:
        from hydra._internal.utils import _locate

        obj = _locate(target)
        sig = inspect.signature(obj)
    except Exception:  # noqa: BLE001 - not locatable here: instantiate raises the real error
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()):
        return None
    return {
        name
        for name, p in sig.parameters.items()
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }


def _check_node_keys(node, path: str, known: dict[str, frozenset[str]]) -> None:
    from omegaconf import OmegaConf

    if not OmegaConf.is_dict(node):
        return
    keys = [str(k) for k in node.keys()]
    if "_target_" in keys:
        params = _target_parameters(str(node["_target_"]))
        if params is not None:
            for key in keys:
                if key not in params and key not in _HYDRA_NODE_KEYS:
                    raise _unknown_key_error(path, key, params, plain(node[key]))
    elif path in _NAMED_SECTIONS:
        for key in keys:
            _check_node_keys(node[key], f"{path}.{key}", known)
        return
    elif path in known:
        for key in keys:
            if key not in known[path]:
                raise _unknown_key_error(path, key, known[path], plain(node[key]))
    for key in keys:
        if key != "hydra" and OmegaConf.is_dict(node._get_node(key)):
            _check_node_keys(node[key], f"{path}.{key}" if path else key, known)


def _check_known_keys(cfg) -> None:
    """No key that no code reads: every section's keys are those the packaged config files
    define (a misspelt ``+uncertainty.offset_widht=100`` would otherwise be ignored silently),
    a ``_target_`` node's keys are its target's keyword arguments; the closest valid key is
    suggested."""
    _check_node_keys(cfg, "", _known_keys(str(config_dir())))


def _check_finite(node, path: str = "") -> None:
    """No NaN or infinity anywhere in the config (a NaN window start would switch the filter
    off silently): every numeric leaf, lists and nested sections included."""
    from omegaconf import OmegaConf

    if OmegaConf.is_dict(node):
        for key in node.keys():
            if key != "hydra":
                _check_finite(node._get_node(key), f"{path}.{key}" if path else str(key))
    elif OmegaConf.is_list(node):
        for i in range(len(node)):
            _check_finite(node._get_node(i), f"{path}[{i}]")
    else:
        value = node._value() if hasattr(node, "_value") else node
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(expected(path, "a finite number", value))


def validate_values(cfg) -> None:
    """No unknown key anywhere, the type and range of every key in RANGES / CHOICES / BOOLS and
    no non-finite number anywhere; each message names the key, the expected form and the given
    value."""
    _check_known_keys(cfg)
    for key, rng in RANGES.items():
        value = _select(cfg, key)
        if value is _MISSING:
            continue
        value = plain(value)
        if not rng.ok(value):
            raise ConfigError(expected(key, rng.form(), value))
    for key, options in CHOICES.items():
        value = _select(cfg, key)
        if value is not _MISSING and value not in options:
            raise ConfigError(expected(key, f"one of {list(options)}", plain(value)))
    for key in BOOLS:
        value = _select(cfg, key)
        if value is not _MISSING and not isinstance(value, bool):
            raise ConfigError(expected(key, "true or false", plain(value)))
    _check_names(cfg)
    # safety.windows: WindowSchedule names the offending window and field (compose.build_setup)
    for key in cfg.keys():
        if key not in ("hydra", "safety"):
            _check_finite(cfg._get_node(key), str(key))
    safety = _select(cfg, "safety")
    for key in safety.keys() if hasattr(safety, "keys") else ():
        if key != "windows":
            _check_finite(safety._get_node(key), f"safety.{key}")


def _check_names(cfg) -> None:
    """String-valued keys with a fixed vocabulary outside CHOICES: the kernel, the GP cache,
    fine-tuning's trainable parameters, figure formats."""
    name = _select(cfg, "kernel.kernel")
    if name is not _MISSING:
        from ptsf_torch.learning.kernels import KERNELS

        if name not in KERNELS:
            raise ConfigError(expected("kernel.kernel", f"one of {list(KERNELS)}", plain(name)))
    cache = _select(cfg, "gp.cache_dir")
    if cache is not _MISSING and cache is not None and not (isinstance(cache, str) and cache):
        raise ConfigError(expected("gp.cache_dir", "null or a directory path", plain(cache)))
    trainable = plain(_select(cfg, "finetune.trainable"))
    if trainable is not _MISSING:
        from ptsf_torch.study.finetune import TRAINABLE

        if not (isinstance(trainable, list) and trainable and set(trainable) <= set(TRAINABLE)):
            raise ConfigError(
                expected(
                    "finetune.trainable", f"a non-empty list from {list(TRAINABLE)}", trainable
                )
            )
    formats = plain(_select(cfg, "output.formats"))
    if formats is not _MISSING:
        ok = isinstance(formats, list) and len(formats) > 0
        ok = ok and all(isinstance(f, str) and f in FIGURE_FORMATS for f in formats)
        if not ok:
            raise ConfigError(
                expected("output.formats", f"a non-empty list from {list(FIGURE_FORMATS)}", formats)
            )


#: image formats matplotlib's Agg, PDF, PS and SVG backends write (checked before any work:
#: a wrong one would otherwise fail after the rollouts, leaving no metrics.json)
FIGURE_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp")
#: Python ints torch generators accept after seeded()'s mapping (numpy SeedSequence accepts any)
SEED_LIMIT = 2**63 - 1
#: the most integration steps sim.horizon / sim.dt may ask for (1e8 steps of one run's state
#: record alone are > 3 GB); a horizon that is not a whole number of steps is refused too
MAX_STEPS = 10**8


def validate_top_level(cfg) -> None:
    """Checks that need no object construction; run before any work."""
    validate_values(cfg)
    if cfg.dtype != "float64":  # the QP and the error bound refuse float32 (settings)
        from ptsf_torch.core.settings import FLOAT64_ONLY

        raise ConfigError(expected("dtype", FLOAT64_ONLY.removeprefix("torch."), cfg.dtype))
    if abs(cfg.seed) > SEED_LIMIT:
        raise ConfigError(expected("seed", "an integer with |seed| <= 2^63 - 1", cfg.seed))
    _check_steps(cfg.sim.dt, cfg.sim.horizon)
    check_device(cfg.device)


def _check_steps(dt: float, horizon: float) -> None:
    if dt > horizon:
        raise ConfigError(expected("sim.dt", f"<= sim.horizon = {horizon}", dt))
    steps = horizon / dt
    if steps > MAX_STEPS:
        raise ConfigError(
            expected(
                "sim.horizon / sim.dt",
                f"at most {MAX_STEPS:.0e} integration steps",
                f"{horizon:g} / {dt:g} = {steps:.3g} steps",
            )
        )
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError(
            expected(
                "sim.horizon",
                f"a whole number of steps of sim.dt = {dt:g} (e.g. {round(steps) * dt:g})",
                horizon,
            )
        )


def check_device(name) -> None:
    """``device``: a torch device that holds data and exists on this machine."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(
            expected("device", "a torch device such as 'cpu', 'cuda' or 'cuda:1'", name)
        ) from err
    available = {
        "cpu": True,
        "cuda": torch.cuda.is_available(),
        "mps": torch.backends.mps.is_available(),
    }
    if device.type not in available:
        raise ConfigError(
            expected("device", f"a device type from {list(available)} (one that holds data)", name)
        )
    if not available[device.type]:
        raise ConfigError(expected("device", f"an available device (no {device.type} here)", name))
    if device.type == "cuda" and device.index is not None:
        if device.index >= torch.cuda.device_count():
            raise ConfigError(
                expected("device", f"cuda:i with i < {torch.cuda.device_count()}", name)
            )
