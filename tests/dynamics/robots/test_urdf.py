"""URDFArm: differentiability, agreement with pybullet (an independent rigid-body implementation),
full float64 precision of the kinematics, and error messages."""

from __future__ import annotations

import math

import pytest
import torch
from robot_helpers import F64, PLANAR_GRAVITY, make_robot, random_states, rel_err

from ptsf_torch.core.exceptions import ConfigError, PTSFError
from ptsf_torch.dynamics.robots import URDFArm, asset_path

# A spatial arm exercising what the planar assets do not: joint-origin and inertial rpy rotations,
# off-diagonal inertias, a continuous, a prismatic and a non-axis-aligned revolute joint, and a
# link with mass behind a fixed joint. Numbers are deliberately not binary fractions.
SPATIAL_URDF = """<?xml version="1.0"?>
<robot name="spatial4">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.1 0.02 0.3" rpy="0.2 -0.1 0.3"/><mass value="1.3"/>
    <inertia ixx="0.03" ixy="0.002" ixz="-0.001" iyy="0.025" iyz="0.0015" izz="0.02"/></inertial></link>
  <link name="b"><inertial><origin xyz="0.15 -0.03 0.01" rpy="-0.4 0.25 0.1"/><mass value="0.9"/>
    <inertia ixx="0.012" ixy="-0.001" ixz="0.0005" iyy="0.018" iyz="0.0" izz="0.016"/></inertial></link>
  <link name="c"><inertial><origin xyz="0.02 0.01 0.12" rpy="0 0 0"/><mass value="0.7"/>
    <inertia ixx="0.006" ixy="0" ixz="0" iyy="0.007" iyz="0" izz="0.004"/></inertial></link>
  <link name="d"><inertial><origin xyz="0.1 0 0.0" rpy="0.3 0 0.2"/><mass value="0.4"/>
    <inertia ixx="0.002" ixy="0.0002" ixz="0" iyy="0.003" iyz="0.0001" izz="0.0025"/></inertial></link>
  <link name="tip"><inertial><origin xyz="0.05 0.01 0" rpy="0 0 0"/><mass value="0.2"/>
    <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0003"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
  <joint name="j2" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.05 0 0.4" rpy="1.2 0.1 0"/><axis xyz="0 1 0"/></joint>
  <joint name="j3" type="prismatic"><parent link="b"/><child link="c"/>
    <origin xyz="0.3 0.1 0" rpy="0.1 0.2 -0.3"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="50" velocity="5"/></joint>
  <joint name="j4" type="revolute"><parent link="c"/><child link="d"/>
    <origin xyz="0.0 0.05 0.2" rpy="-0.2 0.4 0.7"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="d"/><child link="tip"/>
    <origin xyz="0.25 0 0" rpy="0 0.5 0"/></joint>
</robot>
"""

ZERO_INERTIAL = (
    '<inertial><mass value="0"/>'
    '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>'
)


# --------------------------------------------------------------------------- differentiability


def test_gradcheck_f_and_g_two_link():
    urdf = make_robot("two_link_urdf")
    q, dq = random_states(2, batch=(2,), seed=31)
    x = torch.cat([q, dq], -1).requires_grad_(True)
    assert torch.autograd.gradcheck(urdf.f_and_g, (x,), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_gradcheck_dynamics_terms_planar3():
    urdf = make_robot("planar3_urdf")
    q, dq = random_states(3, batch=(2,), seed=32)
    q.requires_grad_(True)
    dq.requires_grad_(True)
    assert torch.autograd.gradcheck(urdf.dynamics_terms, (q, dq), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_state_jacobian_matches_analytic_arm():
    """d(f, g)/dx of the URDF arm equals that of the closed-form arm (autograd through C)."""
    arm, urdf = make_robot("two_link_analytic"), make_robot("two_link_urdf")
    q, dq = random_states(2, batch=(3,), seed=33)
    x = torch.cat([q, dq], -1)
    for fn_a, fn_u in ((arm.f, urdf.f), (arm.g, urdf.g)):
        Ja = torch.autograd.functional.jacobian(fn_a, x)
        Ju = torch.autograd.functional.jacobian(fn_u, x)
        assert Ja.abs().max() > 0.1
        torch.testing.assert_close(Ju, Ja, rtol=0, atol=1e-10)


def test_second_derivatives_through_coriolis():
    """Barrier chains differentiate f twice; gradgradcheck the drift of the two-link URDF."""
    urdf = make_robot("two_link_urdf")
    q, dq = random_states(2, batch=(1,), seed=34)
    x = torch.cat([q, dq], -1).requires_grad_(True)
    assert torch.autograd.gradgradcheck(urdf.f, (x,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_no_grad_with_input_that_requires_grad():
    """Regression: under torch.no_grad a view of a tensor with requires_grad=True reports
    requires_grad but has no graph; dynamics_terms used to fail with 'appears to not have been
    used in the graph'."""
    urdf = make_robot("planar3_urdf")
    q, dq = random_states(3, batch=(4,), seed=35)
    x = torch.cat([q, dq], -1)
    f_ref, g_ref = urdf.f_and_g(x)
    xg = x.clone().requires_grad_(True)
    with torch.no_grad():
        f, g = urdf.f_and_g(xg)
        dx = urdf.dynamics(xg, torch.zeros(4, 3, dtype=F64))
    assert not f.requires_grad and not g.requires_grad
    torch.testing.assert_close(f, f_ref, rtol=0, atol=0)
    torch.testing.assert_close(g, g_ref, rtol=0, atol=0)
    torch.testing.assert_close(dx[:, 3:], f_ref, rtol=0, atol=0)


def test_outputs_detached_without_grad_and_attached_with_grad():
    urdf = make_robot("two_link_urdf")
    q, dq = random_states(2, batch=(3,), seed=36)
    M, C, G = urdf.dynamics_terms(q, dq)
    assert not (M.requires_grad or C.requires_grad or G.requires_grad)
    # gradients flow when only dq requires grad: dC/d(dq) at dq = e1 for the two-link arm
    dqg = dq.clone().requires_grad_(True)
    C = urdf.coriolis(q, dqg)
    assert C.requires_grad
    (dC,) = torch.autograd.grad(C[:, 1].sum(), dqg)
    # C_2 = h dq1^2, h = m2 l1 r2 sin q2 = sin(q2) / 2
    ref = torch.stack([torch.sin(q[:, 1]) * dq[:, 0], torch.zeros(3, dtype=F64)], -1)
    torch.testing.assert_close(dC, ref, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- float64 kinematics


def test_planar3_kinematics_full_precision():
    """The frames of planar3 sit at exactly 1.0, 1.8 and 2.4 m along the arm. pytorch-kinematics
    builds joint origins in float32; before URDFArm rebuilt them in float64 the 0.8 m offset came
    out as 0.800000012 m (M, G off by ~1e-8 relative)."""
    arm = make_robot("planar3_urdf")
    P0 = arm.frame_positions(torch.zeros(3, dtype=F64))
    expected = torch.tensor([[0, 0, 0], [1.0, 0, 0], [1.8, 0, 0], [2.4, 0, 0]], dtype=F64)
    torch.testing.assert_close(P0, expected, rtol=0, atol=1e-15)
    # closed-form planar forward kinematics at random q
    q, _ = random_states(3, batch=(8,), seed=37)
    lengths = torch.tensor([1.0, 0.8, 0.6], dtype=F64)
    phi = q.cumsum(-1)
    seg = torch.stack([lengths * phi.cos(), lengths * phi.sin(), torch.zeros_like(phi)], -1)
    pts = torch.cat([torch.zeros(8, 1, 3, dtype=F64), seg.cumsum(-2)], -2)
    torch.testing.assert_close(arm.frame_positions(q), pts, rtol=0, atol=1e-14)


def test_planar3_closed_form_dynamics():
    """planar3 at q = 0: M33 = I3 + m3 r3^2, M23 = M33 + m3 l2 r3, G3 = m3 r3 g."""
    arm = make_robot("planar3_urdf")
    M = arm.mass_matrix(torch.zeros(3, dtype=F64))
    G = arm.gravity(torch.zeros(3, dtype=F64))
    m3, r3, i3, l2 = 0.6, 0.3, 0.018, 0.8
    assert abs(M[2, 2].item() - (i3 + m3 * r3**2)) < 1e-15
    assert abs(M[1, 2].item() - (i3 + m3 * r3**2 + m3 * l2 * r3)) < 1e-15
    assert abs(G[2].item() - m3 * r3 * 9.81) < 1e-14
    # G1 = g (m1 r1 + m2 (l1 + r2) + m3 (l1 + l2 + r3))
    g1 = 9.81 * (1.0 * 0.5 + 0.8 * 1.4 + 0.6 * 2.1)
    assert abs(G[0].item() - g1) < 1e-13


def test_axis_is_normalised():
    xml = asset_path("two_link.urdf").read_text()
    scaled = URDFArm(xml.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 2.5"/>'), PLANAR_GRAVITY)
    ref = make_robot("two_link_urdf")
    q, dq = random_states(2, batch=(4,), seed=38)
    for a, b in zip(ref.dynamics_terms(q, dq), scaled.dynamics_terms(q, dq)):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        scaled.frame_positions(q), ref.frame_positions(q), rtol=0, atol=1e-14
    )


def test_sources_string_path_and_asset_name_agree():
    path = asset_path("planar3.urdf")
    arms = [
        URDFArm("planar3.urdf", gravity=PLANAR_GRAVITY),
        URDFArm(path, gravity=PLANAR_GRAVITY),
        URDFArm(str(path), gravity=PLANAR_GRAVITY),
        URDFArm(path.read_text(), gravity=PLANAR_GRAVITY),
    ]
    q, dq = random_states(3, batch=(2,), seed=39)
    ref = arms[0].dynamics_terms(q, dq)
    for arm in arms[1:]:
        assert arm.joint_names == ["joint1", "joint2", "joint3"]
        for a, b in zip(ref, arm.dynamics_terms(q, dq)):
            torch.testing.assert_close(b, a, rtol=0, atol=0)


def test_gravity_vector_direction():
    """The same planar arm with gravity along -z (perpendicular to its plane) has no gravity
    torque; with gravity along +y the torque flips sign."""
    q, _ = random_states(3, batch=(4,), seed=40)
    G_y = make_robot("planar3_urdf").gravity(q)
    assert URDFArm("planar3.urdf").gravity(q).abs().max() < 1e-13
    G_up = URDFArm("planar3.urdf", gravity=(0.0, 9.81, 0.0)).gravity(q)
    torch.testing.assert_close(G_up, -G_y, rtol=0, atol=1e-13)


# --------------------------------------------------------------------------- errors


def test_unknown_asset_name_raises_naming_robot_urdf():
    with pytest.raises(ConfigError, match=r"urdf") as err:
        URDFArm("no_such_arm.urdf")
    assert "planar3.urdf" in str(err.value)  # lists the shipped assets
    with pytest.raises(ConfigError, match=r"urdf"):
        asset_path("missing.urdf")


def test_urdf_without_masses_raises():
    xml = """<robot name="r"><link name="a"/><link name="b"/>
      <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
      <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""
    with pytest.raises(ConfigError, match=r"urdf"):
        URDFArm(xml)


def test_bad_tip_link_and_gravity_raise():
    with pytest.raises(ConfigError, match=r"tip_link"):
        URDFArm("planar3.urdf", tip_link="nope")
    with pytest.raises(PTSFError, match=r"gravity"):
        URDFArm("planar3.urdf", gravity=(0.0, -9.81))


def test_tip_link_selects_last_frame():
    arm = URDFArm("planar3.urdf", gravity=PLANAR_GRAVITY, tip_link="link3")
    P = arm.frame_positions(torch.zeros(3, dtype=F64))
    # link3 is already a joint frame, so it is not repeated: 3 joint frames only
    assert P.shape == (3, 3)
    assert abs(P[-1, 0].item() - 1.8) < 1e-15


# --------------------------------------------------------------------------- pybullet


@pytest.fixture(scope="module")
def pybullet():
    return pytest.importorskip("pybullet")


def _load(pb, path, gravity):
    cid = pb.connect(pb.DIRECT)
    body = pb.loadURDF(
        str(path), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
    )
    pb.setGravity(*gravity, physicsClientId=cid)
    return cid, body


def _compare_with_pybullet(pb, cid, body, arm, states, tol):
    m = arm.dof
    movable = [
        j
        for j in range(pb.getNumJoints(body, physicsClientId=cid))
        if pb.getJointInfo(body, j, physicsClientId=cid)[2] != pb.JOINT_FIXED
    ]
    names = [pb.getJointInfo(body, j, physicsClientId=cid)[1].decode() for j in movable]
    assert names == arm.joint_names  # same joint order, so vectors compare index by index
    assert movable == list(range(m))
    q, dq, ddq = states
    worst = {"M": 0.0, "ID": 0.0, "G": 0.0, "com": 0.0}
    for qi, dqi, ddqi in zip(q, dq, ddq):
        M, C, G = arm.dynamics_terms(qi, dqi)
        M_pb = torch.tensor(
            pb.calculateMassMatrix(body, qi.tolist(), physicsClientId=cid), dtype=F64
        )
        tau_pb = torch.tensor(
            pb.calculateInverseDynamics(
                body, qi.tolist(), dqi.tolist(), ddqi.tolist(), physicsClientId=cid
            ),
            dtype=F64,
        )
        G_pb = torch.tensor(
            pb.calculateInverseDynamics(
                body, qi.tolist(), [0.0] * m, [0.0] * m, physicsClientId=cid
            ),
            dtype=F64,
        )
        worst["M"] = max(worst["M"], rel_err(M, M_pb))
        worst["ID"] = max(worst["ID"], rel_err((M @ ddqi) + C + G, tau_pb))
        worst["G"] = max(worst["G"], rel_err(G, G_pb))
        # centre-of-mass positions (pybullet's linkWorldPosition); pybullet's *link frame*
        # position (worldLinkFramePosition) is only single precision (errors ~6e-8), so it is
        # not used. Links with mass are, in both, all links behind a movable or fixed joint.
        for j, v in enumerate(qi.tolist()):
            pb.resetJointState(body, j, v, physicsClientId=cid)
        com_pb = torch.tensor(
            [
                pb.getLinkState(body, j, computeForwardKinematics=True, physicsClientId=cid)[0]
                for j in range(pb.getNumJoints(body, physicsClientId=cid))
            ],
            dtype=F64,
        )
        com, *_ = arm._jacobians(qi.reshape(1, m))
        worst["com"] = max(worst["com"], float((com[0] - com_pb[: com.shape[1]]).abs().max()))
    assert max(worst.values()) < tol, worst
    return worst


def _random_motion(m, runs, seed, q_scale=math.pi):
    gen = torch.Generator().manual_seed(seed)
    q = (2 * torch.rand(runs, m, generator=gen, dtype=F64) - 1) * q_scale
    dq = 2 * torch.randn(runs, m, generator=gen, dtype=F64)
    ddq = 2 * torch.randn(runs, m, generator=gen, dtype=F64)
    return q, dq, ddq


def test_planar3_matches_pybullet(pybullet, tmp_path):
    """M, M ddq + C + G and G of the shipped three-link arm against pybullet.

    pybullet gives a link without <inertial> (here: 'tip') mass 1 and unit inertia (it warns "No
    inertial data for link, using mass=1"); the URDF convention, and URDFArm, treat it as
    massless. So pybullet loads a copy in which 'tip' has an explicit zero-mass inertial. The
    agreement is then ~1e-15; 1e-10 is far below the ~1e-8 error that float32 joint offsets caused
    (see test_planar3_kinematics_full_precision)."""
    xml = asset_path("planar3.urdf").read_text()
    assert '<link name="tip"/>' in xml
    path = tmp_path / "planar3_massless_tip.urdf"
    path.write_text(xml.replace('<link name="tip"/>', f'<link name="tip">{ZERO_INERTIAL}</link>'))
    cid, body = _load(pybullet, path, PLANAR_GRAVITY)
    try:
        arm = make_robot("planar3_urdf")
        _compare_with_pybullet(pybullet, cid, body, arm, _random_motion(3, 8, seed=41), tol=1e-10)
    finally:
        pybullet.disconnect(cid)


def test_pybullet_default_tip_mass_explains_shipped_file(pybullet):
    """Loading the shipped file unchanged, pybullet's mass-1 'tip' makes the arms differ by O(1):
    the zero-mass copy above is needed, the discrepancy is not a URDFArm bug."""
    cid, body = _load(pybullet, asset_path("planar3.urdf"), PLANAR_GRAVITY)
    try:
        info = pybullet.getDynamicsInfo(body, 3, physicsClientId=cid)
        assert info[0] == 1.0  # pybullet's default mass for the inertial-less 'tip'
        arm = make_robot("planar3_urdf")
        q = torch.zeros(3, dtype=F64)
        M_pb = torch.tensor(
            pybullet.calculateMassMatrix(body, q.tolist(), physicsClientId=cid), dtype=F64
        )
        # the extra unit mass 0.6 m behind joint 3: M33 grows by 1 (inertia) + 0.6^2
        assert abs(M_pb[2, 2].item() - arm.mass_matrix(q)[2, 2].item() - 1.36) < 1e-8
    finally:
        pybullet.disconnect(cid)


def test_spatial_arm_matches_pybullet(pybullet, tmp_path):
    """Rotated joint and inertial frames, off-diagonal inertias, prismatic and continuous joints, a
    massive link behind a fixed joint, gravity along -z. Measured agreement ~1e-13 (pybullet
    diagonalises the inertia tensors numerically); the float32 offsets gave ~1e-6."""
    path = tmp_path / "spatial4.urdf"
    path.write_text(SPATIAL_URDF)
    cid, body = _load(pybullet, path, (0.0, 0.0, -9.81))
    try:
        arm = URDFArm(SPATIAL_URDF)
        assert arm.joint_names == ["j1", "j2", "j3", "j4"]
        q, dq, ddq = _random_motion(4, 8, seed=42, q_scale=2.0)
        q[:, 2] *= 0.2  # prismatic joint within its limits
        _compare_with_pybullet(pybullet, cid, body, arm, (q, dq, ddq), tol=1e-11)
    finally:
        pybullet.disconnect(cid)


def test_spatial_arm_contract():
    """Passivity and M > 0 on the spatial arm (prismatic joint included)."""
    arm = URDFArm(SPATIAL_URDF)
    q, dq = random_states(4, batch=(4,), seed=43, q_range=1.5)
    assert bool((torch.linalg.eigvalsh(arm.mass_matrix(q)) > 0).all())
    h = 1e-6
    Mdot = (arm.mass_matrix(q + h * dq) - arm.mass_matrix(q - h * dq)) / (2 * h)
    lhs = torch.einsum("bi,bij,bj->b", dq, Mdot, dq)
    rhs = 2 * (dq * arm.coriolis(q, dq)).sum(-1)
    assert float((lhs - rhs).abs().max() / lhs.abs().max()) < 1e-6
    qg = q.clone().requires_grad_(True)
    (dV,) = torch.autograd.grad(arm.potential_energy(qg).sum(), qg)
    assert rel_err(arm.gravity(q), dV) < 1e-12
