"""The figure functions on small synthetic rollouts: what a reviewer would check by eye, as tests
(issue 17, item 1): the safe region from the configured barrier, y-limits that contain what the
legend claims, mathtext labels, one distinct style per controller, windows marked, legends
outside the data."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from matplotlib.colors import to_hex

from ptsf_torch.safety import JointBoxBarrier
from ptsf_torch.safety.barriers import paper_joint_barrier
from ptsf_torch.study import plots

HP = math.pi / 2
WINDOWS = [(0.0, 1.0), (1.0, 3.0)]  # the second one cut by the 2 s horizon


@pytest.fixture
def synthetic():
    """Two controllers, 5 runs, 41 steps over [0, 2] s; PTSC's worst h4 = -0.478 in one run at
    one time (the friction point of issue 17), h1 > 0 everywhere (0 must still be shown)."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 2.0, 41)
    q_ref = np.stack([0.5 + 0.3 * np.sin(t), 0.2 * np.cos(t)], -1)
    q = {n: q_ref + 0.05 * rng.standard_normal((5, 41, 2)) for n in ("ptsc", "ptsgpc")}
    h = {n: 0.5 + 0.1 * rng.random((5, 41, 4)) for n in ("ptsc", "ptsgpc")}
    h["ptsc"][3, 7, 3] = -0.478
    h["ptsgpc"][1, 30, 2] = 4.9
    u = 5.0 * rng.standard_normal((5, 40, 2))
    u[2, 10, 0], u[4, 11, 1] = 500.0, -500.0  # spikes the legend used to hide
    return {"t": t, "q_ref": q_ref, "q": q, "h": h, "u": u}


def _close(fig):
    import matplotlib.pyplot as plt

    plt.close(fig)


def _legends(fig):
    return [a.get_legend() for a in fig.axes if a.get_legend() is not None] + list(fig.legends)


def _assert_legends_outside(fig):
    fig.canvas.draw()
    legends = _legends(fig)
    assert legends, "expected a legend"
    for leg in legends:
        box = leg.get_window_extent()
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent()), f"legend over the axes {ax}"


def _fig_barrier(s):
    return plots.barrier_figure(s["t"], s["h"], paper_joint_barrier().names, WINDOWS, unit="rad")


def test_styles_distinct_with_fallback():
    names = ["ptsc", "ptsgpc", "oracle", "nominal", "mine", "yours", "theirs"]
    styles = plots.controller_styles(names)
    colors = [to_hex(s.color) for s in styles.values()]
    assert len(set(colors)) == len(names)
    assert to_hex(plots.COLORS["safe"]) not in colors  # the safe region's green is no controller
    assert styles["ptsc"] == plots.STYLES["ptsc"] and styles["mine"].label == "mine"
    assert plots.controller_styles(["mine"]) == {"mine": styles["mine"]}  # deterministic


def test_every_figure_uses_the_table(synthetic):
    s = synthetic
    fig = plots.joint_space_figure(s["q_ref"], s["q"], barrier=paper_joint_barrier())
    colors = {to_hex(line.get_color()) for line in fig.axes[0].get_lines()}
    assert {to_hex(plots.STYLES[n].color) for n in ("ptsc", "ptsgpc")} <= colors
    _close(fig)
    fig = _fig_barrier(s)
    med = {line.get_label(): to_hex(line.get_color()) for line in fig.axes[0].get_lines()}
    assert med["PTSC median"] == plots.STYLES["ptsc"].color.lower()
    assert med["PTSGPC median"] == plots.STYLES["ptsgpc"].color.lower()
    _close(fig)


def test_barrier_ylim_contains_band_and_zero(synthetic):
    fig = _fig_barrier(synthetic)
    for i, ax in enumerate(fig.axes):
        lo, hi = ax.get_ylim()
        vals = np.concatenate([v[..., i].ravel() for v in synthetic["h"].values()])
        assert lo < vals.min() and hi > vals.max(), (i, (lo, hi), vals.min(), vals.max())
        assert lo < 0.0 < hi
    assert fig.axes[3].get_ylim()[0] < -0.478
    _close(fig)


def test_bands_are_translucent_in_their_own_colours(synthetic):
    """Two overlapping bands stay distinguishable: each a translucent fill in its controller's
    colour (no hatching, whose overlapping patterns could not be told apart)."""
    fig = _fig_barrier(synthetic)
    fills = [c for c in fig.axes[0].collections if len(c.get_facecolor())]
    faces = {to_hex(c.get_facecolor()[0]) for c in fills}
    assert {plots.STYLES[n].color.lower() for n in ("ptsc", "ptsgpc")} <= faces
    assert all(not c.get_hatch() for c in fills)
    assert all(c.get_facecolor()[0][3] == pytest.approx(plots.BAND_ALPHA) for c in fills)
    _close(fig)


def test_labels_are_mathtext(synthetic):
    s = synthetic
    fig = _fig_barrier(s)
    label = fig.axes[0].get_ylabel()
    assert label.startswith("$h_1^{(1)}$ [rad]") and r"$q_{1}\geq 0$" in label
    assert r"\leq \pi/2" in fig.axes[3].get_ylabel()
    assert fig.axes[-1].get_xlabel() == "$t$ [s]"
    _close(fig)
    fig = plots.gp_error_figure(s["t"][:-1], np.abs(s["u"]) + 1e-3, np.abs(s["u"]) + 1.0)
    assert r"\mu_{1}" in fig.axes[0].get_ylabel() and "rad/s" in fig.axes[0].get_ylabel()
    _close(fig)
    fig = plots.control_figure(s["t"][:-1], s["u"])
    assert fig.axes[1].get_ylabel().startswith("$u_{2}$ [N")
    _close(fig)
    fig = plots.joint_space_figure(s["q_ref"], s["q"])
    assert (fig.axes[0].get_xlabel(), fig.axes[0].get_ylabel()) == ("$q_1$ [rad]", "$q_2$ [rad]")
    _close(fig)
    assert plots.barrier_label(0, "p1:plane0") == "$h_1^{(1)}$\np1:plane0"  # plain text kept


@pytest.mark.parametrize("kind", ["paper", "joint_box"])
def test_safe_region_mask_equals_h_nonnegative(kind):
    q1, q2 = np.linspace(-1.0, 2.5, 61), np.linspace(-2.5, 2.5, 57)
    Q1, Q2 = np.meshgrid(q1, q2)
    if kind == "paper":
        barrier = paper_joint_barrier()
        expect = (Q1 >= 0) & (Q1 <= HP) & (Q1 + Q2 >= 0) & (Q1 + Q2 <= HP)
    else:
        barrier = JointBoxBarrier([0.0, -HP], [HP, HP])
        expect = (Q1 >= 0) & (Q1 <= HP) & (Q2 >= -HP) & (Q2 <= HP)
    h, mask = plots.safe_region(barrier, q1, q2)
    assert h.shape == (57, 61, 4) and mask.shape == (57, 61)
    np.testing.assert_array_equal(mask, expect)
    assert mask.any() and not mask.all()


def test_safe_region_rejects_a_bad_barrier():
    with pytest.raises(ValueError, match=r"expected h of shape \(3, 2, d_h\).*got \(3, 2\)"):
        plots.safe_region(lambda q: q.sum(-1), np.zeros(2), np.zeros(3))


def _shaded(ax, point) -> bool:
    """Whether ``point`` lies in a filled contour (the safe region) of ``ax``."""
    for coll in ax.collections:
        if hasattr(coll, "levels") and hasattr(coll, "get_paths") and coll.get_hatch() is None:
            if getattr(coll, "filled", False):
                return any(p.contains_point(point) for p in coll.get_paths())
    return False


def test_joint_space_draws_the_configured_barrier(synthetic):
    s = synthetic
    inside_box_only = (0.3, -1.2)  # q1 + q2 < 0: outside the paper polygon, inside the box
    box = JointBoxBarrier([0.0, -HP], [HP, HP])
    fig = plots.joint_space_figure(s["q_ref"], s["q"], barrier=box)
    assert _shaded(fig.axes[0], inside_box_only)
    assert fig.axes[0].get_ylim()[0] <= -HP  # the whole box is in view
    _close(fig)
    fig = plots.joint_space_figure(s["q_ref"], s["q"], barrier=paper_joint_barrier())
    assert not _shaded(fig.axes[0], inside_box_only) and _shaded(fig.axes[0], (0.5, 0.5))
    _close(fig)


def test_joint_space_window_boundary_markers(synthetic):
    s = synthetic
    fig = plots.joint_space_figure(
        s["q_ref"], s["q"], barrier=paper_joint_barrier(), t=s["t"], windows=WINDOWS
    )
    texts = [a.get_text() for a in fig.axes[0].texts]
    assert texts == ["$t = 1$ s"]  # t = 4 s is beyond the 2 s horizon
    diamonds = [
        ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "D" and len(ln.get_xdata())
    ]
    assert len(diamonds) == 3  # reference and run 0 of both controllers at t = 1 s
    _assert_legends_outside(fig)
    _close(fig)


def test_windows_marked_and_labelled(synthetic):
    fig = _fig_barrier(synthetic)
    texts = [a.get_text() for a in fig.axes[0].texts]
    assert texts == ["$W_{1}$ start", "$W_{1}$ end / $W_{2}$ start"]  # W2 ends after the horizon
    for ax in fig.axes:
        xs = sorted(ln.get_xdata()[0] for ln in ax.get_lines() if ln.get_linestyle() in "---")
        assert {0.0, 1.0} <= set(xs)
    _close(fig)


def test_control_ylim_contains_spikes(synthetic):
    s = synthetic
    fig = plots.control_figure(s["t"][:-1], s["u"], windows=WINDOWS)
    assert fig.axes[0].get_ylim()[1] > 500 and fig.axes[1].get_ylim()[0] < -500
    _assert_legends_outside(fig)
    _close(fig)


def test_gp_error_ylim_and_legend(synthetic):
    s = synthetic
    err, eta = np.abs(s["u"]) * 1e-3 + 1e-4, np.abs(s["u"]) + 2.0
    fig = plots.gp_error_figure(s["t"][:-1], err, eta, windows=WINDOWS)
    for j, ax in enumerate(fig.axes):
        lo, hi = ax.get_ylim()
        assert lo < err[..., j].min() and hi > eta[..., j].max() and ax.get_ylabel()
    _assert_legends_outside(fig)
    _close(fig)


@pytest.mark.parametrize("which", ["joint", "barrier", "ratio"])
def test_legends_outside_the_data(synthetic, which):
    s = synthetic
    if which == "joint":
        fig = plots.joint_space_figure(s["q_ref"], s["q"], barrier=paper_joint_barrier())
    elif which == "barrier":
        fig = _fig_barrier(s)
    else:
        g = np.linspace(0, 1, 10)
        pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        paths = {"worst": s["q_ref"], "others": s["q"]["ptsgpc"]}
        fig = plots.bound_ratio_figure(pts, 2.0 * pts[:, 0] + 0.1, 3, paths, "ptsgpc")
    _assert_legends_outside(fig)
    _close(fig)


def _arm_frames(q):
    """A planar two-link arm (unit links) at ``q (..., T, 2)``: ``(..., T, 3, 3)``."""
    z = np.zeros_like(q[..., 0])
    elbow = np.stack([np.cos(q[..., 0]), np.sin(q[..., 0]), z], -1)
    tip = elbow + np.stack([np.cos(q.sum(-1)), np.sin(q.sum(-1)), z], -1)
    return np.stack([np.zeros_like(elbow), elbow, tip], -2)


def test_task_space_title_promises_only_what_it_draws(synthetic):
    s = synthetic
    ref, fr = _arm_frames(s["q_ref"]), {n: _arm_frames(q) for n, q in s["q"].items()}
    fig = plots.task_space_figure(ref, fr)
    assert "orange" not in fig.axes[0].get_title() and "joint space" in fig.axes[0].get_title()
    _assert_legends_outside(fig)
    _close(fig)
    geometry = {"planes": np.array([[0.0, 1.0, 0.0, 0.0]]), "circles": np.zeros((0, 4))}
    fig = plots.task_space_figure(ref, fr, geometry)
    assert "orange: unsafe" in fig.axes[0].get_title()
    unsafe = to_hex(plots.COLORS["unsafe"])
    faces = [
        to_hex(c.get_facecolor()[0]) for c in fig.axes[0].collections if len(c.get_facecolor())
    ]
    assert unsafe in faces
    _close(fig)


def test_animation_writes_or_skips(synthetic, tmp_path, monkeypatch, caplog):
    s = synthetic
    frames = {n: _arm_frames(q[0]) for n, q in s["q"].items()}
    h = {n: v[0] for n, v in s["h"].items()}
    anim = plots.arm_animation(frames, s["t"], h, windows=WINDOWS, max_frames=5)
    assert list(anim.frames) == [0, 10, 20, 30, 40] and anim.fig.axes[1].get_ylim()[0] < 0
    path = plots.save_animation(anim, tmp_path, "animation", fps=5)
    assert path is not None and (tmp_path / path.rsplit("/", 1)[-1]).stat().st_size > 0
    from matplotlib import animation

    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    assert plots.animation_writer() is None
    with caplog.at_level(logging.INFO, logger="ptsf_torch"):
        assert plots.write_arm_animation(tmp_path, "none", frames, s["t"], h) is None
    assert "no writer installed" in caplog.text and not list(tmp_path.glob("none.*"))


def test_animation_rejects_mismatched_times(synthetic):
    s = synthetic
    frames = {"ptsc": _arm_frames(s["q"]["ptsc"][0])}
    with pytest.raises(ValueError, match="expected frames and h with 40 times"):
        plots.arm_animation(frames, s["t"][:-1], {"ptsc": s["h"]["ptsc"][0]})


def test_report_plot_uses_the_style_table():
    from ptsf_torch.app import report

    rows = [{"gp.noise": v, "ptsc.x": 0.1 * v, "ptsgpc.x": 0.2 * v} for v in (1, 2, 3)]
    series = {"ptsc": [r["ptsc.x"] for r in rows], "ptsgpc": [r["ptsgpc.x"] for r in rows]}
    fig = report._plot_figure(rows, "gp.noise", "ptsf_rate_strict_w2", series)
    lines = {ln.get_label(): to_hex(ln.get_color()) for ln in fig.axes[0].get_lines()}
    assert lines == {
        "PTSC (mean)": plots.STYLES["ptsc"].color.lower(),
        "PTSGPC (mean)": plots.STYLES["ptsgpc"].color.lower(),
    }
    assert fig.axes[0].get_ylabel() == "PTSf rate (strict), window 2"
    _assert_legends_outside(fig)


def test_metric_labels():
    assert plots.metric_label("ptsf_rate_last") == "PTSf rate, last reached window"
    assert plots.metric_label("min_h").startswith("$")
    assert plots.metric_label("some_key") == "some key"


def test_output_animation_is_a_boolean_option_off_by_default(compose_cfg):
    from ptsf_torch.app.config import validate_values
    from ptsf_torch.core.exceptions import ConfigError

    assert compose_cfg().output.animation is False
    validate_values(compose_cfg(["output.animation=true"]))
    with pytest.raises(ConfigError, match="output.animation: expected true or false"):
        validate_values(compose_cfg(["output.animation=3"]))


def test_a_prismatic_joint_is_labelled_in_metres(synthetic):
    s = synthetic
    fig = plots.joint_space_figure(s["q_ref"], s["q"], units=("m", "rad"))
    assert (fig.axes[0].get_xlabel(), fig.axes[0].get_ylabel()) == ("$q_1$ [m]", "$q_2$ [rad]")
    _close(fig)
    g = np.linspace(0, 1, 10)
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    fig = plots.bound_ratio_figure(pts, pts[:, 0] + 0.1, 0, units=("m", "rad"))
    assert fig.axes[0].get_xlabel().endswith("[m]") and fig.axes[0].get_ylabel().endswith("[rad]")
    _close(fig)


def test_the_robots_name_their_joint_units():
    from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm
    from ptsf_torch.study.experiment import _barrier_unit, _joint_units

    class Integrator:  # a system that names no joint units
        block_dim = 2

    assert _joint_units(Integrator()) == (None, None)

    assert TwoLinkArm().joint_units == ("rad", "rad")
    pytest.importorskip("pybullet_data")
    panda = URDFArm("pybullet_data:franka_panda/panda.urdf", tip_link="panda_grasptarget")
    assert panda.joint_units == ("rad",) * 7 + ("m", "m")  # the two finger joints slide
    assert _barrier_unit(JointBoxBarrier([0, 0], [1, 1]), TwoLinkArm()) == "rad"


def test_every_controller_and_u_nom_in_the_control_figure(synthetic):
    s = synthetic
    u = {n: s["u"] + k for k, n in enumerate(("nominal", "ptsc", "ptsgpc", "oracle"))}
    fig = plots.control_figure(s["t"][:-1], u, controller="ptsgpc", u_nom=s["u"][0] - 3.0)
    labels = {t.get_text() for t in fig.axes[0].get_legend().get_texts()}
    for name in ("nominal", "PTSC", "PTSGPC", "oracle"):
        assert f"{name} median" in labels and f"{name} min..max" in labels, labels
    assert "PTSGPC run 0: u_nom" in labels
    _close(fig)


def test_the_other_runs_are_in_the_legend(synthetic):
    s = synthetic
    fig = plots.joint_space_figure(s["q_ref"], s["q"])
    labels = {t.get_text() for t in fig.axes[0].get_legend().get_texts()}
    assert "thin: the other runs" in labels
    _close(fig)
    ref, fr = _arm_frames(s["q_ref"]), {n: _arm_frames(q) for n, q in s["q"].items()}
    fig = plots.task_space_figure(ref, fr, arm="ptsc")
    labels = {t.get_text() for t in fig.axes[0].get_legend().get_texts()}
    assert "thin: the other runs" in labels
    assert "PTSC arm, run 0 (dark to light in time)" in labels  # the arm of the named one
    _close(fig)


def test_the_task_plane_follows_the_motion(synthetic):
    """A cart-pole moves in x-z (its y is constant): that plane is shown, not x-y."""
    s = synthetic
    planar = _arm_frames(s["q_ref"])
    assert plots.task_plane(planar) == (0, 1)
    xz = planar[..., [0, 2, 1]]  # the same motion in the x-z plane
    assert plots.task_plane(xz) == (0, 2)
    assert plots.task_plane(planar[..., [2, 0, 1]]) == (1, 2)
