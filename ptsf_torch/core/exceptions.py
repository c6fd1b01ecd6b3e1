"""Typed errors of ptsf_torch.

Every error raised at a public entry point comes from here and is phrased
``"<parameter>: expected <form> (got <value>)"`` so that a user can see which input to fix.
"""

from __future__ import annotations

__all__ = [
    "PTSFError",
    "ConfigError",
    "ShapeError",
    "ValueRangeError",
    "NonFiniteError",
    "SimulationError",
    "ArtifactError",
    "WorkerError",
    "expected",
]


class PTSFError(Exception):
    """Base class of all ptsf_torch errors."""


class ConfigError(PTSFError, ValueError):
    """A configuration key has an unknown name, a wrong type or an invalid value."""


class ShapeError(PTSFError, ValueError):
    """A tensor argument has the wrong shape."""


class ValueRangeError(PTSFError, ValueError):
    """A numeric argument lies outside its valid range."""


class NonFiniteError(PTSFError, ValueError):
    """An input contains NaN or inf."""


class SimulationError(PTSFError, RuntimeError):
    """A rollout produced a non-finite quantity; the message names run, time and quantity."""


class ArtifactError(PTSFError, ValueError):
    """A saved file (GP checkpoint, GP cache entry, fine-tuning result) cannot be used: missing,
    not a torch zip archive, truncated, corrupted (CRC or integrity hash mismatch), unsafe to
    unpickle, or without the expected content. The message names the file and the reason in
    one line (ptsf_torch.core.integrity)."""


class WorkerError(PTSFError, RuntimeError):
    """A worker process (core.parallel) died while its results were awaited: killed by a signal
    (the out-of-memory killer's SIGKILL) or exited; the message names the item it was running,
    its pid and its exit code or signal."""


def expected(name: str, form: str, got: object) -> str:
    """Format the standard message ``"name: expected form (got got)"``."""
    return f"{name}: expected {form} (got {got!r})"
