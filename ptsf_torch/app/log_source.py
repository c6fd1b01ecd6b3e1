"""``data.source: logs``: the GP's training data from logged trajectories (learning.log_data).

The config keys (``data.path``, ``data.acceleration``, ``data.selection``, ``data.noise_std``,
``data.box``, ``data.num_points``) become the library's arguments here; app.compose calls these
functions inside ``config_path("data", **LOG_KEYS)``, so that a library error comes back with
the key it came from (``window: ...`` -> ``data.acceleration.window: ...``). A
relative ``data.path`` is resolved against the folder the command was started in (Hydra's
original working directory; this project's Hydra does not change into the run folder).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ptsf_torch.app.config import plain
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.learning.log_data import (
    AccelerationFilter,
    check_window,
    training_data_from_logs,
)
from ptsf_torch.learning.logs import TrajectoryLog, read_logs

__all__ = ["LOG_KEYS", "check_log_settings", "check_log_source", "log_paths", "log_training_data"]

#: library argument -> the config section that holds it (app.compose.config_path)
LOG_KEYS = {
    "window": "data.acceleration",
    "order": "data.acceleration",
    "gap_factor": "data.acceleration",
    "method": "data.acceleration",
    "path": "data",
    "num_points": "data",
    "selection": "data",
    "noise_std": "data",
    "box": "data",
}


def log_paths(value) -> Path | list[Path]:
    """``data.path`` (a string or a list of strings) as absolute paths: a relative one is taken
    from the folder the command was started in."""
    value = plain(value)
    ok = isinstance(value, str) and value
    ok = ok or (isinstance(value, list) and value and all(isinstance(v, str) and v for v in value))
    if not ok:
        raise ConfigError(
            expected(
                "data.path",
                "a log file (.npz / .csv), a folder of them or a list of files with "
                "data.source=logs",
                value,
            )
        )
    base = _launch_dir()
    if isinstance(value, str):
        return base / Path(value).expanduser()
    return [base / Path(v).expanduser() for v in value]


def _launch_dir() -> Path:
    from hydra.core.hydra_config import HydraConfig
    from hydra.utils import get_original_cwd

    return Path(get_original_cwd()) if HydraConfig.initialized() else Path.cwd()


def _filter(cfg: DictConfig) -> AccelerationFilter:
    node = plain(OmegaConf.select(cfg, "data.acceleration", default=None)) or {}
    return AccelerationFilter(**node)


def read_configured_logs(cfg: DictConfig, dof: int) -> list[TrajectoryLog]:
    """The logs of ``data.path``, read and validated for a robot of ``dof`` joints."""
    return read_logs(log_paths(cfg.data.path), dof=dof)


def check_log_settings(cfg: DictConfig) -> None:
    """The settings that only make sense with one logged robot: a per-run offset of d
    (``uncertainty.offset_width``) would give every run a d other than the logged one."""
    width = OmegaConf.select(cfg, "uncertainty.offset_width", default=0.0)
    if width not in (0, 0.0, None):
        raise ConfigError(
            expected(
                "uncertainty.offset_width",
                "0 with data.source=logs (the logs measure one robot's d; per-run offsets "
                "would make each run's true d differ from the logged one)",
                width,
            )
        )


def check_log_source(cfg: DictConfig, system) -> None:
    """Before any work: the filter settings and the logs themselves (every file read and
    validated, the window no longer than the longest piece)."""
    filt = _filter(cfg)
    check_window(read_configured_logs(cfg, system.block_dim), filt)


def log_training_data(cfg: DictConfig, setup):
    """(TrainingData, metrics.json ``data_source``) from the logs of ``data.path``."""
    from ptsf_torch.core.seeding import seeded

    logs = read_configured_logs(cfg, setup.system.block_dim)
    data, source = training_data_from_logs(
        logs,
        system=setup.system,
        input_map=setup.input_map,
        num_points=cfg.data.num_points,
        runs=cfg.runs,
        seed=int(seeded(cfg.seed, 3).initial_seed()),
        selection=OmegaConf.select(cfg, "data.selection", default="random"),
        filter=_filter(cfg),
        noise_std=plain(cfg.data.noise_std),
        box=plain(cfg.data.box),
        dtype=setup.x0.dtype,
        device=setup.x0.device,
    )
    return data, source.as_dict()
