"""Torque limits (robots/limits.py): qp.u_min/u_max from the URDF's effort limits with
``robot.torque_limits: urdf``, their errors before any work, and the torque-limit activity that
metrics.py reports (fraction of steps with an input on its bound)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from robot_helpers import F64, PLANAR_GRAVITY

from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.dynamics.robots import TwoLinkArm, asset_path, resolve_input_limits, urdf_robot
from ptsf_torch.sim.metrics import _torque_limit_activity, input_saturation


def _file_efforts(path: Path, names) -> list[float]:
    """``effort`` of each named joint read from the file by a regular expression (independent
    of the URDF parsers under test)."""
    text = path.read_text()
    out = []
    for name in names:
        block = re.search(rf'<joint name="{name}".*?</joint>', text, re.S).group(0)
        out.append(float(re.search(r'effort="([^"]+)"', block).group(1)))
    return out


def _pybullet_data(relative: str) -> Path:
    pybullet_data = pytest.importorskip("pybullet_data")
    return Path(pybullet_data.getDataPath()) / relative


def test_planar3_limits_from_urdf_equal_the_file():
    arm = urdf_robot("planar3.urdf", gravity=PLANAR_GRAVITY, torque_limits="urdf")
    effort = _file_efforts(asset_path("planar3.urdf"), arm.joint_names)
    assert effort == [200.0, 200.0, 200.0]
    lo, hi = resolve_input_limits(arm)
    assert hi == effort and lo == [-e for e in effort]


@pytest.mark.parametrize(
    "relative, locked, expected_efforts",
    [
        ("kuka_iiwa/model.urdf", None, [300.0] * 7),
        (
            "franka_panda/panda.urdf",
            {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
            [87.0] * 4 + [12.0] * 3,
        ),
    ],
)
def test_seven_dof_limits_from_urdf_equal_the_file(relative, locked, expected_efforts):
    arm = urdf_robot(f"pybullet_data:{relative}", torque_limits="urdf", locked_joints=locked)
    effort = _file_efforts(_pybullet_data(relative), arm.joint_names)
    assert effort == expected_efforts
    assert resolve_input_limits(arm) == ([-e for e in effort], effort)
    torch.testing.assert_close(arm.effort_limits, torch.tensor(effort, dtype=F64))


def test_config_limits_without_urdf_source():
    arm = TwoLinkArm()
    assert resolve_input_limits(arm) == (None, None)
    assert resolve_input_limits(arm, u_min=-5, u_max=[4.0, 6.0]) == ([-5.0, -5.0], [4.0, 6.0])


def test_u_min_above_u_max_raises_naming_the_joints():
    with pytest.raises(ConfigError, match=r"u_min/u_max: expected u_min < u_max .*\[1\]"):
        resolve_input_limits(TwoLinkArm(), u_min=[-1.0, 3.0], u_max=[1.0, 2.0])


def test_wrong_number_of_limits_raises():
    with pytest.raises(ConfigError, match=r"u_max: expected null, a number or 2 numbers"):
        resolve_input_limits(TwoLinkArm(), u_max=[1.0, 2.0, 3.0])


def test_urdf_limits_and_config_limits_together_raise():
    arm = urdf_robot("planar3.urdf", gravity=PLANAR_GRAVITY, torque_limits="urdf")
    with pytest.raises(ConfigError, match=r"u_min/u_max: expected null with torque"):
        resolve_input_limits(arm, u_max=[1.0, 1.0, 1.0])


def test_bad_torque_limits_value_raises_before_parsing():
    with pytest.raises(ConfigError, match=r"torque_limits: expected one of \[None, 'urdf'\]"):
        urdf_robot("no_such_file.urdf", torque_limits="file")


def test_build_setup_takes_urdf_limits_and_checks_bounds_first(compose_cfg):
    from ptsf_torch.app import compose

    base = ["+experiment=planar3", "runs=2", "robot.backend=autograd"]
    setup, _ = compose.build_setup(compose_cfg(base + ["robot.torque_limits=urdf"]))
    assert setup.qp_kwargs["u_max"] == [200.0] * 3 and setup.qp_kwargs["u_min"] == [-200.0] * 3
    bad = base + ["qp.u_min=[5.0,5.0,5.0]", "qp.u_max=[1.0,1.0,1.0]"]
    with pytest.raises(ConfigError, match=r"qp\.u_min/u_max: expected u_min < u_max"):
        compose.build_setup(compose_cfg(bad))


def test_unknown_backend_in_config_names_the_key(compose_cfg):
    from ptsf_torch.app import compose

    with pytest.raises(ConfigError, match=r"robot\.backend: expected did you mean 'autograd'"):
        compose.build_setup(compose_cfg(["+experiment=planar3", "robot.backend=autograt"]))


def test_input_saturation_counts_steps_on_a_bound():
    # 2 runs, 4 steps, 2 joints; bounds [-1, -2] .. [1, 2]
    u = torch.tensor(
        [
            [[1.0, 0.0], [0.5, -2.0], [0.0, 0.0], [1.0 - 1e-9, 2.0]],
            [[0.0, 0.0], [0.0, 0.0], [-0.999, 1.999], [0.0, 0.0]],
        ],
        dtype=F64,
    )
    lo, hi = [-1.0, -2.0], [1.0, 2.0]
    per_joint = input_saturation(u, lo, hi)
    assert per_joint.tolist() == [[2, 2], [0, 0]]
    any_ = input_saturation(u, lo, hi, any_joint=True)
    assert any_.tolist() == [3, 0]
    assert input_saturation(u, None, hi, any_joint=True).tolist() == [2, 0]  # upper bound only
    red = {"saturated": per_joint, "saturated_any": any_}
    out = _torque_limit_activity(red, torch.tensor([True, True]), steps=4)
    assert out["torque_limit_active_fraction"] == 3 / 8
    assert out["torque_limit_active_fraction_per_joint"] == [2 / 8, 2 / 8]
    assert out["torque_limit_active_runs"] == 1
    assert _torque_limit_activity({"saturated": None}, torch.tensor([True]), 4) == {}
