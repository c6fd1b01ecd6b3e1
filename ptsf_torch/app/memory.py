"""Memory estimate of a Monte Carlo study, checked before any allocation.

A config such as ``sim.horizon=1e6``, ``bound.test_points=1e8`` or ``data.num_points=1e5`` with
uniform sampling would otherwise end in a raw allocator error (or a swapping machine) after minutes of
work. :func:`estimate_study_bytes` gives the dominant allocations from the sizes alone, and
:func:`check_fits` refuses a study whose estimate exceeds the machine's memory, naming the
config keys of the largest term.

The per-term formulas are rough upper estimates of the tensors that exist at the same time (368
bytes per run-step and controller for the two-link arm's records), meant to refuse absurd sizes
before any allocation, not exact accounting.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = ["StudySize", "estimate_study_bytes", "check_fits", "physical_memory_bytes"]

#: bytes of one float64 number
_F64 = 8
#: refuse a study whose estimate exceeds this fraction of physical memory
MEMORY_FRACTION = 0.9


@dataclass(frozen=True, kw_only=True)
class StudySize:
    """The sizes that decide a study's memory (all plain integers).

    runs: Monte Carlo runs R; batch: runs simulated together (``sim.batch_size`` or R);
    steps: integration steps; controllers: simulated controllers; order n, dof m, barrier rows
    d_h, GP input dim d_in; points N per run, dense (not a Kronecker grid); test_points and
    check_points (uniform check grid size) per run."""

    runs: int
    batch: int
    steps: int
    controllers: int
    order: int
    dof: int
    rows: int
    gp: bool
    d_in: int
    points: int
    dense: bool
    test_points: int
    check_points: int
    #: inducing points M of a sparse GP (gp.model=sgpr), None for the exact GP
    inducing: int | None = None


def estimate_study_bytes(size: StudySize) -> dict[str, tuple[int, str]]:
    """Term name -> (bytes, the config keys that set it)."""
    s = size
    per_step = s.order * s.dof + s.dof + 6 * s.rows + 4 * s.dof + 8  # state, u, info records
    out = {
        "rollout records": (
            s.controllers * s.batch * (s.steps + 1) * per_step * _F64,
            "runs (or sim.batch_size) x sim.horizon / sim.dt",
        )
    }
    if not s.gp:
        return out
    data = s.runs * s.points * (s.d_in + s.dof) * _F64
    if s.inducing is not None:  # sparse: M x M factors per run and output, blocked K_ZX
        M = min(s.inducing, s.points)
        out["GP inducing factors"] = (
            data + 6 * s.runs * s.dof * M * M * _F64 + 4 * 2**24 * _F64,
            "runs x gp.inducing_points^2",
        )
        cross = s.runs * s.dof * s.test_points * M * _F64
    elif s.dense:  # per run and output: the N x N covariance and its Cholesky factor
        out["GP covariance"] = (
            data + 2 * s.runs * s.dof * s.points**2 * _F64,
            "runs x data.num_points^2 (data.sampling=uniform)",
        )
        cross = s.runs * s.dof * s.test_points * s.points * _F64
    else:  # Kronecker grid: factors per dimension, the data and their solves
        out["GP data"] = (4 * data, "runs x data.num_points")
        cross = s.runs * s.dof * s.test_points * 8 * _F64
    out["GP test points"] = (cross, "runs x bound.test_points")
    out["uniform bound check"] = (  # chunked over points; float32 ratio maps of a few runs
        min(s.runs, 8) * s.check_points * 4,
        "bound.check_resolution^d_in (or bound.check_points)",
    )
    return out


def physical_memory_bytes() -> int | None:
    """Total physical memory (None where the platform does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits(size: StudySize, *, limit: int | None = None) -> dict[str, int]:
    """Raise ConfigError naming the largest term's keys if the estimate exceeds ``limit``
    (default: MEMORY_FRACTION of physical memory); returns the estimate per term [bytes]."""
    terms = estimate_study_bytes(size)
    total = sum(b for b, _ in terms.values())
    limit = limit if limit is not None else physical_memory_bytes()
    if limit is not None and total > MEMORY_FRACTION * limit:
        name, (nbytes, keys) = max(terms.items(), key=lambda kv: kv[1][0])
        hint = "; set sim.batch_size" if name == "rollout records" and size.batch > 1 else ""
        raise ConfigError(
            expected(
                keys,
                f"a study that fits in memory (estimated {total / 2**30:.1f} GiB, "
                f"{name} {nbytes / 2**30:.1f} GiB; this machine has {limit / 2**30:.1f} GiB{hint})",
                _sizes_text(size),
            )
        )
    return {name: b for name, (b, _) in terms.items()}


def _sizes_text(s: StudySize) -> str:
    return (
        f"runs={s.runs}, batch={s.batch}, steps={s.steps}, controllers={s.controllers}, "
        f"GP points={s.points}, test_points={s.test_points}, check points={s.check_points}"
    )
