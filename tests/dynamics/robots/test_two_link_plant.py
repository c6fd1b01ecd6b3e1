"""The scripted two-link plant (robots.two_link_plant) against Plant(TwoLinkArm,
SinusoidalUncertainty): bit-identical derivatives and RK4 steps for every offset layout and batch
shape, and plant_for / TwoLinkArm.fused_plant pick it only where it is that function."""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.core.exceptions import ShapeError
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.robots.two_link_plant import TwoLinkSinusoidalPlant
from ptsf_torch.dynamics.systems import IntegratorChain, Plant, plant_for
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.sim.rollout import between_samples, integrator_step, rk4_step

F64 = torch.float64
S, C, c = [[5.0, 0.0], [0.0, 5.0]], [[0.0, 3.0], [3.0, 0.0]], [0.0, 30.0]


def _d(offset=None):
    return SinusoidalUncertainty(S, C, c, state_dim=4, offset=offset)


def _states(*batch, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = 3 * torch.randn(*batch, 4, generator=gen, dtype=F64)
    return x, 40 * torch.randn(*batch, 2, generator=gen, dtype=F64)


@pytest.mark.parametrize("offset", [None, "shared", "per_run"])
@pytest.mark.parametrize("batch", [(5,), (5, 7)])
def test_scripted_plant_is_bit_identical_to_plant(offset, batch):
    gen = torch.Generator().manual_seed(1)
    off = {"shared": torch.randn(2, generator=gen, dtype=F64), "per_run": None, None: None}[offset]
    if offset == "per_run":
        off = torch.randn(5, 2, generator=gen, dtype=F64)
    arm = TwoLinkArm(masses=[1.3, 0.7], lengths=[0.9, 1.2])
    d = _d(off)
    fused, ref = plant_for(arm, d, exact=True), Plant(arm, d)
    assert isinstance(fused, TwoLinkSinusoidalPlant)
    x, u = _states(*batch)
    assert torch.equal(fused(x, u), ref(x, u))
    assert torch.equal(integrator_step(fused, x, u, 1e-3), rk4_step(ref, x, u, 1e-3))
    assert torch.equal(integrator_step(fused, x, u, 1e-3, "euler"), x + 1e-3 * ref(x, u))


def test_between_samples_with_the_scripted_plant_is_bit_identical():
    arm, d = (
        TwoLinkArm(),
        _d(torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(2))),
    )
    x, _ = _states(3, 21)
    _, u = _states(3, 20, seed=3)
    got = between_samples(plant_for(arm, d), x, u, 1e-3, 10)
    ref = between_samples(Plant(arm, d), x, u, 1e-3, 10)
    assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])


def test_plant_for_falls_back_to_plant_where_it_is_not_that_function():
    class Heavier(TwoLinkArm):  # a subclass may change the dynamics
        pass

    d = _d()
    assert type(plant_for(Heavier(), d)) is Plant
    assert type(plant_for(TwoLinkArm(), None)) is Plant  # d = 0
    assert type(plant_for(TwoLinkArm(), lambda x: x[..., :2])) is Plant  # another d
    assert type(plant_for(IntegratorChain(2, 2), d)) is Plant  # another system
    assert TwoLinkArm().fused_plant(d, exact=True) is not None  # bit-identical: exact too
    joint_only = SinusoidalUncertainty(S, C, c, state_dim=2)  # Plant would refuse x (..., 4)
    assert type(plant_for(TwoLinkArm(), joint_only)) is Plant


def test_scripted_plant_names_bad_shapes():
    fused = plant_for(TwoLinkArm(), _d())
    x, u = _states(4)
    with pytest.raises(ShapeError, match="x"):
        fused(x[..., :3], u)
    with pytest.raises(ShapeError, match="u"):
        fused.rk4_step(x, u[..., :1], 1e-3)


def _blas_is_fma() -> bool:
    """Whether this machine's BLAS computes a length-2 product as a * b then a fused
    multiply-add, as _acceleration_rows writes it (then the row layout is bit-identical)."""
    gen = torch.Generator().manual_seed(9)
    a, b = (
        torch.randn(4096, 2, generator=gen, dtype=F64),
        torch.randn(2, 2, generator=gen, dtype=F64),
    )
    rows = torch.addcmul(a[:, 0] * b[0, 0], a[:, 1], b[0, 1])
    return torch.equal((a @ b.T)[:, 0], rows)


@pytest.mark.parametrize("offset", [None, "shared", "per_run"])
@pytest.mark.parametrize("batch", [(5,), (5, 7), (3, 3000)])
def test_the_row_layout_rk4_step_equals_the_exact_one(offset, batch):
    """TwoLinkSinusoidalPlant(rows=True) (plant_for without ``exact``: the between-samples
    re-check) takes the RK4 step on contiguous state rows: the same operations, so equal to the
    exact step to round-off, and bit for bit where the BLAS product is a * b + fma (this
    machine)."""
    gen = torch.Generator().manual_seed(5)
    off = {
        None: None,
        "shared": torch.randn(2, generator=gen, dtype=F64),
        "per_run": torch.randn(batch[0], 2, generator=gen, dtype=F64),
    }[offset]
    arm = TwoLinkArm(masses=[1.3, 0.7], lengths=[0.9, 1.2])
    d = _d(off)
    rows, exact = plant_for(arm, d, exact=False), plant_for(arm, d, exact=True)
    assert rows.rows and not exact.rows
    x, u = _states(*batch, seed=6)
    got, ref = rows.rk4_step(x, u, 1e-4), exact.rk4_step(x, u, 1e-4)
    assert torch.equal(ref, rk4_step(Plant(arm, d), x, u, 1e-4))
    torch.testing.assert_close(got, ref, rtol=1e-14, atol=1e-12)
    if _blas_is_fma():
        assert torch.equal(got, ref)
