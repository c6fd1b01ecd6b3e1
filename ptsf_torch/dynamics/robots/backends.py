"""Build a URDF arm with a chosen dynamics backend (the ``_target_`` of conf/robot/*.yaml).

    BACKENDS = {"autograd": URDFArm, "pinocchio": PinocchioArm}

``autograd`` (the reference): pytorch-kinematics + Lagrangian, C by autograd, differentiable to
any order, ~6 ms per call for the iiwa (measured, robot dynamics bench item). ``pinocchio``:
CRBA / RNEA from Pinocchio, first-order analytical derivatives (robots/pinocchio_arm.py); needs
the ``[robots]`` extra. Both share forward kinematics, joint limits and effort limits.
``auto`` (the default of :func:`urdf_robot`): pinocchio where Pinocchio is importable, else
autograd (f and g of 100 states: 1.8 ms against 33 ms for planar3, 2.3 ms against 64 ms for the
iiwa, measured on one thread).
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.dynamics.robots.limits import TORQUE_LIMIT_SOURCES
from ptsf_torch.dynamics.robots.urdf import URDFArm
from ptsf_torch.dynamics.robots.urdf_xml import lock_joints

__all__ = ["AUTO", "BACKENDS", "urdf_robot", "backend_class", "resolve_backend"]

#: backend name -> "module:class" (imported on use: pinocchio is optional)
BACKENDS = {
    "autograd": "ptsf_torch.dynamics.robots.urdf:URDFArm",
    "pinocchio": "ptsf_torch.dynamics.robots.pinocchio_arm:PinocchioArm",
}


#: the backend that picks pinocchio where it is installed, else autograd
AUTO = "auto"


def resolve_backend(name: str) -> str:
    """``name``, with ``"auto"`` resolved: ``"pinocchio"`` where Pinocchio is importable, else
    ``"autograd"`` (the same dynamics to round-off, tests/dynamics/robots/test_pinocchio.py)."""
    if name != AUTO:
        return name
    return "pinocchio" if importlib.util.find_spec("pinocchio") is not None else "autograd"


def backend_class(name: str) -> type:
    """The Manipulator class of backend ``name`` (``"auto"``: :func:`resolve_backend`); unknown
    names get the closest suggestion."""
    name = resolve_backend(name)
    if name not in BACKENDS:
        close = difflib.get_close_matches(str(name), list(BACKENDS), n=1, cutoff=0.5)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ConfigError(expected("backend", f"{hint}one of {[AUTO, *BACKENDS]}", name))
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def urdf_robot(
    urdf: str | Path,
    *,
    backend: str = AUTO,
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    tip_link: str | None = None,
    locked_joints: Mapping[str, float] | None = None,
    torque_limits: str | None = None,
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: str | torch.device = "cpu",
) -> URDFArm:
    """A URDF arm with the dynamics of ``backend`` (``"auto"``: pinocchio where installed, else
    autograd; module docstring).

    ``locked_joints``: joint name -> position held fixed (the joint leaves the model: e.g. the
    panda's fingers, m = 9 -> 7). ``torque_limits``: null (the QP takes ``qp.u_min/u_max``) or
    ``"urdf"`` (the QP's input bounds are the file's effort limits, robots.limits); stored on the
    robot as ``robot.torque_limits``. Every argument is checked before the URDF is parsed.
    """
    cls = backend_class(backend)
    if torque_limits not in TORQUE_LIMIT_SOURCES:
        raise ConfigError(
            expected("torque_limits", f"one of {list(TORQUE_LIMIT_SOURCES)}", torque_limits)
        )
    if locked_joints is not None and not isinstance(locked_joints, Mapping):
        raise ConfigError(
            expected("locked_joints", "null or a mapping joint name -> position", locked_joints)
        )
    xml = URDFArm._read(urdf)
    if locked_joints:
        xml = lock_joints(xml, dict(locked_joints))
    robot = cls(xml, gravity=gravity, tip_link=tip_link, dtype=dtype, device=device)
    robot.torque_limits = torque_limits
    robot.locked_joints = dict(locked_joints or {})
    return robot
