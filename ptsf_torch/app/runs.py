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

A run folder is data, never code, and :func:`load_run` trusts none of it blindly:

- **The config** is the one metrics.json records (``job.config``, the resolved config of the
  job; the keys that do not change results, jobs.NOT_RESULT_KEYS, from the packaged defaults);
  a folder without it (not written by ``ptsf_torch.train``) is refused.
  Hydra's ``.hydra/config.yaml``, where present, must agree with it key for key (resolved, the
  same keys left out): a disagreement means the file was edited after the run, or a second
  sweep into the same folder rewrote it, so the folder is refused (ArtifactError naming the
  differing keys) rather than crediting the results to the wrong settings.
- **Every ``_target_``** of that config is checked against the allow-list of
  :mod:`ptsf_torch.app.targets` (ptsf_torch's own classes and functions, and those registered
  with :func:`allow_target`) before anything is imported or built.
- **gp.pt** must have the SHA-256 that metrics.json records under ``artifacts`` (checked before
  the file is unpickled, with ``weights_only=True``, and its seal verified), and the loaded
  GP's training data the recorded ``artifacts.training_data`` hash: a gp.pt copied from another
  run, or edited and resealed, is refused. A folder written before ptsf_torch recorded these
  hashes (no ``artifacts`` key) loads with an :class:`UnverifiedRunWarning`.

npz arrays load with ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ptsf_torch.app.targets import allow_target, check_targets
from ptsf_torch.core.exceptions import ArtifactError, ConfigError, expected
from ptsf_torch.sim.rollout import Rollout

__all__ = ["Run", "UnverifiedRunWarning", "allow_target", "load_arrays", "load_run"]


class UnverifiedRunWarning(UserWarning):
    """A run folder without the artifact hashes in metrics.json (written before ptsf_torch
    recorded them): its gp.pt was loaded without checking that it belongs to the run."""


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
        bound (the bound is recomputed from the GP and the seed: the same numbers). The
        config's targets are checked again (``config`` is a public field) and gp.pt against
        its recorded hash before it is read."""
        if self._setup is None:
            from ptsf_torch.app.compose import build_setup, saved_gp_bound
            from ptsf_torch.learning.gp import MultiOutputGP

            check_targets(self.config, source=f"run folder {self.path}")
            setup, specs = build_setup(self.config)
            gp_path = self.path / "gp.pt"
            if any(s.model == "gp" for s in specs.values()):
                _check_gp_file(gp_path, self.metrics)
                setup.gp = MultiOutputGP.load(gp_path, device=setup.x0.device)
                _check_training_data(gp_path, setup.gp, self.metrics)
                setup.bound = saved_gp_bound(self.config, setup, setup.gp)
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
    """The finished run in folder ``path`` (metrics.json with ``complete: true``), checked as
    the module docstring says before anything is built: the config from ``job.config``, which
    ``.hydra/config.yaml`` (if present) must match, only allowed ``_target_`` in it, and gp.pt
    with its recorded SHA-256 (no ``artifacts`` record: an :class:`UnverifiedRunWarning`).

    Raises:
        ArtifactError: no or unfinished metrics.json, no ``job.config``, a ``.hydra/config.yaml``
            that disagrees with it (naming the keys), or a gp.pt with another hash.
        TargetNotAllowed: a ``_target_`` outside the allow-list (its config path and target).
    """
    path = Path(path)
    metrics = _read_metrics(path)
    config = _run_config(path, metrics)
    _check_hydra_record(path, metrics)
    check_targets(config, source=f"run folder {path}")
    if (path / "gp.pt").is_file():
        if "artifacts" not in metrics:
            warnings.warn(
                f"{path}/metrics.json records no artifact hashes (a run folder written before "
                "ptsf_torch recorded them): its gp.pt loads without a check that it belongs "
                "to this run",
                UnverifiedRunWarning,
                stacklevel=2,
            )
        _check_gp_file(path / "gp.pt", metrics)
    return Run(path, metrics, config)


def _read_metrics(path: Path) -> dict:
    """metrics.json of a finished run (``complete: true``)."""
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
    if not isinstance(metrics, dict) or metrics.get("complete") is not True:
        raise ArtifactError(
            expected("path", "a finished run (metrics.json with complete: true)", str(path))
        )
    return metrics


def _recorded_config(path: Path, metrics: dict) -> dict:
    """metrics.json's ``job.config`` (a dict), or an ArtifactError."""
    job = metrics.get("job")
    config = job.get("config") if isinstance(job, dict) else None
    if not isinstance(config, dict):
        raise ArtifactError(
            expected(
                "path",
                "a run recorded by ptsf_torch.train (metrics.json with job.config)",
                f"{path} (no job.config)",
            )
        )
    return config


def _run_config(path: Path, metrics: dict) -> DictConfig:
    """The config the run used: metrics.json's ``job.config`` with the keys that do not change
    results (jobs.NOT_RESULT_KEYS) from the packaged defaults."""
    from ptsf_torch.app.config import config_dir
    from ptsf_torch.app.jobs import NOT_RESULT_KEYS

    config = dict(_recorded_config(path, metrics))  # metrics["job"] stays as saved
    check_targets(config, source=f"run folder {path} (metrics.json job.config)")
    defaults = OmegaConf.load(Path(config_dir()) / "config.yaml")
    for key in NOT_RESULT_KEYS:
        if key not in config and key in defaults:
            config[key] = (
                OmegaConf.to_container(defaults[key])
                if OmegaConf.is_config(defaults[key])
                else defaults[key]
            )
    return OmegaConf.create(config)


def _check_hydra_record(path: Path, metrics: dict) -> None:
    """Refuse a ``.hydra/config.yaml`` that disagrees with ``job.config`` (compared as
    jobs.job_record normalises a config: resolved, JSON values, NOT_RESULT_KEYS left out)."""
    from omegaconf.errors import OmegaConfBaseException

    from ptsf_torch.app.jobs import NOT_RESULT_KEYS

    hydra_file = path / ".hydra" / "config.yaml"
    if not hydra_file.is_file():
        return
    try:
        saved = OmegaConf.to_container(OmegaConf.load(hydra_file), resolve=True)
    except (OSError, ValueError, OmegaConfBaseException) as err:
        raise ArtifactError(
            expected(".hydra/config.yaml", "a readable, resolvable YAML config", f"{err}")
        ) from None
    if not isinstance(saved, dict):
        raise ArtifactError(expected(".hydra/config.yaml", "a mapping", type(saved).__name__))
    for key in NOT_RESULT_KEYS:
        saved.pop(key, None)
    saved = json.loads(json.dumps(saved))
    differing = _differences(saved, _recorded_config(path, metrics))
    if differing:
        shown = ", ".join(differing[:10]) + (
            f" (+{len(differing) - 10} more)" * (len(differing) > 10)
        )
        raise ArtifactError(
            f"run folder {path}: .hydra/config.yaml disagrees with the config metrics.json "
            f"records (job.config) at {shown}: the file was edited after the run or another "
            "run or sweep into the same folder rewrote it, so it is unknown which settings "
            "gave these results; refused"
        )


def _differences(a: object, b: object, where: str = "") -> list[str]:
    """Dotted paths at which two JSON-like trees differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            sub = f"{where}.{key}" if where else str(key)
            if key not in a or key not in b:
                out.append(sub)
            else:
                out.extend(_differences(a[key], b[key], sub))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            p for i, (x, y) in enumerate(zip(a, b)) for p in _differences(x, y, f"{where}[{i}]")
        ]
    return [] if a == b and type(a) is type(b) else [where or "<root>"]


def _recorded_hash(metrics: dict, name: str) -> str | None:
    """metrics.json ``artifacts.<name>.sha256``; None if the run recorded no artifacts (a
    folder written before ptsf_torch recorded them: load_run warns once)."""
    artifacts = metrics.get("artifacts")
    if artifacts is None:
        return None
    digest = (artifacts.get(name) or {}).get("sha256") if isinstance(artifacts, dict) else None
    if not (isinstance(digest, str) and len(digest) == 64):
        raise ArtifactError(
            expected(f"metrics.json artifacts.{name}.sha256", "64 hex digits", digest)
        )
    return digest


def _check_gp_file(gp_path: Path, metrics: dict) -> None:
    """Refuse a gp.pt whose bytes do not have the recorded SHA-256 (before it is unpickled)."""
    from ptsf_torch.core.integrity import artifact_error, file_sha256

    recorded = _recorded_hash(metrics, "gp.pt")
    if recorded is None or not gp_path.is_file():
        return  # a missing file: MultiOutputGP.load names it
    actual = file_sha256(gp_path)
    if actual != recorded:
        raise artifact_error(
            gp_path,
            f"not the GP of this run: its sha256 is {actual}, metrics.json records {recorded} "
            "(copied from another run or modified after it was written)",
            what="GP checkpoint",
        )


def _check_training_data(gp_path: Path, gp, metrics: dict) -> None:
    """Refuse a loaded GP whose training data do not have the recorded SHA-256."""
    from ptsf_torch.core.integrity import artifact_error

    recorded = _recorded_hash(metrics, "training_data")
    actual = gp.data.sha256()
    if recorded is not None and actual != recorded:
        raise artifact_error(
            gp_path,
            f"its training data hash to sha256 {actual}, metrics.json records {recorded} "
            "(not the data of this run)",
            what="GP checkpoint",
        )
