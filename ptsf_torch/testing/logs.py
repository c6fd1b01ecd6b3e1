"""A simulated log of the paper's two-link arm with a known d, for tests and examples of the
log pipeline (learning.logs, learning.log_data).

The arm (``TwoLinkArm()``) with the paper's d (offset 0) is driven by a computed-torque tracker
of a random multi-sine reference (0.2, 0.5, 0.9 Hz; the tracker knows f, g but not d) whose
input is held between samples (zero-order hold, as the log format says), integrated by the
library's RK4 step of the true plant with ``substeps`` steps per sample. Each segment starts on
its reference. Noise is added to the logged q and dq only; ``qdd_true`` and ``d_true`` are those
of the noise-free state at each sample.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import Plant, plant_for
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.learning.logs import TrajectoryLog

__all__ = ["paper_d", "two_link_log"]

_FREQUENCIES_HZ = (0.2, 0.5, 0.9)


def paper_d() -> SinusoidalUncertainty:
    """The paper's d(x) = [5 sin q1 + 3 cos q2, 3 cos q1 + 5 sin q2 + 30] (no offset)."""
    return SinusoidalUncertainty([[5.0, 0.0], [0.0, 5.0]], [[0.0, 3.0], [3.0, 0.0]], [0.0, 30.0])


def two_link_log(
    *,
    segments: int = 6,
    seconds: float = 1.2,
    rate_hz: float = 500.0,
    substeps: int = 1,
    noise_q: float = 0.0,
    noise_dq: float = 0.0,
    seed: int = 0,
) -> TrajectoryLog:
    """``segments`` recordings of ``seconds`` each at ``rate_hz`` (simulated together as a
    batch), one :class:`TrajectoryLog` with segment ids 0, 1, ... and t from 0 in each."""
    arm, d = TwoLinkArm(), paper_d()
    plant, step = Plant(arm, d), plant_for(arm, d, exact=True)
    rng = np.random.default_rng(seed)
    w = 2 * math.pi * np.asarray(_FREQUENCIES_HZ)
    amp = rng.uniform(0.3, 1.0, (segments, 2, w.size))
    phase = rng.uniform(0.0, 2 * math.pi, (segments, 2, w.size))

    def reference(t: float):
        s = w * t + phase
        return [
            torch.as_tensor(v)
            for v in (
                (amp * np.sin(s)).sum(-1),
                (amp * w * np.cos(s)).sum(-1),
                -(amp * w**2 * np.sin(s)).sum(-1),
            )
        ]

    samples, h = round(seconds * rate_hz), 1.0 / rate_hz
    q_r, dq_r, _ = reference(0.0)
    x = torch.cat([q_r, dq_r], -1)
    xs, us = [], []
    for k in range(samples):
        q_r, dq_r, ddq_r = reference(k * h)
        v = ddq_r + 25.0 * (q_r - x[:, :2]) + 10.0 * (dq_r - x[:, 2:])
        u = arm.inverse_dynamics(x[:, :2], x[:, 2:], v)  # g^-1 (v - f)
        xs.append(x)
        us.append(u)
        for _ in range(substeps):
            x = step.rk4_step(x, u, h / substeps)
    X, U = torch.stack(xs, 1), torch.stack(us, 1)  # (segments, T, 4), (segments, T, 2)
    qdd = plant(X, U)[..., 2:]
    noisy = X.numpy() + rng.standard_normal(X.shape) * np.array([noise_q] * 2 + [noise_dq] * 2)
    flat = (segments * samples, 2)
    return TrajectoryLog(
        t=np.tile(h * np.arange(samples), segments),
        q=noisy[..., :2].reshape(flat),
        dq=noisy[..., 2:].reshape(flat),
        u=U.numpy().reshape(flat),
        segment=np.repeat(np.arange(segments), samples),
        meta={"robot": "two_link", "source": "ptsf_torch.testing.logs", "rate_hz": rate_hz},
        qdd_true=qdd.numpy().reshape(flat),
        d_true=d(X).numpy().reshape(flat),
    )
