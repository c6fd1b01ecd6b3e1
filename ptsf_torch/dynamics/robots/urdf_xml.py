"""URDF text checks and rewrites shared by every dynamics backend (no torch, no dynamics library).

- :func:`check_structure`: joint types every backend can handle (revolute, continuous, prismatic,
  fixed) and an inertia on the rigid body of every moving joint, before any model is built;
- :func:`lock_joints`: turn chosen movable joints into fixed joints at given positions (e.g. the
  panda's two finger joints), so that every backend sees the same reduced arm;
- :func:`continuous_as_revolute`: a continuous joint as an unlimited revolute one (same dynamics;
  Pinocchio would otherwise give it two configuration coordinates, cos and sin);
- :func:`effort_limits`: the ``<limit effort=...>`` of each movable joint.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence

from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = [
    "SUPPORTED_JOINTS",
    "check_structure",
    "lock_joints",
    "continuous_as_revolute",
    "effort_limits",
    "movable_joint_names",
]

#: URDF joint types of a fixed-base serial/tree arm that every backend handles
SUPPORTED_JOINTS = ("revolute", "continuous", "prismatic", "fixed")
MOVABLE_JOINTS = ("revolute", "continuous", "prismatic")


def _parse(xml: str) -> ET.Element:
    try:
        return ET.fromstring(xml)
    except ET.ParseError as err:
        raise ConfigError(expected("urdf", "well-formed URDF XML", str(err))) from None


def _has_inertia(link: ET.Element) -> bool:
    inertial = link.find("inertial")
    if inertial is None:
        return False
    mass = inertial.find("mass")
    if mass is not None and float(mass.get("value", "0")) > 0:
        return True
    inertia = inertial.find("inertia")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    return inertia is not None and any(float(inertia.get(k, "0")) != 0 for k in keys)


def movable_joint_names(xml: str) -> list[str]:
    """Names of the movable joints in file order."""
    return [j.get("name") for j in _parse(xml).iter("joint") if j.get("type") in MOVABLE_JOINTS]


def check_structure(xml: str, *, backend: str = "autograd") -> None:
    """Raise a ConfigError naming ``robot.urdf`` for a joint type outside
    :data:`SUPPORTED_JOINTS` or a moving joint whose rigid body (its child link plus the links
    fixed to it) has no ``<inertial>`` with mass or inertia (M(q) would be singular)."""
    root = _parse(xml)
    joints = list(root.iter("joint"))
    for joint in joints:
        if joint.get("type") not in SUPPORTED_JOINTS:
            raise ConfigError(
                expected(
                    "urdf",
                    f"joints of type {list(SUPPORTED_JOINTS)} for the {backend!r} backend (a "
                    "fixed-base arm)",
                    f"joint {joint.get('name')!r} of type {joint.get('type')!r}",
                )
            )
    links = {link.get("name"): link for link in root.iter("link")}
    fixed_children: dict[str, list[str]] = {}
    for joint in joints:
        if joint.get("type") == "fixed":
            parent = joint.find("parent").get("link")
            fixed_children.setdefault(parent, []).append(joint.find("child").get("link"))

    def body_has_inertia(name: str) -> bool:
        if name in links and _has_inertia(links[name]):
            return True
        return any(body_has_inertia(c) for c in fixed_children.get(name, []))

    for joint in joints:
        if joint.get("type") in MOVABLE_JOINTS:
            child = joint.find("child").get("link")
            if not body_has_inertia(child):
                raise ConfigError(
                    expected(
                        "urdf",
                        "an <inertial> (mass or inertia > 0) on the link moved by every movable "
                        "joint, or on a link fixed to it",
                        f"link {child!r} of joint {joint.get('name')!r} without one",
                    )
                )


def _rpy_to_matrix(rpy: Sequence[float]) -> list[list[float]]:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p)) + (
        math.cos(y),
        math.sin(y),
    )
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def _matrix_to_rpy(R: list[list[float]]) -> list[float]:
    """URDF convention R = Rz(y) Ry(p) Rx(r)."""
    p = math.asin(max(-1.0, min(1.0, -R[2][0])))
    if abs(R[2][0]) < 1.0 - 1e-12:
        return [math.atan2(R[2][1], R[2][2]), p, math.atan2(R[1][0], R[0][0])]
    return [math.atan2(-R[1][2], R[1][1]), p, 0.0]  # gimbal lock: roll absorbs yaw


def _axis_angle(axis: Sequence[float], angle: float) -> list[list[float]]:
    n = math.sqrt(sum(a * a for a in axis))
    x, y, z = (a / n for a in axis)
    c, s, v = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    return [
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ]


def _matmul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _floats(text: str | None, default: Sequence[float]) -> list[float]:
    return [float(v) for v in text.split()] if text else list(default)


def lock_joints(xml: str, locked: Mapping[str, float] | None) -> str:
    """URDF text with each joint of ``locked`` (name -> position [rad or m]) made fixed at that
    position: origin' = origin * motion(axis, position), so forward kinematics and dynamics equal
    the full arm's with that joint held still (q_j = position, dq_j = ddq_j = 0)."""
    if not locked:
        return xml
    root = _parse(xml)
    joints = {j.get("name"): j for j in root.iter("joint")}
    movable = [n for n, j in joints.items() if j.get("type") in MOVABLE_JOINTS]
    for name, value in dict(locked).items():
        if name not in movable:
            raise ConfigError(
                expected("locked_joints", f"names of movable joints from {movable}", name)
            )
        joint = joints[name]
        limit = joint.find("limit")
        if joint.get("type") != "continuous" and limit is not None:
            lo, hi = float(limit.get("lower", "-inf")), float(limit.get("upper", "inf"))
            if not lo <= float(value) <= hi:
                raise ConfigError(
                    expected(f"locked_joints.{name}", f"a position in [{lo}, {hi}]", value)
                )
        _fix_joint(joint, float(value))
    return ET.tostring(root, encoding="unicode")


def _fix_joint(joint: ET.Element, value: float) -> None:
    origin = joint.find("origin")
    if origin is None:
        origin = ET.SubElement(joint, "origin")
    xyz = _floats(origin.get("xyz"), [0.0, 0.0, 0.0])
    R = _rpy_to_matrix(_floats(origin.get("rpy"), [0.0, 0.0, 0.0]))
    axis_node = joint.find("axis")
    axis = _floats(None if axis_node is None else axis_node.get("xyz"), [1.0, 0.0, 0.0])
    if joint.get("type") == "prismatic":
        n = math.sqrt(sum(a * a for a in axis))
        shift = [value * a / n for a in axis]
        xyz = [xyz[i] + sum(R[i][k] * shift[k] for k in range(3)) for i in range(3)]
    else:
        R = _matmul(R, _axis_angle(axis, value))
    origin.set("xyz", " ".join(repr(v) for v in xyz))
    origin.set("rpy", " ".join(repr(v) for v in _matrix_to_rpy(R)))
    joint.set("type", "fixed")
    for tag in ("axis", "limit", "mimic", "dynamics", "safety_controller", "calibration"):
        for node in joint.findall(tag):
            joint.remove(node)


def continuous_as_revolute(xml: str) -> str:
    """Continuous joints as revolute joints without position limits (same dynamics)."""
    root = _parse(xml)
    changed = False
    for joint in root.iter("joint"):
        if joint.get("type") == "continuous":
            joint.set("type", "revolute")
            limit = joint.find("limit")
            if limit is None:
                limit = ET.SubElement(joint, "limit")
            limit.set("lower", "-1e10")
            limit.set("upper", "1e10")
            limit.set("effort", limit.get("effort", "0"))
            limit.set("velocity", limit.get("velocity", "0"))
            changed = True
    return ET.tostring(root, encoding="unicode") if changed else xml


def effort_limits(xml: str, joint_names: Sequence[str]) -> list[float]:
    """``<limit effort>`` of each joint in ``joint_names`` [Nm or N]; ``inf`` where the file gives
    none or 0 (URDF: no limit stated)."""
    joints = {j.get("name"): j for j in _parse(xml).iter("joint")}
    out = []
    for name in joint_names:
        limit = joints[name].find("limit")
        effort = float(limit.get("effort", "0")) if limit is not None else 0.0
        out.append(effort if effort > 0 else math.inf)
    return out
