"""Training data construction, argument validation and safe persistence of MultiOutputGP."""

from __future__ import annotations

import math
import os
import pickle
import random
import re
import warnings
import zipfile

import pytest
import torch
from learning_helpers import F64, dataset, make_data

from ptsf_torch.core.exceptions import (
    ArtifactError,
    ConfigError,
    NonFiniteError,
    ShapeError,
    ValueRangeError,
)
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
from ptsf_torch.learning import InputMap, MultiOutputGP, TrainingData, make_dataset, paper_box

PAPER_D = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])


# ------------------------------------------------------------------------------------ data
def test_paper_grid_dataset():
    """900 points on the 30 x 30 grid over [-2 pi, 2 pi]^2, GP input x1 of the 4-D state, noise
    std 0.01, one offset per Monte Carlo run."""
    g = torch.Generator().manual_seed(0)
    offsets = sample_offsets(3, 2, 15.0, g)
    d = PAPER_D.with_offset(offsets)
    data = make_dataset(d, 3, InputMap("x1", 2, 4), paper_box(), 900, "grid", 0.01, g)
    assert data.inputs.shape == (1, 900, 2) and data.targets.shape == (3, 900, 2)
    assert data.inputs.dtype == data.targets.dtype == F64
    assert data.shared_inputs and data.runs == 3 and data.num_points == 900
    axis = torch.linspace(-2 * math.pi, 2 * math.pi, 30, dtype=F64)
    X = data.inputs[0]
    for k in range(2):
        torch.testing.assert_close(torch.unique(X[:, k]), axis, rtol=0, atol=1e-12)
    assert torch.unique(X, dim=0).shape[0] == 900
    torch.testing.assert_close(data.box, torch.tensor(paper_box(), dtype=F64))
    torch.testing.assert_close(data.noise_std, torch.tensor([0.01, 0.01], dtype=F64))
    # targets = d(x) + noise, d from the paper's closed form plus the run's offset
    q1, q2 = X[:, 0], X[:, 1]
    clean = torch.stack(
        [5 * torch.sin(q1) + 3 * torch.cos(q2), 3 * torch.cos(q1) + 5 * torch.sin(q2) + 30], -1
    )
    clean = clean.unsqueeze(0) + offsets[:, None, :]
    res = data.targets - clean
    assert res.abs().max() < 6 * 0.01
    assert 0.009 < float(res.std()) < 0.011
    assert abs(float(res.mean())) < 0.002


def test_input_map_pads_other_blocks_with_zeros():
    seen = {}

    def d_true(x):
        seen["x"] = x
        return x[..., :2] * 2.0

    g = torch.Generator().manual_seed(1)
    data = make_dataset(d_true, 2, InputMap("x1", 2, 4), [[-1, 1], [-1, 1]], 16, "grid", 0.0, g)
    assert seen["x"].shape == (2, 16, 4)
    assert (seen["x"][..., 2:] == 0).all()
    torch.testing.assert_close(data.targets, 2.0 * data.inputs.expand(2, 16, 2))
    full = make_dataset(
        lambda x: x[..., :2] + x[..., 2:],
        2,
        InputMap("state", 2, 4),
        [[-1, 1]] * 4,
        10,
        "uniform",
        0.0,
        g,
    )
    assert full.inputs.shape == (2, 10, 4)


def test_uniform_dataset_has_per_run_inputs_in_box():
    data = dataset("uniform", runs=3, num_points=50)
    assert data.inputs.shape == (3, 50, 2) and not data.shared_inputs
    assert not torch.equal(data.inputs[0], data.inputs[1])
    assert (data.inputs >= -2).all() and (data.inputs <= 2).all()


def test_make_dataset_argument_errors():
    g = torch.Generator().manual_seed(0)
    imap = InputMap("x1", 2, 4)
    with pytest.raises(ConfigError, match=r"num_points"):
        make_dataset(PAPER_D, 1, imap, paper_box(), 901, "grid", 0.01, g)
    with pytest.raises(ConfigError, match=r"sampling"):
        make_dataset(PAPER_D, 1, imap, paper_box(), 900, "sobol", 0.01, g)
    with pytest.raises(ValueRangeError, match=r"noise_std"):
        make_dataset(PAPER_D, 1, imap, paper_box(), 900, "grid", -0.01, g)
    with pytest.raises(ShapeError, match=r"box"):
        make_dataset(PAPER_D, 1, imap, [[-1, 1]], 900, "grid", 0.01, g)
    with pytest.raises(ConfigError, match=r"input"):
        InputMap("q", 2, 4)


# ------------------------------------------------------------------------------ validation
def _tensors(runs=2, n=10, d=2, m=2):
    g = torch.Generator().manual_seed(0)
    return (
        torch.rand(1, n, d, generator=g, dtype=F64),
        torch.randn(runs, n, m, generator=g, dtype=F64),
        [0.1] * m,
        [[0.0, 1.0]] * d,
    )


@pytest.mark.parametrize("which", ["inputs", "targets"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_training_data_raises(which, bad):
    x, y, s, box = _tensors()
    (x if which == "inputs" else y)[0, 3, 1] = bad
    with pytest.raises(NonFiniteError, match=rf"^{which}:"):
        make_data(x, y, s, box)


def test_mismatched_shapes_raise():
    x, y, s, box = _tensors()
    with pytest.raises(ShapeError, match=r"^targets:"):
        make_data(x, y[:, :9], s, box)
    with pytest.raises(ShapeError, match=r"^inputs:"):
        make_data(x.expand(3, 10, 2), y, s, box)  # 3 input sets for 2 runs
    with pytest.raises(ShapeError, match=r"^inputs:"):
        make_data(x[0], y, s, box)
    with pytest.raises(ShapeError, match=r"^box"):
        make_data(x, y, s, [[0.0, 1.0]])
    with pytest.raises(ShapeError, match=r"^box"):
        make_data(x, y, s, [[1.0, 0.0], [0.0, 1.0]])


def test_wrong_input_dim_at_prediction_raises():
    gp = MultiOutputGP(make_data(*_tensors()))
    with pytest.raises(ShapeError, match=r"^x:"):
        gp.posterior(torch.zeros(2, 5, 3, dtype=F64))
    with pytest.raises(ShapeError, match=r"^x:"):
        gp.posterior(torch.zeros(3, 5, 2, dtype=F64))  # 3 runs for a 2-run model
    with pytest.raises(ShapeError, match=r"^x:"):
        gp.posterior(torch.zeros(2, dtype=F64))
    with pytest.raises(NonFiniteError, match=r"^x:"):
        gp.check_inputs(torch.tensor([[[0.0, float("nan")]]], dtype=F64))
    mean, var = gp.posterior(torch.zeros(1, 4, 2, dtype=F64))  # leading 1 broadcasts over runs
    assert mean.shape == var.shape == (2, 4, 2)


@pytest.mark.parametrize(
    "kwargs,name,exc",
    [
        (dict(lengthscale=0.0), "lengthscale", ValueRangeError),
        (dict(lengthscale=-0.4), "lengthscale", ValueRangeError),
        (dict(lengthscale=float("nan")), "lengthscale", ValueRangeError),
        (dict(lengthscale=[0.4, -0.1], ard=True), "lengthscale", ValueRangeError),
        (dict(lengthscale=[0.4, 0.5]), "lengthscale", ShapeError),  # 2 values, no ARD
        (dict(noise_std=0.0), "noise_std", ValueRangeError),
        (dict(noise_std=-0.01), "noise_std", ValueRangeError),
        (dict(signal_std=0.0), "signal_std", ValueRangeError),
        (dict(kernel="rq", rq_alpha=-1.0), "rq_alpha", ValueRangeError),
        (dict(kernel="periodic"), "kernel", ConfigError),
        (dict(variance_mode="love"), "variance_mode", ConfigError),
    ],
)
def test_invalid_hyperparameters_raise(kwargs, name, exc):
    data = make_data(*_tensors())
    with pytest.raises(exc, match="^" + name.replace(".", r"\.") + ":"):
        MultiOutputGP(data, **kwargs)


# ----------------------------------------------------------------------------- persistence
def _custom_gp():
    """rq, ARD, cached variance, learnt noise, per-run inputs, distinct hyperparameters per
    (run, output): everything that load() has to restore."""
    data = dataset("uniform", runs=2, num_points=30, noise=0.05)
    gp = MultiOutputGP(
        data,
        kernel="rq",
        ard=True,
        lengthscale=[0.5, 0.9],
        signal_std=1.3,
        rq_alpha=2.5,
        learn_noise=True,
        variance_mode="cached",
    )
    with torch.no_grad():
        base = gp.model.covar_module.base_kernel
        base.lengthscale = torch.tensor(
            [[[[0.5, 0.9]], [[0.6, 1.1]]], [[[0.7, 0.4]], [[1.2, 0.8]]]], dtype=F64
        )
        base.alpha = torch.tensor([[[2.5], [0.7]], [[1.5], [4.0]]], dtype=F64)
        gp.model.covar_module.outputscale = torch.tensor([[1.69, 0.5], [2.0, 0.9]], dtype=F64)
        gp.likelihood.noise = torch.tensor([[[0.01], [0.02]], [[0.03], [0.04]]], dtype=F64)
    return gp


def test_save_load_round_trip(tmp_path):
    gp = _custom_gp()
    path = tmp_path / "sub" / "gp.pt"
    gp.save(path)
    assert path.exists()
    loaded = MultiOutputGP.load(path)
    xq = -2 + 4 * torch.rand(2, 20, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    with torch.no_grad():
        m0, v0 = gp.posterior(xq)
        m1, v1 = loaded.posterior(xq)
    assert torch.equal(m0, m1) and torch.equal(v0, v1)
    assert loaded.hyperparameters() == gp.hyperparameters()
    assert (loaded.kernel_name, loaded.ard, loaded.learn_noise, loaded.variance_mode) == (
        "rq",
        True,
        True,
        "cached",
    )
    assert loaded.likelihood.raw_noise.requires_grad
    for a in ("inputs", "targets", "noise_std", "box"):
        assert torch.equal(getattr(loaded.data, a), getattr(gp.data, a))
    # the checkpoint is plain tensors and builtins: loadable with weights_only=True
    state = torch.load(path, weights_only=True)
    assert isinstance(state, dict) and state["format"] == "ptsf_torch.gp/2"
    assert all(isinstance(v, torch.Tensor) for v in state["model"].values())


def test_load_rejects_foreign_checkpoint(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"format": "something/else", "model": {}}, path)
    with pytest.raises(ArtifactError, match=rf"^GP checkpoint {re.escape(str(path))}: format"):
        MultiOutputGP.load(path)
    torch.save([1, 2, 3], path)
    with pytest.raises(ArtifactError, match=r"expected a dict \(got 'list'\)"):
        MultiOutputGP.load(path)


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # raw pickle.dump file
@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_load_refuses_malicious_pickle(tmp_path, writer):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    payload = {"format": "ptsf_torch.gp/1", "model": _Evil(marker)}
    if writer == "torch.save":
        torch.save(payload, path)
    else:
        with open(path, "wb") as fh:
            pickle.dump(payload, fh)
    with pytest.raises(ArtifactError, match=re.escape(str(path))) as info:
        MultiOutputGP.load(path)
    assert not marker.exists()
    assert "weights_only" not in str(info.value) and "\n" not in str(info.value)
    # the payload is live: an unsafe load would have run it (proves the check above can fail)
    if writer == "torch.save":
        torch.load(path, weights_only=False)
    else:
        pickle.loads(path.read_bytes())
    assert marker.exists()


def test_training_data_dataclass_properties():
    x, y, s, box = _tensors(runs=3)
    data = make_data(x, y, s, box)
    assert isinstance(data, TrainingData)
    assert (data.runs, data.num_points, data.shared_inputs) == (3, 10, True)


# ------------------------------------------------------------- integrity of saved GPs (issue 18)
RAW_LS = "covar_module.base_kernel.raw_lengthscale"


def _ls_bytes(gp) -> bytes:
    return gp.model.covar_module.base_kernel.raw_lengthscale.detach().contiguous().numpy().tobytes()


def _flip_in_file(path, needle: bytes, bit: int) -> None:
    """Flip ``bit`` of ``needle`` where it lies in the file (the zip member's CRC is now wrong)."""
    raw = bytearray(path.read_bytes())
    at = raw.find(needle)
    assert at >= 0 and raw.find(needle, at + 1) < 0
    raw[at + bit // 8] ^= 1 << (bit % 8)
    path.write_bytes(bytes(raw))


def _flip_in_member(path, needle: bytes, bit: int) -> None:
    """Rewrite the zip with ``bit`` of the member holding ``needle`` flipped and every CRC
    correct: only the integrity hash can tell."""
    with zipfile.ZipFile(path) as archive:
        members = [(i.filename, archive.read(i.filename)) for i in archive.infolist()]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        for name, data in members:
            if data == needle:
                data = bytearray(data)
                data[bit // 8] ^= 1 << (bit % 8)
            archive.writestr(name, bytes(data))


def _one_line_naming(err: pytest.ExceptionInfo, path) -> str:
    text = str(err.value)
    assert str(path) in text and "\n" not in text and "weights_only" not in text, text
    return text


@pytest.mark.parametrize("bit", [42, 62])  # a low mantissa bit; the exponent (was: Cholesky fail)
@pytest.mark.parametrize("how", ["in_file", "crc_rewritten", "altered_after_sealing"])
def test_load_refuses_a_flipped_lengthscale_bit(tmp_path, how, bit):
    from ptsf_torch.core.integrity import seal

    gp = MultiOutputGP(dataset("grid", runs=2, num_points=36, noise=0.05), lengthscale=0.4883)
    path = tmp_path / "gp.pt"
    needle = _ls_bytes(gp)
    if how == "altered_after_sealing":
        state = seal(gp.state())
        flipped = state["model"][RAW_LS].clone()
        flipped.view(torch.int64).bitwise_xor_(1 << bit)
        state["model"][RAW_LS] = flipped  # after sealing: the hash no longer matches
        torch.save(state, path)
    else:
        gp.save(path)
        (_flip_in_file if how == "in_file" else _flip_in_member)(path, needle, bit)
    # the damage is real: a plain safe load reads another lengthscale without any error
    tampered = torch.load(path, weights_only=True)["model"][RAW_LS]
    assert tampered.numpy().tobytes() != needle
    with pytest.raises(ArtifactError, match="integrity check failed") as info:
        MultiOutputGP.load(path)
    _one_line_naming(info, path)


def test_load_refuses_200_flipped_bytes(tmp_path):
    """200 random bytes flipped in a 0.7 MB checkpoint (the first damage of a few seeds that a
    plain safe torch.load reads without an error, with training data off)."""
    gp = MultiOutputGP(dataset("grid", runs=50, num_points=900, noise=0.05))
    path = tmp_path / "gp.pt"
    gp.save(path)
    intact = path.read_bytes()
    for seed in range(20):
        raw = bytearray(intact)
        rng = random.Random(seed)
        for i in rng.sample(range(len(raw)), 200):
            raw[i] ^= rng.randrange(1, 256)
        path.write_bytes(bytes(raw))
        try:
            silent = torch.load(path, weights_only=True)
        except Exception:  # noqa: BLE001 - this damage torch notices; look for a silent one
            continue
        break
    else:
        pytest.fail("no silent damage among the seeds")
    off = (silent["targets"] - gp.data.targets).abs().nan_to_num(nan=float("inf")).max()
    assert off > 0.01  # torch.load alone would have given wrong training data
    with pytest.raises(ArtifactError, match="integrity check failed") as info:
        MultiOutputGP.load(path)
    _one_line_naming(info, path)


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        ("missing", "no such file"),
        ("directory", "got a directory"),
        ("empty", "got an empty file"),
        ("truncated_half", "expected a zip archive"),
        ("truncated_tail", "expected a zip archive"),
        ("raw_pickle", "expected a zip archive"),
        ("garbage", "expected a zip archive"),
        ("list", "expected a dict"),
        ("missing_key", "missing \\['inputs'\\]"),
    ],
)
def test_load_damaged_file_raises_artifact_error(tmp_path, damage, reason):
    from ptsf_torch.core.integrity import seal

    gp = MultiOutputGP(dataset("grid", runs=2, num_points=36, noise=0.05))
    path = tmp_path / "gp.pt"
    gp.save(path)
    raw = path.read_bytes()
    if damage == "missing":
        path.unlink()
    elif damage == "directory":
        path.unlink()
        path.mkdir()
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated_half":
        path.write_bytes(raw[: len(raw) // 2])
    elif damage == "truncated_tail":
        path.write_bytes(raw[:-10])
    elif damage == "raw_pickle":  # a valid state, pickled without torch's zip container
        path.write_bytes(pickle.dumps(seal(gp.state())))
    elif damage == "garbage":
        path.write_bytes(b"definitely not a checkpoint")
    elif damage == "list":
        torch.save([1, 2, 3], path)
    else:
        state = gp.state()
        del state["inputs"]
        torch.save(seal(state), path)
    with pytest.raises(ArtifactError, match=reason) as info:
        MultiOutputGP.load(path)
    _one_line_naming(info, path)


@pytest.mark.parametrize("version", ["gp/2", "gp/1"])
def test_load_file_without_hash_warns_and_loads(tmp_path, version):
    """Files written before sealing (no "sha256") still load, with a warning."""
    from ptsf_torch.core.integrity import UnsealedFileWarning

    gp = MultiOutputGP(dataset("uniform", runs=2, num_points=30, noise=0.05), lengthscale=0.7)
    state = gp.state()
    del state["constructor_args"]  # as written before this key existed
    if version == "gp/1":  # 0.1: zero mean, no prior-mean keys, no mean parameter
        state["format"] = "ptsf_torch.gp/1"
        for key in ("structure", "prior_mean", "mean_estimate", "mean_value"):
            del state[key]
        del state["model"]["mean_module.constant"]
    path = tmp_path / "old.pt"
    torch.save(state, path)
    with pytest.warns(UnsealedFileWarning, match="no integrity hash"):
        loaded = MultiOutputGP.load(path)
    xq = -2 + 4 * torch.rand(2, 20, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    with torch.no_grad():
        torch.testing.assert_close(loaded.posterior(xq), gp.posterior(xq), rtol=0, atol=1e-12)


def test_sealed_file_loads_without_warning(tmp_path):
    gp = MultiOutputGP(dataset("grid", runs=2, num_points=36, noise=0.05))
    gp.save(tmp_path / "gp.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MultiOutputGP.load(tmp_path / "gp.pt")
    assert isinstance(torch.load(tmp_path / "gp.pt", weights_only=True)["sha256"], str)


@pytest.mark.parametrize("structure", ["auto", "dense"])
def test_save_load_keeps_structure_and_posterior(tmp_path, structure):
    """On a shared grid with rbf, "auto" takes the Kronecker path and "dense" the Cholesky one:
    the loaded model takes the same one."""
    gp = MultiOutputGP(dataset("grid", runs=2, num_points=36, noise=0.05), structure=structure)
    gp.save(tmp_path / "gp.pt")
    loaded = MultiOutputGP.load(tmp_path / "gp.pt")
    assert loaded.structure == structure
    assert loaded._constructor_kwargs() == gp._constructor_kwargs()
    xq = -2 + 4 * torch.rand(2, 20, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    with torch.no_grad():
        torch.testing.assert_close(loaded.posterior(xq), gp.posterior(xq), rtol=0, atol=1e-12)
        assert ("kron" in loaded.posterior_cache()) == (structure == "auto")


def test_state_saves_every_constructor_argument():
    """Each constructor argument is saved by name (``constructor_args``), restored from the
    GPyTorch state dict (hyperparameter values), from the data, or given again (code)."""
    import inspect

    gp = _custom_gp()
    state = gp.state()
    saved = set(state["constructor_args"])
    assert saved == set(gp._constructor_kwargs()) - {"mean_function"}
    assert all(name in state for name in saved)
    in_state_dict = {"lengthscale", "signal_std", "noise_std", "rq_alpha"}
    other = {"self", "data", "mean_function", "_estimate_mean"}
    params = set(inspect.signature(MultiOutputGP.__init__).parameters)
    assert params == saved | in_state_dict | other, params - saved - in_state_dict - other


def test_training_data_hash_is_canonical():
    """The same values give one hash in float32 and float64; any value, shape or field change
    gives another (metrics.json artifacts.training_data)."""
    inputs = torch.tensor([[[0.0, 0.5], [1.0, -0.25]]], dtype=F64)
    targets = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]], dtype=F64)
    box = torch.tensor([[-1.0, 1.0], [-1.0, 1.0]], dtype=F64)
    noise = torch.tensor([0.01, 0.01], dtype=F64)
    digest = TrainingData(inputs, targets, noise, box).sha256()
    assert len(digest) == 64
    same = TrainingData(inputs.float(), targets.float(), noise, box.float())
    assert same.sha256() == digest
    other = [
        TrainingData(inputs, targets + 1e-12, noise, box),
        TrainingData(inputs, targets, noise * 2, box),
        TrainingData(inputs, targets, noise, box * 2),
        TrainingData(inputs.expand(2, 2, 2), targets.expand(2, 2, 2), noise, box),
        # the same bytes as another data set: 2 runs of 1 point each instead of 1 run of 2
        TrainingData(inputs.reshape(2, 1, 2), targets.reshape(2, 1, 2), noise, box),
    ]
    assert len({d.sha256() for d in other} | {digest}) == 6
