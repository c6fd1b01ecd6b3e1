"""The uniform check of the error bound (learning.coverage): Lemma 1 per run, for all x.

References are independent: functions drawn from the GP prior (random Fourier features of the
rbf kernel, exact in distribution as the number of features grows) must be covered in at least
1 - m delta of the runs; a planted violation (a large constant under a zero-mean prior with
sigma_f = 1, the paper's situation) must be flagged.
"""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.learning import ErrorBound, MultiOutputGP, TrainingData, grid_points
from ptsf_torch.learning.coverage import (
    WorstRatio,
    bound_ratio,
    check_points,
    ratio_summary,
    uniform_check,
)
from ptsf_torch.learning.data import InputMap

F64 = torch.float64
LS = 0.5


class PriorSamples:
    """R functions of a 1-D input, f_r(q) = sqrt(2/F) sum_i a_ri cos(w_ri q + b_ri) with
    w ~ N(0, 1/l^2), b ~ U[0, 2 pi], a ~ N(0, 1): approximately samples of GP(0, rbf(l, 1)),
    plus ``offset``. Called on states (R, Q, 2) (position, velocity)."""

    def __init__(self, runs: int, seed: int, features: int = 2000, offset: float = 0.0):
        g = torch.Generator().manual_seed(seed)
        self.w = torch.randn(runs, features, generator=g, dtype=F64) / LS
        self.b = 2 * math.pi * torch.rand(runs, features, generator=g, dtype=F64)
        self.a = torch.randn(runs, features, generator=g, dtype=F64)
        self.scale = math.sqrt(2.0 / features)
        self.offset = offset

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        q = x[..., :1]  # (R, Q, 1)
        feats = torch.cos(q * self.w.unsqueeze(1) + self.b.unsqueeze(1))  # (R, Q, F)
        f = self.scale * (feats * self.a.unsqueeze(1)).sum(-1, keepdim=True)
        return f + self.offset


def _fit(d, runs: int, prior_mean: str = "zero", n: int = 21, noise: float = 0.05, seed=0):
    box = torch.tensor([[-3.0, 3.0]], dtype=F64)
    X = grid_points(box, n).unsqueeze(0)  # (1, n, 1)
    imap = InputMap("x1", 1, 2)
    g = torch.Generator().manual_seed(seed + 100)
    y = d(imap.to_state(X).expand(runs, -1, -1)) + noise * torch.randn(runs, n, 1, generator=g)
    data = TrainingData(X, y, torch.tensor([noise], dtype=F64), box)
    gp = MultiOutputGP(data, lengthscale=LS, signal_std=1.0, prior_mean=prior_mean)
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(seed))
    return gp, bound, imap


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_prior_samples_are_covered_in_at_least_one_minus_delta_of_runs(seed):
    runs = 40
    d = PriorSamples(runs, seed)
    gp, bound, imap = _fit(d, runs, seed=seed)
    out = uniform_check(gp, bound, d, imap, resolution=601)
    assert out["coverage"] >= 1 - bound.delta  # m = 1
    assert out["per_run"].shape == (runs,)
    # the ratio is an actual measurement, not a constant: errors are O(noise), far below eta
    assert 0 < out["worst"]["value"] < 1


def test_a_planted_constant_under_a_zero_mean_prior_is_flagged():
    runs = 10
    d = PriorSamples(runs, 3, offset=30.0)  # far outside GP(0, k) with sigma_f = 1
    gp, bound, imap = _fit(d, runs)
    out = uniform_check(gp, bound, d, imap, resolution=601, keep_maps=True)
    assert out["coverage"] < 1 - bound.delta
    worst = out["worst"]
    assert worst["value"] > 1
    # where it fails: beyond the last data point the mean reverts to 0 -> near the box edge
    assert abs(worst["input"][0]) > 2.5
    # the map is that run's ratio at the check points and its maximum is the run's worst ratio
    assert out["map"]["run"] == worst["run"]
    assert out["map"]["points"].shape == (601, 1)
    assert float(out["map"]["ratio"].max()) == pytest.approx(worst["value"], rel=1e-6)
    # the same data with an estimated constant prior mean: the assumption fits again
    fixed, bound_c, _ = _fit(d, runs, prior_mean="constant")
    assert uniform_check(fixed, bound_c, d, imap, resolution=601)["coverage"] >= 0.99


def test_uniform_coverage_is_per_run_not_pooled():
    # run 0 fails at one point out of 5, run 1 nowhere: pooled pointwise 0.9, uniform 0.5
    ratio = torch.full((2, 5, 1), 0.5, dtype=F64)
    ratio[0, 3, 0] = 1.5
    s = ratio_summary(ratio)
    assert s["coverage"] == 0.5
    assert float((ratio <= 1).double().mean()) == 0.9
    assert s["per_run"].tolist() == [1.5, 0.5]
    assert s["worst"] == {"value": 1.5, "run": 0, "output": 0, "point": 3}


def test_joint_over_outputs_and_worst_location():
    ratio = torch.zeros(3, 4, 2, dtype=F64)
    ratio[1, 2, 1] = 2.0  # output 2 of run 1
    ratio[2, 0, 0] = 1.0  # exactly 1: covered (<=)
    inputs = torch.arange(8, dtype=F64).reshape(1, 4, 2)
    s = ratio_summary(ratio, inputs)
    assert s["coverage"] == pytest.approx(2 / 3)
    assert s["coverage_per_output"] == [1.0, pytest.approx(2 / 3)]
    assert s["worst"]["run"] == 1 and s["worst"]["output"] == 1 and s["worst"]["point"] == 2
    assert s["worst"]["input"] == [4.0, 5.0]


def test_streaming_over_chunks_equals_one_block():
    g = torch.Generator().manual_seed(0)
    ratio = torch.rand(4, 50, 3, generator=g, dtype=F64) * 2
    acc = WorstRatio(4, 3, F64, "cpu")
    for start in range(0, 50, 7):
        acc.update(ratio[:, start : start + 7], start)
    a, b = acc.summary(), ratio_summary(ratio)
    assert torch.equal(a["per_run"], b["per_run"])
    assert a["worst"] == b["worst"] and a["coverage"] == b["coverage"]


def test_bound_ratio_handles_zero_bounds():
    err = torch.tensor([0.0, 1.0, 0.5], dtype=F64)
    eta = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    assert bound_ratio(err, eta).tolist() == [0.0, math.inf, 0.5]


def test_check_points_grid_and_sobol():
    box = torch.tensor([[-1.0, 1.0], [0.0, 2.0]], dtype=F64)
    x, info = check_points(box, resolution=5)
    assert x.shape == (25, 2) and info == {"method": "grid", "resolution": 5, "points": 25}
    assert x.amin(0).tolist() == [-1.0, 0.0] and x.amax(0).tolist() == [1.0, 2.0]  # edges in
    box4 = torch.tensor([[0.0, 1.0]] * 3 + [[-2.0, 2.0]], dtype=F64)
    x4, info4 = check_points(box4, points=64, seed=3)
    assert info4["method"] == "sobol" and x4.shape == (64 + 16, 4)
    assert ((x4 >= box4[:, 0]) & (x4 <= box4[:, 1])).all()
    corners = x4[-16:]
    assert ((corners == box4[:, 0]) | (corners == box4[:, 1])).all()
    again, _ = check_points(box4, points=64, seed=3)
    assert torch.equal(x4, again)  # seeded: reproducible


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"resolution": 1}, "resolution"),
        ({"resolution": 2.5}, "resolution"),
        ({"points": 0}, "points"),
    ],
)
def test_check_points_bad_input(kwargs, key):
    box = torch.tensor([[0.0, 1.0]], dtype=F64)
    with pytest.raises(ConfigError, match=rf"^{key}: expected an integer"):
        check_points(box, **kwargs)


@pytest.mark.parametrize("structure", ["auto", "dense"])
@pytest.mark.parametrize("prior_mean", ["zero", "constant"])
def test_posterior_grid_equals_the_pointwise_posterior(structure, prior_mean):
    from learning_helpers import dataset

    gp = MultiOutputGP(dataset("grid", runs=3), structure=structure, prior_mean=prior_mean)
    axes = [torch.linspace(-2.5, 2.5, 7, dtype=F64), torch.linspace(-1.0, 3.0, 5, dtype=F64)]
    pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(1, -1, 2)
    with torch.no_grad():  # the Kronecker path applies outside autograd only
        assert ("kron" in gp.posterior_cache()) == (structure == "auto")
        mean, var = gp.posterior_grid(axes)
        ref_mean, ref_var = gp.posterior(pts)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-10)
    torch.testing.assert_close(var, ref_var, rtol=0, atol=1e-10)


def test_uniform_check_on_a_grid_equals_a_direct_evaluation():
    from learning_helpers import dataset, small_uncertainty

    runs = 3
    d = small_uncertainty(runs, torch.Generator().manual_seed(0))  # the data's own d
    gp = MultiOutputGP(dataset("grid", runs=runs, noise=0.05), prior_mean="constant")
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(0))
    imap = InputMap("x1", 2, 4)
    out = uniform_check(gp, bound, d, imap, resolution=41)
    x, _ = check_points(gp.data.box, resolution=41)
    with torch.no_grad():
        mean, var = gp.posterior(x.unsqueeze(0))
        ratio = (d(imap.to_state(x).expand(runs, -1, -1)) - mean).abs() / bound.eta(var.sqrt())
    torch.testing.assert_close(out["per_run"], ratio.amax((1, 2)), rtol=1e-9, atol=0)
    assert out["check"] == {"method": "grid", "resolution": 41, "points": 41 * 41}
    # the worst run's map, recomputed for that run alone (d has subset()), equals the direct one
    mapped = uniform_check(gp, bound, d, imap, resolution=41, keep_maps=True)["map"]
    worst = int(ratio.amax((1, 2)).argmax())
    assert mapped["run"] == worst
    torch.testing.assert_close(
        mapped["ratio"].double(), ratio[worst].amax(-1), rtol=1e-6, atol=1e-9
    )


@pytest.mark.parametrize("workers", [2, 3])
@pytest.mark.parametrize("prior_mean", ["zero", "constant"])
def test_the_check_in_worker_processes_equals_one_process_bit_for_bit(workers, prior_mean):
    """workers > 1: blocks of the point chunks checked by forked processes (core.parallel),
    folded in point order: per-run ratios, coverage and the worst point unchanged, bit for bit
    (a dense GP whose factorisation all runs share: splitting the runs instead would change
    its triangular solves' round-off, 5e-14 relative, measured)."""
    runs = 7
    d = PriorSamples(runs, 4, offset=2.0)
    gp, bound, imap = _fit(d, runs, prior_mean=prior_mean)
    pts = dict(resolution=301, points=5000)
    for method in ({"resolution": 5001}, {"resolution": 301}):  # 10 point chunks and 1
        one = uniform_check(gp, bound, d, imap, **{**pts, **method})
        many = uniform_check(gp, bound, d, imap, workers=workers, **{**pts, **method})
        assert torch.equal(one["per_run"], many["per_run"])
        assert one["coverage"] == many["coverage"] and one["worst"] == many["worst"]


def test_fold_keeps_the_first_of_tied_maxima_across_blocks():
    """Blocks folded in point order with ties to the earlier point: folding the accumulators of
    three blocks equals one update over all points and the first-occurrence argmax (numpy),
    with maxima tied inside a block, across two blocks and across all three; folding them in
    reverse would give the later point."""
    R, Q, m = 4, 12, 2
    ratio = torch.zeros(R, Q, m, dtype=F64)
    ratio[0, [1, 5, 9], 0] = 3.0  # tied in blocks 0, 1 and 2: point 1
    ratio[0, [6, 10], 1] = 2.0  # tied in blocks 1 and 2, above block 0: point 6
    ratio[1, :, 0] = 1.0  # every point tied: point 0
    ratio[1, [8, 11], 1] = 4.0  # tied inside the last block: point 8
    ratio[2, [2, 7], 0] = 5.0  # blocks 0 and 1, block 2 lower: point 2
    ratio[2, 11, 1] = 7.0  # a strict maximum in the last block
    ratio[3] = torch.rand(Q, m, generator=torch.Generator().manual_seed(0), dtype=F64)
    blocks = [(0, 4), (4, 8), (8, 12)]
    parts = []
    for lo, hi in blocks:
        acc = WorstRatio(R, m, F64, "cpu")
        for start in range(lo, hi, 3):  # chunks inside the block (the last one shorter)
            acc.update(ratio[:, start : min(start + 3, hi)], start)
        parts.append(acc)
    folded = parts[0]
    for part in parts[1:]:
        folded.fold(part)
    first = torch.from_numpy(ratio.numpy().argmax(axis=1))  # numpy: the first maximum
    assert torch.equal(folded.index, first)
    assert torch.equal(folded.value, ratio.amax(1))
    assert folded.index[:3].tolist() == [[1, 6], [0, 8], [2, 11]]
    one = WorstRatio(R, m, F64, "cpu")
    one.update(ratio, 0)
    assert torch.equal(one.index, first) and torch.equal(one.value, folded.value)


class _Wall:
    """d = +inf for positions q > q_star, 0 elsewhere: every check point past q_star has the
    same (infinite) ratio, a tie across the worker blocks."""

    def __init__(self, q_star: float):
        self.q_star = q_star

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        q = x[..., :1]
        return torch.where(q > self.q_star, torch.inf, 0.0).to(x.dtype)


@pytest.mark.parametrize("q_star, block", [(-2.5, 0), (-0.5, 1), (2.0, 2)])
def test_worker_blocks_give_a_tie_to_the_earliest_point(q_star, block):
    """5001 grid points in 10 chunks of 512, 3 workers: blocks of chunks 0-3, 4-7, 8-9 (points
    0-2047, 2048-4095, 4096-5000). With the wall starting in block 0, 1 or 2 (tied infinite
    ratios in it and every later block) the worst point is the first grid point past q_star,
    with and without workers; a reversed fold, or ties to the later block, report a later one."""
    runs = 3
    gp, bound, imap = _fit(PriorSamples(runs, 4), runs)
    wall = _Wall(q_star)
    grid = check_points(gp.data.box, resolution=5001)[0][:, 0]
    first = int(torch.nonzero(grid > q_star)[0])
    assert first // 2048 == block
    for workers in (1, 3):
        out = uniform_check(gp, bound, wall, imap, resolution=5001, workers=workers)
        assert out["worst"]["value"] == math.inf and out["worst"]["run"] == 0
        assert out["worst"]["point"] == first, (workers, out["worst"])
        assert out["worst"]["input"] == [float(grid[first])]


def test_worst_input_from_the_kept_inputs_at_each_runs_worst_point():
    """summary(worst_inputs=inputs_at_worst(x)) reports the input of the worst run's worst
    point, as summary(inputs=x) does: here run 2, output 1, point 3 (per-run inputs)."""
    R, Q, m = 3, 5, 2
    ratio = torch.zeros(R, Q, m, dtype=F64)
    ratio[0, 1, 0] = 1.0
    ratio[2, 3, 1] = 2.0
    inputs = torch.arange(R * Q * 2, dtype=F64).reshape(R, Q, 2)  # (R, Q, d): per-run inputs
    acc = WorstRatio(R, m, F64, "cpu")
    acc.update(ratio, 0)
    kept = acc.summary(worst_inputs=acc.inputs_at_worst(inputs))["worst"]
    assert kept == acc.summary(inputs)["worst"]
    assert kept["run"] == 2 and kept["output"] == 1 and kept["point"] == 3
    assert kept["input"] == inputs[2, 3].tolist()
