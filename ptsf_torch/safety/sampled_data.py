"""Sampled-data margin for the last chain link: safety between samples under a held input.

Theorem 1 is a continuous-time result; the controller computes u_k at t_k and holds it over
[t_k, t_k + dt] (zero-order hold). With psi_i(t, x, u) := h*_{n+1,i} the last link of barrier i
(safety.chain, eq. 14; the QP enforces psi_i(t_k, x_k, u_k) >= 0), the continuous-time argument
needs psi_i >= 0 on the whole hold interval. Following Breeden, Garg and Panagou ("Control barrier
functions in sampled-data systems", IEEE L-CSS 2022, Theorem 2): if psi_i can fall by at most
nu_i over one hold interval, enforcing

    psi_i(t_k, x_k, u_k) >= nu_i                                                      (margin)

keeps psi_i >= 0 between samples, hence h_n, ..., h_1 >= 0 (forward invariance of the chain
under Theorem 1's gain condition). Breeden et al. bound nu = L_psi dt sup ||x'|| with a Lipschitz
constant of psi and a bound on the state rate; the same idea with high relative degree and
finite-time windows is Liu, Xiao and Belta (arXiv 2511.11897). ptsf_torch offers two sources for
nu, added together (``SampledDataMargin``):

- ``constant`` (nu_0 >= 0, in the units of psi): a bound the user derived, e.g. L_psi dt v_max
  from Lipschitz constants of the closed loop over one step and input bounds;
- ``drift_factor`` (kappa_d >= 0): nu_k,i = kappa_d max{0, psi_i(t_{k-1}, x_{k-1}, u_{k-1}) -
  psi_i(t_k, x_k, u_{k-1})}, the fall of psi_i over the *last* hold interval with its held input
  (measured exactly from the chain at the two samples, no extra model evaluation). This is a
  one-step-history estimate of Breeden's L_psi dt ||x'||, not a bound: trajectories are smooth
  over 1 ms, so the next interval's fall is close to the last one's. The margin changes u, which
  changes the next fall: kappa_d = 1 was stable on the paper's experiment, kappa_d = 2 fed back
  and destabilised it (measured, README), so the constant part, not a larger factor, is the
  safety allowance. At a window start (gains and phi reset) there is no comparable last
  interval: the estimate restarts there.

With both zero (the default of the library) the filter is the paper's. ``python -m
ptsf_torch.app.train`` reports the strict rates (metrics.py) and, on a 10x finer re-simulation of the
held inputs, whether h >= 0 also held between samples.
"""

from __future__ import annotations

import torch

from ptsf_torch.core.exceptions import ValueRangeError, expected

__all__ = ["SampledDataMargin"]


class SampledDataMargin:
    """nu ``(R, d_h)`` to add to the QP's right-hand side b (A u >= b + nu), see the module
    docstring. Stateful over a rollout: :meth:`reset` at its start, :meth:`margin` before each
    QP, :meth:`update` with the applied input after it."""

    def __init__(self, constant: float = 0.0, drift_factor: float = 0.0) -> None:
        for name, value in (("constant", constant), ("drift_factor", drift_factor)):
            if not (isinstance(value, int | float) and not isinstance(value, bool) and value >= 0):
                raise ValueRangeError(expected(name, "a number >= 0", value))
        self.constant, self.drift_factor = float(constant), float(drift_factor)
        self.reset()

    @property
    def active(self) -> bool:
        return self.constant > 0 or self.drift_factor > 0

    def reset(self) -> None:
        self._last: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._window = None

    def margin(self, A: torch.Tensor, b: torch.Tensor, window: int) -> torch.Tensor:
        """nu for the constraint ``A (R, d_h, m) u >= b (R, d_h)`` of the current sample in
        ``window``."""
        nu = torch.full_like(b, self.constant)
        if self.drift_factor > 0 and self._last is not None and window == self._window:
            A_prev, b_prev, u_prev = self._last
            u = u_prev.unsqueeze(-1)
            psi_then = (A_prev @ u).squeeze(-1) - b_prev  # psi at t_{k-1} with u_{k-1}
            psi_now = (A @ u).squeeze(-1) - b  # psi at t_k with the same held input
            nu = nu + self.drift_factor * (psi_then - psi_now).clamp_min(0.0)
        self._window = window
        return nu

    def update(self, A: torch.Tensor, b: torch.Tensor, u: torch.Tensor) -> None:
        """Remember this sample's constraint (without margin) and the applied input. Runs whose
        input is not finite (a failed QP) keep no history."""
        if self.drift_factor > 0:
            finite = torch.isfinite(u).all(-1, keepdim=True)
            self._last = (A.detach(), b.detach(), torch.where(finite, u, 0.0).detach())
