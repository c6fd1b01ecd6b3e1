"""Robot models: analytic two-link arm and URDF arms with a choice of dynamics backend
(``autograd``: pytorch-kinematics + Lagrangian, the reference; ``pinocchio``: CRBA/RNEA from
Pinocchio, the ``[robots]`` extra)."""

from ptsf_torch.dynamics.robots.backends import BACKENDS, backend_class, urdf_robot
from ptsf_torch.dynamics.robots.base import Manipulator
from ptsf_torch.dynamics.robots.limits import resolve_input_limits
from ptsf_torch.dynamics.robots.two_link import TwoLinkArm
from ptsf_torch.dynamics.robots.urdf import URDFArm, asset_path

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


def __getattr__(name: str):
    # PinocchioArm is imported on use: its module needs no pinocchio at import, but keeping the
    # optional backend out of the package import keeps `import ptsf_torch` light
    if name == "PinocchioArm":
        from ptsf_torch.dynamics.robots.pinocchio_arm import PinocchioArm

        return PinocchioArm
    raise AttributeError(name)
