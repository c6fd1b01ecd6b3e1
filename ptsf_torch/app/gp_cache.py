"""A cache of trained GPs (config ``gp.cache_dir``; off by default), so that a repeated run on
the same data and hyperparameter configuration skips the marginal-likelihood fit.

**Key.** SHA-256 of the training data (inputs, targets, noise std and box: their dtype, shape and
bytes, so the data seed, ``runs``, ``num_points``, sampling, noise and the per-run d all enter)
and of a JSON description of everything else the trained model depends on: the kernel config,
the ``gp`` config without ``cache_dir``, the device, and the code that trains it (:func:`key_provenance`:
the version of ptsf_torch, ``jobs.code_hash()`` and the versions of torch, gpytorch and
linear_operator). Any change gives another key, i.e. a miss; nothing is ever invalidated in place.

The code hash is the one of the whole package (every ``.py`` file and packaged config, the hash
``skip_finished`` compares), not of the modules that train the GP: those are learning/, parts of
core/ and app/ (compose's fit, this key, the config schema) and change with their imports, so a
hand-kept list could miss one and reuse a stale model, while a superfluous module only costs one
retraining after an edit. The hash is computed once per process (it is the run's provenance too).

**Files.** ``<cache_dir>/<key>.pt``: ``MultiOutputGP.state()`` plus ``cache_key`` and
``fit_losses``, sealed with an integrity hash (ptsf_torch.core.integrity) and written atomically
(``io.atomic_torch_save``: a crash never leaves a truncated entry). Loading reads the file once
through ``integrity.load_state`` (zip CRCs, ``torch.load(weights_only=True)``, SHA-256 of the
whole content), so a cache file can never execute code and a flipped bit is never used.

**Never fails a run.** An entry that cannot be read, is corrupted (CRC or hash mismatch), has no
hash (written before entries were sealed), belongs to another key, holds other training data or
does not rebuild a model is ignored with a warning and the GP retrained (and the entry
rewritten). So is an entry that loads but whose model is unusable: a quick probe of the
posterior at a few training inputs (the Cholesky / Kronecker factorisation the run will use,
kept for it) must succeed and be finite. An unwritable cache directory only warns.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import torch

from ptsf_torch.app import jobs
from ptsf_torch.core.exceptions import NonFiniteError, expected
from ptsf_torch.core.integrity import load_state, seal
from ptsf_torch.learning.data import TrainingData
from ptsf_torch.learning.gp import MultiOutputGP

__all__ = ["gp_cache_key", "key_provenance", "cache_path", "load_cached_gp", "save_cached_gp"]

log = logging.getLogger("ptsf_torch")

CACHE_FORMAT = "ptsf_torch.gp-cache/1"
_DATA_FIELDS = ("inputs", "targets", "noise_std", "box")
#: training inputs at which a loaded entry's posterior is probed
_PROBE_POINTS = 4


def key_provenance() -> dict[str, str]:
    """What besides data and config decides the trained GP: the package version, the hash of its
    code (``jobs.code_hash``: the whole package) and the versions of torch, gpytorch and
    linear_operator (the numerics of the fit)."""
    import gpytorch
    import linear_operator

    from ptsf_torch._version import __version__

    return {
        "ptsf_torch": __version__,
        "code_hash": jobs.code_hash(),
        "torch": str(torch.__version__),
        "gpytorch": gpytorch.__version__,
        "linear_operator": linear_operator.__version__,
    }


def gp_cache_key(data: TrainingData, config: dict) -> str:
    """Hex key of ``data``, the JSON-serialisable ``config`` and :func:`key_provenance` (see the
    module docstring)."""
    h = hashlib.sha256()
    meta = {"format": CACHE_FORMAT, "config": config, "versions": key_provenance()}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for name in _DATA_FIELDS:
        t = getattr(data, name).detach().cpu().contiguous()
        h.update(f"|{name}:{t.dtype}:{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:40]


def cache_path(cache_dir: str | Path, key: str) -> Path:
    return Path(cache_dir).expanduser() / f"{key}.pt"


def _probe(gp: MultiOutputGP) -> None:
    """Raise unless the posterior at a few training inputs is computable and finite (builds the
    factorisation the run uses; it stays cached in ``gp``)."""
    x = gp.data.inputs[:, :_PROBE_POINTS]
    with torch.no_grad():
        mean, var = gp.posterior(x)
    for name, value in (("mean", mean), ("variance", var)):
        if not bool(torch.isfinite(value).all()):
            raise NonFiniteError(
                expected(f"posterior {name} at training inputs", "finite values", value.tolist())
            )


def load_cached_gp(
    cache_dir: str | Path, key: str, data: TrainingData, device: str | torch.device = "cpu"
) -> tuple[MultiOutputGP, list[float]] | None:
    """The cached model of ``key`` and its fit losses, or None (a miss, or an unusable entry:
    then a warning says why). Never raises for a bad entry (see the module docstring)."""
    path = cache_path(cache_dir, key)
    try:
        if not path.is_file():
            return None
        state = load_state(path, what="GP cache entry", allow_unsealed=False)
        if state.get("cache_key") != key:
            raise ValueError(expected("cache_key", key, state.get("cache_key")))
        losses = [float(v) for v in state.get("fit_losses", [])]
        gp = MultiOutputGP._from_state(state, path=path, device=device, what="GP cache entry")
        del state
        for name in _DATA_FIELDS:
            a, b = getattr(gp.data, name), getattr(data, name)
            if a.shape != b.shape or a.dtype != b.dtype or not torch.equal(a, b.to(a.device)):
                raise ValueError(f"its training data ({name}) differ from this run's")
        _probe(gp)
    except Exception as err:  # noqa: BLE001 - a bad cache entry must never fail the run
        reason = " ".join(str(err).split())
        warnings.warn(
            f"GP cache: ignoring {path} ({type(err).__name__}: {reason}); retraining",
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
    from ptsf_torch.core.io import atomic_torch_save

    path = cache_path(cache_dir, key)
    try:
        state = gp.state()
        state["cache_key"] = key
        state["fit_losses"] = [float(v) for v in losses]
        atomic_torch_save(seal(state), path)
    except Exception as err:  # noqa: BLE001 - the cache never fails a run
        warnings.warn(
            f"GP cache: could not write {path} ({type(err).__name__}: {err})",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    log.info("GP cache: stored %s", path)
    return path
