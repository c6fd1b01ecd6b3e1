"""The Pinocchio dynamics backend (robots/pinocchio_arm.py) against the autograd reference
(URDFArm) and pybullet on four robots, its analytical-derivative backward (gradcheck), joint
locking, and the bad-input errors of the backend factory (robots/backends.py).

Measured (this file, seed 0): largest |pinocchio - autograd| over M, C, G, f, g ~1e-14 on the
iiwa, panda, planar3 and two-link arms; |pinocchio - pybullet| on M, M ddq + C + G, G ~1e-14.
"""

from __future__ import annotations

import math
import sys

import pytest
import torch
from robot_helpers import F64, PLANAR_GRAVITY, random_states
from test_urdf import SPATIAL_URDF

from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm, asset_path, urdf_robot

pytest.importorskip("pinocchio")
pybullet = pytest.importorskip("pybullet")
pybullet_data = pytest.importorskip("pybullet_data")

SPATIAL = (0.0, 0.0, -9.81)
#: id -> (urdf, gravity, q scale)
ROBOTS = {
    "iiwa7": ("pybullet_data:kuka_iiwa/model.urdf", SPATIAL, 2.0),
    "panda": ("pybullet_data:franka_panda/panda.urdf", SPATIAL, 1.5),
    "planar3": ("planar3.urdf", PLANAR_GRAVITY, 3.0),
    "two_link": ("two_link.urdf", PLANAR_GRAVITY, 3.0),
}
TOL = 1e-10
_ARMS: dict = {}


def _arms(name: str):
    """(pinocchio arm, autograd arm), one pair per session."""
    if name not in _ARMS:
        urdf, gravity, _ = ROBOTS[name]
        _ARMS[name] = tuple(
            urdf_robot(urdf, backend=b, gravity=gravity) for b in ("pinocchio", "autograd")
        )
    return _ARMS[name]


def _states(name: str, runs: int, seed: int):
    m = _arms(name)[0].dof
    q, dq = random_states(m, batch=(runs,), seed=seed, q_range=ROBOTS[name][2])
    if name == "panda":
        q[:, 7:] = 0.02 + 0.01 * q[:, 7:] / ROBOTS[name][2]  # fingers inside [0, 0.04]
    return q, dq


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_matches_autograd_reference(name):
    pin_arm, ref = _arms(name)
    assert type(pin_arm).__name__ == "PinocchioArm" and pin_arm.joint_names == ref.joint_names
    q, dq = _states(name, 8, seed=51)
    x = torch.cat([q, dq], -1)
    pairs = list(zip(pin_arm.dynamics_terms(q, dq), ref.dynamics_terms(q, dq)))
    pairs += list(zip(pin_arm.f_and_g(x), ref.f_and_g(x)))
    errs = [float((a - b).abs().max()) for a, b in pairs]
    assert max(errs) < TOL, dict(zip("MCGfg", errs))
    assert min(float(b.abs().max()) for _, b in pairs) > 1e-3  # non-trivial values


def test_two_link_matches_analytic_arm():
    pin_arm, _ = _arms("two_link")
    q, dq = _states("two_link", 8, seed=52)
    for a, b in zip(pin_arm.dynamics_terms(q, dq), TwoLinkArm().dynamics_terms(q, dq)):
        assert float((a - b).abs().max()) < TOL


def _pybullet_body(name: str, tmp_path):
    urdf = ROBOTS[name][0]
    if urdf.startswith("pybullet_data:"):
        import os

        path = os.path.join(pybullet_data.getDataPath(), urdf.split(":", 1)[1])
    else:  # pybullet gives an <inertial>-less link mass 1 (see test_urdf): make it explicit 0
        xml = (
            asset_path(urdf)
            .read_text()
            .replace(
                '<link name="tip"/>',
                '<link name="tip"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" '
                'iyy="0" iyz="0" izz="0"/></inertial></link>',
            )
        )
        path = tmp_path / urdf
        path.write_text(xml)
    cid = pybullet.connect(pybullet.DIRECT)
    body = pybullet.loadURDF(
        str(path), useFixedBase=True, flags=pybullet.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
    )
    pybullet.setGravity(*ROBOTS[name][1], physicsClientId=cid)
    return cid, body


def _pybullet_terms(cid, body, q, dq, ddq):
    """pybullet's M, inverse dynamics M ddq + C + G and G at one state (lists in, tensors out)."""
    zero = [0.0] * len(q)
    M = pybullet.calculateMassMatrix(body, q, physicsClientId=cid)
    tau = pybullet.calculateInverseDynamics(body, q, dq, ddq, physicsClientId=cid)
    G = pybullet.calculateInverseDynamics(body, q, zero, zero, physicsClientId=cid)
    return [torch.tensor(v, dtype=F64) for v in (M, tau, G)]


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_matches_pybullet(name, tmp_path):
    pin_arm, _ = _arms(name)
    q, dq = _states(name, 6, seed=53)
    ddq = 2.0 * torch.randn(q.shape, generator=torch.Generator().manual_seed(54), dtype=F64)
    M, C, G = pin_arm.dynamics_terms(q, dq)
    tau = (M @ ddq.unsqueeze(-1)).squeeze(-1) + C + G
    cid, body = _pybullet_body(name, tmp_path)
    try:
        for i in range(q.shape[0]):
            ref = _pybullet_terms(cid, body, q[i].tolist(), dq[i].tolist(), ddq[i].tolist())
            errs = [float((a - b).abs().max()) for a, b in zip((M[i], tau[i], G[i]), ref)]
            assert max(errs) < TOL, dict(zip(("M", "ID", "G"), errs))
    finally:
        pybullet.disconnect(cid)


def test_locked_fingers_equal_full_panda_with_fingers_held(tmp_path):
    """locked_joints: the 7-DoF panda (fingers fixed at 0.02 m) is the upper-left block of the
    9-DoF model's M, and its C, G, with finger velocity and acceleration 0 (pybullet and the
    autograd backend with the same locking agree)."""
    locked = {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}
    urdf = ROBOTS["panda"][0]
    arms = [urdf_robot(urdf, backend=b, locked_joints=locked) for b in ("pinocchio", "autograd")]
    assert arms[0].dof == arms[1].dof == 7 and arms[0].locked_joints == locked
    q, dq = random_states(7, batch=(5,), seed=55, q_range=1.5)
    terms = [arm.dynamics_terms(q, dq) for arm in arms]
    for a, b in zip(*terms):
        assert float((a - b).abs().max()) < TOL
    M, C, G = terms[0]
    cid, body = _pybullet_body("panda", tmp_path)
    try:
        for i in range(5):
            qf = q[i].tolist() + [0.02, 0.02]
            dqf = dq[i].tolist() + [0.0, 0.0]
            M_pb, CG_pb, G_pb = _pybullet_terms(cid, body, qf, dqf, [0.0] * 9)
            assert float((M[i] - M_pb[:7, :7]).abs().max()) < TOL
            assert float((C[i] + G[i] - CG_pb[:7]).abs().max()) < TOL
            assert float((G[i] - G_pb[:7]).abs().max()) < TOL
    finally:
        pybullet.disconnect(cid)
    # the grasp target moved with the fingers' fixed frame: forward kinematics agree too
    torch.testing.assert_close(
        arms[0].frame_positions(q), arms[1].frame_positions(q), rtol=0, atol=1e-12
    )


def test_spatial_arm_continuous_and_prismatic_joints():
    """Rotated frames, off-diagonal inertias, a continuous and a prismatic joint: the continuous
    joint is given to Pinocchio as an unlimited revolute one (one coordinate, same dynamics)."""
    arms = [urdf_robot(SPATIAL_URDF, backend=b) for b in ("pinocchio", "autograd")]
    q, dq = random_states(4, batch=(6,), seed=56, q_range=2.0)
    q[:, 2] *= 0.2
    for a, b in zip(arms[0].dynamics_terms(q, dq), arms[1].dynamics_terms(q, dq)):
        assert float((a - b).abs().max()) < TOL


# --------------------------------------------------------------------------- gradients


def test_gradcheck_dynamics_terms_iiwa():
    """The backward (Pinocchio's RNEA / gravity derivatives) against finite differences."""
    pin_arm, _ = _arms("iiwa7")
    q, dq = _states("iiwa7", 2, seed=57)
    q.requires_grad_(True)
    dq.requires_grad_(True)
    assert torch.autograd.gradcheck(pin_arm.dynamics_terms, (q, dq), eps=1e-6, atol=1e-6, rtol=1e-6)


def test_gradcheck_one_step_of_the_plant_panda():
    """One RK4 step of x' = f(x) + g(x) u through the new backend, w.r.t. x and u (what
    fine-tuning differentiates), on the panda (tree: fingers after the hand)."""
    from ptsf_torch.sim.rollout import integrator_step

    pin_arm, _ = _arms("panda")
    q, dq = _states("panda", 1, seed=58)
    x = torch.cat([q, dq], -1).requires_grad_(True)
    u = torch.randn(1, 9, generator=torch.Generator().manual_seed(59), dtype=F64)
    u.requires_grad_(True)
    step = lambda x, u: integrator_step(pin_arm.dynamics, x, u, 1e-3)  # noqa: E731
    assert torch.autograd.gradcheck(step, (x, u), eps=1e-6, atol=1e-6, rtol=1e-6)


def test_gradients_equal_autograd_reference():
    pin_arm, ref = _arms("planar3")
    q, dq = _states("planar3", 4, seed=60)
    x = torch.cat([q, dq], -1)
    jac = [torch.autograd.functional.jacobian(arm.f, x) for arm in (pin_arm, ref)]
    assert float((jac[0] - jac[1]).abs().max()) < 1e-9 and float(jac[1].abs().max()) > 1e-2


def test_forward_without_grad_is_detached():
    pin_arm, _ = _arms("planar3")
    q, dq = _states("planar3", 3, seed=61)
    with torch.no_grad():
        M, C, G = pin_arm.dynamics_terms(q.requires_grad_(True), dq)
    assert not (M.requires_grad or C.requires_grad or G.requires_grad)


# --------------------------------------------------------------------------- bad input


def test_unknown_backend_suggests_closest():
    with pytest.raises(ConfigError, match=r"backend: expected did you mean 'pinocchio'"):
        urdf_robot("planar3.urdf", backend="pinochio")
    with pytest.raises(ConfigError, match=r"one of \['auto', 'autograd', 'pinocchio'\]"):
        urdf_robot("planar3.urdf", backend="mujoco")


@pytest.mark.parametrize("backend", ["autograd", "pinocchio"])
def test_unsupported_joint_type_raises_before_parsing(backend):
    xml = SPATIAL_URDF.replace('name="j3" type="prismatic"', 'name="j3" type="planar"')
    with pytest.raises(ConfigError, match=r"urdf: expected joints of type .*'j3'.*planar"):
        urdf_robot(xml, backend=backend)


@pytest.mark.parametrize("backend", ["autograd", "pinocchio"])
def test_moving_link_without_inertial_raises(backend):
    # link 'c' (moved by j3) loses its <inertial>: M would be singular in the j3 direction
    start = SPATIAL_URDF.index('<link name="c">')
    end = SPATIAL_URDF.index("</link>", start) + len("</link>")
    xml = SPATIAL_URDF[:start] + '<link name="c"/>' + SPATIAL_URDF[end:]
    with pytest.raises(ConfigError, match=r"link 'c' of joint 'j3'"):
        urdf_robot(xml, backend=backend)


def test_massless_link_with_massive_fixed_child_is_accepted():
    # planar3's <inertial>-less 'tip' sits behind a fixed joint: its parent carries the mass
    assert urdf_robot("planar3.urdf", backend="pinocchio", gravity=PLANAR_GRAVITY).dof == 3


def test_locked_joint_errors():
    urdf = ROBOTS["panda"][0]
    with pytest.raises(ConfigError, match=r"locked_joints: expected names of movable"):
        urdf_robot(urdf, locked_joints={"panda_joint8": 0.0})  # a fixed joint
    with pytest.raises(ConfigError, match=r"locked_joints\.panda_finger_joint1"):
        urdf_robot(urdf, locked_joints={"panda_finger_joint1": 0.5})  # outside [0, 0.04]


def test_missing_pinocchio_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # import pinocchio -> ImportError
    with pytest.raises(ConfigError, match=r'backend: .*pip install -e "\.\[robots\]"'):
        urdf_robot("planar3.urdf", backend="pinocchio")


def test_pinocchio_result_is_float64_on_the_input_device():
    pin_arm, _ = _arms("two_link")
    q = torch.zeros(2, dtype=F64)
    M, C, G = pin_arm.dynamics_terms(q, q)
    assert M.shape == (2, 2) and C.shape == G.shape == (2,)
    assert M.dtype == F64 and M.device == q.device
    # q = 0 (both links along x): G = [(m1 r1 + m2 l1) g + m2 r2 g, m2 r2 g] = [2 g, g / 2]
    torch.testing.assert_close(G, torch.tensor([2 * 9.81, 9.81 / 2], dtype=F64), rtol=0, atol=1e-12)
    assert math.isclose(float(M[1, 1]), 1 / 3, rel_tol=1e-12)  # I2 + m2 r2^2 = 1/12 + 1/4
    assert isinstance(pin_arm, URDFArm)  # shares kinematics with the reference


def test_auto_backend_is_pinocchio_where_installed(monkeypatch):
    """The default backend of urdf_robot: pinocchio here (installed), autograd without it."""
    from ptsf_torch.dynamics.robots.pinocchio_arm import PinocchioArm

    robot = urdf_robot("planar3.urdf", gravity=PLANAR_GRAVITY)  # backend not given: auto
    assert isinstance(robot, PinocchioArm)
    monkeypatch.setitem(sys.modules, "pinocchio", None)
    robot = urdf_robot("planar3.urdf", backend="auto", gravity=PLANAR_GRAVITY)
    assert type(robot) is URDFArm
