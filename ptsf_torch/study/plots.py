"""The paper's figures (section IV), written as PNG and PDF, and one style table for all of them.

1. joint-space trajectories over the safe region of the configured barrier (shaded where every
   h^(i) >= 0, evaluated on a grid), with window-boundary markers (reference, PTSC, PTSGPC);
2. h_1^(i) over time for PTSC and PTSGPC with Monte Carlo bands (min..max, median);
3. GP prediction error |d_j - mu_j| against its bound eta_j along the PTSGPC trajectories;
4. PTSGPC control inputs;
5. (beyond the paper) the arm in task space with the task-space barriers' planes and obstacles;
6. (optional) an animation of the arm with min_i h^(i)(t).

Every figure takes its colours and line styles from :data:`STYLES` (controllers, through
:func:`controller_styles`) and :data:`COLORS` (regions and quantities); ``report`` and
``feasibility`` use the same tables. Legends sit outside the data axes, y-limits contain every
value a band claims to show (and h = 0), window starts and ends are drawn and labelled.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "STYLES",
    "COLORS",
    "Style",
    "controller_styles",
    "metric_label",
    "barrier_label",
    "legend_outside",
    "save_figure",
    "safe_region",
    "joint_space_figure",
    "barrier_figure",
    "gp_error_figure",
    "bound_ratio_figure",
    "control_figure",
    "task_space_figure",
    "task_space_geometry",
    "robot_frames",
    "arm_animation",
    "ArmAnimation",
    "save_animation",
    "animation_writer",
    "write_arm_animation",
]

log = logging.getLogger("ptsf_torch")


@dataclass(frozen=True)
class Style:
    """How one controller is drawn in every figure: line colour and style, a hatch pattern (for
    fills that need one; the min..max bands are translucent fills in the colour, BAND_ALPHA),
    the marker of its points and the name shown in legends."""

    color: str
    linestyle: str
    hatch: str
    marker: str
    label: str


#: controller name -> style (Okabe-Ito colours, distinguishable with colour-vision deficiency;
#: the green #009E73 is kept for the safe region). Unknown names: :func:`controller_styles`.
STYLES: dict[str, Style] = {
    "reference": Style("black", "--", "", "", "reference"),
    "ptsc": Style("#D55E00", "-", "////", "s", "PTSC"),
    "ptsgpc": Style("#0072B2", "-", "\\\\\\\\", "o", "PTSGPC"),
    "oracle": Style("#CC79A7", "-.", "xx", "^", "oracle"),
    "nominal": Style("#7F7F7F", ":", "..", "v", "nominal"),
}
_FALLBACK = (  # Paul Tol's muted set, none of them in STYLES or COLORS
    ("#882255", "--", "++"),
    ("#332288", "-.", "oo"),
    ("#999933", ":", "--"),
    ("#44AA99", "--", "||"),
    ("#AA4499", "-.", "**"),
    ("#DDCC77", ":", "OO"),
)
_MARKERS = "DPX*hp"

#: regions and quantities (not controllers)
COLORS: dict[str, str] = {
    "safe": "#009E73",  # safe region, h = 0 lines
    "unsafe": "#E69F00",  # unsafe side of task-space planes, obstacles
    "infeasible": "#CC3311",  # feasibility tool: QP infeasible
    "h2_zero": "#332288",  # feasibility tool: h_2 = 0 lines
    "gp_error": "#E69F00",  # |d_j - mu_j|
    "eta": "#332288",  # the bound eta_j
    "window": "0.35",  # window starts (solid) and ends (dashed)
    "run0": "black",  # the highlighted run
}


def controller_styles(names: Sequence[str]) -> dict[str, Style]:
    """The style of every name in ``names``: :data:`STYLES` where known, else the next unused
    fallback colour (so that every name gets a distinct colour)."""
    out, k = {}, 0
    for name in names:
        if name in STYLES:
            out[name] = STYLES[name]
            continue
        color, ls, hatch = _FALLBACK[k % len(_FALLBACK)]
        out[name] = Style(color, ls, hatch, _MARKERS[k % len(_MARKERS)], str(name))
        k += 1
    return out


_METRICS = {
    "ptsf_rate": "PTSf rate",
    "ptsf_rate_strict": "PTSf rate (strict)",
    "ptsf_rate_certified": "PTSf rate (certified)",
    "ptsf_rate_last": "PTSf rate, last reached window",
    "min_h": r"$\min_{i,t}\ h^{(i)}$",
    "tracking_rmse": "tracking RMSE [rad]",
    "qp_infeasible_steps": "QP infeasible steps",
}


def metric_label(key: str) -> str:
    """A readable axis label for a metric key (``ptsf_rate_strict_w2`` -> ``PTSf rate (strict),
    window 2``); unknown keys with underscores as spaces."""
    match = re.fullmatch(r"(.*)_w(\d+)", key)
    if match and match.group(1) in _METRICS:
        return f"{_METRICS[match.group(1)]}, window {match.group(2)}"
    return _METRICS.get(key, key.replace("_", " "))


def _math_constraint(name: str) -> str:
    """``q1+q2<=pi/2`` -> ``$q_{1}+q_{2}\\leq\\pi/2$``; names that are not such formulas stay text."""
    if not re.fullmatch(r"[A-Za-z0-9_.+\-*/ ()<>=]+", name) or not re.search(r"[<>]=?", name):
        return name.replace("$", r"\$")
    text = re.sub(r"\bpi\b", r"\\pi", name)
    text = re.sub(r"([A-Za-z])(\d+)", r"\1_{\2}", text)
    text = text.replace(">=", r"\geq ").replace("<=", r"\leq ")
    return f"${text}$"


def axis_label(symbol: str, unit: str | None) -> str:
    """``symbol [unit]``; the symbol alone for no unit."""
    return f"{symbol} [{unit}]" if unit else symbol


def _other_runs_entry(ax) -> None:
    """The legend entry of the thin lines (the runs besides run 0)."""
    ax.plot([], [], color="0.5", lw=0.5, alpha=0.6, label="thin: the other runs")


def barrier_label(i: int, name: str, unit: str | None = None) -> str:
    """Mathtext y-label of barrier row ``i`` (0-based): ``$h_1^{(i+1)}$ [unit]`` and its name."""
    u = f" [{unit}]" if unit else ""
    return f"$h_1^{{({i + 1})}}${u}\n{_math_constraint(name)}"


def save_figure(fig, out_dir: Path, name: str, formats: Sequence[str]) -> list[str]:
    """Write ``fig`` as ``out_dir/name.<fmt>`` for every format; returns the paths."""
    paths = []
    for fmt in formats:
        path = Path(out_dir) / f"{name}.{fmt}"
        fig.savefig(path, dpi=130, bbox_inches="tight")
        paths.append(str(path))
    plt.close(fig)
    return paths


# --- shared pieces -------------------------------------------------------------------------------


def _limits(*arrays, include: Sequence[float] = (), pad: float = 0.05, log: bool = False):
    """(lo, hi) containing every finite value of ``arrays`` and ``include``, padded by ``pad`` of
    the span (log: of the decades; only positive values)."""
    vals = [np.asarray(a, dtype=float).ravel() for a in arrays] + [np.asarray(include, float)]
    v = np.concatenate(vals)
    v = v[np.isfinite(v) & (v > 0)] if log else v[np.isfinite(v)]
    if v.size == 0:
        return (0.1, 10.0) if log else (-1.0, 1.0)
    lo, hi = float(v.min()), float(v.max())
    if log:
        a, b = math.log10(lo), math.log10(hi)
        span = max(b - a, 1.0)
        return 10 ** (a - pad * span), 10 ** (b + pad * span)
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    return lo - pad * span, hi + pad * span


#: opacity of a min..max band: two overlapping bands stay distinguishable (their colours mix
#: where they overlap, each band's edges keep its own colour and line style)
BAND_ALPHA = 0.18


def _band(ax, t, values, style: Style, label: str) -> None:
    """Median (thick) and min..max envelope (translucent fill in the style's colour, edges in
    its line style) of ``values (R, T)``."""
    lo, hi, med = values.min(0), values.max(0), np.median(values, axis=0)
    ax.fill_between(
        t, lo, hi, facecolor=style.color, alpha=BAND_ALPHA, lw=0, label=f"{label} min..max"
    )
    for edge in (lo, hi):
        ax.plot(t, edge, color=style.color, lw=0.6, ls=style.linestyle, alpha=0.8)
    ax.plot(t, med, color=style.color, lw=1.6, ls=style.linestyle, label=f"{label} median")


def _mark_windows(ax, windows, *, horizon: float | None = None, label: bool = False) -> None:
    """Window starts (solid) and ends (dashed) as vertical lines; ``label``: their names above
    the axes (``W1 start``, ``W1 end / W2 start`` where they coincide, ...). ``windows``:
    (t0, duration) pairs; ends after ``horizon`` are not drawn."""
    marks: dict[float, list[str]] = {}
    for k, (t0, dur) in enumerate(windows):
        ax.axvline(t0, color=COLORS["window"], lw=0.8, ls="-", zorder=0.5)
        marks.setdefault(round(t0, 9), []).append(f"$W_{{{k + 1}}}$ start")
        if horizon is None or t0 + dur <= horizon + 1e-9:
            ax.axvline(t0 + dur, color=COLORS["window"], lw=0.8, ls="--", zorder=0.5)
            marks.setdefault(round(t0 + dur, 9), []).insert(0, f"$W_{{{k + 1}}}$ end")
    if not label:
        return
    first, last = min(marks, default=0.0), horizon if horizon is not None else max(marks, default=0)
    for time, names in marks.items():
        ha = "left" if time <= first else "right" if time >= last - 1e-9 else "center"
        ax.text(
            time, 1.02, " / ".join(names), transform=ax.get_xaxis_transform(), fontsize=7, ha=ha
        )


def legend_outside(ax, **kwargs):
    """The legend of ``ax`` to the right of it, outside the data area."""
    kwargs.setdefault("fontsize", 8)
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


# --- 1. joint space ------------------------------------------------------------------------------


def safe_region(barrier: Callable, q1: np.ndarray, q2: np.ndarray):
    """The configured barrier on the grid ``q1 (n1,) x q2 (n2,)``: ``h (n2, n1, d_h)`` and the
    safe mask ``(n2, n1)`` (every h^(i) >= 0). ``barrier(q (..., 2)) -> (..., d_h)``, a torch
    callable (any 2-D joint-space barrier of ptsf_torch.safety)."""
    import torch

    Q1, Q2 = np.meshgrid(np.asarray(q1, float), np.asarray(q2, float))
    q = torch.as_tensor(np.stack([Q1, Q2], axis=-1), dtype=torch.float64)
    with torch.no_grad():
        h = barrier(q)
    h = h.detach().cpu().numpy() if hasattr(h, "detach") else np.asarray(h)
    if h.shape[:2] != Q1.shape or h.ndim != 3:
        raise ValueError(
            f"barrier: expected h of shape ({Q1.shape[0]}, {Q1.shape[1]}, d_h) for q "
            f"({Q1.shape[0]}, {Q1.shape[1]}, 2) (got {tuple(h.shape)})"
        )
    return h, (h >= 0).all(-1)


def _joint_view(q_ref, trajectories, barrier):
    """x and y limits: every trajectory and the safe region's extent (searched within the data's
    box widened by pi/2), padded."""
    pts = np.concatenate([q_ref.reshape(-1, 2)] + [q.reshape(-1, 2) for q in trajectories.values()])
    lo, hi = pts.min(0), pts.max(0)
    if barrier is not None:
        g1 = np.linspace(lo[0] - math.pi / 2, hi[0] + math.pi / 2, 160)
        g2 = np.linspace(lo[1] - math.pi / 2, hi[1] + math.pi / 2, 160)
        _, mask = safe_region(barrier, g1, g2)
        if mask.any():
            ys, xs = np.nonzero(mask)
            lo = np.minimum(lo, [g1[xs.min()], g2[ys.min()]])
            hi = np.maximum(hi, [g1[xs.max()], g2[ys.max()]])
    pad = 0.08 * max(float((hi - lo).max()), 1e-3)
    return (lo[0] - pad, hi[0] + pad), (lo[1] - pad, hi[1] + pad)


def _draw_safe_region(ax, barrier, xlim, ylim, grid: int) -> None:
    """Shade the safe region of ``barrier`` and draw its constraints' zero lines."""
    g1, g2 = np.linspace(*xlim, grid), np.linspace(*ylim, grid)
    h, mask = safe_region(barrier, g1, g2)
    if mask.any():
        ax.contourf(
            g1, g2, mask.astype(float), levels=[0.5, 1.5], colors=[COLORS["safe"]], alpha=0.18
        )
    for i in range(h.shape[-1]):
        if h[..., i].min() < 0 < h[..., i].max():
            ax.contour(
                g1,
                g2,
                h[..., i],
                levels=[0.0],
                colors=[COLORS["safe"]],
                linewidths=0.8,
                linestyles="--",
            )
    ax.fill([], [], color=COLORS["safe"], alpha=0.18, label=r"safe set (all $h^{(i)} \geq 0$)")
    ax.plot([], [], color=COLORS["safe"], lw=0.8, ls="--", label=r"$h^{(i)} = 0$")


def _boundary_markers(ax, q, t, times, style, *, text: bool) -> None:
    """Markers on the path ``q (T, 2)`` at the window boundaries ``times``; ``text``: t = ... s."""
    for s in times:
        k = int(np.argmin(np.abs(t - s)))
        if abs(t[k] - s) > 0.5 * (t[1] - t[0] if len(t) > 1 else 1.0):
            continue  # boundary beyond the horizon
        ax.plot(*q[k], marker="D", color=style.color, mec="black", mew=0.7, ms=5, zorder=4)
        if text:
            ax.annotate(
                f"$t = {s:g}$ s", q[k], textcoords="offset points", xytext=(5, 5), fontsize=7
            )


def joint_space_figure(
    q_ref: np.ndarray,
    trajectories: dict[str, np.ndarray],
    max_runs: int = 100,
    *,
    barrier: Callable | None = None,
    t: np.ndarray | None = None,
    windows: Sequence[tuple[float, float]] = (),
    grid: int = 300,
    units: Sequence[str | None] = ("rad", "rad"),
) -> plt.Figure:
    """Joint-space paths ``trajectories[name] (R, T, 2)`` (thin, run 0 bold, initial states as
    dots) and the reference ``q_ref (T, 2)`` over the safe region of ``barrier`` (a callable
    ``q (..., 2) -> h (..., d_h)``; None: no region), evaluated on a ``grid x grid`` mesh.
    With ``t (T,)``, run 0 and the reference carry diamonds at the window boundaries
    (``windows``: (t0, duration) pairs). ``units``: of q_1 and q_2 (the robot's joint_units)."""
    fig, ax = plt.subplots(figsize=(6.0, 5.0))
    xlim, ylim = _joint_view(q_ref, trajectories, barrier)
    if barrier is not None:
        _draw_safe_region(ax, barrier, xlim, ylim, grid)
    times = sorted({b for t0, d in windows for b in (t0, t0 + d) if b > 0})
    ref = STYLES["reference"]
    ax.plot(q_ref[:, 0], q_ref[:, 1], color=ref.color, ls=ref.linestyle, lw=1.2, label=ref.label)
    styles = controller_styles(list(trajectories))
    for name, q in trajectories.items():
        st = styles[name]
        for r in range(min(max_runs, q.shape[0])):
            ax.plot(q[r, :, 0], q[r, :, 1], color=st.color, ls=st.linestyle, lw=0.5, alpha=0.25)
        ax.plot(
            q[0, :, 0],
            q[0, :, 1],
            color=st.color,
            ls=st.linestyle,
            lw=1.6,
            label=f"{st.label} (run 0 bold)",
        )
        ax.plot(
            q[:, 0, 0],
            q[:, 0, 1],
            st.marker,
            color=st.color,
            ms=3,
            ls="none",
            label=f"{st.label} initial states",
        )
        if t is not None:
            _boundary_markers(ax, q[0], t, times, st, text=False)
    if t is not None and times:
        _boundary_markers(ax, q_ref, t, times, ref, text=True)
        ax.plot([], [], "D", color="white", mec="black", label="window boundaries")
    _other_runs_entry(ax)
    ax.set(xlim=xlim, ylim=ylim, xlabel=axis_label("$q_1$", units[0]))
    ax.set_ylabel(axis_label("$q_2$", units[1]))
    if units[0] == units[1]:
        ax.set_aspect("equal", adjustable="box")
    ax.set_title("Joint-space trajectories and the safe set of the configured barrier", fontsize=10)
    legend_outside(ax)
    return fig


# --- 2-4. signals over time ----------------------------------------------------------------------


def barrier_figure(
    t: np.ndarray,
    h: dict[str, np.ndarray],
    names: Sequence[str],
    windows,
    *,
    unit: str | None = None,
) -> plt.Figure:
    """``h[name] (R, T, d_h)`` over ``t (T,)``: one panel per barrier row (``names (d_h,)``), one
    band (median, min..max over runs) per controller; h = 0 and window starts/ends drawn; the
    y-limits contain every band and 0. ``unit``: of h, for the labels."""
    d = len(names)
    fig, axes = plt.subplots(d, 1, figsize=(7, 1.9 * d + 0.4), sharex=True, squeeze=False)
    axes = axes[:, 0]
    styles = controller_styles(list(h))
    for i, ax in enumerate(axes):
        for name, values in h.items():
            _band(ax, t, values[..., i], styles[name], styles[name].label)
        ax.axhline(0.0, color="black", lw=0.8, label="$h = 0$")
        _mark_windows(ax, windows, horizon=float(t[-1]), label=i == 0)
        ax.set_ylabel(barrier_label(i, names[i], unit), fontsize=8)
        ax.set_ylim(*_limits(*(v[..., i] for v in h.values()), include=[0.0]))
    legend_outside(axes[0])
    axes[-1].set_xlabel("$t$ [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle("Barrier values $h_1^{(i)}(t)$: median and min..max over Monte Carlo runs")
    return fig


def gp_error_figure(
    t: np.ndarray, err: np.ndarray, eta: np.ndarray, *, windows=(), unit: str = "rad/s$^2$"
) -> plt.Figure:
    """``err, eta (R, T, m)`` over ``t (T,)``: |d_j - mu_j| and eta_j along the PTSGPC
    trajectories (log scale; y-limits contain both bands)."""
    m = err.shape[-1]
    fig, axes = plt.subplots(m, 1, figsize=(7, 2.2 * m + 0.4), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for j, ax in enumerate(axes):
        err_style = Style(
            COLORS["gp_error"], "-", "////", "", rf"$|d_{{{j + 1}}} - \mu_{{{j + 1}}}|$"
        )
        eta_style = Style(COLORS["eta"], "--", "\\\\\\\\", "", rf"$\eta_{{{j + 1}}}$")
        _band(ax, t, err[..., j], err_style, err_style.label)
        _band(ax, t, eta[..., j], eta_style, eta_style.label)
        ax.set_yscale("log")
        ax.set_ylim(*_limits(err[..., j], eta[..., j], log=True))
        _mark_windows(ax, windows, horizon=float(t[-1]), label=j == 0)
        ax.set_ylabel(
            rf"$|d_{{{j + 1}}} - \mu_{{{j + 1}}}|$, $\eta_{{{j + 1}}}$ [{unit}]", fontsize=9
        )
        legend_outside(ax)
    axes[-1].set_xlabel("$t$ [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle("GP prediction error and its bound along the PTSGPC runs (median, min..max)")
    return fig


def control_figure(
    t: np.ndarray,
    u: np.ndarray | dict[str, np.ndarray],
    title: str = "Control inputs",
    *,
    controller: str = "ptsgpc",
    windows=(),
    unit: str = r"N$\,$m",
    u_nom: np.ndarray | None = None,
) -> plt.Figure:
    """Control inputs over ``t (T,)``: per input one band (median, min..max over runs) per
    controller of ``u`` (a dict ``name -> (R, T, m)``, or one array ``(R, T, m)`` of
    ``controller``), run 0 of ``controller`` (black) and, given ``u_nom (T, m)``, the nominal
    input u_nom that its filter received in run 0 (dotted); the y-limits contain every run."""
    series = u if isinstance(u, dict) else {controller: u}
    run0 = series.get(controller, next(iter(series.values())))
    m = run0.shape[-1]
    styles = controller_styles(list(series))
    fig, axes = plt.subplots(m, 1, figsize=(7, 2.0 * m + 0.4), sharex=True, squeeze=False)
    axes = axes[:, 0]
    label0 = styles.get(controller, controller_styles([controller])[controller]).label
    for j, ax in enumerate(axes):
        for name, values in series.items():
            _band(ax, t, values[..., j], styles[name], styles[name].label)
        ax.plot(t, run0[0, :, j], color=COLORS["run0"], lw=0.6, alpha=0.7, label=f"{label0} run 0")
        shown = [v[..., j] for v in series.values()]
        if u_nom is not None:
            ax.plot(
                t, u_nom[:, j], color=COLORS["run0"], lw=0.9, ls=":", label=f"{label0} run 0: u_nom"
            )
            shown.append(u_nom[None, :, j])
        ax.set_ylim(*_limits(*shown, include=[0.0]))
        _mark_windows(ax, windows, horizon=float(t[-1]), label=j == 0)
        ax.set_ylabel(f"$u_{{{j + 1}}}$ [{unit}]")
        legend_outside(ax, fontsize=7)
    axes[-1].set_xlabel("$t$ [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle(title)
    return fig


def bound_ratio_figure(
    points: np.ndarray,
    ratio: np.ndarray,
    run: int,
    paths: dict[str, np.ndarray] | None = None,
    controller: str | None = None,
    units: Sequence[str | None] = ("rad", "rad"),
) -> plt.Figure:
    """The uniform bound check of one run: ``ratio (Q,)`` = max_j |d_j - mu_j| / eta_j on a full
    grid ``points (Q, 2)`` of the GP input box (log colour scale, the contour ratio = 1 in red: the
    bound fails inside it), with the run's trajectory (``paths["worst"] (T, 2)``) and others
    (``paths["others"] (R', T, 2)``, grey) of ``controller``."""
    from matplotlib.colors import LogNorm

    k = int(round(math.sqrt(points.shape[0])))
    X = points[:, 0].reshape(k, k)
    Y = points[:, 1].reshape(k, k)
    Z = np.maximum(ratio.reshape(k, k), 1e-6)
    fig, ax = plt.subplots(figsize=(6.4, 5.4))
    norm = LogNorm(vmin=max(Z.min(), 1e-3), vmax=max(Z.max(), 1.0))
    mesh = ax.pcolormesh(X, Y, Z, norm=norm, rasterized=True)  # a vector PDF of 90k cells is MBs
    fig.colorbar(mesh, ax=ax, label=r"$\max_j\ |d_j - \mu_j|\ /\ \eta_j$")
    if Z.max() >= 1.0:
        ax.contour(X, Y, Z, levels=[1.0], colors=[COLORS["infeasible"]], linewidths=1.2)
        ax.plot([], [], color=COLORS["infeasible"], lw=1.2, label="ratio = 1 (bound fails inside)")
    if paths is not None:
        for k, q in enumerate(paths["others"]):
            label = "other runs" if k == 0 else None
            ax.plot(q[:, 0], q[:, 1], color="0.6", lw=0.4, alpha=0.5, label=label)
        q = paths["worst"]
        ax.plot(q[:, 0], q[:, 1], color="white", lw=1.4, label=f"run {run} ({controller})")
    if ax.get_legend_handles_labels()[0]:  # below the axes; grey face: the white path shows
        ax.legend(
            loc="upper left",
            bbox_to_anchor=(0.0, -0.12),
            fontsize=8,
            ncol=3,
            facecolor="0.7",
            framealpha=1.0,
        )
    ax.set_xlabel(axis_label("GP input 1 ($q_1$)", units[0]))
    ax.set_ylabel(axis_label("GP input 2 ($q_2$)", units[1]))
    verdict = "bound fails inside the contour" if Z.max() > 1.0 else "bound holds everywhere"
    ax.set_title(f"Error-bound ratio, worst run {run}: max {Z.max():.3g} ({verdict})", fontsize=9)
    return fig


# --- 5. task space -------------------------------------------------------------------------------


def task_space_geometry(barrier) -> dict[str, np.ndarray]:
    """Half-planes ``(P, 4)`` and circles ``(C, 4)`` of the task-space barriers in ``barrier``
    (a TaskSpaceBarrier, or a StackedBarrier containing some); empty arrays otherwise."""
    parts = getattr(barrier, "parts", [barrier])
    planes, circles = [np.zeros((0, 4))], [np.zeros((0, 4))]
    for part in parts:
        if hasattr(part, "planes") and hasattr(part, "circles"):
            planes.append(part.planes.detach().cpu().numpy().reshape(-1, 4))
            circles.append(part.circles.detach().cpu().numpy().reshape(-1, 4))
    return {"planes": np.concatenate(planes), "circles": np.concatenate(circles)}


def robot_frames(system, q: np.ndarray | object, stride: int = 1) -> np.ndarray:
    """Frame positions ``(..., T', K, 3)`` of joint trajectories ``q (..., T, m)`` (every
    ``stride``-th time) from the robot's forward kinematics."""
    import torch

    q = torch.as_tensor(q)[..., ::stride, :]
    with torch.no_grad():
        return system.frame_positions(q).detach().cpu().numpy()


def task_plane(*frames: np.ndarray) -> tuple[int, int]:
    """The two Cartesian axes (i < j) along which the frame positions ``(..., K, 3)`` spread
    most: the plane the robot moves in (x-y for an arm in that plane, x-z for a cart-pole)."""
    pts = np.concatenate([np.asarray(f).reshape(-1, 3) for f in frames])
    spread = np.ptp(pts, axis=0)
    i, j = sorted(int(a) for a in np.argsort(-spread, kind="stable")[:2])
    return i, j


def _task_view(ref_frames, frames, i: int, j: int):
    pts = np.concatenate([ref_frames.reshape(-1, 3)] + [f.reshape(-1, 3) for f in frames.values()])
    lo, hi = pts.min(0), pts.max(0)
    pad = 0.15 * max(hi[i] - lo[i], hi[j] - lo[j], 1e-3)
    return (lo[i] - pad, hi[i] + pad), (lo[j] - pad, hi[j] + pad), pts


def _draw_geometry(ax, geometry, i: int, j: int, xlim, ylim) -> bool:
    """Unsafe sides of the half-planes (shaded) with their boundaries, and the obstacles (discs)
    in the shown plane; True when anything was drawn."""
    drawn = False
    X, Y = np.meshgrid(np.linspace(*xlim, 200), np.linspace(*ylim, 200))
    for *n, o in geometry["planes"]:
        val = n[i] * X + n[j] * Y + o  # n . p + o in the shown plane (the other coordinate 0)
        if val.min() < 0:
            ax.contourf(X, Y, val, levels=[val.min() - 1, 0], colors=[COLORS["unsafe"]], alpha=0.2)
            if val.max() > 0:
                ax.contour(X, Y, val, levels=[0], colors=[COLORS["unsafe"]], linewidths=1.2)
            drawn = True
    for cx, cy, cz, r in geometry["circles"]:
        c = (cx, cy, cz)
        ax.add_patch(plt.Circle((c[i], c[j]), r, color=COLORS["unsafe"], alpha=0.4, lw=0))
        drawn = True
    if drawn:
        ax.fill([], [], color=COLORS["unsafe"], alpha=0.3, label="unsafe (task-space barrier)")
    return drawn


def _draw_tips(ax, ref_frames, frames, i: int, j: int, max_runs: int) -> None:
    ref = STYLES["reference"]
    ax.plot(
        ref_frames[:, -1, i],
        ref_frames[:, -1, j],
        color=ref.color,
        ls=ref.linestyle,
        lw=1.2,
        label="reference tip",
    )
    styles = controller_styles(list(frames))
    for name, f in frames.items():
        st = styles[name]
        for r in range(min(max_runs, f.shape[0])):
            ax.plot(
                f[r, :, -1, i], f[r, :, -1, j], color=st.color, ls=st.linestyle, lw=0.5, alpha=0.25
            )
        ax.plot(
            f[0, :, -1, i],
            f[0, :, -1, j],
            color=st.color,
            ls=st.linestyle,
            lw=1.4,
            label=f"{st.label} tip",
        )
        ax.plot(f[:, 0, -1, i], f[:, 0, -1, j], st.marker, color=st.color, ms=2, ls="none")


def _draw_snapshots(ax, name: str, f: np.ndarray, i: int, j: int, snapshots: int) -> None:
    """The arm of run 0 of ``f (R, T, K, 3)`` at ``snapshots`` times, dark to light."""
    T = f.shape[1]
    for s, k in enumerate(np.linspace(0, T - 1, snapshots).astype(int)):
        shade = 0.15 + 0.6 * s / max(snapshots - 1, 1)
        label = f"{controller_styles([name])[name].label} arm, run 0 (dark to light in time)"
        ax.plot(
            f[0, k, :, i],
            f[0, k, :, j],
            "-o",
            color=str(shade),
            lw=2.0,
            ms=3,
            label=label if s == 0 else None,
        )


def task_space_figure(
    ref_frames: np.ndarray,
    frames: dict[str, np.ndarray],
    geometry: dict[str, np.ndarray] | None = None,
    axes: tuple[int, int] = (0, 1),
    max_runs: int = 100,
    snapshots: int = 4,
    *,
    arm: str | None = None,
) -> plt.Figure:
    """Task-space picture: tip paths of every shown controller (thin, one per run), the
    reference tip path (dashed), the arm of run 0 at ``snapshots`` times (of controller ``arm``;
    None: the last one; dark to light in time), the half-planes (shaded unsafe side) and circular obstacles of the
    barrier. ``ref_frames (T, K, 3)``, ``frames[name] (R, T, K, 3)``; ``axes`` picks the two
    Cartesian coordinates shown (x-y for a planar arm in that plane)."""
    i, j = axes
    labels = "xyz"
    fig, ax = plt.subplots(figsize=(6, 5.5))
    xlim, ylim, allp = _task_view(ref_frames, frames, i, j)
    empty = {"planes": np.zeros((0, 4)), "circles": np.zeros((0, 4))}
    unsafe = _draw_geometry(ax, geometry or empty, i, j, xlim, ylim)
    _draw_tips(ax, ref_frames, frames, i, j, max_runs)
    _other_runs_entry(ax)
    if frames and snapshots > 0:
        name = arm if arm in frames else list(frames)[-1]
        _draw_snapshots(ax, name, frames[name], i, j, snapshots)
    ax.set(xlim=xlim, ylim=ylim, xlabel=f"${labels[i]}$ [m]", ylabel=f"${labels[j]}$ [m]")
    ax.set_aspect("equal")
    title = "Task space"
    if float(np.ptp(allp[:, 3 - i - j])) > 1e-9:  # a spatial arm: say that this is a projection
        title += f", {labels[i]}-{labels[j]} projection (spheres as discs)"
    if unsafe:
        title += "; orange: unsafe"
    else:
        title += "\n(the barrier acts in joint space: its safe set is in the joint_space figure)"
    ax.set_title(title, fontsize=10)
    legend_outside(ax, fontsize=7)
    return fig


# --- 6. animation --------------------------------------------------------------------------------


def _animation_axes(frames, t, h, i: int, j: int):
    fig, (ax_arm, ax_h) = plt.subplots(1, 2, figsize=(10, 4.4))
    fig.subplots_adjust(left=0.07, right=0.86, wspace=0.3)  # room for the legend (no bbox crop)
    allp = np.concatenate([f.reshape(-1, 3) for f in frames.values()])
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.1 * max(hi[i] - lo[i], hi[j] - lo[j], 1e-3)
    ax_arm.set(xlim=(lo[i] - pad, hi[i] + pad), ylim=(lo[j] - pad, hi[j] + pad))
    ax_arm.set_aspect("equal")
    ax_arm.set(xlabel=f"${'xyz'[i]}$ [m]", ylabel=f"${'xyz'[j]}$ [m]", title="arm, run 0")
    ax_h.set(xlim=(float(t[0]), float(t[-1])), xlabel="$t$ [s]")
    ax_h.set_ylim(*_limits(*(v.min(-1) for v in h.values()), include=[0.0]))
    ax_h.set_ylabel(r"$\min_i\ h_1^{(i)}(t)$")
    ax_h.axhline(0.0, color="black", lw=0.8)
    return fig, ax_arm, ax_h


@dataclass
class ArmAnimation:
    """The figure of :func:`arm_animation`, ``draw(k)`` that sets it to time index ``k``, and
    the ``frames`` (time indices) to show."""

    fig: plt.Figure
    draw: Callable[[int], list]
    frames: np.ndarray

    def func_animation(self, **kwargs):
        """A matplotlib FuncAnimation (for notebooks and interactive backends)."""
        from matplotlib.animation import FuncAnimation

        return FuncAnimation(self.fig, self.draw, frames=self.frames, **kwargs)


def arm_animation(
    frames: dict[str, np.ndarray],
    t: np.ndarray,
    h: dict[str, np.ndarray],
    *,
    axes: tuple[int, int] = (0, 1),
    windows=(),
    max_frames: int = 60,
) -> ArmAnimation:
    """An animation of run 0 of every controller: left the arm (``frames[name] (T, K, 3)``, its
    tip trace), right min_i h_1^(i)(t) (``h[name] (T, d_h)``) drawn up to the current time
    ``t (T,)``; at most ``max_frames`` frames."""
    i, j = axes
    T = len(t)
    if any(f.shape[0] != T for f in frames.values()) or any(v.shape[0] != T for v in h.values()):
        raise ValueError(
            f"arm_animation: expected frames and h with {T} times (got "
            f"{[f.shape[0] for f in frames.values()]}, "
            f"{[v.shape[0] for v in h.values()]})"
        )
    fig, ax_arm, ax_h = _animation_axes(frames, t, h, i, j)
    _mark_windows(ax_h, windows, horizon=float(t[-1]), label=True)
    styles = controller_styles(list(frames))
    arts = {}
    for name in frames:
        st = styles[name]
        arm = ax_arm.plot([], [], "-o", color=st.color, lw=2.5, ms=4, label=st.label)[0]
        trace = ax_arm.plot([], [], color=st.color, lw=0.8, ls=st.linestyle)[0]
        hline = ax_h.plot([], [], color=st.color, ls=st.linestyle, lw=1.4, label=st.label)[0]
        arts[name] = (arm, trace, hline)
    cursor = ax_h.axvline(float(t[0]), color="black", lw=0.6)
    legend_outside(ax_h)

    def draw(k):
        for name, (arm, trace, hline) in arts.items():
            f = frames[name]
            arm.set_data(f[k, :, i], f[k, :, j])
            trace.set_data(f[: k + 1, -1, i], f[: k + 1, -1, j])
            hline.set_data(t[: k + 1], h[name][: k + 1].min(-1))
        cursor.set_xdata([t[k], t[k]])
        ax_arm.set_title(f"arm, run 0, $t = {t[k]:.2f}$ s")
        return [a for trio in arts.values() for a in trio] + [cursor]

    steps = np.unique(np.linspace(0, T - 1, min(max_frames, T)).astype(int))
    return ArmAnimation(fig, draw, steps)


def animation_writer(*, fps: int = 20):
    """``(extension, writer)``: ffmpeg (mp4) where installed, else Pillow (gif); None when
    neither is."""
    from matplotlib import animation

    if animation.writers.is_available("ffmpeg"):
        return "mp4", animation.FFMpegWriter(fps=fps)
    if animation.writers.is_available("pillow"):
        return "gif", animation.PillowWriter(fps=fps)
    return None


def save_animation(anim: ArmAnimation, out_dir: Path, name: str, *, fps: int = 15) -> str | None:
    """``out_dir/name.mp4`` (ffmpeg) or ``.gif`` (Pillow) of ``anim``, one figure draw per frame
    (FuncAnimation.save draws each twice), then its figure is closed; None, with a logged
    message, when neither writer is installed."""
    found = animation_writer(fps=fps)
    if found is None:
        plt.close(anim.fig)
        log.info("output.animation: no writer installed (ffmpeg or Pillow); animation skipped")
        return None
    ext, writer = found
    path = Path(out_dir) / f"{name}.{ext}"
    try:
        with writer.saving(anim.fig, path, dpi=80):
            for k in anim.frames:
                anim.draw(int(k))
                writer.grab_frame()
    finally:
        plt.close(anim.fig)
    return str(path)


def write_arm_animation(out_dir: Path, name: str, frames, t, h, **kwargs) -> str | None:
    """:func:`arm_animation` (same arguments) saved by :func:`save_animation`; checks for a
    writer first, so that nothing is built when there is none (None, a logged message)."""
    if animation_writer() is None:
        log.info("output.animation: no writer installed (ffmpeg or Pillow); animation skipped")
        return None
    return save_animation(arm_animation(frames, t, h, **kwargs), out_dir, name)
