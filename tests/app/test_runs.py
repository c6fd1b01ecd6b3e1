"""ptsf_torch.app.runs: a finished run folder reopens as metrics, rollouts, config and controllers
that reproduce the recorded run; rollouts.npz holds no duplicates and restores skipped arrays."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch

import ptsf_torch
from ptsf_torch.app.jobs import job_record
from ptsf_torch.app.runs import load_arrays, load_run
from ptsf_torch.core.exceptions import ArtifactError, ConfigError
from ptsf_torch.dynamics.systems import Plant
from ptsf_torch.sim.rollout import rollout
from ptsf_torch.study.experiment import _Arrays

SMALL = [
    "+experiment=two_link",
    "runs=3",
    "sim.horizon=0.3",
    "progress=false",
    "output.figures=false",
    "bound.test_points=50",
    "bound.check_resolution=21",
    "metrics.fine_substeps=1",
]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One small study per array dtype, run as train.main records it (job.config)."""
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.config import config_dir
    from ptsf_torch.app.train import run

    out = {}
    for dtype in ("float64", "float32"):
        overrides = [*SMALL, f"output.array_dtype={dtype}"]
        with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
            cfg = compose(config_name="config", overrides=overrides)
        path = tmp_path_factory.mktemp(dtype)
        run(cfg, path, job=job_record(cfg, overrides))
        out[dtype] = path
    return out


def test_load_run_returns_the_saved_metrics_and_config(finished):
    run = ptsf_torch.load_run(finished["float64"])  # the lazy top-level name
    saved = json.loads((finished["float64"] / "metrics.json").read_text())
    assert run.metrics == saved
    assert run.controllers == ["nominal", "ptsc", "ptsgpc", "oracle"]
    assert run.config.runs == 3 and run.config.sim.horizon == 0.3


def test_rebuilt_controller_reproduces_the_recorded_rollout(finished):
    """The rebuilt setup (config + sealed gp.pt) re-simulates every run to 1e-12."""
    run = load_run(finished["float64"])
    setup = run.setup()
    for name in ("ptsc", "ptsgpc"):
        rec = run.rollout(name)
        again = rollout(
            Plant(setup.system, setup.d_true),
            run.controller(name),
            setup.x0,
            setup.horizon,
            setup.dt,
            setup.method,
        )
        assert torch.equal(rec.t, again.t)
        torch.testing.assert_close(rec.x, again.x, rtol=0, atol=1e-12)
        torch.testing.assert_close(rec.u, again.u, rtol=0, atol=1e-12)
        torch.testing.assert_close(rec.info["eta"], again.info["eta"], rtol=0, atol=1e-12)


def test_rollouts_have_no_duplicates_and_restore_skipped_arrays(finished):
    with zipfile.ZipFile(finished["float64"] / "rollouts.npz") as zf:
        names = {n[: -len(".npy")] for n in zf.namelist()}
    # t once; no per-controller t, no h_all next to h, no gp_eta (= eta), no u_nom of nominal
    assert "t" in names and not any(n.endswith("/t") for n in names)
    assert not any(n.endswith(("/h_all", "/gp_eta")) for n in names)
    assert "nominal/u_nom" not in names and "ptsgpc/u_nom" in names
    # PTSC has no model: its eta is all zero and is skipped, then restored by load_arrays
    assert "ptsc/eta" not in names
    arrays = load_arrays(finished["float64"] / "rollouts.npz")
    assert arrays["ptsc/eta"].shape == (3, 300, 2) and not arrays["ptsc/eta"].any()
    assert arrays["ptsc/infeasible"].dtype == np.bool_
    assert arrays["ptsgpc/h"].shape == (3, 301, 4)
    assert "_skipped" not in arrays
    # unbatched: (R, T, ...) float records in Fortran order (better compression), same values
    assert arrays["ptsgpc/x"].flags.f_contiguous and arrays["ptsgpc/x"].shape == (3, 301, 4)
    rec = load_run(finished["float64"]).rollout("ptsgpc")
    np.testing.assert_array_equal(rec.x.numpy(), arrays["ptsgpc/x"])


def test_float32_arrays_are_the_float64_ones_rounded(finished):
    a = load_arrays(finished["float64"] / "rollouts.npz")
    b = load_arrays(finished["float32"] / "rollouts.npz")
    assert sorted(a) == sorted(b)
    for key in a:
        if a[key].dtype.kind == "f":
            assert b[key].dtype == np.float32, key
            np.testing.assert_array_equal(b[key], a[key].astype(np.float32), err_msg=key)
        else:
            np.testing.assert_array_equal(b[key], a[key], err_msg=key)
    size = {k: (finished[k] / "rollouts.npz").stat().st_size for k in finished}
    assert size["float32"] < 0.75 * size["float64"]


def test_skipped_arrays_are_the_same_batched_and_unbatched(tmp_path):
    """_Arrays drops an optional key only if it is zero in every batch (here: non-zero only in
    the second one), and the file is the same for one batch and for two."""
    zero, some = np.zeros((2, 3)), np.zeros((2, 3))
    some[1, 2] = 1.5
    batches = [
        {"a/x": np.full((2, 3), 0.0), "a/zero": zero, "a/some": zero},
        {"a/x": np.full((2, 3), 1.0), "a/zero": zero, "a/some": some},
    ]
    whole = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    out = {}
    for batched, parts in ((False, [whole]), (True, batches)):
        folder = tmp_path / str(batched)
        folder.mkdir()
        arrays = _Arrays(folder, batched, "float64")
        for j, part in enumerate(parts):
            arrays.begin(j, 2 * j)
            for key, value in part.items():
                arrays.add(key, value, optional=key != "a/x")
            arrays.end()
        arrays.finish()
        with zipfile.ZipFile(folder / "rollouts.npz") as zf:
            assert "a/zero.npy" not in zf.namelist() and "a/some.npy" in zf.namelist()
        out[batched] = load_arrays(folder / "rollouts.npz")
    assert sorted(out[False]) == sorted(out[True])
    for key in out[False]:
        np.testing.assert_array_equal(out[False][key], out[True][key], err_msg=key)
    assert out[True]["a/zero"].shape == (4, 3) and not out[True]["a/zero"].any()
    assert out[True]["a/some"][3, 2] == 1.5 and out[True]["a/some"].sum() == 1.5


def test_bad_folders_are_named(tmp_path):
    with pytest.raises(ArtifactError, match="no metrics.json"):
        load_run(tmp_path)
    (tmp_path / "metrics.json").write_text(json.dumps({"complete": False}))
    with pytest.raises(ArtifactError, match="complete: true"):
        load_run(tmp_path)
    (tmp_path / "metrics.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="valid JSON"):
        load_run(tmp_path)
    with pytest.raises(ArtifactError, match="rollouts.npz"):
        load_arrays(tmp_path / "rollouts.npz")


def _crafted_npz(path, damage: str) -> None:
    """A rollouts.npz that is no npz archive of numeric arrays, as ``damage`` says."""
    import pickle

    t = np.linspace(0.0, 1.0, 64)
    if damage == "object_array":  # np.savez pickles it; loading it would run pickle
        np.savez(path, t=t, x=np.array([{"a": 1}, None], dtype=object))
    elif damage == "pickle":
        path.write_bytes(pickle.dumps({"t": t}))
    elif damage == "npy":
        with path.open("wb") as fh:
            np.save(fh, t)
    elif damage == "skipped":
        np.savez(path, t=t, _skipped=np.asarray(["a/zero;<f8;3,x"]))
    else:
        np.savez(path, t=t)
        raw = bytearray(path.read_bytes())
        if damage == "truncated":
            raw = raw[: len(raw) // 2]
        elif damage == "empty":
            raw = bytearray()
        else:  # a flipped bit in the array's bytes: the member's CRC no longer matches
            at = bytes(raw).find(t.tobytes())
            raw[at + 100] ^= 0x10
        path.write_bytes(bytes(raw))


@pytest.mark.parametrize(
    ("damage", "got"),
    [
        ("object_array", "an object array 'x' in {path}"),
        ("truncated", "{path}, unreadable: BadZipFile"),
        ("empty", "{path}, unreadable: EOFError"),
        ("flipped_bit", "array 't' in {path}, unreadable: BadZipFile: Bad CRC-32"),
        ("pickle", "{path}, a pickle, not loaded"),
        ("npy", "{path}, a single .npy array"),
        ("skipped", "_skipped in {path}: expected entries 'key;dtype;shape'"),
    ],
)
def test_a_crafted_or_damaged_npz_is_an_artifact_error(tmp_path, damage, got):
    """Before: numpy's own errors ("Object arrays cannot be loaded when allow_pickle=False",
    BadZipFile, EOFError) without the file; now an ArtifactError naming file and array, also
    from the other reader of rollouts.npz (bench_robots.study_report)."""
    import re

    from ptsf_torch.app.bench_robots import study_report

    path = tmp_path / "rollouts.npz"
    _crafted_npz(path, damage)
    if damage != "skipped":
        got = f"rollouts.npz: expected an npz archive of numeric arrays (got {got}"
    message = re.escape(got.format(path=path))
    with pytest.raises(ArtifactError, match=message):
        load_arrays(path)
    (tmp_path / "metrics.json").write_text(json.dumps({"controllers": {}, "complete": True}))
    with pytest.raises(ArtifactError, match=message):
        study_report(tmp_path)


def test_unknown_controller_name(finished):
    with pytest.raises(ConfigError, match=r"one of \['nominal'"):
        load_run(finished["float64"]).rollout("ptsgp")


def test_a_rollout_with_another_dt_than_the_chain_is_refused(finished):
    run = load_run(finished["float64"])
    setup = run.setup()
    with pytest.raises(ConfigError, match="sampling period 0.001"):
        rollout(
            Plant(setup.system, setup.d_true),
            run.controller("ptsgpc"),
            setup.x0,
            0.01,
            2e-3,
        )
