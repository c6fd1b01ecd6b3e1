"""ptsf_torch.app.runs: a finished run folder reopens as metrics, rollouts, config and controllers
that reproduce the recorded run; rollouts.npz holds no duplicates and restores skipped arrays."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import ptsf_torch
from ptsf_torch.app.jobs import job_record
from ptsf_torch.app.runs import UnverifiedRunWarning, allow_target, load_arrays, load_run
from ptsf_torch.app.targets import TargetNotAllowed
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
    (tmp_path / "metrics.json").write_text("[1, 2]")  # valid JSON, not a record
    with pytest.raises(ArtifactError, match="complete: true"):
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


# ---------------------------------------------------------------- a run folder is data, not code
@pytest.fixture(scope="module")
def other_run(tmp_path_factory):
    """Another small study (seed 1: other d, other training data, another GP), no arrays."""
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.config import config_dir
    from ptsf_torch.app.train import run

    overrides = [*SMALL, "seed=1", "sim.horizon=0.02", "output.save_arrays=false"]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    path = tmp_path_factory.mktemp("seed1")
    run(cfg, path, job=job_record(cfg, overrides))
    return path


def _copy(folder, tmp_path):
    import shutil

    return Path(shutil.copytree(folder, tmp_path / "run"))


def _edit_job_config(folder, edit):
    metrics = json.loads((folder / "metrics.json").read_text())
    edit(metrics["job"]["config"])
    (folder / "metrics.json").write_text(json.dumps(metrics))


def _first_u(run):
    ro = run.rollout("ptsgpc")
    u, _ = run.controller("ptsgpc")(ro.t[0], ro.x[:, 0])
    return u, ro.u[:, 0]


class _Payload:
    """Unpickling it creates ``marker`` (stands for any code an attacker would run)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import builtins

        return builtins.open, (self.marker, "w")


def test_a_torch_load_payload_in_the_config_is_refused_before_anything_runs(finished, tmp_path):
    """Before: controller() instantiated torch.load(weights_only=False) over the embedded
    pickle (Hydra's blocklist stops os.system only), which ran the payload."""
    import base64
    import pickle

    marker = tmp_path / "payload_ran"
    folder = _copy(finished["float64"], tmp_path)
    blob = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    node = {
        "_target_": "torch.load",
        "f": {
            "_target_": "io.BytesIO",
            "initial_bytes": {"_target_": "base64.b64decode", "s": blob},
        },
        "weights_only": False,
    }
    _edit_job_config(folder, lambda c: c["controllers"].__setitem__("ptsgpc", node))
    with pytest.raises(TargetNotAllowed) as info:
        load_run(folder).controller("ptsgpc")
    assert not marker.exists()
    text = str(info.value)
    where = "controllers.ptsgpc"
    for sub, target in (("", "torch.load"), (".f", "io.BytesIO")):
        assert f"{where}{sub}: _target_ '{target}'" in text
    assert f"{where}.f.initial_bytes: _target_ 'base64.b64decode'" in text


@pytest.mark.parametrize("kind", ["open", "copyfile"])
def test_file_writing_targets_are_refused(finished, tmp_path, kind):
    """builtins.open(mode='w') truncated a file (nested in the robot node: Hydra builds nested
    nodes first, without the robot's dtype/device), shutil.copyfile overwrote one."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    if kind == "open":
        where, node = (
            "robot.masses",
            {"_target_": "builtins.open", "file": str(victim), "mode": "w"},
        )
    else:
        source = tmp_path / "junk.txt"
        source.write_text("junk")
        where = "controllers.ptsc"
        node = {"_target_": "shutil.copyfile", "src": str(source), "dst": str(victim)}
    folder = _copy(finished["float64"], tmp_path)
    section, key = where.split(".")
    _edit_job_config(folder, lambda c: c[section].__setitem__(key, node))
    with pytest.raises(TargetNotAllowed, match=rf"{where}: _target_ '{node['_target_']}'"):
        load_run(folder).controller("ptsgpc")
    assert victim.read_text() == "precious"


def test_a_user_registered_target_is_allowed(finished, tmp_path, monkeypatch):
    """A robot class of the user's own package loads once registered, with the recorded u."""
    from ptsf_torch.app import targets

    monkeypatch.setattr(targets, "_registered", set())
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "my_robots.py").write_text(
        "from ptsf_torch.dynamics.robots import TwoLinkArm as MyArm\n"
    )
    monkeypatch.syspath_prepend(str(package))
    folder = _copy(finished["float64"], tmp_path)
    _edit_job_config(folder, lambda c: c["robot"].__setitem__("_target_", "my_robots.MyArm"))
    with pytest.raises(TargetNotAllowed, match="robot: _target_ 'my_robots.MyArm'"):
        load_run(folder)
    allow_target("my_robots.MyArm")
    u, recorded = _first_u(load_run(folder))
    torch.testing.assert_close(u, recorded, rtol=0, atol=1e-9)


def _compose_small(*extra):
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.config import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=[*SMALL, *extra])


def test_a_hydra_config_edited_after_the_run_is_refused(finished, tmp_path):
    """Before: .hydra/config.yaml won over job.config, so a rewritten file (an edit, or a
    second sweep into the folder) credited the results to other settings."""
    from omegaconf import OmegaConf

    folder = _copy(finished["float64"], tmp_path)
    (folder / ".hydra").mkdir()
    honest = _compose_small("output.array_dtype=float64", "progress=true")  # not a result key
    OmegaConf.save(honest, folder / ".hydra" / "config.yaml")
    u, recorded = _first_u(load_run(folder))  # the honest record agrees
    torch.testing.assert_close(u, recorded, rtol=0, atol=1e-9)

    edited = _compose_small("output.array_dtype=float64", "safety.alpha=300", "sim.horizon=0.2")
    OmegaConf.save(edited, folder / ".hydra" / "config.yaml")
    with pytest.raises(ArtifactError, match="disagrees") as info:
        load_run(folder)
    assert "at safety.alpha, sim.horizon:" in str(info.value)


def _reseal(path, edit):
    from ptsf_torch.core.integrity import load_state, seal

    state = load_state(path)
    edit(state)
    torch.save(seal(state), path)


def test_a_gp_from_another_run_is_refused(finished, other_run, tmp_path):
    """Before: another run's sealed gp.pt loaded silently (another GP, other inputs u)."""
    import shutil

    folder = _copy(finished["float64"], tmp_path)
    shutil.copyfile(other_run / "gp.pt", folder / "gp.pt")
    with pytest.raises(ArtifactError, match="not the GP of this run") as info:
        load_run(folder).controller("ptsgpc")
    recorded = json.loads((finished["float64"] / "metrics.json").read_text())["artifacts"]
    assert str(folder / "gp.pt") in str(info.value)
    assert f"records {recorded['gp.pt']['sha256']}" in str(info.value)


def _scale_lengthscales(state: dict) -> None:
    """An edit of a saved GP state: every lengthscale x 3."""
    for key in state["model"]:
        if "lengthscale" in key:
            state["model"][key] = state["model"][key] * 3.0


def test_a_gp_edited_and_resealed_is_refused(finished, tmp_path):
    """The seal is a plain SHA-256 of the content: anyone recomputes it after an edit."""
    folder = _copy(finished["float64"], tmp_path)

    _reseal(folder / "gp.pt", _scale_lengthscales)
    with pytest.raises(ArtifactError, match="not the GP of this run"):
        load_run(folder)


def test_gp_training_data_are_checked_against_the_record(finished, tmp_path):
    """Resealed gp.pt with other targets and its new file hash written into metrics.json:
    the training-data hash still refuses it."""
    from ptsf_torch.core.integrity import file_sha256

    folder = _copy(finished["float64"], tmp_path)
    _reseal(folder / "gp.pt", lambda s: s.__setitem__("targets", s["targets"] + 1.0))
    metrics = json.loads((folder / "metrics.json").read_text())
    metrics["artifacts"]["gp.pt"]["sha256"] = file_sha256(folder / "gp.pt")
    (folder / "metrics.json").write_text(json.dumps(metrics))
    with pytest.raises(ArtifactError, match="training data hash to sha256"):
        load_run(folder).setup()


def test_metrics_record_the_artifact_hashes(finished):
    from ptsf_torch.core.integrity import file_sha256
    from ptsf_torch.learning.gp import MultiOutputGP

    artifacts = json.loads((finished["float64"] / "metrics.json").read_text())["artifacts"]
    gp_path = finished["float64"] / "gp.pt"
    assert artifacts["gp.pt"]["sha256"] == file_sha256(gp_path)
    assert artifacts["training_data"]["sha256"] == MultiOutputGP.load(gp_path).data.sha256()


def test_a_folder_without_artifact_hashes_loads_with_a_warning(finished, tmp_path):
    folder = _copy(finished["float64"], tmp_path)
    metrics = json.loads((folder / "metrics.json").read_text())
    del metrics["artifacts"]
    (folder / "metrics.json").write_text(json.dumps(metrics))
    with pytest.warns(UnverifiedRunWarning, match="records no artifact hashes"):
        run = load_run(folder)
    u, recorded = _first_u(run)
    torch.testing.assert_close(u, recorded, rtol=0, atol=1e-9)


def test_a_folder_without_job_config_is_refused(finished, tmp_path):
    folder = _copy(finished["float64"], tmp_path)
    metrics = json.loads((folder / "metrics.json").read_text())
    del metrics["job"]
    (folder / "metrics.json").write_text(json.dumps(metrics))
    with pytest.raises(ArtifactError, match="no job.config"):
        load_run(folder)


def test_a_gp_replaced_after_load_run_is_refused_when_the_setup_is_built(finished, tmp_path):
    """setup() checks gp.pt against its recorded hash again before reading it: a file replaced
    (edited and resealed) between load_run and the first controller is refused."""
    folder = _copy(finished["float64"], tmp_path)
    run = load_run(folder)

    _reseal(folder / "gp.pt", _scale_lengthscales)
    with pytest.raises(ArtifactError, match="not the GP of this run"):
        run.controller("ptsgpc")


@pytest.mark.parametrize("artifacts", [{}, {"gp.pt": {}}, {"gp.pt": {"sha256": "ab"}}])
def test_an_artifacts_record_without_the_gp_hash_is_refused(finished, tmp_path, artifacts):
    """An ``artifacts`` entry without gp.pt's 64-digit hash is no unverified old folder (that
    one has no ``artifacts`` key): refused, naming the key, instead of skipping the check."""
    folder = _copy(finished["float64"], tmp_path)
    metrics = json.loads((folder / "metrics.json").read_text())
    metrics["artifacts"] = artifacts
    (folder / "metrics.json").write_text(json.dumps(metrics))
    with pytest.raises(ArtifactError, match=r"artifacts\.gp\.pt\.sha256: expected 64 hex digits"):
        load_run(folder)


def test_a_target_set_on_a_loaded_run_is_refused_when_the_setup_is_built(finished, tmp_path):
    """``Run.config`` is a public field: setup() checks its targets again, so a node set after
    load_run cannot instantiate a foreign target (here one that truncates a file)."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    run = load_run(_copy(finished["float64"], tmp_path))
    run.config.robot.masses = {"_target_": "builtins.open", "file": str(victim), "mode": "w"}
    with pytest.raises(TargetNotAllowed, match=r"robot\.masses: _target_ 'builtins\.open'"):
        run.controller("ptsgpc")
    assert victim.read_text() == "precious"


def test_a_hydra_config_that_changes_only_a_value_type_is_refused(finished, tmp_path):
    """An equal value of another type (seed 0 -> 0.0, workers 1 -> true) is another config to
    Hydra and the library: compared with its type, not by ``==``."""
    from omegaconf import OmegaConf

    folder = _copy(finished["float64"], tmp_path)
    (folder / ".hydra").mkdir()
    record = OmegaConf.to_container(_compose_small("output.array_dtype=float64"))
    record["seed"] = float(record["seed"])
    OmegaConf.save(OmegaConf.create(record), folder / ".hydra" / "config.yaml")
    with pytest.raises(ArtifactError, match="disagrees") as info:
        load_run(folder)
    assert "at seed:" in str(info.value)
