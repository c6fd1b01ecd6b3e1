"""GainPolicy (ptsf_torch.safety.gains) on its own: what tests/safety/test_gains.py (the rule
through BarrierChain on hand-computed chains) does not cover: defaults, argument errors,
``choose`` entry by entry (h = 0 edge cases, ceiling and floor interplay, fixed gains), ``last``,
the purpose of Theorem 1's condition (h_2(t0) > 0 for an initially safe state) and the
``feasible`` kind's preconditions. Every expected value is computed by hand in the comments:

    bound = max{0, -dh/h} (h = 0: +inf if dh < 0, else 0)
    c     = min(ceiling, max(floor, (1 + margin) bound + margin));  flagged where c <= bound
"""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.core.settings import GAIN_FEASIBILITY_MARGIN, GAIN_FLOOR, GAIN_MARGIN
from ptsf_torch.safety import BarrierChain, GainPolicy, LinearBarrier, WindowSchedule
from ptsf_torch.safety.gains import GAIN_POLICIES

D = torch.float64
INF = math.inf


def _col(*values):
    return torch.tensor(values, dtype=D).unsqueeze(-1)


def test_defaults_are_the_documented_settings():
    p = GainPolicy()
    assert GAIN_POLICIES == ("theorem1", "feasible")
    assert (p.kind, p.c_last, p.fixed, p.ceiling) == ("theorem1", 1.0, None, None)
    assert (p.margin, p.floor, p.feasibility_margin) == (0.1, 1.0, 1.0)
    assert (GAIN_MARGIN, GAIN_FLOOR, GAIN_FEASIBILITY_MARGIN) == (0.1, 1.0, 1.0)


@pytest.mark.parametrize(
    "kwargs, got",
    [
        (dict(kind="paper"), "'paper'"),
        (dict(c_last=0.0), "0.0"),  # c_n > 0
        (dict(c_last=[1.0, -2.0]), r"\[1.0, -2.0\]"),
        (dict(floor=0.0), "0.0"),
        (dict(margin=0.0), "0.0"),  # strict: c_i > bound needs a margin > 0
        (dict(margin=-0.1), "-0.1"),
        (dict(ceiling=0.5), "0.5"),  # below the floor 1
        (dict(fixed=[0.0]), r"\[0.0\]"),
        (dict(fixed=-1.0), "-1.0"),
        (dict(feasibility_margin=-1.0), "-1.0"),
        (dict(feasibility_margin="1"), "'1'"),
        (dict(feasibility_margin=None), "None"),
    ],
)
def test_bad_arguments_are_value_range_errors(kwargs, got):
    with pytest.raises(ValueRangeError, match=rf"\(got {got}\)"):
        GainPolicy(**kwargs)


def test_ceiling_equal_to_floor_and_zero_feasibility_margin_are_allowed():
    p = GainPolicy(floor=2.0, ceiling=2.0, feasibility_margin=0)
    c, bad = p.choose(0, _col(1.0, 1.0), _col(0.0, -5.0), 500.0)
    # bounds 0 and 5: both gains pinned at 2; only the second violates c > bound
    assert c[:, 0].tolist() == [2.0, 2.0] and bad[:, 0].tolist() == [False, True]


@pytest.mark.parametrize(
    "kwargs, got",
    [
        (dict(c_last=[1.0, 2.0, 3.0]), r"\[1.0, 2.0, 3.0\]"),  # 2 barrier rows
        (dict(c_last=[[1.0], [2.0]]), r"\[\[1.0\], \[2.0\]\]"),
        (dict(fixed=[1.0, 2.0]), r"\[1.0, 2.0\]"),  # order 2: one gain c_1
    ],
)
def test_gain_lengths_are_checked_against_the_chain(kwargs, got):
    with pytest.raises(ConfigError, match=rf"\(got {got}\)"):
        BarrierChain(
            LinearBarrier([[1.0], [-1.0]], [1.0, 1.0]),
            order=2,
            dof=1,
            schedule=WindowSchedule([(0.0, 1.0)]),
            gains=GainPolicy(**kwargs),
            dt=1e-3,
        )


# --------------------------------------------------------------------------------- choose()
# (h, dh, bound, c with margin 0.2, floor 0.5, ceiling 50, flagged)
_CHOOSE = [
    (2.0, -3.0, 1.5, 2.0, False),  # 1.2 * 1.5 + 0.2 = 2.0
    (2.0, 3.0, 0.0, 0.5, False),  # moving inwards: bound 0, 0.2 -> floor 0.5
    (-1.0, 3.0, 3.0, 3.8, False),  # initially unsafe, moving in: -dh/h = 3 -> 3.8
    (-1.0, -3.0, 0.0, 0.5, False),  # unsafe and moving out: -dh/h = -3 -> bound 0
    (0.0, 0.0, 0.0, 0.5, False),  # on the boundary at rest: bound 0
    (0.0, 2.0, 0.0, 0.5, False),  # on the boundary moving in
    (0.0, -2.0, INF, 50.0, True),  # on the boundary moving out: no finite gain; ceiling, flagged
    (0.5, -20.0, 40.0, 48.2, False),  # 1.2 * 40 + 0.2 = 48.2 < 50
    (0.5, -25.0, 50.0, 50.0, True),  # 60.2 capped at 50 = bound: c > bound fails
    (0.5, -21.0, 42.0, 50.0, False),  # 50.6 capped at 50 > 42: capped but not violated
]


def test_choose_entry_by_entry():
    p = GainPolicy(margin=0.2, floor=0.5, ceiling=50.0)
    h = torch.tensor([[c[0] for c in _CHOOSE]], dtype=D)  # (1, 10): ten barriers of one run
    dh = torch.tensor([[c[1] for c in _CHOOSE]], dtype=D)
    c, bad = p.choose(0, h, dh, default_ceiling=1e6)  # an explicit ceiling wins over the default
    for k, (hk, dhk, bound, ck, flagged) in enumerate(_CHOOSE):
        assert c[0, k].item() == pytest.approx(ck, rel=1e-14), (hk, dhk)
        assert bool(bad[0, k]) is flagged, (hk, dhk)
        if not flagged:
            assert ck > bound  # Theorem 1's strict inequality
    assert c.shape == bad.shape == (1, 10) and bad.dtype == torch.bool


def test_default_ceiling_is_used_without_one_and_never_below_the_floor():
    h, dh = _col(0.5, 0.0), _col(-50.0, -1.0)  # bounds 100 and inf
    c, bad = GainPolicy().choose(0, h, dh, default_ceiling=20.0)
    assert c[:, 0].tolist() == [20.0, 20.0] and bad[:, 0].tolist() == [True, True]
    # kappa / dt below the floor (a coarse sampling period): the floor wins
    c, bad = GainPolicy(floor=3.0).choose(0, _col(1.0), _col(-1.0), default_ceiling=2.0)
    assert c.item() == 3.0 and not bad.item()  # bound 1 < 3


def test_fixed_gains_scalar_and_per_link():
    h, dh = _col(1.0, 1.0), _col(-1.5, -0.5)  # bounds 1.5 and 0.5
    scalar = GainPolicy(fixed=2.0)
    for i in (0, 1):  # one constant for every link
        c, bad = scalar.choose(i, h, dh, 500.0)
        assert c[:, 0].tolist() == [2.0, 2.0] and not bad.any()
    per_link = GainPolicy(fixed=[1.5, 0.25])
    c0, bad0 = per_link.choose(0, h, dh, 500.0)
    c1, bad1 = per_link.choose(1, h, dh, 500.0)
    assert c0[:, 0].tolist() == [1.5, 1.5] and bad0[:, 0].tolist() == [True, False]  # 1.5 = bound
    # fixed gains ignore floor, margin and ceiling: 0.25 < floor 1 is kept (and flagged)
    assert c1[:, 0].tolist() == [0.25, 0.25] and bad1[:, 0].tolist() == [True, True]
    c0[0, 0] = 99.0  # a fresh tensor, not a view of the policy's constants
    assert per_link.choose(0, h, dh, 500.0)[0][0, 0].item() == 1.5


def test_last_gain_broadcasts_to_the_barriers():
    like = torch.zeros(3, 2, dtype=D)
    c = GainPolicy(c_last=[2.0, 0.5]).last(like)
    assert c.shape == (3, 2) and c.dtype == D
    assert c.tolist() == [[2.0, 0.5]] * 3
    c[0, 0] = 7.0  # writable, not an expanded view
    assert c[1, 0].item() == 2.0
    c32 = GainPolicy(c_last=4.0).last(torch.zeros(2, 1, dtype=torch.float32))
    assert c32.dtype == torch.float32 and c32.tolist() == [[4.0], [4.0]]


def test_theorem1_condition_makes_the_second_link_start_safe():
    """The condition's purpose (paper, proof of Theorem 1): with h_1(t0) > 0 and c_1 > -dh/h,
    h_2(t0) = dh + c_1 phi(t0) h = dh + c_1 h > 0 (phi(t0) = 1). Hand case on q'' = u with
    h = 1 - q, dh = -v: (q, v) = (0.5, 1): c_1 = 2.3, h_2 = -1 + 1.15 = 0.15 > 0; a gain at the
    bound (2) would give h_2 = 0."""
    chain = BarrierChain(
        LinearBarrier([[-1.0]], [1.0]),
        order=2,
        dof=1,
        schedule=WindowSchedule([(0.0, 1.0)], 0.0),
        gains=GainPolicy(ceiling=1e6),
        dt=1e-3,
    )
    gen = torch.Generator().manual_seed(0)
    q = 0.999 * torch.rand(64, 1, generator=gen, dtype=D)  # h = 1 - q in (0.001, 1]
    v = 3 * torch.randn(64, 1, generator=gen, dtype=D)
    x = torch.cat([torch.tensor([[0.5, 1.0]], dtype=D), torch.cat([q, v], -1)])
    chain.start_window(0, 0.0, x)
    h1, h2 = chain.values(0.0, x)
    assert chain.gains[0][0].item() == pytest.approx(2.3, rel=1e-14)
    assert h2[0].item() == pytest.approx(0.15, rel=1e-12)
    assert bool((h1 > 0).all()) and bool((h2 > 0).all())
    assert not chain.gain_violated.any()


def test_feasible_kind_needs_order_two_and_the_dynamics():
    def chain(order):
        return BarrierChain(
            LinearBarrier([[-1.0]], [1.0]),
            order=order,
            dof=1,
            schedule=WindowSchedule([(0.0, 1.0)], 0.0),
            gains=GainPolicy(kind="feasible"),
            dt=1e-3,
        )

    with pytest.raises(ConfigError, match="'feasible'"):
        chain(3).start_window(0, 0.0, torch.zeros(1, 3, dtype=D))
    with pytest.raises(ConfigError, match="f, g"):
        chain(2).start_window(0, 0.0, torch.zeros(1, 2, dtype=D))


def test_feasible_kind_keeps_the_rule_gains_when_they_are_feasible():
    """No input bounds and A = J g = -1 != 0: the QP is feasible for any gains, so the LP's
    minimum is the lower bound, the Theorem 1 gains themselves (2.3 and the floor 1)."""
    x = torch.tensor([[0.5, 1.0], [0.0, -1.0]], dtype=D)
    gains = {}
    for kind in ("theorem1", "feasible"):
        chain = BarrierChain(
            LinearBarrier([[-1.0]], [1.0]),
            order=2,
            dof=1,
            schedule=WindowSchedule([(0.0, 1.0)], 0.0),
            gains=GainPolicy(kind=kind),
            dt=1e-3,
        )
        f, g = torch.zeros(2, 1, dtype=D), torch.ones(2, 1, 1, dtype=D)
        chain.start_window(0, 0.0, x, f=f, g=g)
        gains[kind] = chain.gains[0]
        if kind == "feasible":
            assert chain.gains_feasible.tolist() == [True, True]
            assert (chain.infeasibility_certificate == 0).all()
        else:
            assert chain.gains_feasible is None
    torch.testing.assert_close(gains["theorem1"], _col(2.3, 1.0), rtol=1e-14, atol=0)
    torch.testing.assert_close(gains["feasible"], gains["theorem1"], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(margin=float("inf")), "margin"),
        (dict(c_last=float("inf")), "c_last"),
        (dict(fixed=[float("inf")]), "fixed"),
        (dict(floor="1"), "floor"),
        (dict(ceiling=float("nan")), "ceiling"),
    ],
)
def test_non_finite_or_non_numeric_gains_are_refused(kwargs, name):
    """Before: inf was accepted for margin, c_last and fixed; floor="1" raised a bare TypeError."""
    with pytest.raises(ValueRangeError, match=rf"^{name}: expected"):
        GainPolicy(**kwargs)
