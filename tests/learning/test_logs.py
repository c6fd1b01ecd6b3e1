"""Logged trajectories -> training data: the file format (learning.logs) and the pipeline
(learning.log_data) on a simulated two-link log with a known d (ptsf_torch.testing.logs)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from ptsf_torch.core.exceptions import ArtifactError, NonFiniteError, ShapeError, ValueRangeError
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import IntegratorChain
from ptsf_torch.learning.data import InputMap, TrainingData
from ptsf_torch.learning.log_data import (
    AccelerationFilter,
    log_measurements,
    savgol_derivative,
    training_data_from_logs,
)
from ptsf_torch.learning.logs import TrajectoryLog, read_logs, write_log
from ptsf_torch.testing.logs import paper_d, two_link_log

NOISE_Q, NOISE_DQ = 1e-4, 1e-3  # rad, rad/s: injected into the simulated log


@pytest.fixture(scope="module")
def clean_log() -> TrajectoryLog:
    """6 segments x 1.2 s at 500 Hz of the paper's arm and d (3600 samples, noise-free)."""
    return two_link_log(segments=6, seconds=1.2, rate_hz=500.0, seed=0)


def _noisy(log: TrajectoryLog, seed: int = 1) -> TrajectoryLog:
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        log,
        q=log.q + NOISE_Q * rng.standard_normal(log.q.shape),
        dq=log.dq + NOISE_DQ * rng.standard_normal(log.dq.shape),
    )


def _small_log(T: int = 50, n: int = 2, **changes) -> TrajectoryLog:
    t = 0.002 * np.arange(T)
    q = np.stack([np.sin(t + j) for j in range(n)], 1)
    arrays = dict(
        t=t,
        q=q,
        dq=np.stack([np.cos(t + j) for j in range(n)], 1),
        u=0.1 * q,
        segment=np.repeat([3, 7], [T // 2, T - T // 2]),
    )
    arrays.update(changes)
    return TrajectoryLog(**arrays)


def _assert_same(a: TrajectoryLog, b: TrajectoryLog, *, truths: bool = True) -> None:
    for name in ("t", "q", "dq", "u", "segment") + (("qdd_true", "d_true") if truths else ()):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)


# --- the file format -----------------------------------------------------------------------------


def test_npz_round_trip_keeps_every_array_and_meta(tmp_path, clean_log):
    log = dataclasses.replace(clean_log, meta={"robot": "two_link", "joint_names": ["a", "b"]})
    path = write_log(tmp_path / "run.npz", log)
    (back,) = read_logs(path, dof=2)
    _assert_same(log, back)
    assert back.meta == log.meta and back.source == str(path) and len(back.sha256) == 64
    assert back.segment.dtype == np.int64 and len(back.segments()) == 6


def test_csv_round_trip_and_a_hand_written_csv(tmp_path):
    log = _small_log()
    (back,) = read_logs(write_log(tmp_path / "run.csv", log))
    _assert_same(log, back, truths=False)  # 17 significant digits: exact
    text = (
        "# t [s], q [rad], dq [rad/s], u [N m]\nt,q_0,dq_0,u_0\n0,0.1,9,1\n# mid\n0.01,0.2,11,2\n"
    )
    (tmp_path / "hand.csv").write_text(text)
    (hand,) = read_logs(tmp_path / "hand.csv")
    assert hand.dof == 1 and hand.q[:, 0].tolist() == [0.1, 0.2] and (hand.segment == 0).all()


def test_folder_is_read_sorted_by_name_and_a_list_in_its_order(tmp_path):
    a, b = _small_log(T=40), _small_log(T=60)
    write_log(tmp_path / "b.npz", b)
    write_log(tmp_path / "a.csv", a)
    (tmp_path / "notes.txt").write_text("not a log")
    logs = read_logs(tmp_path)
    assert [lg.samples for lg in logs] == [40, 60]
    listed = read_logs([str(tmp_path / "b.npz"), tmp_path / "a.csv"])
    assert [lg.samples for lg in listed] == [60, 40]
    with pytest.raises(ArtifactError, match=r"^path: expected an existing log file or folder"):
        read_logs(tmp_path / "missing.npz")
    with pytest.raises(ArtifactError, match=r"^path: expected a file ending in \.npz or \.csv"):
        read_logs(tmp_path / "notes.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArtifactError, match=r"^path: expected a folder holding \.npz or \.csv"):
        read_logs(tmp_path / "empty")


# --- corrupt input: refused before any work, naming the file and the array ----------------------


def _npz(tmp_path, name="bad.npz", **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def _arrays(T=50, n=2):
    log = _small_log(T=T, n=n)
    return dict(t=log.t, q=log.q, dq=log.dq, u=log.u)


def test_nan_is_refused_with_its_sample_and_joint(tmp_path):
    arrays = _arrays()
    arrays["dq"][7, 1] = np.nan
    path = _npz(tmp_path, **arrays)
    with pytest.raises(
        NonFiniteError, match=r"^path\[.*bad\.npz\]\.dq: expected finite values .*sample 7, joint 1"
    ):
        read_logs(path)


def test_time_not_increasing_within_a_segment_is_refused(tmp_path):
    arrays = _arrays()
    arrays["t"][10] = arrays["t"][9]
    with pytest.raises(
        ValueRangeError, match=r"\.t: expected strictly increasing times within a segment .*t\[9\]"
    ):
        read_logs(_npz(tmp_path, **arrays))
    # across a segment boundary t may start again
    arrays = _arrays()
    arrays["t"][25:] -= arrays["t"][25]
    arrays["segment"] = np.repeat([0, 1], 25)
    assert len(read_logs(_npz(tmp_path, "ok.npz", **arrays))[0].segments()) == 2
    arrays["segment"] = np.repeat([0, 1, 0], [20, 10, 20])  # id 0 twice: not one recording
    arrays["t"] = 0.002 * np.arange(50)
    with pytest.raises(
        ValueRangeError, match=r"\.segment: expected each id in one contiguous block"
    ):
        read_logs(_npz(tmp_path, "twice.npz", **arrays))


def test_wrong_or_missing_arrays_and_columns_are_refused(tmp_path):
    arrays = _arrays()
    arrays["qd"] = arrays.pop("dq")
    with pytest.raises(
        ArtifactError,
        match=r"^path\[.*\]: expected arrays \['t', 'q', 'dq', 'u'\].*missing \['dq'\], unknown \['qd'\]",
    ):
        read_logs(_npz(tmp_path, **arrays))
    arrays = _arrays()
    arrays["qdd"] = arrays["q"]  # a typo of qdd_true: refused, not ignored
    with pytest.raises(ArtifactError, match=r"missing \[\], unknown \['qdd'\]"):
        read_logs(_npz(tmp_path, "typo.npz", **arrays))
    (tmp_path / "cols.csv").write_text("t,q_0,q_1,dq_0,dq_1,u_0\n0,0,0,0,0,0\n0.1,0,0,0,0,0\n")
    with pytest.raises(ArtifactError, match=r"expected columns t, q_0\.\.q_\{n-1\}"):
        read_logs(tmp_path / "cols.csv")
    (tmp_path / "text.csv").write_text("t,q_0,dq_0,u_0\n0,0,zero,0\n0.1,0,0,0\n")
    with pytest.raises(ArtifactError, match=r"expected numbers in every data row"):
        read_logs(tmp_path / "text.csv")
    arrays = _arrays()
    arrays["u"] = arrays["u"][:, :1]
    with pytest.raises(ShapeError, match=r"\.u: expected shape \(50, 2\)"):
        read_logs(_npz(tmp_path, "shape.npz", **arrays))


def test_inconsistent_joint_counts_are_refused(tmp_path):
    write_log(tmp_path / "a.npz", _small_log(n=2))
    write_log(tmp_path / "b.npz", _small_log(n=3))
    with pytest.raises(
        ShapeError, match=r"b\.npz\]\.q: expected 2 joint columns \(that of a\.npz\)"
    ):
        read_logs(tmp_path)
    with pytest.raises(
        ShapeError, match=r"a\.npz\]\.q: expected 7 joint columns \(the robot's dof\)"
    ):
        read_logs(tmp_path / "a.npz", dof=7)
    with pytest.raises(
        ShapeError, match=r"^logs\[0\]\.q: expected 2 joint columns \(the system's dof"
    ):
        log_measurements([_small_log(n=3)], system=TwoLinkArm())


def test_units_that_look_like_degrees_or_milliseconds_are_refused(tmp_path):
    arrays = _arrays()
    arrays["q"] = np.degrees(arrays["q"]) * 150  # up to ~8600 deg
    with pytest.raises(ValueRangeError, match=r"\.q: expected \|q\| <= 100 .*suggest degrees"):
        read_logs(_npz(tmp_path, **arrays))
    arrays = _arrays()
    arrays["dq"] = np.degrees(arrays["dq"])  # deg/s with q in rad: |dq| < 1000 but 57 x q's rate
    with pytest.raises(
        ValueRangeError, match=r"\.dq: expected the time derivative of q .*ratio 0\.0175 at joint 0"
    ):
        read_logs(_npz(tmp_path, "degs.npz", **arrays))
    arrays = _arrays()
    arrays["t"] = arrays["t"] * 1000.0  # ms: 2 per sample
    with pytest.raises(ValueRangeError, match=r"\.t: expected seconds .*\(milliseconds\?\)"):
        read_logs(_npz(tmp_path, "ms.npz", **arrays))


def test_too_few_samples_for_the_window_are_refused():
    with pytest.raises(
        ValueRangeError,
        match=r"^window: expected at most the samples of a log segment .*longest 25",
    ):
        log_measurements(
            [_small_log(T=50)], system=TwoLinkArm(), filter=AccelerationFilter(window=31)
        )
    for bad in (
        dict(window=30),
        dict(window=31, order=31),
        dict(window=31, order=0),
        dict(gap_factor=1.0),
    ):
        with pytest.raises(
            ValueRangeError,
            match=rf"^{next(iter(bad)) if 'order' not in bad else 'order'}: expected",
        ):
            AccelerationFilter(**bad)


# --- the filter ------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", [2, 3, 4])
def test_savgol_derivative_is_exact_on_a_polynomial_of_degree_order(order):
    dt = 0.004  # not 1: the derivative must use the actual spacing
    t = 0.3 + dt * np.arange(80)
    coeffs = np.array([0.7, -1.3, 2.1, -0.4, 0.9])[: order + 1]  # degree = order
    y = np.polynomial.polynomial.polyval(t, coeffs)
    dy = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(coeffs))
    est = savgol_derivative(y[:, None], dt, window=11, order=order)[:, 0]
    np.testing.assert_allclose(est, dy, rtol=0, atol=1e-9 * np.abs(dy).max())  # ends too (interp)


def _sine_log(t: np.ndarray, w: float = 2 * math.pi * 0.8) -> TrajectoryLog:
    """q = sin(w t) on a unit double integrator with u = 0: y = qdd = -w^2 q exactly."""
    q = np.sin(w * t)[:, None]
    return TrajectoryLog(t=t, q=q, dq=w * np.cos(w * t)[:, None], u=np.zeros_like(q))


def test_uneven_sampling_is_resampled_onto_a_uniform_grid():
    rng = np.random.default_rng(0)
    w = 2 * math.pi * 0.8
    dt = 0.002 * (1 + rng.uniform(-0.3, 0.3, 1500))  # 30 % jitter
    log = _sine_log(np.cumsum(dt), w)
    m = log_measurements([log], system=IntegratorChain(2, 1))
    err = m.y[:, 0] + w**2 * m.states[:, 0]
    # measured: max 1.9e-3 (linear interpolation of dq between jittered samples); taking the
    # samples as uniform (a mutant) gives ~10 (30 % timing errors in the derivative)
    assert np.abs(err).max() < 5e-3 and m.counts["pieces_resampled"] == 1


def test_gaps_and_segment_ids_split_and_short_pieces_are_dropped():
    t = 0.002 * np.arange(400)
    t[200:] += 0.01  # one gap of 6 spacings (> 3 x the median)
    t[380:] += 0.01  # a second one, leaving a piece of 20 samples (< window 31): dropped
    log = _sine_log(t)
    m = log_measurements([log], system=IntegratorChain(2, 1))
    c = m.counts
    assert (c["gaps_split"], c["pieces"], c["pieces_dropped_short"]) == (2, 3, 1)
    assert c["samples_in_short_pieces"] == 20 and c["samples_dropped_edges"] == 2 * 2 * 15
    assert c["samples_pool"] == 400 - 20 - 60 == m.y.shape[0]
    err = m.y[:, 0] + (2 * math.pi * 0.8) ** 2 * m.states[:, 0]
    assert np.abs(err).max() < 1e-3  # measured 2.4e-5; filtered across the gaps (a mutant): more
    seg = dataclasses.replace(log, t=0.002 * np.arange(400) % 0.4, segment=np.repeat([0, 1], 200))
    assert log_measurements([seg], system=IntegratorChain(2, 1)).counts["pieces"] == 2


# --- the pipeline on a simulated log with a known d ------------------------------------------------


def test_pipeline_recovers_the_known_d_of_a_noise_free_log(clean_log):
    m = log_measurements([clean_log], system=TwoLinkArm())
    err = m.y - paper_d()(torch.as_tensor(m.states)).numpy()
    rms, worst = np.sqrt((err**2).mean(0)), np.abs(err).max(0)
    # measured: RMS 0.0010, 0.0026 and max 0.0064, 0.016 rad/s^2 (d itself is up to ~40); the
    # hold's u[k] instead of the mean of u[k-1], u[k] (a mutant) gives RMS 0.15, 0.30
    assert (rms < 0.005).all() and (worst < 0.05).all(), (rms, worst)
    np.testing.assert_allclose(m.d_true, paper_d()(torch.as_tensor(_at_kept(clean_log))).numpy())


def _at_kept(log: TrajectoryLog) -> np.ndarray:
    """The true states of the samples the pipeline keeps (window 31: 15 dropped at each end)."""
    rows = np.concatenate([i[15:-15] for i in log.segments()])
    return np.concatenate([log.q, log.dq], 1)[rows]


def test_pipeline_on_a_noisy_log_and_its_noise_estimate(clean_log):
    log = _noisy(clean_log)
    m = log_measurements([log], system=TwoLinkArm())
    err = m.y - paper_d()(torch.as_tensor(m.states)).numpy()
    rms, worst = np.sqrt((err**2).mean(0)), np.abs(err).max(0)
    # the dq noise through the derivative filter: ||h|| / dt = 0.0504 * 500 = 25.2 per rad/s
    expected = NOISE_DQ * AccelerationFilter().noise_gain() / 0.002
    # measured: estimate 0.0247, 0.0255; RMS error 0.0243, 0.0257; max 0.083, 0.092 (< 4 sigma
    # over 3420 correlated samples); expected 0.0252
    np.testing.assert_allclose(m.noise_std, expected, rtol=0.15)
    np.testing.assert_allclose(rms, m.noise_std, rtol=0.2)
    assert (worst < 6 * m.noise_std).all()


def test_training_data_from_logs_feeds_the_gp_unchanged(clean_log):
    log = _noisy(clean_log)
    arm = TwoLinkArm()
    imap = InputMap("state", 2, 4)
    data, source = training_data_from_logs(
        [log], system=arm, input_map=imap, num_points=200, runs=3, seed=5
    )
    assert isinstance(data, TrainingData) and data.inputs.shape == (1, 200, 4)
    assert data.targets.shape == (3, 200, 2) and torch.equal(data.targets[0], data.targets[2])
    assert torch.equal(
        data.noise_std, torch.tensor(source.noise_std_estimated, dtype=torch.float64)
    )
    assert (data.inputs[0] >= data.box[:, 0]).all() and (data.inputs[0] <= data.box[:, 1]).all()
    err = data.targets[0] - paper_d()(data.inputs[0])
    assert float(err.abs().max()) < 0.15  # measured 0.077 (~3 noise std)
    again, _ = training_data_from_logs(
        [log], system=arm, input_map=imap, num_points=200, runs=3, seed=5
    )
    assert again.sha256() == data.sha256()
    other, _ = training_data_from_logs(
        [log], system=arm, input_map=imap, num_points=200, runs=3, seed=6
    )
    assert other.sha256() != data.sha256()
    record = json.loads(json.dumps(source.as_dict()))  # metrics.json-ready
    assert record["samples"]["samples_pool"] == 3420 and record["selection"]["points"] == 200
    assert record["filter"] == {"method": "savgol", "window": 31, "order": 3, "gap_factor": 3.0}
    assert record["noise_std_from"] == "estimated" and len(record["y_minus_d_true_rms"]) == 2
    given, src = training_data_from_logs(
        [log],
        system=arm,
        input_map=InputMap("x1", 2, 4),
        num_points=100,
        noise_std=0.05,
        selection="farthest",
        box=[[-4, 4], [-4, 4]],
    )
    assert given.noise_std.tolist() == [0.05, 0.05] and src.noise_std_from == "given"
    assert given.inputs.shape == (1, 100, 2) and given.box.tolist() == [[-4, 4], [-4, 4]]
    with pytest.raises(ValueRangeError, match=r"^num_points: expected at most the 3420 usable"):
        training_data_from_logs([log], system=arm, input_map=imap, num_points=5000)
    with pytest.raises(ValueRangeError, match=r"^selection: expected one of"):
        training_data_from_logs([log], system=arm, input_map=imap, num_points=10, selection="grid")


def test_farthest_point_selection_spreads_over_the_visited_region(clean_log):
    arm, imap = TwoLinkArm(), InputMap("x1", 2, 4)
    kw = dict(system=arm, input_map=imap, num_points=60, seed=0)
    far, _ = training_data_from_logs([clean_log], selection="farthest", **kw)
    rnd, _ = training_data_from_logs([clean_log], selection="random", **kw)

    def closest_pair(z):
        d = torch.cdist(z, z) + torch.eye(z.shape[0]) * 1e9
        return float(d.min())

    # measured: 0.24 (farthest) vs 0.004 (random)
    assert closest_pair(far.inputs[0]) > 10 * closest_pair(rnd.inputs[0])
