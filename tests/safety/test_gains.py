"""Theorem 1's gain condition, checked against bounds computed by hand (issue 18, item 12a).

Theorem 1 (paper) needs c_i > max{0, -dh_i(t0) / h_i(t0)} for i < n at each window start t0;
safety.gains documents the rule c_i = min(ceiling, max(floor, (1 + margin) * bound + margin)).
Every expected gain below is worked out by hand from the barrier's closed form and that rule; the
code's own ``gain_violated`` flag is never used to select which entries to check, it is itself
compared with the hand-computed set of ceilinged entries.
"""

import math

import pytest
import torch

from ptsf_torch.safety import BarrierChain, GainPolicy, LinearBarrier, WindowSchedule

D = torch.float64
DT, KAPPA = 1e-3, 0.5
CEILING = KAPPA / DT  # 500: the default ceiling kappa / dt
MARGIN, FLOOR = 0.1, 1.0


def _rule(bound: float, margin=MARGIN, floor=FLOOR, ceiling=CEILING) -> float:
    """The documented choice, written out independently of ptsf_torch."""
    return min(ceiling, max(floor, (1 + margin) * bound + margin))


def _theorem1_bound(h: float, dh: float) -> float:
    """max{0, -dh/h}; +inf where h = 0 and dh < 0 (no finite gain satisfies the theorem)."""
    if h == 0:
        return math.inf if dh < 0 else 0.0
    return max(0.0, -dh / h)


# Double integrator q'' = u, barriers h_a = 1 - q (q <= 1) and h_b = 2 + q (q >= -2):
# dh_a = -v, dh_b = v. Per run (q, v) and the hand-computed bound and gain of each barrier.
_CASES = [
    # q,     v,    bound_a, c_a,    bound_b, c_b
    (0.5, 1.0, 2.0, 2.3, 0.0, 1.0),  # h_a = 0.5, dh_a = -1: c = 1.1 * 2 + 0.1
    (0.75, 2.0, 8.0, 8.9, 0.0, 1.0),  # h_a = 0.25, dh_a = -2
    (0.0, -1.0, 0.0, 1.0, 0.5, 1.0),  # moving away from h_a: floor; h_b: 1.1*0.5+0.1 < floor
    (0.5, 0.4, 0.8, 1.0, 0.0, 1.0),  # 1.1 * 0.8 + 0.1 = 0.98 < floor
    (1.5, -1.0, 2.0, 2.3, 2 / 7, 1.0),  # initially unsafe h_a = -0.5, dh_a = +1: -dh/h = 2
    (1.5, 1.0, 0.0, 1.0, 0.0, 1.0),  # h_a = -0.5, dh_a = -1: -dh/h = -2 -> 0
    (1.0, 1.0, math.inf, CEILING, 0.0, 1.0),  # h_a = 0, dh_a < 0: unbounded -> ceiling
    (1.0, -1.0, 0.0, 1.0, 1 / 3, 1.0),  # h_a = 0, dh_a > 0: bound 0; h_b = 3, dh_b = -1
    (0.998046875, 1.0, 512.0, CEILING, 0.0, 1.0),  # h_a = 2^-9: 1.1 * 512 + 0.1 > ceiling
    (-1.5, -2.0, 0.0, 1.0, 4.0, 4.5),  # h_b = 0.5, dh_b = -2
]


def _double_integrator_chain(policy: GainPolicy) -> BarrierChain:
    barrier = LinearBarrier([[-1.0], [1.0]], [1.0, 2.0])
    schedule = WindowSchedule([(0.0, 1.0), (1.0, 3.0)], 400.0)
    return BarrierChain(
        barrier, order=2, dof=1, schedule=schedule, gains=policy, dt=DT, kappa=KAPPA
    )


def test_hand_bounds_of_the_cases_are_right():
    """The table's bounds are Theorem 1's max{0, -dh/h} of h_a = 1 - q, h_b = 2 + q."""
    for q, v, bound_a, _, bound_b, _ in _CASES:
        assert _theorem1_bound(1 - q, -v) == pytest.approx(bound_a, rel=1e-12, abs=0)
        assert _theorem1_bound(2 + q, v) == pytest.approx(bound_b, rel=1e-12, abs=0)


def test_second_order_gains_exceed_the_theorem1_bound_by_the_margin():
    chain = _double_integrator_chain(GainPolicy(margin=MARGIN, floor=FLOOR))
    x = torch.tensor([[q, v] for q, v, *_ in _CASES], dtype=D)
    chain.start_window(1, 1.0, x)
    c1, c2 = chain.gains
    bound = torch.tensor([[c[2], c[4]] for c in _CASES], dtype=D)
    expected = torch.tensor([[c[3], c[5]] for c in _CASES], dtype=D)
    # the margin itself: c - bound >= margin * (1 + bound) wherever no ceiling applies
    capped = (1 + MARGIN) * bound + MARGIN > CEILING
    assert capped.sum() == 2 and bool(capped[6, 0]) and bool(capped[8, 0])
    ok = ~capped
    excess = c1[ok] - bound[ok]
    assert (excess >= MARGIN * (1 + bound[ok]) - 1e-12).all(), f"c - bound = {excess.tolist()}"
    assert (excess >= MARGIN - 1e-12).all()
    torch.testing.assert_close(c1, expected, rtol=1e-12, atol=0)
    # the flag marks exactly the hand-identified ceilinged entries
    assert torch.equal(chain.gain_violated, capped)
    torch.testing.assert_close(c2, torch.ones_like(c2), rtol=0, atol=0)  # c_n = c_last


def test_margin_and_floor_enter_the_gain_as_documented():
    """Another margin, floor and ceiling: c = min(100, max(0.25, 1.5 * bound + 0.5))."""
    policy = GainPolicy(margin=0.5, floor=0.25, ceiling=100.0, c_last=[2.0, 3.0])
    chain = _double_integrator_chain(policy)
    x = torch.tensor([[q, v] for q, v, *_ in _CASES], dtype=D)
    chain.start_window(0, 0.0, x)
    c1, c2 = chain.gains
    # e.g. run 0: 1.5 * 2 + 0.5 = 3.5; run 2, barrier b: 1.5 * 0.5 + 0.5 = 1.25; run 1: 12.5
    expected = torch.tensor(
        [[_rule(c[2], 0.5, 0.25, 100.0), _rule(c[4], 0.5, 0.25, 100.0)] for c in _CASES],
        dtype=D,
    )
    assert expected[0, 0] == 3.5 and expected[2, 1] == 1.25 and expected[1, 0] == 12.5
    torch.testing.assert_close(c1, expected, rtol=1e-12, atol=0)
    bound = torch.tensor([[c[2], c[4]] for c in _CASES], dtype=D)
    ok = torch.isfinite(bound) & (1.5 * bound + 0.5 <= 100.0)
    assert (c1[ok] - bound[ok] >= 0.5 - 1e-12).all()
    torch.testing.assert_close(c2, torch.tensor([[2.0, 3.0]], dtype=D).expand(10, 2))


def test_third_order_gains_from_the_hand_computed_chain():
    """n = 3, h = 1 - x1 on x1''' = u, window (1, 2) at t0 = 1: phi(t0) = 1, dphi(t0) = 2/T = 1.

    h1 = 1 - x1, dh1 = -x2; c1 from them; h2 = dh1 + c1 phi h1 = -x2 + c1 h1,
    dh2 = -x3 + c1 dphi h1 + c1 phi dh1 = -x3 + c1 h1 - c1 x2; c2 from h2, dh2. E.g. x = (0.5, 1, 3):
    c1 = 2.3, h2 = 0.15, dh2 = -4.15, bound 27.67, c2 = 1.1 * 27.67 + 0.1 = 30.53."""
    barrier = LinearBarrier([[-1.0]], [1.0])
    schedule = WindowSchedule([(0.0, 1.0), (1.0, 2.0)], 400.0)
    chain = BarrierChain(
        barrier, order=3, dof=1, schedule=schedule, gains=GainPolicy(c_last=0.7), dt=DT, kappa=KAPPA
    )
    states = [(0.5, 1.0, 3.0), (0.0, 0.0, 0.0), (0.5, 0.2, 1.0), (0.9, -0.5, -2.0)]
    chain.start_window(1, 1.0, torch.tensor(states, dtype=D))
    c1, c2, c3 = (c[:, 0] for c in chain.gains)
    exp1, exp2, bounds2 = [], [], []
    for x1, x2, x3 in states:
        h1, dh1 = 1 - x1, -x2
        g1 = _rule(_theorem1_bound(h1, dh1))
        h2 = dh1 + g1 * h1
        dh2 = -x3 + g1 * 1.0 * h1 + g1 * dh1
        b2 = _theorem1_bound(h2, dh2)
        exp1.append(g1)
        exp2.append(_rule(b2))
        bounds2.append(b2)
    assert exp1[0] == pytest.approx(2.3) and exp2[0] == pytest.approx(1.1 * 4.15 / 0.15 + 0.1)
    assert exp2[2] == pytest.approx(1.1 * 0.7 / 0.3 + 0.1)  # c1 = 1 (floor): h2 = 0.3
    torch.testing.assert_close(c1, torch.tensor(exp1, dtype=D), rtol=1e-12, atol=0)
    torch.testing.assert_close(c2, torch.tensor(exp2, dtype=D), rtol=1e-12, atol=0)
    b2 = torch.tensor(bounds2, dtype=D)
    assert (b2 > 1.0).sum() >= 2  # the margin matters (not just the floor)
    assert (c2 - b2 >= MARGIN * (1 + b2) - 1e-12).all()
    torch.testing.assert_close(c3, torch.full_like(c3, 0.7), rtol=0, atol=0)
    assert not chain.gain_violated.any()


def test_fixed_gains_are_checked_against_the_bound_not_changed():
    """``fixed``: c = the constant; flagged where it does not exceed max{0, -dh/h} strictly."""
    policy = GainPolicy(fixed=[2.0])
    h = torch.tensor([[0.5], [0.5], [1.0], [0.0]], dtype=D)
    dh = torch.tensor([[-1.0], [-0.95], [3.0], [-1.0]], dtype=D)  # bounds 2, 1.9, 0, inf
    c, violated = policy.choose(0, h, dh, CEILING)
    torch.testing.assert_close(c, torch.full_like(h, 2.0), rtol=0, atol=0)
    assert violated[:, 0].tolist() == [True, False, False, True]
