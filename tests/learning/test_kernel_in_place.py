"""kernel_matrix's graph-free rbf branch (two buffers, in place) is bit-identical to the
out-of-place formula it replaces, for the broadcast layouts the GP uses; with a graph the
out-of-place path is kept (gradients w.r.t. inputs and hyperparameters)."""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.learning.kernels import kernel_from_sqdist, kernel_matrix

F64 = torch.float64


def _reference(x1, x2, ls, os_):
    a, b = x1 / ls, x2 / ls
    sq = a.pow(2).sum(-1, keepdim=True) + b.pow(2).sum(-1).unsqueeze(-2) - 2 * a @ b.mT
    return kernel_from_sqdist("rbf", sq, os_.unsqueeze(-1).unsqueeze(-1))


@pytest.mark.parametrize(
    "s1, s2, sl, so",
    [
        ((4, 1, 30, 7), (1, 1, 20, 7), (4, 3, 1, 7), (4, 3)),  # runs x outputs (ARD) vs shared X
        ((2, 1, 5, 2), (2, 1, 6, 2), (2, 2, 1, 1), (2, 2)),  # per-run inputs, one lengthscale
        ((3, 5, 2), (3, 5, 2), (3, 1, 2), (3,)),  # K(X, X)
    ],
)
def test_in_place_rbf_is_bit_identical(s1, s2, sl, so):
    g = torch.Generator().manual_seed(0)
    x1, x2 = torch.randn(*s1, generator=g, dtype=F64), torch.randn(*s2, generator=g, dtype=F64)
    ls = 0.5 + torch.rand(*sl, generator=g, dtype=F64)
    os_ = 0.5 + torch.rand(*so, generator=g, dtype=F64)
    with torch.no_grad():
        fast = kernel_matrix("rbf", x1, x2, ls, os_)
    assert torch.equal(fast, _reference(x1, x2, ls, os_))
    with torch.no_grad():  # K(X, X): round-off negatives clamped at 0 the same way
        assert torch.equal(kernel_matrix("rbf", x1, x1, ls, os_), _reference(x1, x1, ls, os_))


def test_graph_keeps_the_differentiable_path():
    g = torch.Generator().manual_seed(1)
    x1 = torch.randn(2, 4, 3, generator=g, dtype=F64, requires_grad=True)
    x2 = torch.randn(2, 5, 3, generator=g, dtype=F64)
    ls = (0.5 + torch.rand(2, 1, 3, generator=g, dtype=F64)).requires_grad_(True)
    os_ = torch.tensor([1.2, 0.7], dtype=F64)
    assert torch.autograd.gradcheck(lambda a, l: kernel_matrix("rbf", a, x2, l, os_), (x1, ls))
