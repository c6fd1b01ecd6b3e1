"""Atomic file writes: a temporary file in the target folder, then ``os.replace``, so an
interrupted run never leaves a truncated ``metrics.json`` or checkpoint behind.

The file gets the mode an ordinary ``open(path, "w")`` would give (0666 minus the umask, 0644
typically): ``tempfile.mkstemp`` creates 0600, which hid metrics.json, rollouts.npz and gp.pt
from collaborators on shared storage while the figures were readable."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_torch_save", "atomic_savez"]


def _umask() -> int:
    """The process umask, read without changing it where Linux says it (``/proc``); elsewhere
    set and restored at once (os.umask is the only portable reader)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _atomic(path: str | Path, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return _atomic(path, lambda fh: fh.write(data))


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    return _atomic(path, lambda fh: torch.save(obj, fh))


def atomic_savez(path: str | Path, **arrays: np.ndarray) -> Path:
    return _atomic(path, lambda fh: np.savez_compressed(fh, **arrays))
