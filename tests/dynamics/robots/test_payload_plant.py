"""The fused panda plant (robots/payload.PayloadPlant): x2' = M^-1 (u - C - (G + G_p) - tau_f)
+ offset equals dynamics.systems.Plant(robot, d) (f + g u + d, d by ABA) to round-off; plant_for
picks it only for a Pinocchio arm with its own payload uncertainty."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pinocchio")
pytest.importorskip("pybullet_data")

from ptsf_torch.dynamics.robots import urdf_robot  # noqa: E402
from ptsf_torch.dynamics.robots.payload import (  # noqa: E402
    PayloadFrictionUncertainty,
    PayloadPlant,
)
from ptsf_torch.dynamics.systems import Plant, plant_for  # noqa: E402
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty  # noqa: E402
from ptsf_torch.testing.robot_contract import random_states, rel_err  # noqa: E402

F64 = torch.float64


def _panda():
    return urdf_robot(
        "pybullet_data:franka_panda/panda.urdf",
        backend="pinocchio",
        tip_link="panda_grasptarget",
        locked_joints={"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
    )


def _payload(robot, runs=3):
    d = PayloadFrictionUncertainty(
        robot,
        payload_mass=1.0,
        payload_link="panda_grasptarget",
        payload_com=(0.0, 0.0, 0.05),
        viscous=[1.0, 1.0, 0.5, 0.5, 0.0, 0.0, 0.0],
        coulomb=[0.5, 0.5, 0.3, 0.3, 0.2, 0.2, 0.2],
    )
    offset = 0.1 * (2 * torch.rand(runs, 7, generator=torch.Generator().manual_seed(1)) - 1)
    return d.with_offset(offset.to(F64))


@pytest.fixture(scope="module")
def panda():
    return _panda()


def test_fused_plant_equals_plant_to_round_off(panda):
    """(R, T, 14) states with per-run offsets and (R, T, 7) inputs (the between-samples shapes),
    and u broadcast from (R, 1, 7): PayloadPlant == Plant to 1e-13 (max-norm relative)."""
    d = _payload(panda)
    q, dq = random_states(7, batch=(3, 40), seed=2, q_range=2.0)
    x = torch.cat([q, dq], -1)
    u = 20 * torch.randn(3, 40, 7, generator=torch.Generator().manual_seed(4), dtype=F64)
    with torch.no_grad():
        ref, fused = Plant(panda, d)(x, u), PayloadPlant(panda, d)(x, u)
        assert fused.shape == ref.shape == (3, 40, 14)
        assert torch.equal(fused[..., :7], dq)
        assert rel_err(fused, ref) < 1e-13
        u1 = u[:, :1]
        assert rel_err(PayloadPlant(panda, d)(x, u1), Plant(panda, d)(x, u1)) < 1e-13
    # the payload matters (G_p is in it), so the agreement is not vacuous
    no_payload = Plant(panda, None)(x, u)
    assert rel_err(no_payload, ref) > 1e-3


def test_fused_plant_nan_where_mass_matrix_is_not_positive_definite(panda, monkeypatch):
    d = _payload(panda, runs=1).nominal()
    q, dq = random_states(7, batch=(4,), seed=5, q_range=2.0)
    x, u = torch.cat([q, dq], -1), torch.zeros(4, 7, dtype=F64)
    real = panda.engine.mass_matrices

    def broken(qn):
        M = real(qn)
        M[2] = -M[2]  # entry 2: negative definite
        return M

    monkeypatch.setattr(panda.engine, "mass_matrices", broken)
    out = PayloadPlant(panda, d)(x, u)
    assert torch.isnan(out[2, 7:]).all() and torch.isfinite(out[[0, 1, 3]]).all()


def test_plant_for_picks_the_fused_plant_only_for_its_own_arm(panda):
    d = _payload(panda)
    assert isinstance(plant_for(panda, d), PayloadPlant)
    twin = _panda()  # the config's `robot: ${robot}` builds a second, identical arm
    assert isinstance(plant_for(twin, d), PayloadPlant)
    assert type(plant_for(panda, None)) is Plant
    zeros = [[0.0] * 7] * 7
    sin = SinusoidalUncertainty(zeros, zeros, [1.0] * 7, state_dim=14)
    assert type(plant_for(panda, sin)) is Plant
    other = urdf_robot(
        "pybullet_data:franka_panda/panda.urdf",
        backend="pinocchio",
        gravity=(0.0, 0.0, -9.0),
        tip_link="panda_grasptarget",
        locked_joints={"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
    )
    assert type(plant_for(other, d)) is Plant  # another gravity: not the same arm
