"""Integrity of saved files (issue 18, ptsf_torch.core.integrity): the content hash covers every key,
dtype, shape, byte and the format; load_state turns every unusable file into one ArtifactError
naming the file, never runs code and never advises an unsafe load; fine-tuning results are
sealed."""

from __future__ import annotations

import os
import pickle
import random
import zipfile
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.config import config_dir
from ptsf_torch.core.exceptions import ArtifactError, PTSFError
from ptsf_torch.core.integrity import (
    HASH_KEY,
    UnsealedFileWarning,
    content_hash,
    load_state,
    seal,
    verify,
)


def _state() -> dict:
    return {
        "format": "test.format/1",
        "weights": torch.arange(6, dtype=torch.float64).reshape(2, 3),
        "nested": {"ints": torch.tensor([1, 2, 3]), "names": ["a", "b"], "flag": True},
        "value": 0.4883,
        "count": 3,
        "none": None,
        "empty": torch.zeros(0, 2),
    }


def _flip_bit(t: torch.Tensor, bit: int) -> torch.Tensor:
    out = t.clone()
    out.view(torch.uint8).reshape(-1)[bit // 8] ^= 1 << (bit % 8)
    return out


# ------------------------------------------------------------------------------------ hashing
def test_artifact_error_is_a_ptsf_value_error():
    assert issubclass(ArtifactError, PTSFError) and issubclass(ArtifactError, ValueError)


@pytest.mark.parametrize(
    "change",
    [
        "one_bit",
        "dtype",
        "shape",
        "key_renamed",
        "key_added",
        "format",
        "number",
        "int_vs_float",
        "string",
        "list_item",
        "bool_vs_int",
        "none_vs_zero",
    ],
)
def test_content_hash_changes_with_any_content(change):
    a, b = _state(), _state()
    if change == "one_bit":
        b["weights"] = _flip_bit(b["weights"], 3)
    elif change == "dtype":  # same bytes, other dtype
        b["weights"] = b["weights"].view(torch.int64)
    elif change == "shape":  # same bytes, other shape
        b["weights"] = b["weights"].reshape(3, 2)
    elif change == "key_renamed":
        b["weights2"] = b.pop("weights")
    elif change == "key_added":
        b["extra"] = None
    elif change == "format":
        b["format"] = "test.format/2"
    elif change == "number":
        b["value"] = 0.4914
    elif change == "int_vs_float":
        b["count"] = 3.0
    elif change == "string":
        b["nested"]["names"] = ["a", "c"]
    elif change == "list_item":
        b["nested"]["names"] = ["a", "b", ""]
    elif change == "bool_vs_int":
        b["nested"]["flag"] = 1
    else:
        b["none"] = 0
    assert content_hash(a) != content_hash(b)


def test_content_hash_ignores_key_order_and_the_hash_entry():
    a = _state()
    b = dict(reversed(list(_state().items())))
    assert content_hash(a) == content_hash(b)
    assert content_hash(seal(a)) == content_hash(a)
    assert len(content_hash(a)) == 64


def test_seal_and_verify_round_trip(tmp_path):
    sealed = seal(_state())
    assert set(sealed) == set(_state()) | {HASH_KEY}
    path = tmp_path / "x.pt"
    torch.save(sealed, path)
    body = verify(torch.load(path, weights_only=True), path)
    assert HASH_KEY not in body and content_hash(body) == content_hash(_state())
    assert torch.equal(body["weights"], _state()["weights"])


def test_verify_names_the_path_on_a_tensor_altered_after_sealing(tmp_path):
    sealed = seal(_state())
    sealed["weights"] = _flip_bit(sealed["weights"], 0)
    path = tmp_path / "x.pt"
    with pytest.raises(ArtifactError, match="integrity check failed") as info:
        verify(sealed, path, what="test file")
    assert str(info.value).startswith(f"test file {path}: ")


def test_verify_unsealed_warns_or_refuses(tmp_path):
    with pytest.warns(UnsealedFileWarning, match="no integrity hash"):
        assert verify(_state(), tmp_path / "x.pt")["value"] == 0.4883
    with pytest.raises(ArtifactError, match="no integrity hash"):
        verify(_state(), tmp_path / "x.pt", allow_unsealed=False)


def test_verify_rejects_a_malformed_hash(tmp_path):
    with pytest.raises(ArtifactError, match="64 lowercase hex digits"):
        verify({**_state(), HASH_KEY: "abc"}, tmp_path / "x.pt")


def test_seal_rejects_what_it_cannot_hash():
    with pytest.raises(ArtifactError, match="format"):
        seal({"weights": torch.zeros(2)})
    with pytest.raises(ArtifactError, match=r"state\['obj'\]: expected"):
        seal({"format": "f/1", "obj": object()})


# ------------------------------------------------------------------------------------ loading
class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _write(path: Path, damage: str, marker: Path) -> None:
    sealed = seal(_state())
    if damage == "ok":
        torch.save(sealed, path)
        return
    torch.save(sealed, path)
    raw = path.read_bytes()
    if damage == "missing":
        path.unlink()
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated":
        path.write_bytes(raw[: len(raw) * 2 // 3])
    elif damage == "not_a_zip":
        path.write_bytes(pickle.dumps(sealed))
    elif damage == "flipped_bit":  # as a disk flips it: the member CRC no longer matches
        needle = sealed["weights"].numpy().tobytes()
        b = bytearray(raw)
        b[raw.find(needle) + 2] ^= 0x10
        path.write_bytes(bytes(b))
    elif damage == "200_bytes":
        b = bytearray(raw)
        rng = random.Random(1)
        for i in rng.sample(range(len(b)), min(200, len(b))):
            b[i] ^= rng.randrange(1, 256)
        path.write_bytes(bytes(b))
    elif damage == "evil_zip":
        torch.save({"format": "test.format/1", "x": _Evil(marker)}, path)
    elif damage == "evil_pickle":
        path.write_bytes(pickle.dumps({"format": "test.format/1", "x": _Evil(marker)}))
    elif damage == "not_a_dict":
        torch.save([1, 2, 3], path)
    elif damage == "other_format":
        torch.save(seal({**_state(), "format": "other/1"}), path)
    elif damage == "missing_key":
        state = _state()
        del state["value"]
        torch.save(seal(state), path)
    elif damage == "hash_mismatch":
        sealed["value"] = 0.4914
        torch.save(sealed, path)
    else:
        raise AssertionError(damage)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        ("missing", "no such file"),
        ("empty", "got an empty file"),
        ("truncated", "expected a zip archive"),
        ("not_a_zip", "expected a zip archive"),
        ("flipped_bit", "does not match its CRC-32"),
        ("200_bytes", "."),
        ("evil_zip", "refused by the safe loader"),
        ("evil_pickle", "expected a zip archive"),
        ("not_a_dict", "expected a dict"),
        ("other_format", "format: expected test.format/1"),
        ("missing_key", "missing \\['value'\\]"),
        ("hash_mismatch", "integrity check failed"),
    ],
)
def test_load_state_turns_every_failure_into_one_artifact_error(tmp_path, damage, reason):
    path, marker = tmp_path / "x.pt", tmp_path / "code_ran"
    _write(path, damage, marker)
    with pytest.raises(ArtifactError, match=reason) as info:
        load_state(path, what="test file", formats=("test.format/1",), required=("value",))
    text = str(info.value)
    assert text.startswith(f"test file {path}: ") and "\n" not in text
    assert "weights_only" not in text and "safe_globals" not in text
    assert not marker.exists()  # the malicious payloads never ran


def test_load_state_reads_a_sealed_file(tmp_path):
    path = tmp_path / "x.pt"
    _write(path, "ok", tmp_path / "m")
    state = load_state(path, formats=("test.format/1",), required=("value",))
    assert HASH_KEY not in state and state["nested"]["names"] == ["a", "b"]


def test_torch_writes_correct_zip_crcs(tmp_path):
    """The premise of the CRC check: an intact torch.save file passes zipfile.testzip."""
    path = tmp_path / "x.pt"
    torch.save(seal(_state()), path)
    with zipfile.ZipFile(path) as archive:
        assert archive.testzip() is None  # torch writes correct CRCs


# --------------------------------------------------------------------------------- fine-tuning
def test_finetuned_checkpoint_is_sealed(tmp_path):
    from ptsf_torch.app.finetune_run import run_finetune

    overrides = [
        "+experiment=two_link_finetune",
        "progress=false",
        "output.figures=false",
        "data.num_points=64",
        "gp.iterations=2",
        "finetune.epochs=1",
        "finetune.loss_window=[0.0,0.02]",
        "finetune.tbptt_steps=5",
        "finetune.train_runs=2",
        "finetune.eval_runs=2",
        "finetune.calibration_runs=49",
        "finetune.scale_resolution=9",
        "bound.check_resolution=21",
        "bound.test_points=20",
        "sim.horizon=0.02",
    ]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    run_finetune(cfg, tmp_path)
    path = tmp_path / "finetuned.pt"
    state = load_state(path, what="fine-tuning result", formats=("ptsf_torch.study.finetune/2",))
    assert state["gp"]["format"] == "ptsf_torch.gp/2" and set(state["params"])
    # the hash covers the nested GP state: one changed training input is caught
    raw = torch.load(path, weights_only=True)
    raw["gp"]["inputs"] = _flip_bit(raw["gp"]["inputs"], 7)
    torch.save(raw, path)
    with pytest.raises(ArtifactError, match="integrity check failed"):
        load_state(path, what="fine-tuning result")


@pytest.mark.parametrize("size", [0, 1, (1 << 20) - 1, 1 << 20, 3 * (1 << 20) + 7])
def test_file_sha256_hashes_every_byte(tmp_path, size):
    """file_sha256 reads in 1 MiB chunks: the digest is that of the whole file for sizes
    around and beyond the chunk, and a change in the last byte changes it."""
    import hashlib

    from ptsf_torch.core.integrity import file_sha256

    data = random.Random(size).randbytes(size)
    path = tmp_path / "blob.bin"
    path.write_bytes(data)
    assert file_sha256(path) == hashlib.sha256(data).hexdigest()
    if size:
        path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
        assert file_sha256(str(path)) != hashlib.sha256(data).hexdigest()
