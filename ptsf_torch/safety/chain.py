"""The barrier chain (paper eqs. 9-11, 14), built by autograd for any order n.

With phi(t) the (capped) blow-up of the active window and gains c_i:

    h_1(x)       = h(x_1)                                                            (9)
    h_{i+1}(t,x) = dh_i/dt + c_i phi(t) h_i,                                         (10)
    dh_i/dt      = sum_{j<=i} dh_i/dx_j x_{j+1} + dh_i/dt|_partial                    (11)

dh_i/dt along the chain x_j' = x_{j+1} is one forward-mode directional derivative (``torch.func.jvp``)
of h_i in the direction (dt = 1, dx = [x_2, ..., x_n, 0]); nesting gives any order. The last link
(eq. 14) is affine in u and tightened by the GP error bound:

    h*_{n+1} = L h_n + c_n phi h_n + J (f(x) + g(x) u + mu(x)) - sum_j |J_{:, j}| eta_j(x) >= 0
    =>  A(t, x) u >= b(t, x),   A = J g,   b = -(L h_n + c_n phi h_n + J (f + mu) - |J| eta)

where L h_n is the jvp of h_n in the direction (1, [x_2, ..., x_n, 0]) and J = dh_n/dx_n.

For n = 2 (every manipulator) a fast path evaluates the same link in closed form from the
barrier's value h, Jacobian J and curvature dq^T (d^2 h) dq (``Barrier.terms``: analytic for
linear barriers and for task-space barriers on a URDF arm, autograd otherwise) and the explicit
phi, dphi of the capped blow-up:

    h_2 = J dq + c_1 phi h,    L h_2 = dq^T (d^2 h) dq + c_1 dphi h + c_1 phi J dq

It agrees with the generic nested-jvp path to round-off (tested); ``fast=False`` forces the
generic path. By
induction h_n is affine in x_n with coefficient dh/dx_1, so J = dh/dx_1 (x_1) for every n >= 2
(for n = 1, h_1 = h and J = dh/dx_1 too); ``Barrier.jacobian`` supplies it (autograd by default).

Shapes: ``t`` float, ``x (R, m*n)``, ``f, mu, eta (R, m)``, ``g (R, m, m)`` -> ``A (R, d_h, m)``,
``b (R, d_h)``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.func import jvp

from ptsf_torch.core.autodiff import autograd_jvp as _autograd_jvp
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import PHI_RATE_KAPPA
from ptsf_torch.safety.barriers import Barrier
from ptsf_torch.safety.blowup import PhiCap, WindowSchedule, dphi, phi
from ptsf_torch.safety.feasibility import feasible_gains
from ptsf_torch.safety.gains import GainPolicy

__all__ = ["BarrierChain"]


class BarrierChain:
    """Chain of a barrier for a system of order ``n`` and block size ``m``; holds the gains and
    the phi cap of the active window (set by :meth:`start_window`)."""

    def __init__(
        self,
        barrier: Barrier,
        *,
        order: int,
        dof: int,
        schedule: WindowSchedule,
        gains: GainPolicy,
        dt: float,
        kappa: float = PHI_RATE_KAPPA,
        fast: bool = True,
        cap: PhiCap | None = None,
    ) -> None:
        block_dim = dof
        if barrier.input_dim != block_dim:
            raise ConfigError(
                expected("barrier", f"a barrier on {block_dim} coordinates", barrier.input_dim)
            )
        if not kappa > 0:
            raise ConfigError(expected("kappa", "a number > 0", kappa))
        _check_gain_lengths(gains, order, barrier.dim)
        self.barrier = barrier
        self.n, self.m = order, block_dim
        self.schedule = schedule
        self.policy = gains
        self.dt = float(dt)
        #: how phi is frozen under sampling (safety.blowup.PhiCap; default: relative, kappa)
        self.cap = PhiCap(kappa=kappa) if cap is None else cap
        self.kappa = self.cap.kappa
        # Nested torch.func jvps (order >= 3) run through op decompositions: ~35 ms per constraint
        # for a 2-row linear barrier at n = 3 versus ~8 ms with nested reverse-mode products
        # (same values); forward mode is kept where it nests at most once.
        self._jvp = jvp if barrier.functorch and order <= 2 else _autograd_jvp
        # an order-2 window start takes (h, dh/dt) from the barrier's closed form (Barrier.rate)
        self._closed_rate = order == 2 and barrier.closed_form_rate
        if self._jvp is jvp and not self._closed_rate:
            # torch.func.jvp's first use loads its decompositions and torch._dynamo (~1-2 s,
            # measured): at construction, not in the first control step
            import torch._decomp.decompositions_for_jvp  # noqa: F401
            import torch._dynamo  # noqa: F401
        self.fast = bool(fast)
        self.window = -1
        self.gains: list[torch.Tensor] = []  # c_1 .. c_n, each (R, d_h)
        self.s_cap: torch.Tensor | None = None
        self.s_fast: torch.Tensor | None = None
        self.gain_violated: torch.Tensor | None = None
        self.gains_feasible: torch.Tensor | None = None
        self.infeasibility_certificate: torch.Tensor | None = None

    # ----------------------------------------------------------------------------- links
    def _shift(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[..., self.m :], torch.zeros_like(x[..., : self.m])], dim=-1)

    def _phi(self, t: torch.Tensor) -> torch.Tensor:
        return self.schedule.phi(self.window, t, self.s_cap)

    def links(self, count: int) -> list[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
        """Functions h_1 .. h_count of (t (R, 1), x (R, m*n)) -> (R, d_h), eq. (9)-(10)."""
        m = self.m
        fns: list[Callable] = [lambda t, x: self.barrier(x[..., :m])]
        for i in range(count - 1):
            prev, c = fns[i], self.gains[i]

            def nxt(t, x, prev=prev, c=c):
                h, dh = self._jvp(prev, (t, x), (torch.ones_like(t), self._shift(x)))
                return dh + c * self._phi(t) * h

            fns.append(nxt)
        return fns

    def time_derivative(
        self, fn, t: torch.Tensor, x: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(h, dh/dt along x_j' = x_{j+1}) for a link ``fn``, eq. (11)."""
        return self._jvp(fn, (t, x), (torch.ones_like(t), self._shift(x)))

    # ---------------------------------------------------------------------------- window
    def start_window(
        self,
        k: int,
        t: float,
        x: torch.Tensor,
        *,
        f: torch.Tensor | None = None,
        g: torch.Tensor | None = None,
        mu: torch.Tensor | None = None,
        eta: torch.Tensor | None = None,
        u_min: torch.Tensor | None = None,
        u_max: torch.Tensor | None = None,
        link_margin: float = 0.0,
    ) -> None:
        """Choose c_1..c_{n-1} at the start of window ``k`` from the state ``x (R, m*n)`` (Theorem
        1) and set the phi cap for the window. The ``feasible`` gain policy (safety.gains) also
        needs the dynamics ``f (R, m)``, ``g (R, m, m)``, the model's ``mu``, ``eta (R, m)`` and
        the QP's input bounds and the constant sampled-data margin ``link_margin`` the QP adds
        (safety.sampled_data) at the window start: it raises gains until the tightened QP is
        feasible (safety.feasibility) and records ``gains_feasible (R,)`` and
        ``infeasibility_certificate`` (Farkas vectors, zero where feasible)."""
        R = x.shape[0]
        self.window = k
        self.s_cap = None  # phi(t0) = 1 regardless of the cap
        tt = torch.full((R, 1), float(t), dtype=x.dtype, device=x.device)
        like = torch.zeros(R, self.barrier.dim, dtype=x.dtype, device=x.device)
        self.gains = []
        violated = torch.zeros_like(like, dtype=torch.bool)
        with torch.no_grad():
            for i in range(self.n - 1):
                if self._closed_rate:  # the same values as the jvp below, bit for bit
                    h, dh = self.barrier.rate(x[..., : self.m], x[..., self.m :])
                else:
                    h, dh = self.time_derivative(self.links(i + 1)[i], tt, x)
                c, bad = self.policy.choose(i, h, dh, self.kappa / self.dt)
                self.gains.append(c)
                violated |= bad
        self.gains.append(self.policy.last(like))
        self.gain_violated = violated
        self.gains_feasible, self.infeasibility_certificate = None, None
        if self.policy.kind == "feasible":
            self._feasible_first_gains(t, x, f, g, mu, eta, u_min, u_max, link_margin)
        c_max = torch.stack(self.gains).amax(0).detach()
        _, T = self.schedule.windows[k]
        alpha = self.schedule.alpha
        alpha = float(alpha.detach()) if isinstance(alpha, torch.Tensor) else alpha
        # piecewise constant in the state: no gradient
        self.s_cap = self.cap.time(T, alpha, c_max, self.cap.effective_dt(self.dt))
        self.s_fast = self.cap.fast_rate_time(T, alpha, c_max, self.dt)

    def ceiling(self) -> float:
        """The largest gain of the policy (its ceiling, by default kappa / dt)."""
        return self.kappa / self.dt if self.policy.ceiling is None else self.policy.ceiling

    def _feasible_first_gains(self, t, x, f, g, mu, eta, u_min, u_max, link_margin) -> None:
        """Raise c_1 (n = 2) so that the tightened QP at the window start is feasible: the last
        link is affine in c_1, so two evaluations give k0 and k1 of safety.feasibility."""
        if self.n != 2:
            raise ConfigError(
                expected("kind", "'theorem1' for a system of order n != 2", "feasible")
            )
        if f is None or g is None:
            raise ConfigError(
                expected("f, g", "the dynamics at the window start (feasible gain policy)", None)
            )
        c_rule = self.gains[0]
        with torch.no_grad():
            self.gains[0] = torch.zeros_like(c_rule)
            A, b0, _ = self.constraint(t, x, f, g, mu, eta)
            self.gains[0] = torch.ones_like(c_rule)
            _, b1, _ = self.constraint(t, x, f, g, mu, eta)
            c, ok, cert = feasible_gains(
                A,
                -b0,
                b0 - b1,
                c_rule,
                self.ceiling(),
                margin=self.policy.feasibility_margin,
                link_margin=link_margin,
                u_min=u_min,
                u_max=u_max,
            )
        self.gains[0] = c
        self.gains_feasible, self.infeasibility_certificate = ok, cert

    def control_substeps(self, t: float) -> int:
        """Control updates per nominal period dt at time ``t``: ``cap.substeps`` once any run
        has reached the nominal-rate cap of the active window (PhiCap), else 1."""
        if self.s_fast is None or self.window < 0:
            return 1
        t0, _ = self.schedule.windows[self.window]
        return self.cap.substeps if bool(((t - t0) >= self.s_fast).any()) else 1

    def cap_active(self, t: float) -> torch.Tensor:
        """``(R, d_h)``: the blow-up is frozen at time ``t``."""
        t0, _ = self.schedule.windows[self.window]
        return (t - t0) >= self.s_cap

    # ------------------------------------------------------------------------ constraint
    def constraint(
        self,
        t: float,
        x: torch.Tensor,
        f: torch.Tensor,
        g: torch.Tensor,
        mu: torch.Tensor | None = None,
        eta: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``A (R, d_h, m)``, ``b (R, d_h)`` of A u >= b (eq. 14) and ``h_1 (R, d_h)``."""
        if self.window < 0:
            raise ConfigError(expected("window", "start_window() before constraint()", self.window))
        R = x.shape[0]
        q = x[..., : self.m]
        if self.fast and self.n == 2:
            dq = x[..., self.m :]
            h1, J, curv = self.barrier.terms(q, dq)  # h, dh/dq, dq^T (d^2 h) dq
            Jdq = (J @ dq.unsqueeze(-1)).squeeze(-1)
            p, dp = self._phi_explicit(t)
            c1, c2 = self.gains
            h_n = Jdq + c1 * p * h1
            Lh = curv + c1 * dp * h1 + c1 * p * Jdq
            cp = c2 * p
        else:
            tt = torch.full((R, 1), float(t), dtype=x.dtype, device=x.device)
            h_n, Lh = self.time_derivative(self.links(self.n)[-1], tt, x)
            J = self.barrier.jacobian(q)  # (R, d_h, m) = dh_n/dx_n
            h1 = self.barrier(q) if self.n > 1 else h_n
            cp = self.gains[-1] * self._phi(tt)
        drift = f if mu is None else f + mu
        known = Lh + cp * h_n + (J @ drift.unsqueeze(-1)).squeeze(-1)
        if eta is not None:
            known = known - (J.abs() @ eta.unsqueeze(-1)).squeeze(-1)
        A = J @ g
        return A, -known, h1

    def _phi_explicit(self, t: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Capped phi and its exact derivative ``(R, d_h)`` at time ``t`` (0 once frozen)."""
        t0, T = self.schedule.windows[self.window]
        like = self.gains[0]
        s = torch.tensor(t - t0, dtype=like.dtype, device=like.device)
        if self.s_cap is None:
            return phi(s, T, self.schedule.alpha), dphi(s, T, self.schedule.alpha)
        s_eff = torch.minimum(s, self.s_cap)
        frozen = s >= self.s_cap
        dp = torch.where(frozen, torch.zeros_like(s_eff), dphi(s_eff, T, self.schedule.alpha))
        return phi(s_eff, T, self.schedule.alpha), dp

    def values(self, t: float, x: torch.Tensor) -> list[torch.Tensor]:
        """[h_1, ..., h_n] ``(R, d_h)`` each at time ``t``."""
        R = x.shape[0]
        tt = torch.full((R, 1), float(t), dtype=x.dtype, device=x.device)
        return [fn(tt, x) for fn in self.links(self.n)]


def _check_gain_lengths(gains: GainPolicy, order: int, rows: int) -> None:
    """c_n: one number or one per barrier row; fixed c_1..c_{n-1}: one number or n - 1 of them
    (a wrong length would otherwise fail as a raw broadcast error at the first window
    start)."""
    c_last = torch.as_tensor(gains.c_last, dtype=torch.float64)
    if c_last.ndim > 1 or (c_last.ndim == 1 and c_last.numel() not in (1, rows)):
        raise ConfigError(
            expected(
                "c_last",
                f"a number or {rows} numbers (one per barrier row)",
                gains.c_last,
            )
        )
    if gains.fixed is not None:
        fixed = torch.as_tensor(gains.fixed, dtype=torch.float64)
        if fixed.ndim > 1 or (fixed.ndim == 1 and fixed.numel() != order - 1):
            raise ConfigError(
                expected(
                    "fixed",
                    f"null, a number or {order - 1} numbers (c_1..c_(n-1), order n = {order})",
                    gains.fixed,
                )
            )
