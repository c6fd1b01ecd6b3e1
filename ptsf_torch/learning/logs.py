"""Logged robot trajectories ``(t, q, dq, u)``: the file format, reading, writing, validation.

The contract (docs/logs.md): a ``.npz`` file holds arrays ``t (T,)`` [s], ``q (T, n)`` [rad or
m], ``dq (T, n)`` [rad/s or m/s], ``u (T, n)`` [N m or N] (``u[k]`` is held on
``[t[k], t[k+1])``), optional ``segment (T,)`` (integer trajectory id: the samples of one id are
one continuous recording), optional ``meta`` (0-d string array of JSON) and, in simulated logs
only, ``qdd_true (T, n)`` and ``d_true (T, n)``. A ``.csv`` file has a header row ``t, q_0..,
dq_0.., u_0.., [segment]`` and may hold ``#`` comment lines (units). A path is one file, a
folder (every ``*.npz`` / ``*.csv`` in it, sorted by name) or a list of files.

Every check runs when a log is built (:class:`TrajectoryLog`), so a file is refused before any
filtering or learning; each error names the file and the array, e.g.
``path[run1.npz].q: expected ...``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ptsf_torch.core.exceptions import (
    ArtifactError,
    NonFiniteError,
    ShapeError,
    ValueRangeError,
    expected,
)
from ptsf_torch.core.integrity import file_sha256

__all__ = [
    "TrajectoryLog",
    "read_logs",
    "write_log",
    "LOG_SUFFIXES",
    "MAX_ABS_Q",
    "MAX_ABS_DQ",
    "DQ_RATE_FACTOR",
]

LOG_SUFFIXES = (".npz", ".csv")
#: |q| above this [rad or m] is refused: a joint angle in degrees (or a length in mm) is likelier
#: than a robot turning 16 times round or a prismatic joint 100 m long
MAX_ABS_Q = 100.0
#: |dq| above this [rad/s or m/s] is refused: 1000 rad/s is ~10^4 rpm, no arm joint moves so fast
MAX_ABS_DQ = 1000.0
#: dq must be the time derivative of q to within this factor either way (the least-squares ratio
#: of q's finite differences to dq, per joint): a mix of degrees and radians is a factor 57
DQ_RATE_FACTOR = 10.0
#: a median sample spacing at or above this [s] is refused: it suggests t in milliseconds (and
#: at 1 Hz no acceleration of an arm can be estimated)
MAX_MEDIAN_DT = 1.0

_REQUIRED = ("t", "q", "dq", "u")
_OPTIONAL = ("segment", "meta", "qdd_true", "d_true")


@dataclass
class TrajectoryLog:
    """One log: ``t (T,)``, ``q, dq, u (T, n)``, ``segment (T,)`` (int64; zeros if the file has
    none), ``meta`` (a dict), optional ``qdd_true, d_true (T, n)`` (simulated logs: the true
    acceleration and d, for tests and evaluation; never used for learning), ``source`` (the file
    it came from, None for one built in memory) and ``sha256`` (of that file's bytes).

    Validated on construction: shapes, finite values, integer segment ids each one contiguous
    block, ``t`` strictly increasing within a segment, plausible units (:data:`MAX_ABS_Q`,
    :data:`MAX_ABS_DQ`, :data:`MAX_MEDIAN_DT`) and dq the rate of q (:data:`DQ_RATE_FACTOR`)."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    u: np.ndarray
    segment: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    qdd_true: np.ndarray | None = None
    d_true: np.ndarray | None = None
    source: str | None = None
    sha256: str | None = None

    def __post_init__(self) -> None:
        self.t = self._array("t", self.t, 1)
        for name in ("q", "dq", "u", "qdd_true", "d_true"):
            if getattr(self, name) is not None or name in _REQUIRED:
                setattr(self, name, self._array(name, getattr(self, name), 2))
        self._check_shapes()
        self.segment = self._segment_ids()
        if not isinstance(self.meta, dict):
            raise ShapeError(expected(self._name("meta"), "a dict (JSON object)", self.meta))
        for name in ("t", "q", "dq", "u", "qdd_true", "d_true"):
            if getattr(self, name) is not None:
                self._check_finite(name)
        self._check_time()
        self._check_units()
        self._check_dq_is_the_rate_of_q()

    @property
    def dof(self) -> int:
        return self.q.shape[1]

    @property
    def samples(self) -> int:
        return self.t.shape[0]

    def segments(self) -> list[np.ndarray]:
        """The sample indices of each segment (in order of appearance)."""
        cuts = np.flatnonzero(np.diff(self.segment) != 0) + 1
        return np.split(np.arange(self.samples), cuts)

    def _name(self, array: str) -> str:
        return f"path[{self.source}].{array}" if self.source is not None else array

    def _array(self, name: str, value, ndim: int) -> np.ndarray:
        arr = np.asarray(value)
        if arr.ndim != ndim or arr.dtype.kind not in "iuf":
            form = "a numeric array of shape (T,)" if ndim == 1 else "a numeric array (T, n)"
            got = f"dtype {arr.dtype}, shape {arr.shape}"
            raise ShapeError(expected(self._name(name), form, got))
        return arr.astype(np.float64, copy=False)

    def _check_shapes(self) -> None:
        T, n = self.t.shape[0], self.q.shape[1]
        if n < 1:
            raise ShapeError(expected(self._name("q"), "at least one joint column", self.q.shape))
        for name in ("q", "dq", "u", "qdd_true", "d_true"):
            arr = getattr(self, name)
            if arr is not None and arr.shape != (T, n):
                form = f"shape ({T}, {n}) like t (T,) and q (T, n)"
                raise ShapeError(expected(self._name(name), form, arr.shape))
        if T < 2:
            raise ValueRangeError(expected(self._name("t"), "at least 2 samples", T))

    def _segment_ids(self) -> np.ndarray:
        T = self.t.shape[0]
        if self.segment is None:
            return np.zeros(T, dtype=np.int64)
        seg = np.asarray(self.segment)
        if seg.shape != (T,):
            raise ShapeError(expected(self._name("segment"), f"shape ({T},)", seg.shape))
        if seg.dtype.kind == "f" and np.all(np.isfinite(seg)) and np.all(seg == np.round(seg)):
            seg = seg.astype(np.int64)
        if seg.dtype.kind not in "iu":
            raise ShapeError(expected(self._name("segment"), "integer ids", f"dtype {seg.dtype}"))
        seg = seg.astype(np.int64)
        starts = seg[np.r_[True, np.diff(seg) != 0]]
        if len(np.unique(starts)) != len(starts):
            again = [int(s) for s in np.unique(starts) if np.sum(starts == s) > 1]
            raise ValueRangeError(
                expected(
                    self._name("segment"),
                    "each id in one contiguous block (one id = one continuous recording)",
                    f"id(s) {again[:5]} in several blocks",
                )
            )
        return seg

    def _check_finite(self, name: str) -> None:
        arr = getattr(self, name)
        bad = ~np.isfinite(arr)
        if bad.any():
            index = np.argwhere(bad)[0].tolist()
            where = f"sample {index[0]}" + (f", joint {index[1]}" if len(index) > 1 else "")
            raise NonFiniteError(
                expected(self._name(name), "finite values", f"{arr[tuple(index)]} at {where}")
            )

    def _check_time(self) -> None:
        dt = np.diff(self.t)
        same = np.diff(self.segment) == 0
        bad = np.flatnonzero(same & (dt <= 0))
        if bad.size:
            k = int(bad[0])
            got = f"t[{k}] = {self.t[k]!r}, t[{k + 1}] = {self.t[k + 1]!r}"
            raise ValueRangeError(
                expected(self._name("t"), "strictly increasing times within a segment", got)
            )
        inside = dt[same]
        if inside.size and np.median(inside) >= MAX_MEDIAN_DT:
            got = f"median spacing {np.median(inside):g}"
            raise ValueRangeError(
                expected(
                    self._name("t"),
                    f"seconds with a median sample spacing < {MAX_MEDIAN_DT:g} s (milliseconds?)",
                    got,
                )
            )

    def _check_dq_is_the_rate_of_q(self) -> None:
        _check_rate(self)

    def _check_units(self) -> None:
        for name, limit, unit in (("q", MAX_ABS_Q, "rad or m"), ("dq", MAX_ABS_DQ, "rad/s, m/s")):
            arr = getattr(self, name)
            worst = float(np.abs(arr).max())
            if worst > limit:
                k, j = np.unravel_index(np.abs(arr).argmax(), arr.shape)
                form = (
                    f"|{name}| <= {limit:g} ({unit}; larger values suggest degrees or mm: convert "
                    "to radians / metres)"
                )
                raise ValueRangeError(
                    expected(self._name(name), form, f"{arr[k, j]:g} at sample {k}, joint {j}")
                )


def _rate_ratio(t, q, dq, same) -> np.ndarray:
    """Per joint, the least-squares factor a in ``(q[k+1] - q[k]) / (t[k+1] - t[k]) = a *
    (dq[k] + dq[k+1]) / 2`` over the intervals within a segment (``same``); NaN for a joint
    that does not move (no dq)."""
    fd = (np.diff(q, axis=0) / np.diff(t)[:, None])[same]
    mid = (0.5 * (dq[1:] + dq[:-1]))[same]
    den = np.sum(mid**2, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, np.sum(fd * mid, axis=0) / den, np.nan)


def _check_rate(log: TrajectoryLog) -> None:
    same = np.diff(log.segment) == 0
    if not same.any():
        return
    ratio = _rate_ratio(log.t, log.q, log.dq, same)
    bad = np.flatnonzero(
        np.isfinite(ratio) & ((ratio > DQ_RATE_FACTOR) | (ratio < 1 / DQ_RATE_FACTOR))
    )
    if bad.size:
        j = int(bad[0])
        raise ValueRangeError(
            expected(
                log._name("dq"),
                f"the time derivative of q (finite differences of q / dq within a factor "
                f"{DQ_RATE_FACTOR:g}; 57.3 or 1/57.3: degrees and radians mixed)",
                f"ratio {ratio[j]:.3g} at joint {j}",
            )
        )


def read_logs(
    path: str | Path | Sequence[str | Path], *, dof: int | None = None
) -> list[TrajectoryLog]:
    """The logs at ``path``: one ``.npz`` / ``.csv`` file, a folder (every such file in it,
    sorted by name; at least one) or a list of files. Every file is read and validated, and all
    must have the same number n of joints (``dof`` if given: the robot's), before this returns."""
    files = _log_files(path)
    logs = [_read_one(f) for f in files]
    want = dof if dof is not None else logs[0].dof
    for log in logs:
        if log.dof != want:
            what = "the robot's dof" if dof is not None else f"that of {files[0].name}"
            raise ShapeError(expected(log._name("q"), f"{want} joint columns ({what})", log.dof))
    return logs


def write_log(path: str | Path, log: TrajectoryLog) -> Path:
    """Write ``log`` to ``path`` (the folder must exist) and return it. ``.npz``: every array
    and ``meta``, read back by read_logs array for array. ``.csv``: a units comment line, the
    header and ``t, q, dq, u, segment`` with 17 significant digits (exact float64 round trip);
    the CSV format has no ``meta``, ``qdd_true`` or ``d_true``, which are not written."""
    path = Path(path)
    if path.suffix == ".npz":
        arrays = {"t": log.t, "q": log.q, "dq": log.dq, "u": log.u, "segment": log.segment}
        arrays["meta"] = np.array(json.dumps(log.meta))
        for name in ("qdd_true", "d_true"):
            if getattr(log, name) is not None:
                arrays[name] = getattr(log, name)
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
        return path
    if path.suffix == ".csv":
        n = log.dof
        header = ["t", *(f"{b}_{j}" for b in ("q", "dq", "u") for j in range(n)), "segment"]
        rows = np.column_stack([log.t, log.q, log.dq, log.u, log.segment.astype(np.float64)])
        units = "# units: t [s], q [rad or m], dq [rad/s or m/s], u [N m or N], segment [id]"
        text = "\n".join(",".join(f"{v:.17g}" for v in row) for row in rows)
        path.write_text(f"{units}\n{','.join(header)}\n{text}\n")
        return path
    raise ArtifactError(expected("path", "a file name ending in .npz or .csv", str(path)))


def _log_files(path) -> list[Path]:
    if isinstance(path, (list, tuple)):
        if not path:
            raise ArtifactError(expected("path", "a non-empty list of log files", path))
        files = [Path(p) for p in path]
    else:
        p = Path(path)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix in LOG_SUFFIXES and f.is_file())
            if not files:
                raise ArtifactError(
                    expected("path", f"a folder holding {' or '.join(LOG_SUFFIXES)} files", str(p))
                )
        else:
            files = [p]
    for f in files:
        if not f.is_file():
            raise ArtifactError(expected("path", "an existing log file or folder", str(f)))
        if f.suffix not in LOG_SUFFIXES:
            raise ArtifactError(
                expected("path", f"a file ending in {' or '.join(LOG_SUFFIXES)}", str(f))
            )
    return files


def _read_one(file: Path) -> TrajectoryLog:
    arrays = _read_npz(file) if file.suffix == ".npz" else _read_csv(file)
    meta = arrays.pop("meta", None)
    return TrajectoryLog(
        **arrays, meta=_parse_meta(file, meta), source=str(file), sha256=file_sha256(file)
    )


def _read_npz(file: Path) -> dict:
    name = f"path[{file}]"
    try:
        with np.load(file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as err:  # noqa: BLE001 - any failure: not a readable npz archive
        raise ArtifactError(expected(name, "a readable .npz archive", str(err)[:120])) from None
    missing = [k for k in _REQUIRED if k not in arrays]
    unknown = sorted(set(arrays) - set(_REQUIRED) - set(_OPTIONAL))
    if missing or unknown:
        form = f"arrays {list(_REQUIRED)} and optionally {list(_OPTIONAL)}"
        raise ArtifactError(
            expected(name, form, f"missing {missing}, unknown {unknown}, has {sorted(arrays)}")
        )
    return arrays


def _read_csv(file: Path) -> dict:
    name = f"path[{file}]"
    lines = [ln for ln in file.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    if len(lines) < 2:
        raise ArtifactError(expected(name, "a header row and data rows", f"{len(lines)} line(s)"))
    header = [h.strip() for h in lines[0].split(",")]
    n = sum(1 for h in header if h.startswith("q_"))
    want = ["t", *(f"{b}_{j}" for b in ("q", "dq", "u") for j in range(n))]
    extra = [h for h in header if h not in want]
    if (
        n < 1
        or sorted(set(header) - {"segment"}) != sorted(want)
        or len(header) != len(set(header))
    ):
        form = "columns t, q_0..q_{n-1}, dq_0..dq_{n-1}, u_0..u_{n-1} and optionally segment"
        raise ArtifactError(expected(name, form, f"header {header} (unexpected {extra})"))
    try:
        data = np.loadtxt(lines[1:], delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as err:
        raise ArtifactError(expected(name, "numbers in every data row", str(err)[:120])) from None
    if data.shape[1] != len(header):
        raise ArtifactError(expected(name, f"{len(header)} values per row", data.shape[1]))
    col = {h: data[:, i] for i, h in enumerate(header)}
    out = {"t": col["t"]}
    for b in ("q", "dq", "u"):
        out[b] = np.stack([col[f"{b}_{j}"] for j in range(n)], axis=1)
    if "segment" in col:
        out["segment"] = col["segment"]
    return out


def _parse_meta(file: Path, meta) -> dict:
    if meta is None:
        return {}
    try:
        value = json.loads(str(np.asarray(meta).item()))
    except (ValueError, TypeError) as err:
        got = str(err)[:80]
        raise ArtifactError(
            expected(f"path[{file}].meta", "a 0-d string array of JSON", got)
        ) from None
    if not isinstance(value, dict):
        raise ArtifactError(expected(f"path[{file}].meta", "a JSON object", value))
    return value
