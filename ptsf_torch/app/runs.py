"""Reopen a finished run folder: its metrics, rollouts, config and trained controllers.

A run folder of ``python -m ptsf_torch.train`` *is* the saved study: ``metrics.json`` (with
``complete: true`` and the resolved config under ``job.config``), ``rollouts.npz`` and the
sealed ``gp.pt`` (ptsf_torch.core.integrity: loaded with ``weights_only=True``, its SHA-256 checked).
:func:`load_run` reads them back; :meth:`Run.controller` rebuilds a controller from the config
and the saved GP, so a collaborator can re-simulate or deploy it without re-training::

    >>> run = load_run("outputs/two_link/2026-12-16/10-00-00")
    >>> run.metrics["controllers"]["ptsgpc"]["ptsf_rate_strict"]
    [1.0, 1.0]
    >>> ro = run.rollout("ptsgpc")            # Rollout: t (T+1,), x (R, T+1, mn), u (R, T, m), info
    >>> ctrl = run.controller("ptsgpc")       # SafetyFilterController with the trained GP
    >>> u, info = ctrl(ro.t[0], ro.x[:, 0])   # u (R, m): the first input of every run again

Nothing here executes code from the folder: npz arrays load with ``allow_pickle=False``, the GP
with ``weights_only=True``; the config is YAML.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ptsf_torch.core.exceptions import ArtifactError, ConfigError, expected
from ptsf_torch.sim.rollout import Rollout

__all__ = ["Run", "load_arrays", "load_run"]

#: the arrays of rollouts.npz that are not per-controller records
_SHARED_KEYS = ("t", "q_ref", "_skipped")


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """rollouts.npz as a dict, with the arrays skipped as all zero / False restored
    (``_skipped``: ``"key;dtype;shape"`` entries, experiment._Arrays). A file that is not an
    npz archive of numeric arrays (an object array, which would need pickle; a truncated or
    corrupted archive) is an ArtifactError naming the file and the array."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(expected("rollouts.npz", "an existing file", str(path)))
    arrays = _read_npz(path)
    for entry in arrays.pop("_skipped", np.asarray([], dtype=np.str_)).tolist():
        key, zeros = _skipped_entry(entry, path)
        arrays[key] = zeros
    return arrays


def _npz_error(path: Path, got: str) -> ArtifactError:
    return ArtifactError(f"{path.name}: expected an npz archive of numeric arrays (got {got})")


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of the npz archive ``path``, read without pickle (``allow_pickle=False``):
    numpy's errors for an object array or a damaged archive become ArtifactErrors."""
    damaged = (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error)
    try:
        data = np.load(path, allow_pickle=False)
    except damaged as err:
        if "pickled" in str(err):  # numpy's advice (load it with pickle) is not ours to give
            raise _npz_error(path, f"{path}, a pickle, not loaded") from None
        raise _npz_error(path, f"{path}, unreadable: {type(err).__name__}: {err}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):  # a plain .npy file
        raise _npz_error(path, f"{path}, a single .npy array")
    arrays = {}
    with data:
        for key in data.files:
            try:
                arrays[key] = data[key]
            except ValueError as err:
                if "allow_pickle" not in str(err):
                    raise _npz_error(path, f"array {key!r} in {path}, unreadable: {err}") from None
                raise _npz_error(path, f"an object array {key!r} in {path}") from None
            except damaged as err:
                why = f"{type(err).__name__}: {err}"
                raise _npz_error(path, f"array {key!r} in {path}, unreadable: {why}") from None
    return arrays


def _skipped_entry(entry: str, path: Path) -> tuple[str, np.ndarray]:
    """``"key;dtype;shape"`` of ``_skipped`` as (key, its all-zero array)."""
    try:
        key, dtype, shape = entry.split(";")
        dims = tuple(int(s) for s in shape.split(",")) if shape else ()
        return key, np.zeros(dims, dtype=np.dtype(dtype))
    except (ValueError, TypeError) as err:
        raise ArtifactError(
            expected(f"_skipped in {path}", "entries 'key;dtype;shape'", f"{entry} ({err})")
        ) from None


@dataclass
class Run:
    """A finished run folder (:func:`load_run`). ``metrics`` is metrics.json, ``config`` the
    resolved config it ran with; the arrays, the setup and the GP load on first use."""

    path: Path
    metrics: dict
    config: DictConfig
    _arrays: dict[str, np.ndarray] | None = field(default=None, repr=False)
    _setup: object | None = field(default=None, repr=False)
    _specs: dict | None = field(default=None, repr=False)

    @property
    def controllers(self) -> list[str]:
        """The controllers of the study, in the order they ran."""
        return list(self.metrics.get("controllers", {}))

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """rollouts.npz (:func:`load_arrays`); an ArtifactError if the run saved no arrays."""
        if self._arrays is None:
            self._arrays = load_arrays(self.path / "rollouts.npz")
        return self._arrays

    def rollout(self, name: str) -> Rollout:
        """Controller ``name``'s recorded rollout as float64 tensors: ``t (T+1,)``,
        ``x (R, T+1, mn)``, ``u (R, T, m)`` and its per-step records in ``info`` (``h`` is
        h(x) on all T + 1 states)."""
        self._check_name(name)
        prefix = f"{name}/"
        records = {
            k[len(prefix) :]: torch.from_numpy(np.asarray(v))
            for k, v in self.arrays.items()
            if k.startswith(prefix)
        }
        cast = {k: v.double() if v.is_floating_point() else v for k, v in records.items()}
        t = torch.from_numpy(self.arrays["t"]).double()
        x, u = cast.pop("x"), cast.pop("u")
        return Rollout(t, x, u, cast)

    def setup(self):
        """The study's MonteCarloSetup rebuilt from the config, with the saved GP and its error
        bound (the bound is recomputed from the GP and the seed: the same numbers)."""
        if self._setup is None:
            from ptsf_torch.app.compose import build_setup, error_bound
            from ptsf_torch.learning.gp import MultiOutputGP

            setup, specs = build_setup(self.config)
            gp_path = self.path / "gp.pt"
            if any(s.model == "gp" for s in specs.values()):
                setup.gp = MultiOutputGP.load(gp_path, device=setup.x0.device)
                setup.bound = error_bound(self.config, setup.gp)
            self._setup, self._specs = setup, specs
        return self._setup

    def controller(self, name: str):
        """Controller ``name`` as it ran (its spec from the config, the saved GP)."""
        self._check_name(name)
        setup = self.setup()
        return setup.controller(self._specs[name])

    def _check_name(self, name: str) -> None:
        if name not in self.controllers:
            raise ConfigError(expected("name", f"one of {self.controllers}", name))


def load_run(path: str | Path) -> Run:
    """The finished run in folder ``path`` (metrics.json with ``complete: true``)."""
    path = Path(path)
    metrics_path = path / "metrics.json"
    if not metrics_path.is_file():
        raise ArtifactError(
            expected("path", "a run folder with metrics.json", f"{path} (no metrics.json)")
        )
    try:
        metrics = json.loads(metrics_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ArtifactError(
            expected("metrics.json", "valid JSON", f"{metrics_path}: {err}")
        ) from None
    if metrics.get("complete") is not True:
        raise ArtifactError(
            expected("path", "a finished run (metrics.json with complete: true)", str(path))
        )
    return Run(path, metrics, _run_config(path, metrics))


def _run_config(path: Path, metrics: dict) -> DictConfig:
    """The config the run used: Hydra's .hydra/config.yaml, else metrics.json's ``job.config``
    with the keys that do not change results (jobs.NOT_RESULT_KEYS) from the packaged defaults."""
    hydra_file = path / ".hydra" / "config.yaml"
    if hydra_file.is_file():
        return OmegaConf.load(hydra_file)
    config = (metrics.get("job") or {}).get("config")
    if config is None:
        raise ArtifactError(
            expected("path", "a run with its config (job.config or .hydra/config.yaml)", str(path))
        )
    from ptsf_torch.app.config import config_dir
    from ptsf_torch.app.jobs import NOT_RESULT_KEYS

    config = dict(config)  # metrics["job"] stays as saved

    defaults = OmegaConf.load(Path(config_dir()) / "config.yaml")
    for key in NOT_RESULT_KEYS:
        if key not in config and key in defaults:
            config[key] = (
                OmegaConf.to_container(defaults[key])
                if OmegaConf.is_config(defaults[key])
                else defaults[key]
            )
    return OmegaConf.create(config)
