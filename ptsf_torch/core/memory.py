"""Peak resident memory of this process (one helper for train, the study's batch log and bench)."""

from __future__ import annotations

import math

__all__ = ["peak_rss_gib"]


def peak_rss_gib() -> float:
    """Peak resident set size of this process so far [GiB]; NaN where the platform does not
    report it (``resource`` is POSIX-only; Linux reports ``ru_maxrss`` in KiB)."""
    try:
        import resource
    except ImportError:  # Windows
        return math.nan
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
