"""Contract tests shared by every barrier implementation."""

import math

import pytest
import torch

from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm
from ptsf_torch.safety import JointBoxBarrier, TaskSpaceBarrier, paper_joint_barrier

D = torch.float64


def _barriers():
    arm = TwoLinkArm()
    return {
        "paper_joint": paper_joint_barrier(arm),
        "joint_box": JointBoxBarrier([0.0, -1.0], [1.5, 1.0], robot=arm),
        "task_space_analytic": TaskSpaceBarrier(arm, circles=[[1.0, 1.0, 0.0, 0.3]]),
        "task_space_urdf": TaskSpaceBarrier(URDFArm("two_link.urdf", gravity=(0, -9.81, 0))),
    }


@pytest.fixture(params=list(_barriers()))
def barrier(request):
    return _barriers()[request.param]


def test_shape_names_and_batching(barrier):
    q = torch.randn(3, 5, 2, dtype=D)
    h = barrier(q)
    assert h.shape == (3, 5, barrier.dim) and len(barrier.names) == barrier.dim
    assert torch.allclose(h[1, 2], barrier(q[1, 2]))


def test_jacobian_matches_finite_differences(barrier):
    q = torch.randn(4, 2, dtype=D)
    e = 1e-6
    fd = torch.stack(
        [(barrier(q + e * v) - barrier(q - e * v)) / (2 * e) for v in torch.eye(2, dtype=D)], -1
    )
    assert torch.allclose(barrier.jacobian(q), fd, atol=1e-7)


def test_paper_safe_set_membership():
    bar = paper_joint_barrier()
    inside = torch.tensor([0.5, 0.3], dtype=D)
    assert (bar(inside) > 0).all()
    qd0 = torch.tensor(
        [math.pi * math.cos(-math.pi / 4) + math.pi / 2, math.pi * math.sin(-math.pi / 4)], dtype=D
    )
    assert bar(qd0)[1] < 0  # the paper's x(0) is unsafe (q1 > pi/2)


def test_paper_joint_set_lies_inside_task_space_quadrant_set():
    """The paper's joint-space set (0 <= q1, q1 + q2 <= pi/2) puts elbow and tip in the first
    quadrant; the converse does not hold (e.g. q1 = pi/4, q1 + q2 = -0.1 keeps the tip above
    the x-axis), so the task-space set is strictly larger."""
    arm = TwoLinkArm()
    ts, js = TaskSpaceBarrier(arm), paper_joint_barrier(arm)
    q = (torch.rand(4000, 2, dtype=D) - 0.5) * 2 * math.pi
    a = (ts(q) >= 0).all(-1)
    b = (js(q) >= 0).all(-1)
    assert (a | ~b).all()  # joint-space safe => task-space safe
    assert (a & ~b).any()  # and strictly larger
    q_counter = torch.tensor([math.pi / 4, -math.pi / 4 - 0.1], dtype=D)
    assert (ts(q_counter) > 0).all() and js(q_counter)[2] < 0


def test_jacobian_and_curvature_of_a_full_state_name_the_fix():
    """Before: LinearBarrier.jacobian of x (3, 4) silently returned (3, 4, 2) and the autograd
    default raised a bare reshape RuntimeError."""
    import pytest
    import torch

    from ptsf_torch.core.exceptions import ShapeError
    from ptsf_torch.safety import paper_joint_barrier

    b, x = paper_joint_barrier(), torch.zeros(3, 4, dtype=torch.float64)
    for call in (lambda: b.jacobian(x), lambda: b.curvature(x, x), lambda: b(x)):
        with pytest.raises(ShapeError, match=r"x\[\.\.\., :2\]"):
            call()
