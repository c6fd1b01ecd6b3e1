"""The trained-GP cache (issue 9, ``gp.cache_dir``): a repeated run skips training, a changed
data / hyperparameter key misses, a bad cache file is ignored with a warning and retrained."""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.runs import load_arrays
from ptsf_torch.app.train import run
from ptsf_torch.learning import MultiOutputGP

TINY = [
    "+experiment=two_link",
    "runs=3",
    "sim.horizon=0.02",
    "output.figures=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
    "gp.optimize=true",
    "gp.iterations=2",
]


def _cfg(cache, *overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=TINY + [f"gp.cache_dir={cache}", *overrides])


def _train(cache, *overrides):
    cfg = _cfg(cache, *overrides)
    setup, _ = build_setup(cfg)
    gp, _, losses, _ = train_gp(cfg, setup)
    return gp, losses


@pytest.fixture
def count_fits(monkeypatch):
    calls = {"n": 0}
    fit = MultiOutputGP.fit

    def counting(self, *args, **kwargs):
        calls["n"] += 1
        return fit(self, *args, **kwargs)

    monkeypatch.setattr(MultiOutputGP, "fit", counting)
    return calls


def test_repeated_run_hits_the_cache_and_is_identical(tmp_path, count_fits):
    cache = tmp_path / "cache"
    first = run(_cfg(cache), tmp_path / "a")
    assert count_fits["n"] == 1 and first["gp"]["cache"]["hit"] is False
    entry = pathlib.Path(first["gp"]["cache"]["path"])
    assert entry.is_file() and entry.parent == cache
    assert not list(cache.glob(".*.tmp"))  # written atomically, nothing left behind
    second = run(_cfg(cache), tmp_path / "b")
    assert count_fits["n"] == 1, "the second run trained again"
    assert second["gp"]["cache"] == {**first["gp"]["cache"], "hit": True}
    assert second["gp"]["fit_losses"] == first["gp"]["fit_losses"] and first["gp"]["fit_losses"]
    for key in ("test_rmse", "bound", "hyperparameters_mean", "uniform_coverage"):
        assert second["gp"][key] == first["gp"][key], key
    a, b = (
        load_arrays(tmp_path / "a" / "rollouts.npz"),
        load_arrays(tmp_path / "b" / "rollouts.npz"),
    )
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    """A cache holding the base entry, shared by the changed-key cases (distinct keys each)."""
    cache = tmp_path_factory.mktemp("cache")
    torch.set_num_threads(1)
    base, _ = _train(cache)
    return cache, base.cache_info["key"], set()


@pytest.mark.parametrize(
    "override",
    [
        "seed=1",  # other data (noise, offsets)
        "runs=2",
        "data.num_points=64",
        "data.noise_std=0.02",
        "data.sampling=uniform",
        "kernel=matern52",
        "kernel.lengthscale=0.5",
        "kernel.signal_std=2.0",
        "gp.noise_std=0.02",
        "gp.learn_noise=true",
        "gp.optimize=false",
        "gp.iterations=3",
        "gp.lr=0.1",
        "gp.optimizer=lbfgs",
        "gp.variance_mode=cached",
    ],
)
def test_changed_key_misses(shared_cache, count_fits, override):
    cache, base_key, seen = shared_cache
    other, _ = _train(cache, override)
    assert other.cache_info["hit"] is False
    assert count_fits["n"] == (0 if override == "gp.optimize=false" else 1)  # trained afresh
    assert other.cache_info["key"] != base_key and other.cache_info["key"] not in seen
    seen.add(other.cache_info["key"])
    again, _ = _train(cache)  # the base entry is still there and still valid
    assert again.cache_info == {"hit": True, "key": base_key, "path": again.cache_info["path"]}


def test_changed_code_hash_misses(tmp_path, count_fits, monkeypatch):
    """A fix to the code (another jobs.code_hash) trains afresh; before, the key held only the
    package version, so the stale model of the old code was reused."""
    from ptsf_torch.app import jobs

    cache = tmp_path / "cache"
    base, _ = _train(cache)
    assert count_fits["n"] == 1 and base.cache_info["hit"] is False
    monkeypatch.setattr(jobs, "code_hash", lambda: "0123456789abcdef")
    fixed, _ = _train(cache)
    assert count_fits["n"] == 2 and fixed.cache_info["hit"] is False
    assert fixed.cache_info["key"] != base.cache_info["key"]
    again, _ = _train(cache)  # the new code's entry
    assert count_fits["n"] == 2 and again.cache_info == {**fixed.cache_info, "hit": True}
    monkeypatch.undo()
    old, _ = _train(cache)  # the old code's entry is still there, under its own key
    assert count_fits["n"] == 2 and old.cache_info == {**base.cache_info, "hit": True}


@pytest.mark.parametrize(
    ("module", "attribute"),
    [
        ("ptsf_torch.app.jobs", "code_hash"),
        ("torch", "__version__"),
        ("gpytorch", "__version__"),
        ("linear_operator", "__version__"),
        ("ptsf_torch._version", "__version__"),
    ],
)
def test_key_holds_the_code_and_library_versions(monkeypatch, module, attribute):
    import importlib
    from types import SimpleNamespace

    from ptsf_torch.app.gp_cache import gp_cache_key

    data = SimpleNamespace(
        inputs=torch.zeros(1, 3, 2),
        targets=torch.ones(1, 3, 1),
        noise_std=torch.ones(1),
        box=torch.zeros(2, 2),
    )
    config = {"kernel": {"kind": "rbf"}, "gp": {"lr": 0.05}, "device": "cpu"}
    key = gp_cache_key(data, config)
    assert key == gp_cache_key(data, config)
    target = importlib.import_module(module)
    other = (lambda: "f" * 16) if attribute == "code_hash" else "0.0.1"
    monkeypatch.setattr(target, attribute, other)
    assert gp_cache_key(data, config) != key


def test_unrelated_settings_share_the_entry(tmp_path):
    """Simulation / output settings do not change the trained GP: same key."""
    cache = tmp_path / "cache"
    base, _ = _train(cache)
    other, _ = _train(cache, "sim.horizon=0.03", "qp.slack_weight=1e5", f"gp.cache_dir={cache}")
    assert other.cache_info == {**base.cache_info, "hit": True}


def _entry(cache) -> pathlib.Path:
    (path,) = cache.glob("*.pt")
    return path


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "other_key", "code"])
def test_bad_cache_file_is_ignored_with_a_warning_and_retrained(tmp_path, count_fits, damage):
    cache = tmp_path / "cache"
    gp0, losses0 = _train(cache)
    path = _entry(cache)
    marker = tmp_path / "code_ran"
    if damage == "garbage":
        path.write_bytes(b"definitely not a checkpoint")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "other_key":  # a valid entry of other data under this key
        other, _ = _train(tmp_path / "other", "seed=5")
        shutil.copy(_entry(tmp_path / "other"), path)
    else:  # a pickle that would run code if loaded without weights_only

        class Payload:
            def __reduce__(self):
                return (pathlib.Path.touch, (marker,))

        torch.save({"format": "ptsf_torch.gp/1", "payload": Payload()}, path)
    fits = count_fits["n"]
    with pytest.warns(RuntimeWarning, match="GP cache: ignoring"):
        gp, losses = _train(cache)
    assert count_fits["n"] == fits + 1 and gp.cache_info["hit"] is False  # retrained
    assert not marker.exists()  # nothing was executed
    assert losses == losses0
    assert torch.equal(gp.lengthscale, gp0.lengthscale)
    again, _ = _train(cache)  # the entry was rewritten and is usable again
    assert again.cache_info["hit"] is True


def test_cache_off_by_default_and_metrics_have_no_cache_entry(tmp_path, compose_cfg):
    cfg = compose_cfg(TINY[:-2])
    assert cfg.gp.cache_dir is None
    metrics = run(cfg, tmp_path)
    assert "cache" not in metrics["gp"]
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert "cache" not in saved["gp"]


# ------------------------------------------------------------------- integrity (issue 18)
RAW_LS = "covar_module.base_kernel.raw_lengthscale"


def _rewrite_member(path: pathlib.Path, needle: bytes, bit: int) -> None:
    """Flip ``bit`` of the zip member holding ``needle``, keeping every CRC correct (only the
    integrity hash can tell)."""
    import zipfile

    with zipfile.ZipFile(path) as archive:
        members = [(i.filename, archive.read(i.filename)) for i in archive.infolist()]
    assert sum(data == needle for _, data in members) == 1
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        for name, data in members:
            if data == needle:
                data = bytearray(data)
                data[bit // 8] ^= 1 << (bit % 8)
            archive.writestr(name, bytes(data))


def _same_gp(a: MultiOutputGP, b: MultiOutputGP) -> None:
    for name in ("lengthscale", "outputscale", "noise"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    xq = a.data.inputs[:, :7]
    with torch.no_grad():
        assert all(torch.equal(x, y) for x, y in zip(a.posterior(xq), b.posterior(xq)))


@pytest.mark.parametrize("bit", [42, 62])  # a low mantissa bit (silently other value); exponent
@pytest.mark.parametrize("how", ["in_file", "crc_rewritten"])
def test_cache_entry_with_a_flipped_bit_is_retrained(tmp_path, count_fits, how, bit):
    cache = tmp_path / "cache"
    gp0, losses0 = _train(cache)
    path = _entry(cache)
    needle = gp0.model.covar_module.base_kernel.raw_lengthscale.detach().numpy().tobytes()
    if how == "in_file":  # the bit as a disk would flip it: the member's CRC is now wrong
        raw = bytearray(path.read_bytes())
        at = raw.find(needle)
        raw[at + bit // 8] ^= 1 << (bit % 8)
        path.write_bytes(bytes(raw))
    else:
        _rewrite_member(path, needle, bit)
    assert torch.load(path, weights_only=True)["model"][RAW_LS].numpy().tobytes() != needle
    fits = count_fits["n"]
    with pytest.warns(RuntimeWarning, match=r"GP cache: ignoring .*integrity check failed"):
        gp, losses = _train(cache)
    assert count_fits["n"] == fits + 1 and gp.cache_info["hit"] is False  # retrained
    assert losses == losses0
    _same_gp(gp, gp0)  # the run's GP is a fresh fit, not the damaged entry
    again, _ = _train(cache)  # the entry was rewritten and is usable again
    assert again.cache_info["hit"] is True
    _same_gp(again, gp0)


@pytest.mark.parametrize(
    ("sampling", "value", "reason"),
    [
        # huge outputscale and lengthscale: K = s^2 11^T + tiny I is not positive definite
        ("uniform", 1e30, "not positive-definite"),
        ("grid", math.nan, "NonFiniteError|LinAlgError"),  # Kronecker path: non-finite posterior
    ],
)
def test_cache_entry_that_loads_but_cannot_be_used_is_retrained(
    tmp_path, count_fits, sampling, value, reason
):
    """An intact, correctly sealed entry whose model fails (Cholesky / non-finite posterior) is a
    miss too: the cache never fails a run."""
    from ptsf_torch.core.integrity import load_state, seal

    over = f"data.sampling={sampling}"
    cache = tmp_path / "cache"
    gp0, losses0 = _train(cache, over)
    path = _entry(cache)
    state = load_state(path, what="GP cache entry")
    for key in (RAW_LS, "covar_module.raw_outputscale"):
        state["model"][key] = torch.full_like(state["model"][key], value)
    torch.save(seal(state), path)
    fits = count_fits["n"]
    with pytest.warns(RuntimeWarning, match=rf"GP cache: ignoring .*({reason})"):
        gp, losses = _train(cache, over)
    assert count_fits["n"] == fits + 1 and gp.cache_info["hit"] is False
    assert losses == losses0
    _same_gp(gp, gp0)
    again, _ = _train(cache, over)
    assert again.cache_info["hit"] is True


def test_cache_entry_without_hash_is_retrained(tmp_path, count_fits):
    """An entry written before entries were sealed cannot be checked: retrained and rewritten."""
    cache = tmp_path / "cache"
    gp0, _ = _train(cache)
    path = _entry(cache)
    state = torch.load(path, weights_only=True)
    del state["sha256"]
    torch.save(state, path)
    fits = count_fits["n"]
    with pytest.warns(RuntimeWarning, match="GP cache: ignoring .*no integrity hash"):
        gp, _ = _train(cache)
    assert count_fits["n"] == fits + 1 and gp.cache_info["hit"] is False
    _same_gp(gp, gp0)
    assert "sha256" in torch.load(path, weights_only=True)  # rewritten sealed
    assert _train(cache)[0].cache_info["hit"] is True


def test_unwritable_entry_state_only_warns(tmp_path, monkeypatch):
    """Whatever goes wrong while writing an entry (here: sealing) only warns."""
    import ptsf_torch.app.gp_cache as cache_module

    def broken(state):
        raise RuntimeError("boom")

    monkeypatch.setattr(cache_module, "seal", broken)
    with pytest.warns(RuntimeWarning, match="GP cache: could not write .*boom"):
        gp, _ = _train(tmp_path / "cache")
    assert gp.cache_info["hit"] is False and not list((tmp_path / "cache").glob("*.pt"))
