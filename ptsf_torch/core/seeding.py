"""Seeded generators: one independent stream per purpose (offsets, x0, data noise, ...)."""

from __future__ import annotations

import torch

__all__ = ["seeded"]


def seeded(seed: int, stream: int) -> torch.Generator:
    """Independent generator per purpose (offsets, x0, data noise, ...) derived from the seed:
    ``seed * 1_000_003 + stream`` where torch's generators accept it (every seed up to ~9e12,
    so earlier results are unchanged), else that number modulo 2^64 (any int up to 2^63 - 1)."""
    value = int(seed) * 1_000_003 + stream
    if not -(2**63) <= value < 2**64:
        value %= 2**64
    return torch.Generator().manual_seed(value)
