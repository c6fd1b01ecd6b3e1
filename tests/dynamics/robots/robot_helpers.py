"""Helpers shared by the robot tests (imported by name; tests/robots is on sys.path)."""

from __future__ import annotations

import torch

from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm, urdf_robot
from ptsf_torch.testing.robot_contract import random_states, rel_err

__all__ = ["F64", "PLANAR_GRAVITY", "ROBOT_NAMES", "make_robot", "random_states", "rel_err"]

try:  # the pinocchio backend (the [robots] extra): its contract runs wherever it is installed
    import pinocchio  # noqa: F401

    HAVE_PINOCCHIO = True
except ImportError:
    HAVE_PINOCCHIO = False

F64 = torch.float64
PLANAR_GRAVITY = (0.0, -9.81, 0.0)

#: (id -> factory) of every robot the contract tests run on.
ROBOT_FACTORIES = {
    "two_link_analytic": lambda: TwoLinkArm(),
    "two_link_urdf": lambda: URDFArm("two_link.urdf", gravity=PLANAR_GRAVITY),
    "planar3_urdf": lambda: URDFArm("planar3.urdf", gravity=PLANAR_GRAVITY),
}
if HAVE_PINOCCHIO:
    ROBOT_FACTORIES["two_link_pinocchio"] = lambda: urdf_robot(
        "two_link.urdf", backend="pinocchio", gravity=PLANAR_GRAVITY
    )
    ROBOT_FACTORIES["planar3_pinocchio"] = lambda: urdf_robot(
        "planar3.urdf", backend="pinocchio", gravity=PLANAR_GRAVITY
    )
ROBOT_NAMES = sorted(ROBOT_FACTORIES)

_CACHE: dict[str, object] = {}


def make_robot(name: str):
    """One instance per robot per session."""
    if name not in _CACHE:
        _CACHE[name] = ROBOT_FACTORIES[name]()
    return _CACHE[name]
