import math

import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.safety import WindowSchedule, cap_time, dphi, phi

D = torch.float64

T, ALPHA = 1.0, 400.0


def test_phi_is_one_at_window_start_and_matches_eq8():
    s = torch.linspace(0, 0.99, 100, dtype=torch.float64)
    t0 = 0.7
    t = t0 + s
    eq8 = (T**2 + ALPHA * ((t - t0) ** 2 - (t - t0) * T) ** 2) / (T + t0 - t) ** 2
    assert torch.allclose(phi(s, T, ALPHA), eq8, rtol=1e-12)
    assert float(phi(torch.tensor(0.0, dtype=torch.float64), T, ALPHA)) == 1.0


@pytest.mark.parametrize("alpha", [0.0, 1.0, 400.0])
def test_phi_increasing_and_unbounded(alpha):
    s = torch.linspace(0, 0.999, 2000, dtype=torch.float64)
    p = phi(s, T, alpha)
    assert (p.diff() > 0).all()
    assert p[-1] > 1e5


def test_dphi_matches_finite_differences():
    s = torch.linspace(0.01, 0.95, 50, dtype=torch.float64)
    eps = 1e-6
    fd = (phi(s + eps, T, ALPHA) - phi(s - eps, T, ALPHA)) / (2 * eps)
    assert torch.allclose(dphi(s, T, ALPHA), fd, rtol=1e-7)


def test_cap_time_hits_the_rate_limit():
    c = torch.tensor([[1.0, 5.0, 50.0]], dtype=torch.float64)
    dt, kappa = 1e-3, 0.5
    s = cap_time(T, ALPHA, c, dt, kappa)
    rate = kappa / dt
    p, dp = c * phi(s, T, ALPHA), c * dphi(s, T, ALPHA)
    # at s_cap one of the two limits is reached (bisection to ~1e-15), neither is exceeded
    hit = torch.minimum((p - rate).abs() / rate, (dp - rate**2).abs() / rate**2)
    assert (hit < 1e-6).all()
    assert (p <= rate * (1 + 1e-9)).all() and (dp <= rate**2 * (1 + 1e-9)).all()
    assert (s.diff() < 0).all()  # larger gains freeze earlier


def test_capped_phi_is_frozen_with_zero_derivative_after_cap():
    sched = WindowSchedule([(0.0, 1.0)], ALPHA)
    s_cap = torch.tensor([[0.5]], dtype=torch.float64)
    t = torch.tensor([[0.3], [0.8]], dtype=torch.float64, requires_grad=True)
    p = sched.phi(0, t, s_cap)
    (g,) = torch.autograd.grad(p.sum(), t)
    assert torch.allclose(p[1], phi(torch.tensor(0.5, dtype=torch.float64), T, ALPHA))
    assert g[1].item() == 0.0
    assert math.isclose(
        g[0].item(), float(dphi(torch.tensor(0.3, dtype=torch.float64), T, ALPHA)), rel_tol=1e-12
    )


def test_window_index_and_validation():
    sched = WindowSchedule([(0.0, 1.0), (1.0, 3.0)], 400)
    assert [sched.index(t) for t in (0.0, 0.5, 0.999, 1.0, 2.5, 10.0)] == [0, 0, 0, 1, 1, 1]
    assert WindowSchedule([(0.5, 1.0)]).index(0.1) == -1
    with pytest.raises(ValueRangeError, match=r"windows\[0\].duration"):
        WindowSchedule([(0.0, 0.0)])
    with pytest.raises(ValueRangeError, match="non-overlapping"):
        WindowSchedule([(0.0, 1.0), (0.5, 1.0)])
    with pytest.raises(ValueRangeError, match="alpha"):
        WindowSchedule([(0.0, 1.0)], alpha=-1)
    with pytest.raises(ConfigError, match="windows"):
        WindowSchedule([])


def test_windows_as_mappings_or_pairs_and_their_intervals():
    a = WindowSchedule([{"t0": 0.0, "duration": 1.0}, {"t0": 1.0, "duration": 3.0}])
    b = WindowSchedule([[0.0, 1.0], [1.0, 3.0]])
    assert a.windows == b.windows == [(0.0, 1.0), (1.0, 3.0)]
    # a pair is (start, duration): [1, 3] is the interval [1, 4), cut by a 3 s horizon
    assert b.describe(1) == "[1, 4)"
    assert b.describe(1, horizon=3.0) == "[1, 4) (cut by the horizon at t = 3)"
    assert b.describe(0, horizon=3.0) == "[0, 1)"
    for bad, key in (
        ([[float("nan"), 1.0]], "t0"),
        ([[float("inf"), 1.0]], "t0"),
        ([[0.0, float("inf")]], "duration"),
        ([[0.0, float("nan")]], "duration"),
    ):
        with pytest.raises(ValueRangeError, match=rf"windows\[0\].{key}: expected a finite"):
            WindowSchedule(bad)
    with pytest.raises(ConfigError, match="the keys t0 and duration"):
        WindowSchedule([{"t0": 0.0, "T": 1.0}])


def test_absolute_cap_equals_the_closed_form():
    from ptsf_torch.safety.blowup import PhiCap

    T, c = 2.0, torch.ones(3, dtype=D)
    # alpha = 0: phi = (T / (T - s))^2 = phi_max at s = T (1 - phi_max^-1/2);
    # dphi = 2 T^2 / (T - s)^3 = dphi_max at T - s = (2 T^2 / dphi_max)^(1/3)
    s_phi = PhiCap("absolute", phi_max=50.0, dphi_max=1e12).time(T, 0.0, c, 1e-3)
    torch.testing.assert_close(s_phi, torch.full_like(c, T * (1 - 50.0**-0.5)), atol=1e-12, rtol=0)
    s_dphi = PhiCap("absolute", phi_max=1e12, dphi_max=500.0).time(T, 0.0, c, 1e-3)
    ref = T - (2 * T**2 / 500.0) ** (1 / 3)
    torch.testing.assert_close(s_dphi, torch.full_like(c, ref), atol=1e-12, rtol=0)
    # the first of the two thresholds freezes phi; independent of the gains and of dt
    both = PhiCap("absolute", phi_max=50.0, dphi_max=500.0).time(T, 0.0, 7 * c, 1e-2)
    torch.testing.assert_close(both, torch.minimum(s_phi, s_dphi), atol=1e-12, rtol=0)
    # the prototype's 6000 / 6000 on the paper's window 2 (T = 3, alpha = 400): dphi first
    proto = PhiCap("absolute").time(3.0, 400.0, torch.ones(1, dtype=D), 1e-3)
    assert float(phi(proto, 3.0, 400.0)) < 6000.0
    assert float(dphi(proto, 3.0, 400.0)) == pytest.approx(6000.0, rel=1e-9)


def test_substeps_move_the_relative_cap_by_the_rate_factor():
    from ptsf_torch.safety.blowup import PhiCap

    T, alpha, dt, c = 1.0, 0.0, 1e-3, torch.tensor([1.0, 4.0], dtype=D)
    cap = PhiCap("relative", kappa=0.5, substeps=10)
    fast = cap.fast_rate_time(T, alpha, c, dt)
    torch.testing.assert_close(fast, cap_time(T, alpha, c, dt, 0.5), atol=0, rtol=0)
    s_cap = cap.time(T, alpha, c, cap.effective_dt(dt))
    torch.testing.assert_close(s_cap, cap_time(T, alpha, c, dt / 10, 0.5), atol=0, rtol=0)
    # hand computation (alpha = 0, the phi threshold binds first for c >= 1 here):
    # c phi = kappa / dt'  ->  s = T (1 - sqrt(c dt' / kappa))
    for dt_eff, s in ((dt, fast), (dt / 10, s_cap)):
        lim_phi = T * (1 - torch.sqrt(c * dt_eff / 0.5))
        lim_dphi = T - (2 * T**2 * c / (0.5 / dt_eff) ** 2) ** (1 / 3)
        torch.testing.assert_close(s, torch.minimum(lim_phi, lim_dphi), atol=1e-12, rtol=0)
    assert (s_cap > fast).all()
    assert PhiCap().fast_rate_time(T, alpha, c, dt) is None


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"kind": "clip"}, "kind"),
        ({"phi_max": 0.0}, "phi_max"),
        ({"dphi_max": -1.0}, "dphi_max"),
        ({"substeps": 0}, "substeps"),
        ({"kind": "absolute", "substeps": 2}, "substeps"),
    ],
)
def test_bad_caps(kwargs, key):
    from ptsf_torch.safety.blowup import PhiCap

    kind = kwargs.pop("kind", "relative")
    with pytest.raises((ConfigError, ValueRangeError), match=rf"^{key}: expected"):
        PhiCap(kind, **kwargs)
