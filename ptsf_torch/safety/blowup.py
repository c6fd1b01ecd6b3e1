"""Blow-up function (paper eq. 8) and the schedule of prescribed-time windows.

On a window (t0, T_pre), with s = t - t0 in [0, T_pre):

    phi(t)  = (T^2 + alpha (s^2 - s T)^2) / (T + t0 - t)^2 = (T / (T - s))^2 + alpha s^2      (8)
    dphi/dt = 2 T^2 / (T - s)^3 + 2 alpha s

phi(t0) = 1, phi is increasing and grows without bound as s -> T.

**Cap.** With the control sampled and held over a step dt, a barrier rate c * phi above ~1/dt
makes the loop diverge. ptsf_torch therefore *freezes* the blow-up at the first time s_cap where
c_max * phi(s) reaches kappa / dt or c_max * dphi(s) reaches (kappa / dt)^2 (c_max: the largest
chain gain of that barrier; kappa = settings.PHI_RATE_KAPPA by default):

    phi_capped(t) = phi(t0 + min(s, s_cap))

This is a continuous function of t whose exact derivative is dphi on s < s_cap and 0 after, so
the barrier chain (built by autograd through time) stays consistent. Past s_cap the filter is an
ordinary time-invariant high-order CBF with the frozen gain. Within a window, ``cap_active``
records where the freeze is in force.

The cap is a *choice* with a price (``PhiCap``, ``CAP_KINDS``): once frozen, phi no longer
blows up, so Definition 2's "safe by t0 + T_pre" is no longer forced by the method; it holds only
if the frozen filter has brought the state in by then. How much of a window it replaces depends
on the gains: in the paper's window 2 (T_pre = 3 s) the relative cap freezes phi from s = 1.12 s
for a barrier with c = 1 and from s = 0.36 s where the feasible gain policy raised c_1 (measured,
metrics.json ``cap_active_from_s``), i.e. for most of the window, not only "close to T_pre". The
kinds:

- ``relative`` (default): the thresholds kappa / dt and (kappa / dt)^2 on c_max phi, c_max dphi
  above, scaled with the gains and the control period;
- ``absolute``: phi_max on phi and dphi_max on dphi, whatever the gains (the authors' prototype
  clips both at 6000; here phi is *frozen* at the first of the two thresholds, which keeps dphi
  the exact derivative of the phi the chain uses, instead of clipping each independently);
- ``substeps`` (with ``relative``): a faster control rate near the window end. Once the relative
  cap at the nominal period dt is reached, the controller runs ``substeps`` times per dt
  (sim.rollout.rollout asks the controller), and the cap moves to kappa substeps / dt: phi follows
  the blow-up further towards T_pre, by the stated factor in the rate c phi.

**Windows.** A schedule [(t0_1, T_1), (t0_2, T_2), ...] of non-overlapping windows
(t0_{k+1} >= t0_k + T_k; the paper's [(0, 1), (1, 3)] touch at t = 1). At time t the active window is the
last one with t0_k <= t; gains are re-chosen at each window start (safety.gains). After the last
window's end phi stays frozen (its cap is always reached before T). Before the first window there
is no safety constraint (the filter passes u_nom through and says so in its diagnostics).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError, expected
from ptsf_torch.core.settings import PHI_ABSOLUTE_CAP, PHI_RATE_KAPPA

__all__ = [
    "phi",
    "dphi",
    "phi_tensor",
    "dphi_tensor",
    "WindowSchedule",
    "cap_time",
    "PhiCap",
    "CAP_KINDS",
    "WINDOW_TIME_TOL",
]

#: times closer than this [s] count as equal when deciding whether a window starts or ends within
#: a simulated horizon (round-off of t0 + T_pre and of k * dt, far below any control period)
WINDOW_TIME_TOL = 1e-9


def phi_tensor(s: torch.Tensor, T: float, alpha: float) -> torch.Tensor:
    """phi at elapsed window times ``s`` (a tensor, any shape), eq. (8); TorchScript-compatible
    (the exported controller calls it too). tensor / tensor is a correctly rounded division, so
    phi(t0) = 1 exactly (``float / tensor`` is computed as float * reciprocal(tensor), 1 ulp
    below 1 for some T)."""
    rest = T - s
    return (torch.full_like(rest, T) / rest) ** 2 + alpha * s**2


def dphi_tensor(s: torch.Tensor, T: float, alpha: float) -> torch.Tensor:
    """Exact time derivative of eq. (8) for a tensor ``s``; TorchScript-compatible. Written as
    reciprocal(tensor) * float, the operation Python's ``float / tensor`` performs."""
    return torch.reciprocal((T - s) ** 3) * (2 * T**2) + 2 * alpha * s


def phi(s: torch.Tensor, T: float, alpha: float) -> torch.Tensor:
    """phi at elapsed window time ``s`` (a tensor of any shape, or a float), eq. (8); valid for
    0 <= s < T."""
    if isinstance(s, torch.Tensor):
        return phi_tensor(s, T, alpha)
    return (T / (T - s)) ** 2 + alpha * s**2


def dphi(s: torch.Tensor, T: float, alpha: float) -> torch.Tensor:
    """Exact time derivative of eq. (8) (``s`` a tensor or a float)."""
    if isinstance(s, torch.Tensor):
        return dphi_tensor(s, T, alpha)
    return 2 * T**2 / (T - s) ** 3 + 2 * alpha * s


def cap_time(
    T: float,
    alpha: float,
    c_max: torch.Tensor,
    dt: float,
    kappa: float = PHI_RATE_KAPPA,
    iters: int = 80,
) -> torch.Tensor:
    """Elapsed time s_cap ``(shape of c_max)`` at which c_max * phi = kappa/dt or
    c_max * dphi = (kappa/dt)^2, whichever comes first (bisection; both are increasing in s)."""
    rate = kappa / dt
    return _first_crossing(
        T,
        lambda s: (c_max * phi(s, T, alpha) >= rate) | (c_max * dphi(s, T, alpha) >= rate**2),
        torch.zeros_like(c_max),
        iters,
    )


def _first_crossing(T: float, over, like: torch.Tensor, iters: int = 80) -> torch.Tensor:
    """The largest s in [0, T) (to bisection accuracy T 2^-iters) with ``over(s)`` false, for a
    predicate ``over`` that is monotone in s (false, then true)."""
    lo = torch.zeros_like(like)
    hi = torch.full_like(like, T)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        hit = over(mid)
        hi = torch.where(hit, mid, hi)
        lo = torch.where(hit, lo, mid)
    return lo


#: kinds of phi cap (``PhiCap.kind``)
CAP_KINDS = ("relative", "absolute")


class PhiCap:
    """How the blow-up is frozen under sampling (module docstring): ``kind`` ``"relative"``
    (kappa) or ``"absolute"`` (phi_max, dphi_max), and ``substeps >= 1`` (relative only: the
    control-rate multiplier once the nominal-rate cap is reached).

    >>> PhiCap("absolute", phi_max=10.0, dphi_max=1e9).time(1.0, 0.0, torch.ones(1), 1e-3)
    tensor([0.6838])
    """

    def __init__(
        self,
        kind: str = "relative",
        *,
        kappa: float = PHI_RATE_KAPPA,
        phi_max: float = PHI_ABSOLUTE_CAP,
        dphi_max: float = PHI_ABSOLUTE_CAP,
        substeps: int = 1,
    ) -> None:
        if kind not in CAP_KINDS:
            raise ConfigError(expected("kind", f"one of {list(CAP_KINDS)}", kind))
        for name, value in (("kappa", kappa), ("phi_max", phi_max), ("dphi_max", dphi_max)):
            if not (isinstance(value, int | float) and not isinstance(value, bool) and value > 0):
                raise ValueRangeError(expected(f"{name}", "a number > 0", value))
        if not (isinstance(substeps, int) and not isinstance(substeps, bool) and substeps >= 1):
            raise ValueRangeError(expected("substeps", "an integer >= 1", substeps))
        if substeps > 1 and kind != "relative":
            raise ConfigError(expected("substeps", "1 unless kind='relative'", substeps))
        self.kind, self.kappa = kind, float(kappa)
        self.phi_max, self.dphi_max, self.substeps = float(phi_max), float(dphi_max), substeps

    def time(self, T: float, alpha: float, c_max: torch.Tensor, dt: float) -> torch.Tensor:
        """s_cap ``(shape of c_max)`` for control period ``dt`` (relative: cap_time)."""
        if self.kind == "relative":
            return cap_time(T, alpha, c_max, dt, self.kappa)
        return _first_crossing(
            T,
            lambda s: (phi(s, T, alpha) >= self.phi_max) | (dphi(s, T, alpha) >= self.dphi_max),
            torch.zeros_like(c_max),
        )

    def fast_rate_time(
        self, T: float, alpha: float, c_max: torch.Tensor, dt: float
    ) -> torch.Tensor | None:
        """Elapsed time from which the control runs ``substeps`` times per dt (the relative cap
        at the nominal period), or None without substeps."""
        return None if self.substeps == 1 else cap_time(T, alpha, c_max, dt, self.kappa)

    def effective_dt(self, dt: float) -> float:
        """The control period the cap is computed for at the window's end."""
        return dt / self.substeps


class WindowSchedule:
    """Prescribed-time windows sharing one ``alpha >= 0``.

    Each window is the half-open interval [t0, t0 + T_pre) (Definition 1; Definition 2 is checked
    at t0 + T_pre), given as a mapping ``{"t0": t0, "duration": T_pre}`` or as a pair
    ``[t0, T_pre]`` (a start and a *duration*, not an interval: ``[1, 3]`` is [1, 4)).
    ``windows`` holds the normalised ``(t0, T_pre)`` pairs; :meth:`describe` prints a window as
    its interval.

    >>> WindowSchedule([{"t0": 0.0, "duration": 1.0}, [1.0, 3.0]]).describe(1, horizon=3.0)
    '[1, 4) (cut by the horizon at t = 3)'
    """

    def __init__(self, windows: Sequence, alpha: float = 400.0) -> None:
        pairs = [self._pair(k, w, windows) for k, w in enumerate(windows or [])]
        if not pairs:
            raise ConfigError(expected("windows", "at least one {t0, duration} window", windows))
        for k, (t0, T) in enumerate(pairs):
            if not (math.isfinite(T) and T > 0):
                raise ValueRangeError(expected(f"windows[{k}].duration", "a finite number > 0", T))
            if not (math.isfinite(t0) and t0 >= 0):
                raise ValueRangeError(expected(f"windows[{k}].t0", "a finite number >= 0", t0))
            if k and not t0 >= pairs[k - 1][0] + pairs[k - 1][1] - 1e-12:
                raise ValueRangeError(
                    expected(
                        f"windows[{k}].t0",
                        f"non-overlapping windows: t0 >= previous t0 + duration = {pairs[k - 1][0] + pairs[k - 1][1]}",
                        t0,
                    )
                )
        if not (isinstance(alpha, (int, float)) and alpha >= 0):
            raise ValueRangeError(expected("alpha", "a number >= 0", alpha))
        self.windows = pairs
        self.alpha = float(alpha)

    @staticmethod
    def _pair(k: int, window, windows) -> tuple[float, float]:
        form = "a list of windows {t0: start, duration: T_pre} (or [t0, T_pre] pairs)"
        try:
            if isinstance(window, Mapping):
                if set(window) != {"t0", "duration"}:
                    raise ConfigError(
                        expected(f"windows[{k}]", "the keys t0 and duration", dict(window))
                    )
                return float(window["t0"]), float(window["duration"])
            t0, T = window
            return float(t0), float(T)
        except (TypeError, ValueError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(expected("windows", form, windows)) from err

    def describe(self, k: int, horizon: float | None = None) -> str:
        """Window ``k`` as its interval, e.g. ``"[1, 4)"``, with ``" (cut by the horizon at
        t = 3)"`` when a simulation of length ``horizon`` ends before t0 + T_pre."""
        t0, T = self.windows[k]
        text = f"[{t0:g}, {t0 + T:g})"
        if horizon is not None and t0 + T > horizon + WINDOW_TIME_TOL:
            text += f" (cut by the horizon at t = {horizon:g})"
        return text

    def __len__(self) -> int:
        return len(self.windows)

    def index(self, t: float) -> int:
        """Active window at time ``t`` (-1 before the first)."""
        k = -1
        for i, (t0, _) in enumerate(self.windows):
            if t >= t0 - 1e-12:
                k = i
        return k

    def phi(self, k: int, t: torch.Tensor, s_cap: torch.Tensor | None = None) -> torch.Tensor:
        """phi of window ``k`` at times ``t`` (tensor), frozen at elapsed time ``s_cap``
        (broadcast with t). Differentiable in t (the chain takes time derivatives by autograd)."""
        t0, T = self.windows[k]
        s = t - t0
        if s_cap is not None:
            s = torch.minimum(s, s_cap)
        return phi(s, T, self.alpha)
