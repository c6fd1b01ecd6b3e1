"""Control-affine systems in canonical form: IntegratorChain, Plant, split/dynamics."""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.core.exceptions import PTSFError, ShapeError, ValueRangeError
from ptsf_torch.dynamics.systems import IntegratorChain, Plant

F64 = torch.float64


def test_integrator_chain_f_and_g():
    chain = IntegratorChain(3, 2, input_gain=2.5)
    assert chain.state_dim == 6 and chain.order == 3 and chain.block_dim == 2
    x = torch.randn(4, 5, 6, dtype=F64, generator=torch.Generator().manual_seed(0))
    f, g = chain.f_and_g(x)
    assert f.shape == (4, 5, 2) and g.shape == (4, 5, 2, 2)
    assert f.dtype == F64 and g.dtype == F64
    assert bool((f == 0).all())
    torch.testing.assert_close(g, 2.5 * torch.eye(2, dtype=F64).expand(4, 5, 2, 2), rtol=0, atol=0)
    torch.testing.assert_close(chain.f(x), f, rtol=0, atol=0)
    torch.testing.assert_close(chain.g(x), g, rtol=0, atol=0)


def test_chain_dynamics_shifts_blocks():
    chain = IntegratorChain(3, 2, input_gain=2.0)
    x = torch.arange(6, dtype=F64).reshape(1, 6)  # [x1, x2, x3] = [(0,1), (2,3), (4,5)]
    u = torch.tensor([[1.0, -1.0]], dtype=F64)
    d = torch.tensor([[0.5, 0.25]], dtype=F64)
    torch.testing.assert_close(
        chain.dynamics(x, u), torch.tensor([[2.0, 3.0, 4.0, 5.0, 2.0, -2.0]], dtype=F64)
    )
    torch.testing.assert_close(
        chain.dynamics(x, u, d), torch.tensor([[2.0, 3.0, 4.0, 5.0, 2.5, -1.75]], dtype=F64)
    )
    blocks = chain.split(x)
    assert len(blocks) == 3
    torch.testing.assert_close(blocks[1], torch.tensor([[2.0, 3.0]], dtype=F64))


def test_plant_adds_uncertainty():
    chain = IntegratorChain(2, 2)
    x = torch.randn(3, 4, dtype=F64, generator=torch.Generator().manual_seed(1))
    u = torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(2))

    def d(xx):
        return torch.stack([xx[..., 0] ** 2, torch.sin(xx[..., 3])], -1)

    nominal, true = Plant(chain), Plant(chain, uncertainty=d)
    torch.testing.assert_close(nominal(x, u), chain.dynamics(x, u), rtol=0, atol=0)
    diff = true(x, u) - nominal(x, u)
    torch.testing.assert_close(diff[:, :2], torch.zeros(3, 2, dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(diff[:, 2:], d(x), rtol=0, atol=1e-15)
    torch.testing.assert_close(true.d(x), d(x), rtol=0, atol=0)
    zero = nominal.d(x)
    assert zero.shape == (3, 2) and zero.dtype == F64 and bool((zero == 0).all())


@pytest.mark.parametrize("order, block", [(0, 1), (2, 0), (1.5, 1), (2, -1)])
def test_invalid_order_or_block_rejected(order, block):
    with pytest.raises(ValueRangeError, match="order|block_dim"):
        IntegratorChain(order, block)


def test_wrong_state_dim_rejected():
    chain = IntegratorChain(2, 3)
    with pytest.raises(ShapeError, match=r"^x: expected a tensor of shape \(\.\.\., 6\)"):
        chain.f_and_g(torch.zeros(2, 5, dtype=F64))
    with pytest.raises(PTSFError):
        chain.split(torch.zeros(7, dtype=F64))
