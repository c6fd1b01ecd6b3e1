"""A cache of trained GPs (config ``gp.cache_dir``; off by default), so that a repeated run on
the same data and hyperparameter configuration skips the marginal-likelihood fit.

**Key.** SHA-256 of the training data (inputs, targets, noise std and box: their dtype, shape and
bytes, so the data seed, ``runs``, ``num_points``, sampling, noise and the per-run d all enter)
and of a JSON description of everything else the trained model depends on (the kernel config,
the ``gp`` config without ``cache_dir``, the device, and the versions of ptsf_torch, torch and
gpytorch). Any change gives another key, i.e. a miss; nothing is ever invalidated in place.

**Files.** ``<cache_dir>/<key>.pt``: ``MultiOutputGP.state()`` plus ``cache_key`` and
``fit_losses``, written atomically (``io.atomic_torch_save``: a crash never leaves a truncated
entry). Loading uses ``torch.load(weights_only=True)`` and :meth:`MultiOutputGP.load` (also
``weights_only``), so a cache file can never execute code. A file that cannot be read, belongs
to another key or holds other training data is ignored with a warning and the GP retrained (and
the entry rewritten); the cache never makes a run fail, and an unwritable cache directory only
warns.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import torch

from .data import TrainingData
from .gp import MultiOutputGP

__all__ = ["gp_cache_key", "cache_path", "load_cached_gp", "save_cached_gp"]

log = logging.getLogger("ptsf_torch")

CACHE_FORMAT = "ptsf_torch.gp-cache/1"
_DATA_FIELDS = ("inputs", "targets", "noise_std", "box")


def gp_cache_key(data: TrainingData, config: dict) -> str:
    """Hex key of ``data`` and the JSON-serialisable ``config`` (see the module docstring)."""
    import gpytorch

    from .. import __version__

    h = hashlib.sha256()
    meta = {
        "format": CACHE_FORMAT,
        "config": config,
        "versions": {
            "ptsf_torch": __version__,
            "torch": torch.__version__,
            "gpytorch": gpytorch.__version__,
        },
    }
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for name in _DATA_FIELDS:
        t = getattr(data, name).detach().cpu().contiguous()
        h.update(f"|{name}:{t.dtype}:{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:40]


def cache_path(cache_dir: str | Path, key: str) -> Path:
    return Path(cache_dir).expanduser() / f"{key}.pt"


def load_cached_gp(
    cache_dir: str | Path, key: str, data: TrainingData, device: str | torch.device = "cpu"
) -> tuple[MultiOutputGP, list[float]] | None:
    """The cached model of ``key`` and its fit losses, or None (a miss, or an unusable file:
    then a warning says why)."""
    path = cache_path(cache_dir, key)
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("cache_key") != key:
            raise ValueError("not a cache entry of this key")
        losses = [float(v) for v in state.get("fit_losses", [])]
        del state
        gp = MultiOutputGP.load(path, device=device)
        for name in _DATA_FIELDS:
            a, b = getattr(gp.data, name), getattr(data, name)
            if a.shape != b.shape or a.dtype != b.dtype or not torch.equal(a, b.to(a.device)):
                raise ValueError(f"its training data ({name}) differ from this run's")
    except Exception as err:  # noqa: BLE001 - a bad cache entry must never fail the run
        warnings.warn(
            f"GP cache: ignoring {path} ({type(err).__name__}: {err}); retraining",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    log.info("GP cache hit: %s", path)
    return gp, losses


def save_cached_gp(
    cache_dir: str | Path, key: str, gp: MultiOutputGP, losses: list[float]
) -> Path | None:
    """Write the entry atomically; returns its path (None, with a warning, if it could not be
    written)."""
    from ..io import atomic_torch_save

    path = cache_path(cache_dir, key)
    state = gp.state()
    state["cache_key"] = key
    state["fit_losses"] = [float(v) for v in losses]
    try:
        atomic_torch_save(state, path)
    except OSError as err:
        warnings.warn(f"GP cache: could not write {path} ({err})", RuntimeWarning, stacklevel=2)
        return None
    log.info("GP cache: stored %s", path)
    return path
