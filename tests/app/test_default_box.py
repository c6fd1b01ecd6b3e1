"""app.compose.default_box: the GP input box when data.box is null."""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from ptsf_torch.app.compose import default_box
from ptsf_torch.dynamics.robots.backends import urdf_robot
from ptsf_torch.learning.data import InputMap

TWO_PI = 2 * math.pi


def _setup(system, kind: str = "x1"):
    m = system.block_dim
    return SimpleNamespace(system=system, input_map=InputMap(kind, m, 2 * m))


def test_a_urdf_robot_learns_within_its_joint_limits():
    robot = urdf_robot("planar3.urdf", backend="autograd", gravity=(0.0, -9.81, 0.0))
    assert default_box(_setup(robot)) == [[-3.14159, 3.14159]] * 3


def test_joints_without_finite_limits_and_other_systems_keep_the_paper_box():
    robot = urdf_robot("planar3.urdf", backend="autograd", gravity=(0.0, -9.81, 0.0))
    lo, hi = robot.joint_limits
    robot.joint_limits = (lo.clone().fill_(-math.inf), hi)  # e.g. continuous joints
    assert default_box(_setup(robot)) == [[-TWO_PI, TWO_PI]] * 3
    plain = SimpleNamespace(block_dim=2)  # no joint limits (the analytic two-link arm)
    assert default_box(_setup(plain)) == [[-TWO_PI, TWO_PI]] * 2
    robot.joint_limits = (torch.zeros(3, dtype=lo.dtype), torch.ones(3, dtype=lo.dtype))
    assert default_box(_setup(robot, "state")) == [[-TWO_PI, TWO_PI]] * 6  # input x, not q
