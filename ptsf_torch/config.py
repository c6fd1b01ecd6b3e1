"""Locating and validating the Hydra configuration (the only Hydra-aware module besides train.py).

The ``conf/`` directory sits at the top of a source checkout; a built wheel carries a copy inside
the package (``ptsf_torch/conf``, see pyproject.toml). ``config_dir()`` finds whichever exists.
"""

from __future__ import annotations

import os
from pathlib import Path

from .exceptions import ConfigError, expected

__all__ = ["config_dir", "validate_top_level", "TORCH_DTYPES"]

TORCH_DTYPES = ("float64", "float32")


def config_dir() -> Path:
    """Absolute path of the configuration directory (``PTSF_CONFIG_DIR`` overrides)."""
    env = os.environ.get("PTSF_CONFIG_DIR")
    candidates = [Path(env)] if env else []
    here = Path(__file__).resolve().parent
    candidates += [here / "conf", here.parent / "conf"]
    for path in candidates:
        if (path / "config.yaml").is_file():
            return path
    raise ConfigError(
        expected("config directory", "a folder with config.yaml", [str(p) for p in candidates])
    )


def _positive(cfg, key: str) -> None:
    node = cfg
    for part in key.split("."):
        node = node[part]
    if not (isinstance(node, (int, float)) and not isinstance(node, bool) and node > 0):
        raise ConfigError(expected(key, "a number > 0", node))


def validate_top_level(cfg) -> None:
    """Checks that need no object construction; run before any work."""
    for key in ("sim.dt", "sim.horizon"):
        _positive(cfg, key)
    if not (isinstance(cfg.runs, int) and cfg.runs >= 1):
        raise ConfigError(expected("runs", "an integer >= 1", cfg.runs))
    if not isinstance(cfg.seed, int):
        raise ConfigError(expected("seed", "an integer", cfg.seed))
    if cfg.dtype not in TORCH_DTYPES:
        raise ConfigError(expected("dtype", f"one of {list(TORCH_DTYPES)}", cfg.dtype))
    if cfg.sim.dt > cfg.sim.horizon:
        raise ConfigError(expected("sim.dt", f"<= sim.horizon = {cfg.sim.horizon}", cfg.sim.dt))
    if cfg.sim.method not in ("rk4", "euler"):
        raise ConfigError(expected("sim.method", "'rk4' or 'euler'", cfg.sim.method))
    if not (isinstance(cfg.metrics.tol, (int, float)) and cfg.metrics.tol >= 0):
        raise ConfigError(expected("metrics.tol", "a number >= 0", cfg.metrics.tol))
