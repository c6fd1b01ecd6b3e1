"""The analytic two-link arm: closed form at hand-checked states, agreement with its URDF, the
Christoffel Coriolis matrix, and parameter validation."""

from __future__ import annotations

import math

import pytest
import torch
from robot_helpers import F64, PLANAR_GRAVITY, make_robot, random_states

from ptsf_torch.core.exceptions import PTSFError, ShapeError
from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm

G0 = 9.81


def _t(*v):
    return torch.tensor(v, dtype=F64)


@pytest.fixture(scope="module")
def arm():
    return TwoLinkArm()


def test_urdf_two_link_equals_analytic_arm():
    arm, urdf = make_robot("two_link_analytic"), make_robot("two_link_urdf")
    q, dq = random_states(2, batch=(32,), seed=21, q_range=math.pi, dq_scale=2.0)
    for a, b in zip(arm.dynamics_terms(q, dq), urdf.dynamics_terms(q, dq)):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-10)
    torch.testing.assert_close(
        urdf.potential_energy(q), arm.potential_energy(q), rtol=0, atol=1e-10
    )
    torch.testing.assert_close(urdf.frame_positions(q), arm.frame_positions(q), rtol=0, atol=1e-10)
    x = torch.cat([q, dq], -1)
    for a, b in zip(arm.f_and_g(x), urdf.f_and_g(x)):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-10)


def test_mass_matrix_closed_form_at_zero(arm):
    # I1 = I2 = 1/12, r = 1/2: M11 = 1/12 + 1/12 + 1/4 + (1 + 1/4 + 1) = 8/3,
    # M12 = 1/12 + (1/4 + 1/2) = 5/6, M22 = 1/12 + 1/4 = 1/3
    M = arm.mass_matrix(_t(0.0, 0.0))
    expected = _t(8 / 3, 5 / 6, 5 / 6, 1 / 3).reshape(2, 2)
    torch.testing.assert_close(M, expected, rtol=0, atol=1e-15)
    assert abs(M[0, 0].item() - 2.6667) < 1e-4


def test_closed_form_at_elbow_right_angle(arm):
    # q2 = pi/2: cos q2 = 0 so M11 = 1/6 + 1/4 + 1 + 1/4 = 5/3, M12 = 1/3, M22 = 1/3;
    # h = m2 l1 r2 sin q2 = 1/2, dq = (1, 2): C = [-h (2*1*2 + 4), h * 1] = [-4, 1/2];
    # q1 = 0, q1 + q2 = pi/2: G = [(1/2 + 1) g, 0]
    q, dq = _t(0.0, math.pi / 2), _t(1.0, 2.0)
    M, C, G = arm.dynamics_terms(q, dq)
    torch.testing.assert_close(M, _t(5 / 3, 1 / 3, 1 / 3, 1 / 3).reshape(2, 2), rtol=0, atol=1e-15)
    torch.testing.assert_close(C, _t(-4.0, 0.5), rtol=0, atol=1e-15)
    torch.testing.assert_close(G, _t(1.5 * G0, 0.0), rtol=0, atol=1e-14)


def test_gravity_and_potential_closed_form(arm):
    # stretched along +x: G = [(m1 r1 + m2 l1 + m2 r2) g, m2 r2 g] = [2 g, g / 2], V = 0
    torch.testing.assert_close(arm.gravity(_t(0.0, 0.0)), _t(2 * G0, 0.5 * G0), rtol=0, atol=1e-14)
    assert arm.potential_energy(_t(0.0, 0.0)).abs() < 1e-15
    # pointing straight up: no torque, V = (m1 r1 + m2 (l1 + r2)) g = 2 g
    up = _t(math.pi / 2, 0.0)
    assert arm.gravity(up).abs().max() < 1e-14
    assert abs(arm.potential_energy(up).item() - 2 * G0) < 1e-13
    # straight down is the minimum of V
    down = _t(-math.pi / 2, 0.0)
    assert abs(arm.potential_energy(down).item() + 2 * G0) < 1e-13


def test_frame_positions_closed_form(arm):
    P = arm.frame_positions(_t(math.pi / 2, -math.pi / 2))
    expected = _t(0, 0, 0, 0, 1, 0, 1, 1, 0).reshape(3, 3)
    torch.testing.assert_close(P, expected, rtol=0, atol=1e-15)


def test_kinetic_energy_closed_form(arm):
    # rotating rigidly about the base at q = 0, dq = (1, 0): T = 1/2 (I_base, whole arm) =
    # 1/2 * M11 = 4/3
    T = arm.kinetic_energy(_t(0.0, 0.0), _t(1.0, 0.0))
    assert abs(T.item() - 4 / 3) < 1e-15


def test_custom_parameters_closed_form():
    arm = TwoLinkArm(masses=[2.0, 0.5], lengths=[1.5, 0.7], com=[0.6, 0.3], inertias=[0.1, 0.02])
    q, dq = _t(0.4, -1.1), _t(0.7, -0.3)
    m1, m2, l1, r1, r2, i1, i2 = 2.0, 0.5, 1.5, 0.6, 0.3, 0.1, 0.02
    c2, s2 = math.cos(-1.1), math.sin(-1.1)
    m11 = i1 + i2 + m1 * r1**2 + m2 * (l1**2 + r2**2 + 2 * l1 * r2 * c2)
    m12 = i2 + m2 * (r2**2 + l1 * r2 * c2)
    m22 = i2 + m2 * r2**2
    h = m2 * l1 * r2 * s2
    C = [-h * (2 * 0.7 * -0.3 + 0.09), h * 0.49]
    c1, c12 = math.cos(0.4), math.cos(0.4 - 1.1)
    G = [(m1 * r1 + m2 * l1) * G0 * c1 + m2 * r2 * G0 * c12, m2 * r2 * G0 * c12]
    M_, C_, G_ = arm.dynamics_terms(q, dq)
    torch.testing.assert_close(M_, _t(m11, m12, m12, m22).reshape(2, 2), rtol=1e-14, atol=0)
    torch.testing.assert_close(C_, _t(*C), rtol=1e-14, atol=0)
    torch.testing.assert_close(G_, _t(*G), rtol=1e-14, atol=0)
    # the second link's length only enters the kinematics
    P = arm.frame_positions(q)
    assert abs((P[2] - P[1]).norm().item() - 0.7) < 1e-15


def test_coriolis_matrix_times_dq_is_coriolis_vector(arm):
    q, dq = random_states(2, batch=(16,), seed=22)
    Cm = arm.coriolis_matrix(q, dq)
    assert Cm.shape == (16, 2, 2)
    torch.testing.assert_close(
        (Cm @ dq.unsqueeze(-1)).squeeze(-1), arm.coriolis(q, dq), rtol=1e-14, atol=1e-14
    )


def test_mdot_minus_two_coriolis_matrix_is_skew(arm):
    q, dq = random_states(2, batch=(16,), seed=23)
    h = 1e-6
    Mdot = (arm.mass_matrix(q + h * dq) - arm.mass_matrix(q - h * dq)) / (2 * h)
    N = Mdot - 2 * arm.coriolis_matrix(q, dq)
    assert N.abs().max() > 0.1  # not trivially zero
    assert (N + N.transpose(-1, -2)).abs().max() < 1e-8
    # exact form: dM/dt = [[-2 h dq2, -h dq2], [-h dq2, 0]] with h = m2 l1 r2 sin q2
    hq = 0.5 * torch.sin(q[:, 1])
    Mdot_exact = torch.stack(
        [
            torch.stack([-2 * hq * dq[:, 1], -hq * dq[:, 1]], -1),
            torch.stack([-hq * dq[:, 1], torch.zeros_like(hq)], -1),
        ],
        -2,
    )
    torch.testing.assert_close(Mdot, Mdot_exact, rtol=0, atol=1e-8)


def test_coriolis_matrix_uses_custom_parameters():
    arm = TwoLinkArm(masses=[1.0, 3.0], lengths=[2.0, 1.0], com=[1.0, 0.25])
    q, dq = random_states(2, batch=(8,), seed=24)
    Cm = arm.coriolis_matrix(q, dq)
    torch.testing.assert_close(
        (Cm @ dq.unsqueeze(-1)).squeeze(-1), arm.coriolis(q, dq), rtol=1e-14, atol=1e-14
    )


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(masses=-1.0), "masses"),
        (dict(masses=[1.0, 0.0]), "masses"),
        (dict(masses=[1.0, float("nan")]), "masses"),
        (dict(lengths=[1.0, 1.0, 1.0]), "lengths"),
        (dict(lengths=[1.0, -2.0]), "lengths"),
        (dict(com=[0.5, 1.5]), "com"),
        (dict(com=[0.5]), "com"),
        (dict(inertias=[0.1, -0.1]), "inertias"),
        (dict(gravity=-9.81), "gravity"),
    ],
)
def test_invalid_parameters_name_the_parameter(kwargs, name):
    with pytest.raises(PTSFError, match=name.replace(".", r"\.")) as err:
        TwoLinkArm(**kwargs)
    assert isinstance(err.value, ValueError)


def test_zero_gravity_allowed():
    arm = TwoLinkArm(gravity=0.0)
    q, _ = random_states(2, batch=(4,), seed=25)
    assert arm.gravity(q).abs().max() == 0
    assert arm.potential_energy(q).abs().max() == 0


def test_wrong_state_shape_rejected(arm):
    with pytest.raises(PTSFError, match=r"^x: expected"):
        arm.f_and_g(torch.zeros(3, 3, dtype=F64))
    with pytest.raises(PTSFError, match=r"^q: expected"):
        arm.dynamics_terms(torch.zeros(3, dtype=F64), torch.zeros(3, dtype=F64))


def test_urdf_two_link_frames_match_analytic_at_zero():
    urdf = URDFArm("two_link.urdf", gravity=PLANAR_GRAVITY)
    P = urdf.frame_positions(torch.zeros(2, dtype=F64))
    torch.testing.assert_close(P, _t(0, 0, 0, 1, 0, 0, 2, 0, 0).reshape(3, 3), rtol=0, atol=0)
    assert urdf.joint_names == ["joint1", "joint2"]


@pytest.mark.parametrize("batch", [(7,), (3, 5)])
def test_closed_form_dynamics_equals_generic_f_plus_g_u(batch):
    """TwoLinkArm.dynamics (the simulator's closed form M^-1 (u - C - G) + d) equals the generic
    ControlAffineSystem.dynamics f + g u + d to round-off, on unequal links (a non-symmetric
    M), for (R, 4) and (R, T, 4) states (between_samples), with and without d; the known part
    also equals M^-1 (u - C - G) by a dense solve."""
    from ptsf_torch.dynamics.systems import ControlAffineSystem

    arm = TwoLinkArm(masses=[1.3, 0.7], lengths=[0.9, 1.2], com=[0.35, 0.5], inertias=[0.1, 0.05])
    gen = torch.Generator().manual_seed(5)
    x = 3 * torch.randn(*batch, 4, generator=gen, dtype=F64)
    u = 40 * torch.randn(*batch, 2, generator=gen, dtype=F64)
    d = torch.randn(*batch, 2, generator=gen, dtype=F64)
    for dd in (None, d):
        new, ref = arm.dynamics(x, u, dd), ControlAffineSystem.dynamics(arm, x, u, dd)
        assert new.shape == (*batch, 4)
        torch.testing.assert_close(new[..., :2], x[..., 2:], rtol=0, atol=0)
        torch.testing.assert_close(new, ref, rtol=1e-13, atol=1e-12)
    M, C, G = arm.dynamics_terms(x[..., :2], x[..., 2:])
    dense = torch.linalg.solve(M, (u - C - G).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(arm.dynamics(x, u)[..., 2:], dense, rtol=1e-12, atol=1e-11)
    with pytest.raises(ShapeError, match="u"):
        arm.dynamics(x, u[..., :1])
