"""Every barrier of ptsf_torch.safety.barriers against the shipped contract
(ptsf_torch.testing.BarrierContract), one subclass per barrier as a user's own barrier test would
be, plus a user-style barrier that only defines h (autograd Jacobian and curvature)."""

from __future__ import annotations

import functools

import torch

from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm
from ptsf_torch.safety import (
    Barrier,
    JointBoxBarrier,
    LinearBarrier,
    StackedBarrier,
    TaskSpaceBarrier,
    joint_limit_barrier,
    paper_joint_barrier,
)
from ptsf_torch.testing import BarrierContract

D = torch.float64
BOTH = (torch.float64, torch.float32)  # linear barriers follow the input's dtype


@functools.cache
def _arm():
    return TwoLinkArm()


@functools.cache
def _urdf_arm():
    return URDFArm("two_link.urdf", gravity=(0.0, -9.81, 0.0))


class DiscBarrier(Barrier):
    """As in experiments/your_robot.py: h(q) = r^2 - |q - centre|^2 (only __call__ defined)."""

    def __init__(self, centre, radius):
        super().__init__(len(centre), ["disc"])
        self.centre, self.r2 = torch.tensor(centre, dtype=D), radius**2

    def __call__(self, q):
        return (self.r2 - (q - self.centre.to(q)).pow(2).sum(-1)).unsqueeze(-1)


class TestLinearBarrier(BarrierContract):
    dtypes = BOTH

    def make_barrier(self):
        return LinearBarrier([[1.0, -2.0, 0.5], [0.0, 1.0, 3.0]], [0.3, -1.0])  # m = 3


class TestLinearBarrierOneJoint(BarrierContract):
    dtypes = BOTH

    def make_barrier(self):
        return LinearBarrier([[-1.0]], [1.0])  # q <= 1: m = 1, d_h = 1


class TestPaperJointBarrier(BarrierContract):
    dtypes = BOTH

    def make_barrier(self):
        return paper_joint_barrier(_arm())


class TestJointBoxBarrier(BarrierContract):
    dtypes = BOTH

    def make_barrier(self):
        return JointBoxBarrier([0.0, -1.0], [1.5, 1.0], robot=_arm())


class TestJointLimitBarrier(BarrierContract):
    def make_barrier(self):
        return joint_limit_barrier(_urdf_arm(), margin=0.5)  # the URDF's +-10 rad, shrunk


class TestTaskSpaceBarrierAnalytic(BarrierContract):
    """Elbow and tip half-planes and a circular obstacle on the analytic arm (functorch)."""

    def make_barrier(self):
        return TaskSpaceBarrier(_arm(), circles=[[1.0, 1.0, 0.0, 0.3]])


class TestTaskSpaceBarrierURDF(BarrierContract):
    """pytorch-kinematics forward kinematics (functorch = False), Jacobian and curvature in
    closed form from URDFArm.frame_kinematics (checked here against autograd of h)."""

    def make_barrier(self):
        barrier = TaskSpaceBarrier(_urdf_arm(), circles=[[0.5, -0.5, 0.0, 0.2]])
        assert not barrier.functorch and barrier.analytic
        return barrier


class TestStackedBarrier(BarrierContract):
    """Joint half-planes stacked with a non-linear task-space part and a part built from a
    callable (as Hydra's ``_partial_`` nodes are)."""

    def make_barrier(self):
        return StackedBarrier(
            [
                paper_joint_barrier(),
                TaskSpaceBarrier(_arm(), planes=[], circles=[[1.0, 1.0, 0.0, 0.3]]),
                lambda robot, dtype, device: JointBoxBarrier([-2.0, -2.0], [2.0, 2.0], robot),
            ],
            robot=_arm(),
        )


class TestUserBarrierWithDefaults(BarrierContract):
    dtypes = BOTH

    def make_barrier(self):
        return DiscBarrier([1.5, 0.0], 0.8)


def test_every_public_barrier_has_a_contract_subclass():
    """A barrier added to ptsf_torch.safety.barriers without a contract subclass here fails."""
    import ptsf_torch.safety.barriers as module

    covered = {
        type(cls().make_barrier()).__name__
        for cls in globals().values()
        if isinstance(cls, type) and issubclass(cls, BarrierContract) and cls is not BarrierContract
    }
    public = {
        name
        for name in module.__all__
        if isinstance(getattr(module, name), type) and name != "Barrier"
    }
    assert public <= covered, public - covered


def test_import_ptsf_torch_does_not_load_the_testing_package():
    """ptsf_torch.testing needs pytest (a test dependency): the library never imports it."""
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys, ptsf_torch; "
        "print('ptsf_torch.testing' in sys.modules, 'pytest' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.split() == ["False", "False"]


class TestTaskSpaceBarrierIiwa(BarrierContract):
    """Closed-form kinematics (URDFArm.frame_kinematics) on the 7-DoF iiwa, planes and a sphere
    on the wrist and flange points, stacked with its joint limits (as conf/experiment/iiwa7)."""

    q_range = 2.0

    def make_barrier(self):
        import pytest

        pytest.importorskip("pybullet_data")
        arm = _iiwa()
        barrier = StackedBarrier(
            [
                joint_limit_barrier(arm, margin=0.25),
                TaskSpaceBarrier(arm, points=[5, 6], planes=[[0.0, 0.0, 1.0, -0.3]], circles=[]),
                TaskSpaceBarrier(arm, points=[6], planes=[], circles=[[0.57, 0.32, 0.52, 0.25]]),
            ],
            robot=arm,
        )
        assert all(getattr(p, "analytic", True) for p in barrier.parts)
        return barrier


@functools.cache
def _iiwa():
    return URDFArm("pybullet_data:kuka_iiwa/model.urdf")
