"""Contract every Manipulator must satisfy (ptsf_torch.testing.RobotContract), run on the
analytic arm and both shipped URDF arms, on every dynamics backend installed (autograd and
pinocchio): one parametrised subclass of the shipped base class, as a user's own robot test
would be (``class TestMyArm(RobotContract): def make_robot(self): ...``).

M(q) ddq + C(q, dq) + G(q) = u with C the Coriolis/centrifugal *vector*; f = -M^-1 (C + G),
g = M^-1. The checks are physics identities, so they hold for any correct rigid-body model.
"""

from __future__ import annotations

import pytest
from robot_helpers import ROBOT_NAMES, make_robot

from ptsf_torch.testing import RobotContract

# RK4 energy drift ~ dt^4. Measured max |E(t) - E(0)| / (T(0) + |V(0)|) at dt = 1e-3 (seed 13):
# 2.2e-8 for the analytic arm over 2 s, 1.9e-12 / 5.5e-10 for the two-link / planar3 URDF arms over
# 0.2 s. Perturbing the model breaks 1e-6 by far: C -> -C gives 2e-2..3.6, C -> 0.5 C 6e-3..1.5,
# G -> 1.01 G 2e-3..3e-2, even C -> 1.001 C gives 1.3e-5..1.4e-3.
#: The URDF arms cost ~4 ms per dynamics evaluation (autograd C): 0.2 s at dt = 1e-3 is 800 calls.
#: The Pinocchio backend costs ~20-50 us per call: 1 s (measured drift ~1e-9).
ENERGY_HORIZON = {"TwoLinkArm": 2.0, "URDFArm": 0.2, "PinocchioArm": 1.0}


class TestShippedRobots(RobotContract):
    """Every robot of robot_helpers.ROBOT_FACTORIES (the test id names it)."""

    planar = True  # all shipped test arms move in the plane z = 0

    @pytest.fixture(autouse=True, params=ROBOT_NAMES, ids=ROBOT_NAMES)
    def _robot_name(self, request):
        self.robot_name = request.param

    def make_robot(self):
        return make_robot(self.robot_name)  # one instance per robot per session

    @property
    def energy_horizon(self) -> float:
        return ENERGY_HORIZON[type(self.make_robot()).__name__]


def test_every_robot_factory_is_covered():
    """The contract runs on every robot the helpers define (pinocchio ones where installed)."""
    import robot_helpers

    assert ROBOT_NAMES == sorted(robot_helpers.ROBOT_FACTORIES)
    assert {"two_link_analytic", "two_link_urdf", "planar3_urdf"} <= set(ROBOT_NAMES)
    if robot_helpers.HAVE_PINOCCHIO:
        assert {"two_link_pinocchio", "planar3_pinocchio"} <= set(ROBOT_NAMES)
