"""URDFArm.frame_kinematics (closed-form point Jacobians and velocity-product accelerations, used
by TaskSpaceBarrier's analytic jacobian/curvature) against autograd of frame_positions, in
float64: the iiwa (7 revolute joints), the panda with its two prismatic finger joints (9 joints, a
tree: the fingers do not move the arm's frames) and the planar two-link URDF."""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.dynamics.robots import URDFArm
from ptsf_torch.safety import Barrier, TaskSpaceBarrier

F64 = torch.float64
ROBOTS = {
    "iiwa7": ("pybullet_data:kuka_iiwa/model.urdf", None),
    "panda9": ("pybullet_data:franka_panda/panda.urdf", "panda_grasptarget"),
    "two_link": ("two_link.urdf", None),
}


@pytest.fixture(scope="module", params=sorted(ROBOTS))
def arm(request):
    urdf, tip = ROBOTS[request.param]
    if urdf.startswith("pybullet_data:"):
        pytest.importorskip("pybullet_data")
    return URDFArm(urdf, tip_link=tip)


def _states(arm, batch=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    q = torch.randn(batch, arm.dof, generator=gen, dtype=F64)
    v = torch.randn(batch, arm.dof, generator=gen, dtype=F64)
    return q, v


def test_positions_jacobian_and_acceleration_match_autograd(arm):
    q, v = _states(arm)
    p, J, a = arm.frame_kinematics(q, v)
    torch.testing.assert_close(p, arm.frame_positions(q), rtol=0, atol=1e-14)
    for b in range(q.shape[0]):
        Jr = torch.autograd.functional.jacobian(lambda z: arm.frame_positions(z), q[b])  # (K,3,m)
        torch.testing.assert_close(J[b], Jr, rtol=0, atol=1e-12)

        def pdot(z, b=b):
            return (
                torch.autograd.functional.jacobian(arm.frame_positions, z, create_graph=True) @ v[b]
            )

        # a = (dJ/dq . v) v: the directional derivative of J(q) v along v
        ar = torch.autograd.functional.jvp(pdot, q[b], v[b])[1]
        torch.testing.assert_close(a[b], ar, rtol=0, atol=1e-11)


def test_acceleration_is_second_difference_along_v(arm):
    """d^2/ds^2 p(q + s v) at s = 0 by a central second difference (independent of autograd)."""
    q, v = _states(arm, seed=1)
    _, _, a = arm.frame_kinematics(q, v)
    s = 1e-4
    fd = (
        arm.frame_positions(q + s * v) - 2 * arm.frame_positions(q) + arm.frame_positions(q - s * v)
    )
    torch.testing.assert_close(a, fd / s**2, rtol=0, atol=1e-6)


def test_prismatic_joints_are_exercised():
    pytest.importorskip("pybullet_data")
    arm = URDFArm("pybullet_data:franka_panda/panda.urdf", tip_link="panda_grasptarget")
    assert not bool(arm._revolute.all())  # the fingers: the prismatic branch is tested above


def test_broadcast_and_unbatched_shapes(arm):
    q, v = _states(arm, batch=6)
    p, J, a = arm.frame_kinematics(q.reshape(2, 3, -1), v[0])
    K = p.shape[-2]
    assert p.shape == (2, 3, K, 3) and J.shape == (2, 3, K, 3, arm.dof) and a.shape == (2, 3, K, 3)
    p1, J1, a1 = arm.frame_kinematics(q[0], v[0])
    assert p1.shape == (K, 3) and J1.shape == (K, 3, arm.dof) and a1.shape == (K, 3)
    torch.testing.assert_close(a1, a[0, 0], rtol=0, atol=1e-13)


def test_task_space_barrier_uses_the_closed_form_and_matches_autograd(arm):
    """Planes and a sphere on every frame point: the analytic jacobian/curvature equal the
    reverse-mode autograd defaults of Barrier (the path they replace) to ~1e-12."""
    K = arm.frame_positions(torch.zeros(arm.dof, dtype=F64)).shape[-2]
    barrier = TaskSpaceBarrier(
        arm,
        points=list(range(K)),
        planes=[[0.0, 0.0, 1.0, -0.3], [0.3, -0.2, 0.9, 0.1]],
        circles=[[0.5, 0.3, 0.5, 0.25], [-0.2, 0.1, 0.4, 0.1]],
    )
    assert barrier.analytic
    q, v = _states(arm, batch=8, seed=2)
    torch.testing.assert_close(
        barrier.jacobian(q), Barrier.jacobian(barrier, q), rtol=0, atol=1e-12
    )
    torch.testing.assert_close(
        barrier.curvature(q, v), Barrier.curvature(barrier, q, v), rtol=1e-12, atol=1e-11
    )


def test_task_space_barrier_gradients_flow_through_the_closed_form():
    """gradcheck of the analytic curvature in q and v (the filter may be differentiated)."""
    arm = URDFArm("two_link.urdf", gravity=(0.0, -9.81, 0.0))
    barrier = TaskSpaceBarrier(arm, circles=[[0.5, -0.5, 0.0, 0.2]])
    q, v = _states(arm, batch=2, seed=3)
    q.requires_grad_(True)
    v.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: barrier.curvature(a, b), (q, v))
    assert torch.autograd.gradcheck(lambda a: barrier.jacobian(a), (q,))


def test_memo_reuses_only_identical_unchanged_inputs_without_a_graph():
    import copy
    import pickle

    arm = URDFArm("two_link.urdf", gravity=(0.0, -9.81, 0.0))
    q, v = _states(arm, batch=3, seed=4)
    with torch.no_grad():
        p1 = arm.frame_positions(q)
        assert arm.frame_positions(q) is p1  # same object, unchanged: reused
        assert arm.frame_positions(q.clone()) is not p1  # equal values, other tensor: computed
        k1 = arm.frame_kinematics(q, v)
        assert arm.frame_kinematics(q, v) is k1
        q2 = q.clone()
        p2 = arm.frame_positions(q2)
        q2 += 0.1  # in place: the memo must not answer with the old values
        torch.testing.assert_close(arm.frame_positions(q2), arm.frame_positions(q2.clone()))
        assert not torch.allclose(arm.frame_positions(q2), p2)
        out = arm.frame_positions(q)
        out.zero_()  # a caller's in-place change of an output is not served again
        assert not torch.equal(arm.frame_positions(q), out)
    qg = q.clone().requires_grad_(True)
    assert arm.frame_positions(qg) is not arm.frame_positions(qg)  # a graph: never shared
    copy.deepcopy(arm)
    pickle.loads(pickle.dumps(arm))
