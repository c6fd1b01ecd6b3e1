"""7-DoF arms from URDFs shipped in pybullet's data package (``pybullet_data:`` paths): M, C, G
against pybullet's own rigid-body algorithms (calculateMassMatrix / calculateInverseDynamics with
the same gravity, URDF_USE_INERTIA_FROM_FILE and a fixed base).

Measured (largest absolute errors over the random states below; max |M| ~ 3.3 and 3.8): KUKA
iiwa M 1.3e-15, M ddq + C + G 1.4e-14, G 1.4e-14. Franka panda (9 joints with the fingers) M 1.8e-15,
inverse dynamics 2.1e-14, G 2.8e-14 after the zero-mass-inertia fix in robots/urdf.py; before it M
differed by exactly 0.2 in the entries coupling the wrist joints (panda_link8 and panda_grasptarget
have mass 0 but I = 0.1 eye(3) behind fixed joints; URDFArm dropped them, pybullet keeps them).
"""

from __future__ import annotations

import math

import pytest
import torch
from robot_helpers import F64

from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.dynamics.robots import URDFArm

pybullet = pytest.importorskip("pybullet")
pybullet_data = pytest.importorskip("pybullet_data")

IIWA = "pybullet_data:kuka_iiwa/model.urdf"
PANDA = "pybullet_data:franka_panda/panda.urdf"
GRAVITY = (0.0, 0.0, -9.81)


@pytest.fixture(scope="module")
def iiwa():
    return URDFArm(IIWA, gravity=GRAVITY)


def _connect(relative: str):
    import os

    cid = pybullet.connect(pybullet.DIRECT)
    body = pybullet.loadURDF(
        os.path.join(pybullet_data.getDataPath(), relative),
        useFixedBase=True,
        flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
        physicsClientId=cid,
    )
    pybullet.setGravity(*GRAVITY, physicsClientId=cid)
    return cid, body


def _errors(arm: URDFArm, relative: str, runs: int, seed: int, q_scale: float, fix=None):
    """Largest absolute errors of M, M ddq + C + G (inverse dynamics) and G over random states,
    and max |M| (for scale)."""
    cid, body = _connect(relative)
    try:
        movable = [
            j
            for j in range(pybullet.getNumJoints(body, physicsClientId=cid))
            if pybullet.getJointInfo(body, j, physicsClientId=cid)[2] != pybullet.JOINT_FIXED
        ]
        names = [pybullet.getJointInfo(body, j, physicsClientId=cid)[1].decode() for j in movable]
        assert names == arm.joint_names  # pybullet orders movable joints like URDFArm
        m = arm.dof
        gen = torch.Generator().manual_seed(seed)
        worst = {"M": 0.0, "ID": 0.0, "G": 0.0, "M_scale": 0.0}
        for _ in range(runs):
            q = (2 * torch.rand(m, generator=gen, dtype=F64) - 1) * q_scale
            if fix is not None:
                q = fix(q)
            dq = 1.5 * torch.randn(m, generator=gen, dtype=F64)
            ddq = 2.0 * torch.randn(m, generator=gen, dtype=F64)
            M, C, G = arm.dynamics_terms(q, dq)
            M_pb = torch.tensor(
                pybullet.calculateMassMatrix(body, q.tolist(), physicsClientId=cid), dtype=F64
            )
            tau_pb = torch.tensor(
                pybullet.calculateInverseDynamics(
                    body, q.tolist(), dq.tolist(), ddq.tolist(), physicsClientId=cid
                ),
                dtype=F64,
            )
            G_pb = torch.tensor(
                pybullet.calculateInverseDynamics(
                    body, q.tolist(), [0.0] * m, [0.0] * m, physicsClientId=cid
                ),
                dtype=F64,
            )
            worst["M"] = max(worst["M"], float((M - M_pb).abs().max()))
            worst["ID"] = max(worst["ID"], float((M @ ddq + C + G - tau_pb).abs().max()))
            worst["G"] = max(worst["G"], float((G - G_pb).abs().max()))
            worst["M_scale"] = max(worst["M_scale"], float(M_pb.abs().max()))
        return worst
    finally:
        pybullet.disconnect(cid)


def test_iiwa_loads_from_pybullet_data(iiwa):
    assert iiwa.dof == 7
    assert iiwa.joint_names == [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]
    lower, upper = iiwa.joint_limits
    torch.testing.assert_close(upper, -lower)
    assert (
        abs(float(upper[0]) - 2.96705972839) < 1e-9 and abs(float(upper[1]) - 2.09439510239) < 1e-9
    )
    # base, 7 joint origins and the flange frame (link 7 is the deepest frame: not repeated)
    P = iiwa.frame_positions(torch.zeros(7, dtype=F64))
    assert P.shape == (7, 3)
    # stretched upright: the joints stack along z (0.1575 + 0.2025 + 0.2045 + 0.2155 + 0.1845 +
    # 0.2155 + 0.081 m), up to the file's rounded pi/2 (1.57079632679: x, y ~ 1e-12)
    assert float(P[:, :2].abs().max()) < 1e-10
    assert abs(float(P[-1, 2]) - 1.261) < 1e-12


def test_iiwa_matches_pybullet(iiwa):
    err = _errors(iiwa, "kuka_iiwa/model.urdf", runs=8, seed=0, q_scale=2.0)
    assert err["M"] < 1e-12 and err["ID"] < 1e-11 and err["G"] < 1e-11, err


def test_panda_matches_pybullet_zero_mass_inertia():
    """panda.urdf has zero-mass links with a rotational inertia (panda_link8, grasptarget):
    pybullet keeps that inertia, and so does URDFArm (it used to drop every zero-mass link)."""
    arm = URDFArm(PANDA, gravity=GRAVITY)
    assert arm.dof == 9  # 7 arm joints + 2 prismatic fingers

    def fingers(q):
        q = q.clone()
        q[7:] = 0.02 + 0.01 * q[7:]  # inside the finger limits [0, 0.04]
        return q

    err = _errors(arm, "franka_panda/panda.urdf", runs=6, seed=1, q_scale=1.5, fix=fingers)
    assert err["M"] < 1e-12 and err["ID"] < 1e-11 and err["G"] < 1e-11, err


def test_pybullet_data_prefix_and_path_agree(iiwa):
    import os

    path = os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf")
    by_path = URDFArm(path, gravity=GRAVITY)
    q = torch.linspace(-1, 1, 7, dtype=F64)
    dq = torch.linspace(0.5, -0.5, 7, dtype=F64)
    for a, b in zip(iiwa.dynamics_terms(q, dq), by_path.dynamics_terms(q, dq)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_unknown_pybullet_data_file_raises():
    with pytest.raises(ConfigError, match=r"robot\.urdf"):
        URDFArm("pybullet_data:no_such/robot.urdf")


def test_iiwa_passivity_and_gravity_gradient(iiwa):
    """dq^T (dM/dt) dq = 2 dq^T C and G = dV/dq on the 7-DoF arm."""
    gen = torch.Generator().manual_seed(3)
    q = (2 * torch.rand(3, 7, generator=gen, dtype=F64) - 1) * math.pi / 2
    dq = torch.randn(3, 7, generator=gen, dtype=F64)
    h = 1e-6
    Mdot = (iiwa.mass_matrix(q + h * dq) - iiwa.mass_matrix(q - h * dq)) / (2 * h)
    lhs = torch.einsum("bi,bij,bj->b", dq, Mdot, dq)
    rhs = 2 * (dq * iiwa.coriolis(q, dq)).sum(-1)
    assert float((lhs - rhs).abs().max()) < 1e-7 * float(lhs.abs().max())
    qg = q.clone().requires_grad_(True)
    (dV,) = torch.autograd.grad(iiwa.potential_energy(qg).sum(), qg)
    torch.testing.assert_close(iiwa.gravity(q), dV, rtol=1e-12, atol=1e-12)
