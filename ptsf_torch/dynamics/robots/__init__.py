"""Robot models: analytic two-link arm and URDF arms with a choice of dynamics backend
(``autograd``: pytorch-kinematics + Lagrangian, the reference; ``pinocchio``: CRBA/RNEA from
Pinocchio, the ``[robots]`` extra).

The URDF side (pytorch-kinematics, which imports matplotlib: ~0.7 s, measured) is imported on
first use of its names, so that a two-link study (whose config names
``ptsf_torch.dynamics.robots.two_link.TwoLinkArm``, importing this package) does not load it.
"""

import importlib

from ptsf_torch.dynamics.robots.base import Manipulator
from ptsf_torch.dynamics.robots.limits import resolve_input_limits
from ptsf_torch.dynamics.robots.two_link import TwoLinkArm

__all__ = [
    "BACKENDS",
    "Manipulator",
    "TwoLinkArm",
    "URDFArm",
    "asset_path",
    "backend_class",
    "resolve_input_limits",
    "urdf_robot",
]

#: names imported on first use -> their module (the URDF stack and the optional Pinocchio backend)
_LAZY = {
    "BACKENDS": "backends",
    "backend_class": "backends",
    "urdf_robot": "backends",
    "URDFArm": "urdf",
    "asset_path": "urdf",
    "PinocchioArm": "pinocchio_arm",
}


def __getattr__(name: str):
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
