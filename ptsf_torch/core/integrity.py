"""Integrity of saved files (GP checkpoints, GP cache entries, fine-tuning results).

**Why.** ``torch.load(weights_only=True)`` never executes code, but it does not check the bytes it
reads: torch's zip reader ignores the members' CRC-32, so one flipped bit in a lengthscale was
loaded as 0.4914 instead of 0.4883 (a "GP cache hit" with another model), a higher bit made the run
die in Cholesky, and 200 flipped bytes gave training inputs off by up to 20.5 without any error.
Its failures were also raw ``OSError`` / ``KeyError`` / ``UnpicklingError`` (the last one advising
a retry with ``weights_only=False``, i.e. running the file's code).

**What.** :func:`seal` adds ``"sha256"``, a SHA-256 of the whole nested state (every key, every
tensor's dtype, shape and raw bytes, every number and string, hence the ``"format"`` version
too, under the scheme tag :data:`HASH_SCHEME`); :func:`verify` recomputes it. :func:`load_state`
reads a file once and checks, in this order: a regular non-empty file, a zip archive whose every
member matches its CRC-32 (``zipfile.ZipFile.testzip``), a safe ``torch.load``
(``map_location="cpu", weights_only=True``), a dict, the format, the integrity hash, the required
keys. Every failure is one :class:`~ptsf_torch.core.exceptions.ArtifactError` whose one-line message
names the file and the reason and never suggests an unsafe load. Files written before the hash
existed (no ``"sha256"`` key) still load, with a :class:`UnsealedFileWarning`, unless the caller
refuses them (the GP cache does: it retrains and rewrites the entry).
"""

from __future__ import annotations

import hashlib
import hmac
import io
import pickle
import re
import struct
import warnings
import zipfile
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

import torch

from ptsf_torch.core.exceptions import ArtifactError, expected

__all__ = [
    "HASH_KEY",
    "HASH_SCHEME",
    "UnsealedFileWarning",
    "artifact_error",
    "content_hash",
    "file_sha256",
    "load_state",
    "seal",
    "verify",
]

#: key of the hash in a sealed state
HASH_KEY = "sha256"
#: version of the byte encoding below; it is hashed first, so a change gives other hashes
HASH_SCHEME = "ptsf_torch.core.integrity/1"


class UnsealedFileWarning(UserWarning):
    """A file without an integrity hash (written before ptsf_torch sealed its files) was loaded
    unchecked."""


def artifact_error(path: str | Path, reason: str, *, what: str = "file") -> ArtifactError:
    """``ArtifactError("<what> <path>: <reason>")`` on one line."""
    text = " ".join(f"{what} {path}: {reason}".split())
    return ArtifactError(text)


# ------------------------------------------------------------------------------------ hashing
def _feed(h: Any, value: Any, where: str) -> None:
    """Feed ``value`` to ``h`` in an unambiguous encoding: a type tag, then a length or a
    fixed-size field, then the content (so no two different states share a byte stream)."""
    if value is None:
        h.update(b"N")
    elif isinstance(value, bool):  # before int: bool is an int
        h.update(b"b1" if value else b"b0")
    elif isinstance(value, int):
        text = str(value).encode()
        h.update(b"i%d:" % len(text) + text)
    elif isinstance(value, float):
        h.update(b"f" + struct.pack("<d", value))  # the exact bits (NaN, -0.0 included)
    elif isinstance(value, str):
        text = value.encode("utf-8", "surrogatepass")
        h.update(b"s%d:" % len(text) + text)
    elif isinstance(value, bytes):
        h.update(b"B%d:" % len(value) + value)
    elif isinstance(value, torch.Tensor):
        if value.layout != torch.strided or value.is_quantized:
            raise ArtifactError(expected(where, "a dense (strided) tensor", str(value.layout)))
        t = value.detach().cpu().contiguous()
        head = f"{t.dtype}:{tuple(t.shape)}".encode()
        h.update(b"T%d:" % len(head) + head)
        raw = t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b""
        h.update(b"%d:" % len(raw) + raw)
    elif isinstance(value, Mapping):
        items = []
        for key, item in value.items():
            if not isinstance(key, (str, int)) or isinstance(key, bool):
                raise ArtifactError(expected(f"{where} key", "a string or an integer", key))
            sub = hashlib.sha256()
            _feed(sub, key, where)
            items.append((sub.digest(), key, item))
        items.sort(key=lambda entry: entry[0])  # order-independent: keyed by the key's encoding
        h.update(b"D%d:" % len(items))
        for _, key, item in items:
            _feed(h, key, where)
            _feed(h, item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        h.update(b"L%d:" % len(value))
        for i, item in enumerate(value):
            _feed(h, item, f"{where}[{i}]")
    else:
        raise ArtifactError(
            expected(
                where,
                "a dict, list, tuple, tensor, number, string, bytes or None",
                type(value).__name__,
            )
        )


def content_hash(state: Mapping[str, Any]) -> str:
    """Hex SHA-256 of ``state`` without its ``"sha256"`` entry (see the module docstring)."""
    if not isinstance(state, Mapping):
        raise ArtifactError(expected("state", "a dict", type(state).__name__))
    h = hashlib.sha256()
    _feed(h, HASH_SCHEME, "scheme")
    _feed(h, {k: v for k, v in state.items() if k != HASH_KEY}, "state")
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of the bytes of the file at ``path`` (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def seal(state: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``state`` with ``"sha256"`` set to its :func:`content_hash` (a previous hash is
    replaced). ``state`` needs a string ``"format"`` (the hash covers it)."""
    if not isinstance(state, Mapping) or not isinstance(state.get("format"), str):
        raise ArtifactError(
            expected(
                "state",
                'a dict with a string "format" entry',
                type(state).__name__
                if not isinstance(state, Mapping)
                else state.get("format", "no format"),
            )
        )
    out = {k: v for k, v in state.items() if k != HASH_KEY}
    out[HASH_KEY] = content_hash(out)
    return out


def verify(
    state: Mapping[str, Any],
    path: str | Path,
    *,
    what: str = "file",
    allow_unsealed: bool = True,
) -> dict[str, Any]:
    """``state`` without its ``"sha256"`` after checking it; raises ArtifactError (naming
    ``path``) on a mismatch. A state without the key (a file written before sealing) is returned
    with an :class:`UnsealedFileWarning`, or refused if ``allow_unsealed`` is false."""
    if not isinstance(state, Mapping):
        raise artifact_error(path, expected("content", "a dict", type(state).__name__), what=what)
    body = {k: v for k, v in state.items() if k != HASH_KEY}
    if HASH_KEY not in state:
        if not allow_unsealed:
            raise artifact_error(
                path,
                "has no integrity hash (written before ptsf_torch sealed its files)",
                what=what,
            )
        warnings.warn(
            f"{what} {path} has no integrity hash (written before ptsf_torch sealed its files): "
            "loaded without an integrity check; save it again to add one",
            UnsealedFileWarning,
            stacklevel=2,
        )
        return body
    stored = state[HASH_KEY]
    if not (isinstance(stored, str) and re.fullmatch(r"[0-9a-f]{64}", stored)):
        raise artifact_error(
            path, expected("its integrity hash", "64 lowercase hex digits", stored), what=what
        )
    actual = content_hash(body)
    if not hmac.compare_digest(actual, stored):
        raise artifact_error(
            path,
            f"integrity check failed: the content hashes to sha256 {actual[:16]}... but the file "
            f"records {stored[:16]}... (corrupted or modified after it was written)",
            what=what,
        )
    return body


# ------------------------------------------------------------------------------------ loading
#: words of torch's unpickling messages that advise an unsafe load: never repeated
_UNSAFE_ADVICE = re.compile(r"weights_only|safe_globals|trusted source|https?://|documentation")


def _load_reason(err: BaseException) -> str:
    """One line for a failed ``torch.load``, without torch's advice to load unsafely."""
    text = str(err)
    kept = [
        " ".join(part.split())
        for part in re.split(r"(?<=[.!?])\s+|\n\s*\n", text)
        if part.strip() and not _UNSAFE_ADVICE.search(part)
    ]
    detail = " ".join(kept) or type(err).__name__
    if len(detail) > 300:
        detail = detail[:297] + "..."
    if isinstance(err, pickle.UnpicklingError):
        return (
            "refused by the safe loader: its pickle needs code or classes beyond tensors and "
            f"builtins ({detail})"
        )
    return f"torch.load failed ({type(err).__name__}: {detail})"


def _archive_bytes(path: Path, fail: Callable[[str], ArtifactError]) -> bytes:
    """The bytes of path once it is a non-empty zip archive whose members match their CRC-32."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise fail("no such file") from None
    except IsADirectoryError:
        raise fail("expected a file (got a directory)") from None
    except OSError as err:
        raise fail(f"cannot be read ({type(err).__name__}: {err.strerror or err})") from None
    if not raw:
        raise fail("expected a zip archive written by torch.save (got an empty file)")
    if not zipfile.is_zipfile(io.BytesIO(raw)):
        raise fail(
            f"expected a zip archive written by torch.save (got {len(raw)} bytes that are not one, "
            "e.g. truncated or a raw pickle)"
        )
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as archive:
            bad = archive.testzip()
    except Exception as err:  # noqa: BLE001 - any zip damage (BadZipFile, zlib.error, EOFError)
        raise fail(f"damaged zip archive ({type(err).__name__}: {err})") from None
    if bad is not None:
        raise fail(
            f"integrity check failed: zip member {bad!r} does not match its CRC-32 (corrupted)"
        )
    return raw


def load_state(
    path: str | Path,
    *,
    what: str = "file",
    formats: Collection[str] | None = None,
    required: Collection[str] = (),
    allow_unsealed: bool = True,
) -> dict[str, Any]:
    """The verified dict saved at ``path`` (without ``"sha256"``); never executes code.

    Args:
        path: the file (read once: the checks and the load see the same bytes).
        what: its kind in messages, e.g. ``"GP checkpoint"``.
        formats: accepted values of its ``"format"`` entry (None: any).
        required: keys it must have.
        allow_unsealed: load a file without an integrity hash (with a warning) instead of
            refusing it.

    Raises:
        ArtifactError: for every reason the file cannot be used (see the module docstring).
    """
    path = Path(path)

    def fail(reason: str) -> ArtifactError:
        return artifact_error(path, reason, what=what)

    raw = _archive_bytes(path, fail)
    try:
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - every loader failure becomes one typed error
        raise fail(_load_reason(err)) from None
    if not isinstance(state, dict):
        raise fail(expected("content", "a dict", type(state).__name__))
    if formats is not None and state.get("format") not in formats:
        raise fail(expected("format", " or ".join(sorted(formats)), state.get("format")))
    body = verify(state, path, what=what, allow_unsealed=allow_unsealed)
    missing = [key for key in required if key not in body]
    if missing:
        raise fail(expected("keys", f"all of {sorted(required)}", f"missing {missing}"))
    return body
