"""Streaming results (issue 18, item 11): with ``sim.batch_size`` the rollouts are reduced batch by
batch to per-run facts (metrics.reduce_rollout and friends) and summarised from those, so the
whole metrics dict, rollouts.npz and the figures equal the unbatched study's, while no record
of all runs is ever kept."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import ptsf_torch.study.experiment as experiment
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.train import run
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty, sample_offsets
from ptsf_torch.learning import ErrorBound, InputMap, MultiOutputGP, make_dataset, paper_box
from ptsf_torch.safety.blowup import WindowSchedule
from ptsf_torch.sim.metrics import (
    concat_reductions,
    ptsf_metrics,
    reduce_rollout,
    rollout_summary,
    summarise_rollout,
    summarise_windows,
    window_reduction,
)
from ptsf_torch.sim.rollout import Fault, Rollout

D = torch.float64
#: 12 runs in batches of 5 (5, 5, 2); two short windows, the second cut by the 0.12 s horizon
SMALL = [
    "+experiment=two_link",
    "runs=12",
    "sim.horizon=0.12",
    "safety.windows=[[0.0,0.05],[0.05,0.1]]",
    "data.num_points=100",
    "bound.test_points=50",
    "bound.check_resolution=41",
    "progress=false",
    "output.formats=[png]",
    "output.plot_runs=7",
]
#: metrics that legitimately differ between identical runs (wall-clock, memory, paths)
VOLATILE = ("timings_s", "peak_rss_gib", "platform", "git_revision")


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=SMALL + list(overrides))


def _stable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in VOLATILE}


# ------------------------------------------------------------------------- the whole experiment
@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    """The same study unbatched and with sim.batch_size=5 (figures on: the batched path keeps
    the first 7 runs, which span two batches, and the ratio figure's worst run)."""
    one, batched = tmp_path_factory.mktemp("one"), tmp_path_factory.mktemp("batched")
    run(_cfg(), one)
    run(_cfg("sim.batch_size=5"), batched)
    return one, batched


def test_batched_metrics_equal_unbatched(studies):
    one, batched = studies
    a = json.loads((one / "metrics.json").read_text())
    b = json.loads((batched / "metrics.json").read_text())
    assert _stable(a) == _stable(b)
    assert a["controllers"]["ptsgpc"]["ptsf_rate"][1] is not None  # both windows were checked
    assert "between_samples" in a["controllers"]["ptsgpc"]
    assert "trajectory" in a["gp"]


def test_batched_arrays_equal_unbatched_and_spool_removed(studies):
    one, batched = studies
    a, b = np.load(one / "rollouts.npz"), np.load(batched / "rollouts.npz")
    assert a.files == b.files  # same keys in the same order
    for key in a.files:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key
    assert a["ptsgpc/x"].shape[0] == 12
    assert not (batched / "rollouts").exists()  # the per-batch spool is joined and removed


def test_batched_figures_equal_unbatched(studies):
    one, batched = studies
    names = json.loads((one / "metrics.json").read_text())["figures"]
    assert "gp_bound_ratio.png" in names and "barriers.png" in names
    for name in names:
        assert (one / name).read_bytes() == (batched / name).read_bytes(), name


def test_batched_run_controllers_is_lazy_and_indexable():
    from ptsf_torch.app.compose import build_setup

    setup, specs = build_setup(_cfg("sim.batch_size=5"))
    specs = {"nominal": specs["nominal"]}
    lazy = experiment.run_controllers(setup, specs)
    assert isinstance(lazy, experiment.BatchedRollouts) and list(lazy) == ["nominal"]
    assert "rollout_nominal" not in setup.timings  # nothing simulated yet
    full = lazy["nominal"]
    setup.batch_size = None
    one = experiment.run_controllers(setup, specs)["nominal"]
    assert full.x.shape[0] == 12 and torch.equal(full.x, one.x) and torch.equal(full.u, one.u)


# ------------------------------------------------------------------- reductions of run batches
def _split(R: int, sizes):
    starts = np.cumsum([0, *sizes])[:-1]
    return [slice(int(s), int(s) + n) for s, n in zip(starts, sizes)]


def test_window_reductions_of_batches_summarise_to_ptsf_metrics():
    gen = torch.Generator().manual_seed(0)
    R, T = 11, 40
    t = torch.linspace(0, 0.4, T + 1, dtype=D)
    h = torch.randn(R, T + 1, 3, generator=gen, dtype=D) + 1.0
    fault_time = torch.full((R,), math.nan, dtype=D)
    fault_time[[2, 9]] = torch.tensor([0.05, 0.3], dtype=D)
    checks = {
        "infeasible": torch.rand(R, T, generator=gen) < 0.05,
        "gain_violated": torch.rand(R, T, 3, generator=gen) < 0.05,
        "bound_ok": torch.rand(R, T, generator=gen) > 0.02,
    }
    schedule = WindowSchedule([(0.0, 0.1), (0.1, 0.4), (0.5, 0.1)], 10.0)  # cut, after horizon
    whole = ptsf_metrics(h, t, schedule, 1e-3, fault_time, checks)
    for sizes in ([11], [1] * 11, [5, 5, 1], [3, 8]):
        parts = [
            window_reduction(
                h[s], t, schedule, 1e-3, fault_time[s], {k: v[s] for k, v in checks.items()}
            )
            for s in _split(R, sizes)
        ]
        assert summarise_windows(concat_reductions(parts), t, schedule) == whole, sizes


def _rollout(R: int, T: int, gen) -> Rollout:
    t = torch.linspace(0, T * 0.01, T + 1, dtype=D)
    x = torch.randn(R, T + 1, 4, generator=gen, dtype=D)
    info = {
        "infeasible": torch.rand(R, T, generator=gen) < 0.1,
        "qp_failed": torch.rand(R, T, generator=gen) < 0.05,
        "cap_active": torch.rand(R, T, 2, generator=gen) < 0.3,
        "gain_violated": torch.rand(R, T, 2, generator=gen) < 0.05,
        "no_feasible_gains": torch.rand(R, T, generator=gen) < 0.3,
        "farkas": torch.rand(R, T, 3, generator=gen, dtype=torch.float32),
        "fault": torch.zeros(R, dtype=torch.bool),
        "fault_time": torch.full((R,), math.nan, dtype=D),
    }
    faults = [Fault(3, 0.12, "non-finite state 'x'"), Fault(R - 1, 0.05, "non-finite input")]
    for f in faults:
        info["fault"][f.run], info["fault_time"][f.run] = True, f.time
    u = torch.randn(R, T, 2, generator=gen, dtype=D)
    return Rollout(t, x, u, info, sorted(faults, key=lambda f: (f.time, f.run)))


def _batch(ro: Rollout, s: slice) -> Rollout:
    faults = [
        Fault(f.run - s.start, f.time, f.what) for f in ro.faults if s.start <= f.run < s.stop
    ]
    info = {k: v[s] for k, v in ro.info.items()}
    return Rollout(ro.t, ro.x[s], ro.u[s], info, faults)


def test_rollout_reductions_of_batches_summarise_to_rollout_summary():
    """Every entry (rates, counts, minima, cap times, Farkas examples, faults renumbered, RMSE)
    of rollout_summary from batches of 1, 4 or 9 runs."""
    gen = torch.Generator().manual_seed(1)
    R, T = 9, 30
    ro = _rollout(R, T, gen)
    h = ro.x[..., :2] + 1.5
    q_ref = torch.zeros(T + 1, 2, dtype=D)
    schedule = WindowSchedule([(0.0, 0.1), (0.1, 0.4)], 10.0)
    bound_ok = torch.rand(R, T, generator=gen) > 0.02
    whole = rollout_summary(ro, h, q_ref, 2, schedule, 1e-3, bound_ok)
    assert whole["faulted_runs"][0]["run"] == R - 1 and whole["farkas_examples"][0]
    for sizes in ([1] * 9, [4, 4, 1], [2, 7]):
        parts = [
            reduce_rollout(_batch(ro, s), h[s], q_ref, 2, schedule, 1e-3, bound_ok[s])
            for s in _split(R, sizes)
        ]
        assert summarise_rollout(concat_reductions(parts), ro.t, schedule) == whole, sizes


def _tensors(tree):
    if torch.is_tensor(tree):
        yield tree
    elif isinstance(tree, dict | list):
        for value in tree.values() if isinstance(tree, dict) else tree:
            yield from _tensors(value)


def test_rollout_reduction_keeps_no_view_of_the_records():
    """A view (e.g. one column of the (R, T, rows) Farkas record) would keep a batch's whole
    record alive until the end of the study: every reduced tensor owns its storage."""
    gen = torch.Generator().manual_seed(3)
    ro = _rollout(5, 30, gen)
    red = reduce_rollout(
        ro,
        ro.x[..., :2] + 1.5,
        torch.zeros(31, 2, dtype=D),
        2,
        WindowSchedule([(0.0, 0.1), (0.1, 0.4)], 10.0),
        1e-3,
    )
    for t in _tensors(red):
        assert t.untyped_storage().nbytes() == t.numel() * t.element_size(), tuple(t.shape)


def test_tracking_rmse_from_per_run_sums_matches_the_pooled_mean():
    gen = torch.Generator().manual_seed(2)
    ro = _rollout(6, 20, gen)
    ro.info["fault"][:] = False
    ro.info["fault_time"][:] = math.nan
    ro.faults = []
    q_ref = torch.randn(21, 2, generator=gen, dtype=D)
    s = rollout_summary(ro, ro.x[..., :2], q_ref, 2, WindowSchedule([(0.0, 0.1)], 10.0), 1e-3)
    pooled = math.sqrt(float((ro.x[..., :2] - q_ref).pow(2).mean()))
    assert s["tracking_rmse"] == pytest.approx(pooled, rel=1e-14)


# ----------------------------------------------------------------------------- GP quality chunks
def test_gp_quality_test_points_in_run_chunks_bit_identical(monkeypatch):
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    R = 7
    d = unc.with_offset(sample_offsets(R, 2, 15.0, torch.Generator().manual_seed(0)))
    imap = InputMap("x1", 2, 4)
    data = make_dataset(d, R, imap, paper_box(), 100, "grid", generator=torch.Generator())
    gp = MultiOutputGP(data)
    bound = ErrorBound.from_gp(gp, generator=torch.Generator().manual_seed(1))

    def quality():
        gen = torch.Generator().manual_seed(3)
        return experiment._pointwise_quality(gp, bound, d, imap, 40, gen)

    one = quality()
    monkeypatch.setattr(experiment, "GP_QUALITY_CHUNK", 3)  # chunks of 3, 3 and 1 runs
    chunked = quality()
    # the same points (one generator stream drawn chunk by chunk): counts and maxima exact,
    # sums over chunks equal up to the order of the additions
    for key in ("test_points_per_run", "pointwise_coverage", "pointwise_coverage_per_output"):
        assert chunked[key] == one[key], key
    assert chunked["max_abs_error"] == one["max_abs_error"]
    for key in ("test_rmse", "mean_eta"):
        assert chunked[key] == pytest.approx(one[key], rel=1e-13, abs=0), key
    assert 0 < one["pointwise_coverage"] <= 1 and min(one["test_rmse"]) > 0


def test_gp_quality_matches_an_independent_pooled_recomputation():
    """The streamed statistics against a direct computation over all (run, point) pairs."""
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    R, Q = 5, 30
    d = unc.with_offset(sample_offsets(R, 2, 15.0, torch.Generator().manual_seed(0)))
    imap = InputMap("x1", 2, 4)
    data = make_dataset(d, R, imap, paper_box(), 64, "grid", generator=torch.Generator())
    gp = MultiOutputGP(data)
    bound = ErrorBound.from_gp(gp, generator=torch.Generator().manual_seed(1))
    got = experiment._pointwise_quality(gp, bound, d, imap, Q, torch.Generator().manual_seed(4))
    box = gp.data.box
    u = torch.rand(R, Q, 2, generator=torch.Generator().manual_seed(4), dtype=D)
    x = box[:, 0] + u * (box[:, 1] - box[:, 0])
    with torch.no_grad():  # the path the quality report takes (Kronecker on a grid)
        mean, var = gp.posterior(x)
    err = (d(imap.to_state(x)) - mean).abs()
    eta = bound.eta(var.sqrt())
    assert got["test_rmse"] == pytest.approx(err.pow(2).mean((0, 1)).sqrt().tolist(), rel=1e-13)
    assert got["pointwise_coverage"] == float((err <= eta).all(-1).double().mean())
    assert got["max_abs_error"] == err.amax((0, 1)).tolist()
    assert got["mean_eta"] == pytest.approx(eta.mean((0, 1)).tolist(), rel=1e-13)


def test_training_data_in_run_chunks_bit_identical(monkeypatch):
    """learning.data evaluates d chunk by chunk of runs: the same targets as one evaluation."""
    import ptsf_torch.learning.data as data_mod

    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    R = 7
    d = unc.with_offset(sample_offsets(R, 2, 15.0, torch.Generator().manual_seed(0)))
    imap = InputMap("x1", 2, 4)

    def targets():
        gen = torch.Generator().manual_seed(9)
        return make_dataset(d, R, imap, paper_box(), 100, "uniform", 0.05, gen).targets

    one = targets()
    monkeypatch.setattr(data_mod, "DATA_CHUNK_RUNS", 3)
    assert torch.equal(targets(), one)
    # and against the closed form: d at the inputs plus the noise of the same stream
    gen = torch.Generator().manual_seed(9)
    box = torch.tensor(paper_box(), dtype=D)
    x = box[:, 0] + torch.rand(R, 100, 2, generator=gen, dtype=D) * (box[:, 1] - box[:, 0])
    noise = torch.randn(R, 100, 2, generator=gen, dtype=D) * 0.05
    assert torch.equal(one, d(imap.to_state(x)) + noise)


def test_uniform_check_in_run_chunks_bit_identical(monkeypatch):
    import ptsf_torch.learning.coverage as coverage

    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    R = 7
    d = unc.with_offset(sample_offsets(R, 2, 15.0, torch.Generator().manual_seed(0)))
    imap = InputMap("x1", 2, 4)
    data = make_dataset(d, R, imap, paper_box(), 100, "grid", generator=torch.Generator())
    gp = MultiOutputGP(data)
    bound = ErrorBound.from_gp(gp, generator=torch.Generator().manual_seed(1))

    def check():
        out = coverage.uniform_check(gp, bound, d, imap, resolution=31, keep_maps=True)
        out["per_run"] = out["per_run"].tolist()
        out["map"] = {k: v.tolist() if torch.is_tensor(v) else v for k, v in out["map"].items()}
        return out

    one = check()
    monkeypatch.setattr(coverage, "RUN_CHUNK", 3)  # chunks of 3, 3 and 1 runs
    assert check() == one


def test_between_samples_chunks_and_barrier_blocks_equal_one_batch(monkeypatch):
    """The between-samples re-check in chunks of runs (BETWEEN_SAMPLES_CHUNK) with the barrier
    in blocks of runs (BETWEEN_SAMPLES_BARRIER_RUNS) gives bit-identical per-run facts to one
    chunk of all 12 runs with one barrier call."""
    from ptsf_torch.app.compose import build_setup

    setup, specs = build_setup(_cfg())
    ro = experiment.run_controllers(setup, {"oracle": specs["oracle"]})["oracle"]
    with torch.no_grad():
        h = setup.barrier(ro.x[..., : setup.system.block_dim])
    results = []
    for chunk, block in ((12, 12), (5, 2), (1, 1)):
        monkeypatch.setattr(experiment, "BETWEEN_SAMPLES_CHUNK", chunk)
        monkeypatch.setattr(experiment, "BETWEEN_SAMPLES_BARRIER_RUNS", block)
        results.append(experiment._between_samples(setup, ro, h))
    for other in results[1:]:
        _assert_identical(results[0], other)
    assert results[0]["runs"] == 12 and bool((results[0]["end_error"] > 0).all())


def _assert_identical(a, b) -> None:
    """Nested dicts / lists of tensors and numbers: equal, tensors bit for bit (NaN == NaN)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_identical(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_identical(x, y)
    elif torch.is_tensor(a):
        assert a.dtype == b.dtype and torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0))
        assert torch.equal(a.isnan(), b.isnan()) if a.is_floating_point() else True
    else:
        assert a == b
