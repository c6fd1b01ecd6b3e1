"""The paper's figures (section IV), written as PNG and PDF.

1. joint-space trajectories with the safe polygon and the constraint lines (reference, PTSC, PTSGPC);
2. h_1^(i) over time for PTSC and PTSGPC with Monte Carlo bands (min..max, median);
3. GP prediction error |d_j - mu_j| against its bound eta_j along the PTSGPC trajectories;
4. PTSGPC control inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "save_figure",
    "joint_space_figure",
    "barrier_figure",
    "gp_error_figure",
    "control_figure",
]


def save_figure(fig, out_dir: Path, name: str, formats: Sequence[str]) -> list[str]:
    paths = []
    for fmt in formats:
        path = Path(out_dir) / f"{name}.{fmt}"
        fig.savefig(path, dpi=130, bbox_inches="tight")
        paths.append(str(path))
    plt.close(fig)
    return paths


def _band(ax, t, values, color, label):
    med = np.median(values, axis=0)
    ax.fill_between(t, values.min(0), values.max(0), color=color, alpha=0.2, lw=0)
    ax.plot(t, med, color=color, lw=1.2, label=label)


def joint_space_figure(q_ref: np.ndarray, trajectories: dict[str, np.ndarray], max_runs: int = 100):
    """``q_ref (T, 2)``; ``trajectories[name] (R, T, 2)``."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    hp = math.pi / 2
    poly = np.array([[0, 0], [hp, -hp], [hp, 0], [0, hp], [0, 0]])
    ax.fill(poly[:, 0], poly[:, 1], color="tab:green", alpha=0.15, label="safe set")
    lim = np.array([-4.5, 5.0])
    for y in (0.0, hp):
        ax.axvline(y, color="tab:green", lw=0.8, ls="--")
    for c in (0.0, hp):
        ax.plot(lim, c - lim, color="tab:green", lw=0.8, ls="--")
    ax.plot(q_ref[:, 0], q_ref[:, 1], "k--", lw=1.2, label="reference")
    colors = {
        "ptsc": "tab:red",
        "ptsgpc": "tab:blue",
        "oracle": "tab:purple",
        "nominal": "tab:gray",
    }
    for name, q in trajectories.items():
        col = colors.get(name, None)
        for r in range(min(max_runs, q.shape[0])):
            ax.plot(q[r, :, 0], q[r, :, 1], color=col, lw=0.5, alpha=0.25)
        ax.plot(q[0, :, 0], q[0, :, 1], color=col, lw=1.4, label=name.upper())
        ax.plot(q[:, 0, 0], q[:, 0, 1], "o", color=col, ms=2)
    ax.set_xlim(-1, 5)
    ax.set_ylim(-4, 3.5)
    ax.set_xlabel("q1 [rad]")
    ax.set_ylabel("q2 [rad]")
    ax.set_title("Joint-space trajectories")
    ax.legend(loc="lower left", fontsize=8)
    return fig


def barrier_figure(
    t: np.ndarray, h: dict[str, np.ndarray], names: Sequence[str], windows
) -> plt.Figure:
    """``h[name] (R, T, d_h)``: one panel per barrier, one band per controller."""
    d = len(names)
    fig, axes = plt.subplots(d, 1, figsize=(7, 1.9 * d), sharex=True)
    axes = np.atleast_1d(axes)
    colors = {
        "ptsc": "tab:red",
        "ptsgpc": "tab:blue",
        "oracle": "tab:purple",
        "nominal": "tab:gray",
    }
    for i, ax in enumerate(axes):
        for name, values in h.items():
            _band(ax, t, values[..., i], colors.get(name), name.upper())
        ax.axhline(0.0, color="k", lw=0.7)
        for t0, _ in windows:
            ax.axvline(t0, color="0.5", lw=0.6, ls=":")
        ax.set_ylabel(f"h_1^({i + 1})\n{names[i]}", fontsize=8)
        lo = min(float(np.quantile(v[..., i], 0.01)) for v in h.values())
        hi = max(float(np.quantile(v[..., i], 0.99)) for v in h.values())
        ax.set_ylim(max(lo, -3.0) - 0.1, min(hi, 5.0) + 0.1)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Barrier values (median, min..max over Monte Carlo runs)")
    return fig


def gp_error_figure(t: np.ndarray, err: np.ndarray, eta: np.ndarray) -> plt.Figure:
    """``err, eta (R, T, m)``: |d_j - mu_j| and eta_j along the PTSGPC trajectories."""
    m = err.shape[-1]
    fig, axes = plt.subplots(m, 1, figsize=(7, 2.2 * m), sharex=True)
    axes = np.atleast_1d(axes)
    for j, ax in enumerate(axes):
        _band(ax, t, err[..., j], "tab:orange", f"|d_{j + 1} - mu_{j + 1}|")
        _band(ax, t, eta[..., j], "tab:blue", f"eta_{j + 1}")
        ax.set_yscale("log")
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("GP prediction error of the uncertainty and its error bound (PTSGPC runs)")
    return fig


def control_figure(
    t: np.ndarray, u: np.ndarray, title: str = "PTSGPC control inputs"
) -> plt.Figure:
    """``u (R, T, m)``."""
    m = u.shape[-1]
    fig, axes = plt.subplots(m, 1, figsize=(7, 2.0 * m), sharex=True)
    axes = np.atleast_1d(axes)
    for j, ax in enumerate(axes):
        _band(ax, t, u[..., j], "tab:blue", f"u{j + 1}")
        ax.plot(t, u[0, :, j], color="k", lw=0.6, alpha=0.7, label="run 0")
        ax.set_ylabel(f"u{j + 1} [Nm]")
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig
