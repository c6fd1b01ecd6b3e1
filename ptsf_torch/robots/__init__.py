"""Robot models: analytic two-link arm and URDF arms (pytorch-kinematics + Lagrangian)."""

from .base import Manipulator
from .two_link import TwoLinkArm
from .urdf import URDFArm, asset_path

__all__ = ["Manipulator", "TwoLinkArm", "URDFArm", "asset_path"]
