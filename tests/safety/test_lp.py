"""The exact simplex (safety.lp) and the feasible policy's gain LP (safety.feasibility.raise_gains)
against SciPy's HiGHS, the independent cross-check; and the policy's semantics (no gain rises
where the rule's gains already give the margin)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import linprog

from ptsf_torch.safety.feasibility import feasible_gains
from ptsf_torch.safety.lp import simplex

D = torch.float64


def _random_lp(gen, n: int, k: int):
    G = torch.randn(k, n, generator=gen, dtype=D)
    h = torch.randn(k, generator=gen, dtype=D)
    cost = torch.randn(n, generator=gen, dtype=D)
    return cost, G, h


@pytest.mark.parametrize("seed", range(40))
def test_simplex_equals_highs_on_random_lps(seed):
    """Random min c x s.t. G x <= h, x >= 0 (feasible, infeasible and unbounded ones): the same
    status, and where optimal the same objective and a feasible x."""
    gen = torch.Generator().manual_seed(seed)
    n, k = 2 + seed % 5, 3 + seed % 7
    cost, G, h = _random_lp(gen, n, k)
    x, status = simplex(cost, G, h)
    ref = linprog(cost.numpy(), A_ub=G.numpy(), b_ub=h.numpy(), bounds=[(0, None)] * n)
    assert status == {0: 0, 2: 1, 3: 2}[ref.status], (status, ref.status)
    if status == 0:
        assert float(cost @ x) == pytest.approx(ref.fun, rel=1e-9, abs=1e-9)
        assert bool((x >= 0).all()) and bool((G @ x <= h + 1e-9).all())


def _highs_gains(A, k0, k1, lo, c_high, rho):
    """The gain LP in (u, c) solved by HiGHS (the formulation of safety.feasibility's docstring)."""
    R, dh, m = A.shape
    out, ok = lo.clone(), []
    for r in range(R):
        res = linprog(
            np.concatenate([np.zeros(m), 1.0 / lo[r].numpy()]),
            A_ub=np.hstack([-A[r].numpy(), -np.diag(k1[r].numpy())]),
            b_ub=(k0[r] - rho[r]).numpy(),
            bounds=[(None, None)] * m + [(float(v), max(c_high, float(v))) for v in lo[r]],
        )
        ok.append(res.status == 0)
        if res.status == 0:
            out[r] = torch.as_tensor(res.x[m:])
    return out, ok


def test_gain_lp_equals_highs_on_random_window_starts():
    """200 random window starts (4 barrier rows in opposite pairs, 2 inputs, like the two-link
    arm): the same feasibility verdict, the same optimal cost sum c_i / c_low,i, and the same
    gains (the optimum is unique here) to 1e-9 relative."""
    gen = torch.Generator().manual_seed(0)
    R = 200
    J = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=D)
    g = torch.randn(R, 2, 2, generator=gen, dtype=D) * 0.3 + torch.eye(2, dtype=D)
    A = J @ g
    k0 = torch.randn(R, 4, generator=gen, dtype=D) * 5 - 3
    k1 = torch.randn(R, 4, generator=gen, dtype=D).abs() * 2 + 0.5 * (torch.rand(R, 4) - 0.7)
    lo = 1.0 + torch.rand(R, 4, generator=gen, dtype=D) * 3
    c, ok, _ = feasible_gains(A, k0, k1, lo, 30.0, margin=1.0, link_margin=0.1)
    ref, ref_ok = _highs_gains(A, k0, k1, lo, 30.0, 1.0 * A.norm(dim=-1) + 0.1)
    assert ok.tolist() == ref_ok and 0 < sum(ref_ok) < R
    assert int(((c > lo).any(-1) & ok).sum()) > 20  # raised gains are exercised
    cost, ref_cost = (c / lo).sum(-1)[ok], (ref / lo).sum(-1)[ok]
    torch.testing.assert_close(cost, ref_cost, rtol=1e-9, atol=0)
    torch.testing.assert_close(c[ok], ref[ok], rtol=1e-9, atol=1e-9)
    assert torch.equal(c[~ok], lo[~ok])


def test_no_gain_rises_where_the_rule_gains_give_the_margin():
    """u >= 1 - k0 - c k1 style pair, m = 1: with c_low the QP has a solution with margin 0.4
    but not 0.6. Margin rho = 0.4: c is c_low exactly (bit for bit); rho = 0.6: the least
    raise, c_1 = (2 rho + 2 - 1.2) / 2 = 1.0 + (rho - 0.4) for k1_1 = 2."""
    A = torch.tensor([[[1.0], [-1.0]]], dtype=D)
    k0 = torch.tensor([[-2.0, 1.2]], dtype=D)  # feasible iff k0_1 + k0_2 + 2 c_1 >= 2 rho
    k1 = torch.tensor([[2.0, 0.0]], dtype=D)
    c_low = torch.tensor([[1.0, 1.0]], dtype=D)  # slack at c_low: -2 + 1.2 + 2 = 1.2 = 2 * 0.6
    kept, ok, _ = feasible_gains(A, k0, k1, c_low, 100.0, margin=0.55)
    assert bool(ok[0]) and torch.equal(kept, c_low)
    raised, ok, _ = feasible_gains(A, k0, k1, c_low, 100.0, margin=0.7)
    assert bool(ok[0]) and raised[0, 1] == 1.0
    assert float(raised[0, 0]) == pytest.approx(1.1, abs=1e-12)


def test_non_finite_rows_keep_their_gains_and_are_not_feasible():
    """A run with a NaN in its data (the artefact's failed rows): c = c_low, feasible False; the
    other run is solved as alone."""
    A = torch.tensor([[[1.0], [-1.0]]], dtype=D).expand(2, 2, 1).clone()
    k0 = torch.tensor([[-3.0, 1.0], [-3.0, 1.0]], dtype=D)
    k0[1, 0] = float("nan")
    k1 = torch.tensor([[2.0, 0.0], [2.0, 0.0]], dtype=D)
    c_low = torch.ones(2, 2, dtype=D)
    c, ok, _ = feasible_gains(A, k0, k1, c_low, 100.0, margin=0.5)
    assert ok.tolist() == [True, False] and torch.equal(c[1], c_low[1])
    torch.testing.assert_close(c[0], torch.tensor([1.5, 1.0], dtype=D), atol=1e-12, rtol=0)
