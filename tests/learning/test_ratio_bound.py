"""The certified bracket of the worst ratio |d - mu| / eta (learning.ratio_bound) against a
supremum known by brute force: a 1-D input, where 200,001 points resolve the ratio's maximum to
~1e-6 relative, and a coarse check grid (11 points) whose maximum is several percent low."""

from __future__ import annotations

import pytest
import torch

from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.learning import ErrorBound, MultiOutputGP, TrainingData, grid_points
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.ratio_bound import bracket, cell_upper_bounds, ratio_bound_constants

F64 = torch.float64


def _setup(runs=2, n=7):
    box = torch.tensor([[-3.0, 3.0]], dtype=F64)
    d = SinusoidalUncertainty([[2.0]], [[1.0]], [0.5], dtype=F64)
    d = d.with_offset(torch.tensor([[0.0], [0.3]], dtype=F64)[:runs])
    X = grid_points(box, n).unsqueeze(0)
    imap = InputMap("x1", 1, 2)
    g = torch.Generator().manual_seed(3)
    y = d(imap.to_state(X).expand(runs, -1, -1)) + 0.05 * torch.randn(runs, n, 1, generator=g)
    data = TrainingData(X, y, torch.tensor([0.05], dtype=F64), box)
    gp = MultiOutputGP(data, lengthscale=0.8, signal_std=1.0, prior_mean="constant")
    bound = ErrorBound.from_gp(gp, delta=0.01, generator=torch.Generator().manual_seed(0))
    return gp, bound, d, imap


def _brute(gp, bound, d, imap):
    x = torch.linspace(-3, 3, 200_001, dtype=F64).reshape(1, -1, 1)
    with torch.no_grad():
        mean, var = gp.posterior(x)
        err = (d(imap.to_state(x.expand(gp.runs, -1, -1))) - mean).abs()
        return (err / bound.eta(var.sqrt())).amax((1, 2))


@pytest.fixture(scope="module")
def case():
    gp, bound, d, imap = _setup()
    return gp, bound, d, imap, _brute(gp, bound, d, imap)


def test_lower_is_the_attained_supremum_to_1pc_and_upper_bounds_it(case):
    gp, bound, d, imap, sup = case
    out = bracket(gp, bound, d, imap, resolution=11, rtol=0.01)
    grid = torch.tensor(out["grid_per_run"], dtype=F64)
    assert (grid < 0.99 * sup).any()  # the grid alone is more than 1 % low: a real test
    lower = torch.tensor(out["lower_per_run"], dtype=F64)
    upper = torch.tensor(out["upper_per_run"], dtype=F64)
    worst = float(sup.max())
    assert abs(out["lower"] - worst) <= 0.01 * worst
    assert (lower <= sup * (1 + 1e-6)).all()  # attained: not above the supremum (round-off)
    assert (upper >= sup).all()  # certified
    assert out["upper"] <= 1.05 * worst  # refined to the target (rtol 1 %) and a little


def test_unrefined_cell_bound_holds_on_every_cell(case):
    """Depth 0 (no refinement): the cell bound of a coarse grid is above the brute-force
    maximum of each cell."""
    gp, bound, d, imap, _ = case
    k = ratio_bound_constants(gp, bound, d)
    axes = [torch.linspace(-3, 3, 7, dtype=F64)]
    with torch.no_grad():
        mean, var = gp.posterior(axes[0].reshape(1, -1, 1))
        err = (d(imap.to_state(axes[0].reshape(1, -1, 1).expand(gp.runs, -1, -1))) - mean).abs()
    U = cell_upper_bounds(err, var.sqrt(), torch.tensor([1.0], dtype=F64), k, k.local(axes))
    x = torch.linspace(-3, 3, 60_001, dtype=F64).reshape(1, -1, 1)
    with torch.no_grad():
        mean, var = gp.posterior(x)
        r = (d(imap.to_state(x.expand(gp.runs, -1, -1))) - mean).abs() / bound.eta(var.sqrt())
    cell = torch.clamp(((x.reshape(-1) + 3) / 1.0).long(), max=5)
    for c in range(6):
        assert (U[:, c] >= r[:, cell == c, 0].amax(1)).all()


def test_no_certified_bound_without_declared_curvature(case):
    gp, bound, d, imap, _ = case

    class Plain:  # the same d without curvature_bound()
        def __call__(self, x):
            return d(x)

        def subset(self, index):
            return d.subset(index)

    out = bracket(gp, bound, Plain(), imap, resolution=11)
    assert out["upper"] is None and "curvature" in out["reason"]
    assert out["lower"] > 0


def _cells(gp, d, imap, vertices: int, fine: int = 60_001):
    """|e| and sigma at ``vertices`` grid points and on a fine grid, and each fine point's cell."""
    axes = [torch.linspace(-3, 3, vertices, dtype=F64)]
    x = torch.linspace(-3, 3, fine, dtype=F64).reshape(1, -1, 1)
    out = []
    with torch.no_grad():
        for pts in (axes[0].reshape(1, -1, 1), x):
            mean, var = gp.posterior(pts)
            err = (d(imap.to_state(pts.expand(gp.runs, -1, -1))) - mean).abs()
            out += [err, var.sqrt()]
    width = 6.0 / (vertices - 1)
    cell = torch.clamp(((x.reshape(-1) + 3) / width).long(), max=vertices - 2)
    return axes, torch.tensor([width], dtype=F64), out, cell


@pytest.mark.parametrize("vertices", [4, 6, 7, 13])
def test_error_and_sigma_parts_of_the_cell_bound_hold_separately(case, vertices):
    """With eta replaced by 1 (scale 0, gamma 1) the cell bound is sup |e| <= max_V |e| +
    curvature slack; with |e| = 1 and eta = sigma it is 1 / inf sigma: both against the fine
    grid, cell by cell (a missing slack or sigma modulus fails on the interior maxima)."""
    import dataclasses

    gp, bound, d, imap, _ = case
    k = ratio_bound_constants(gp, bound, d)
    axes, width, (err, sig, err_f, sig_f), cell = _cells(gp, d, imap, vertices)
    local = k.local(axes)
    e_only = dataclasses.replace(k, scale=torch.zeros_like(k.scale), gamma=torch.ones_like(k.gamma))
    U = cell_upper_bounds(err, sig, width, e_only, local)
    s_only = dataclasses.replace(k, scale=torch.ones_like(k.scale), gamma=torch.zeros_like(k.gamma))
    V = cell_upper_bounds(torch.ones_like(err), sig, width, s_only, local)
    for c in range(vertices - 1):
        inside = cell == c
        assert (U[:, c] >= err_f[:, inside, 0].amax(1)).all(), c
        assert (1 / V[:, c] <= sig_f[:, inside, 0].amin(1)).all(), c
