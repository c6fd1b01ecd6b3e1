"""Contract test suites for your own robots and barriers (like ``gpytorch.test``'s base test
cases): subclass one in a pytest file, override its ``make_...`` hook and pytest runs every
check on your object.

- :class:`RobotContract` (``make_robot()``): a ``Manipulator``'s physics identities (mass matrix
  SPD and independent of dq, Christoffel form and skew symmetry of C, gravity as the gradient of
  the potential, f/g against M, C, G, inverse dynamics, power balance, batching, energy
  conservation with zero input);
- :class:`BarrierContract` (``make_barrier()``): a ``Barrier``'s shapes, batching, Jacobian and
  curvature against autograd and finite differences, the n = 2 chain's fast path against its
  generic autograd path, dtype/device, and its input-shape errors.

Not imported by ``import ptsf_torch`` (it needs pytest, a test dependency)::

    from ptsf_torch.testing import RobotContract

    class TestMyArm(RobotContract):
        def make_robot(self):
            return MyArm()
"""

from ptsf_torch.testing.barrier_contract import BarrierContract
from ptsf_torch.testing.robot_contract import RobotContract

__all__ = ["BarrierContract", "RobotContract"]
