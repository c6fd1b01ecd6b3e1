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

**A bound on the fall** (:func:`margin_bound`, ``safety.sampled_data.kind=bound``). For n = 2,
a barrier linear in q (h_i = a_i^T q + b_i: constant Jacobian, no curvature) and phi frozen by
the relative cap (c_i phi = const, c_i phi <= K := kappa/dt), the last link with the model's
(mu, eta) is

    psi_i = c_1 c_2 phi^2 h_i + (c_1 + c_2) phi a_i^T dq + a_i^T (f + g u + mu) - |a_i|^T eta,

and along the true flow with u held (x' = (dq, ddq), ddq = f + g u + d)

    |psi_i'| <= K^2 |a_i|^T V + 2 K S_i
                + ||a_i|| ((L_F,q + L_mu + L_eta) ||V|| + L_F,dq sup||ddq||)

over the state box (positions in the GP box, |dq_j| <= V_j, |u_j| <= U_j): S_i >= |a_i^T ddq|
from sup |a_i^T f|, sup sum_j |(a_i^T g)_j| U_j and the d bound D (|d_j| <= sup |mu_j| + eta_j,
Lemma 1's event), L_F,q and L_F,dq >= ||D_q (f + g u)|| and ||D_dq f||, L_mu, L_eta >= the
gradients of mu and eta. Then
nu_i = dt sup|psi_i'| bounds the fall over one hold interval (Breeden et al., Theorem 2), and in
h units (the settled h of the last-link equilibrium, c_1 c_2 phi^2 h = nu) nu / K^2. K and V
enter exactly; the suprema of f, g, d, their gradients and the GP's are taken over sample
points of the box times ``safety_factor`` (as L_d of the error bound, learning.bound): the
bound is exact given those constants. It covers the hold intervals after the cap (phi frozen);
before it, phi' adds terms phi' (c_1 h' + c_2 h_2 + c_1 c_2 phi h) that it does not bound.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError, expected

__all__ = ["SampledDataMargin", "margin_bound", "MARGIN_KINDS"]

#: ``safety.sampled_data.kind``: the margin in use is the user's constant + drift estimate, or
#: the bound of :func:`margin_bound` (as a constant, drift factor 0)
MARGIN_KINDS = ("estimate", "bound")

#: sample points of the state box for the suprema of :func:`margin_bound`
MARGIN_BOUND_SAMPLES = 1024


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


def margin_bound(
    *,
    barrier,
    system,
    model: Callable[[torch.Tensor], tuple] | None,
    d_true: Callable[[torch.Tensor], torch.Tensor] | None,
    position_box: torch.Tensor,
    velocity_bound: Sequence[float],
    input_bound: Sequence[float],
    dt: float,
    kappa: float,
    runs: int,
    safety_factor: float = 2.0,
    samples: int = MARGIN_BOUND_SAMPLES,
    generator: torch.Generator | None = None,
) -> dict[str, object]:
    """The bound nu on the fall of the last chain link over one hold interval (module
    docstring, "A bound on the fall"): ``value`` (psi units, the largest over the barrier's
    rows, what the QP's constant margin takes), ``per_row``, ``h_units`` (nu / K^2, K =
    kappa/dt), its terms and how it was derived. ``model``: x ``(R, Q, m n)`` -> (mu, eta) of
    the GP (None: d bounded by ``d_true`` sampled on the same points, ``runs`` members).
    ``position_box (m, 2)``, ``velocity_bound``, ``input_bound``: the state and input box."""
    m = system.block_dim
    if system.order != 2:
        raise ConfigError(
            expected("kind", f"'estimate' for a system of order {system.order}", "bound")
        )
    V = _bound_vector("velocity_bound", velocity_bound, m)
    U = _bound_vector("input_bound", input_bound, m)
    box = torch.as_tensor(position_box, dtype=torch.float64)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    with torch.no_grad():
        x = _box_samples(box, V, samples, gen)  # (Q, 2m)
        a = _linear_normals(barrier, x[:, :m])  # (d_h, m)
        s = float(safety_factor)
        f, g = system.f_and_g(x)  # (Q, m), (Q, m, m)
        Df, Dg = _state_jacobians(system, x)  # (Q, m, 2m), (Q, m, m, 2m)
        # D_x (f + g u) x' = D_q (f + g u) dq + D_dq (f + g u) ddq: each block with its own rate
        L_Fq, L_Fdq = (
            s
            * (
                _fro(Df[..., blk]).max()
                + sum(U[j] * _fro(Dg[:, :, j, blk]).max() for j in range(m))
            )
            for blk in (slice(0, m), slice(m, 2 * m))
        )
        xs = x.unsqueeze(0).expand(runs, *x.shape)
        d_sup, L_mu, L_eta, source = _model_terms(model, d_true, xs, m)
        d_sup = s * d_sup
        aT_f = (f @ a.T).abs().amax(0)  # (d_h,)
        aT_gU = ((a @ g).abs() @ U).amax(0)  # (d_h,)
        S = s * (aT_f + aT_gU) + a.abs() @ d_sup
        ddq_max = float(
            s * (f.norm(dim=-1).max() + (g.flatten(-2).norm(dim=-1) * U.norm()).max())
            + d_sup.norm()
        )
        K = kappa / dt
        velocity_term = K**2 * (a.abs() @ V)
        input_term = 2 * K * S
        rates = (L_Fq + s * (L_mu + L_eta)) * float(V.norm()) + L_Fdq * ddq_max
        lipschitz_term = a.norm(dim=-1) * rates
        per_row = dt * (velocity_term + input_term + lipschitz_term)
        value = float(per_row.max())
    return {
        "value": value,
        "per_row": per_row.tolist(),
        "h_units": value / K**2,
        "units": "of the last chain link psi (rad/s^2 for joint barriers); h_units = value (dt/kappa)^2",
        "terms": {
            "velocity": (dt * velocity_term).tolist(),
            "acceleration": (dt * input_term).tolist(),
            "lipschitz": (dt * lipschitz_term).tolist(),
        },
        "constants": {
            "K": K,
            "velocity_bound": V.tolist(),
            "input_bound": U.tolist(),
            "d_bound": d_sup.tolist(),
            "L_F_q": float(L_Fq),
            "L_F_dq": float(L_Fdq),
            "L_mu": float(L_mu),
            "L_eta": float(L_eta),
            "ddq_max": ddq_max,
        },
        "how": (
            f"dt sup|psi'| over the state box (positions {box.tolist()}, |dq| <= V, |u| <= U) "
            f"with phi frozen (c_i phi <= kappa/dt); suprema of f, g, their Jacobians and "
            f"{source} over {samples} sample points of the box times safety factor {s:g}"
        ),
    }


def _bound_vector(name: str, value, m: int) -> torch.Tensor:
    if value is None:
        raise ConfigError(expected(name, f"a number > 0 or {m} such numbers", value))
    t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    t = t.expand(m) if t.numel() == 1 else t
    if t.shape != (m,) or not bool(torch.isfinite(t).all() and (t > 0).all()):
        raise ValueRangeError(expected(name, f"a number > 0 or {m} such numbers", value))
    return t.clone()


def _box_samples(box: torch.Tensor, V: torch.Tensor, samples: int, gen) -> torch.Tensor:
    """Uniform states of the box ``(samples + 2^(2m), 2m)``, its corners included."""
    lo = torch.cat([box[:, 0], -V])
    hi = torch.cat([box[:, 1], V])
    u = torch.rand(samples, lo.numel(), generator=gen, dtype=torch.float64)
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * lo.numel())
    u = torch.cat([u, corners.reshape(-1, lo.numel())])
    return lo + u * (hi - lo)


def _linear_normals(barrier, q: torch.Tensor) -> torch.Tensor:
    """The constant dh/dq ``(d_h, m)`` of a barrier linear in q; a ConfigError otherwise."""
    J = barrier.jacobian(q).to(torch.float64)
    curv = barrier.curvature(q, torch.ones_like(q)).to(torch.float64)
    if not (torch.allclose(J, J[:1].expand_as(J), atol=1e-12) and bool((curv.abs() < 1e-12).all())):
        raise ConfigError(
            expected("kind", "'estimate' for a barrier that is not linear in x_1", "bound")
        )
    return J[0]


def _fro(t: torch.Tensor) -> torch.Tensor:
    return t.flatten(-2).norm(dim=-1) if t.ndim >= 3 else t.norm(dim=-1)


def _state_jacobians(system, x: torch.Tensor, step: float = 1e-6):
    """Central-difference Jacobians of f ``(Q, m, 2m)`` and g ``(Q, m, m, 2m)`` in x."""
    cols_f, cols_g = [], []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x[0])
        e[i] = step
        fp, gp = system.f_and_g(x + e)
        fm, gm = system.f_and_g(x - e)
        cols_f.append((fp - fm) / (2 * step))
        cols_g.append((gp - gm) / (2 * step))
    return torch.stack(cols_f, -1), torch.stack(cols_g, -1)


def _model_terms(model, d_true, xs: torch.Tensor, m: int, step: float = 1e-6):
    """(sup|d| per output ``(m,)``, sup||D_q mu||, sup||D_q eta||, what bounded d) over the
    samples ``xs (R, Q, 2m)`` of all runs."""
    if model is None:
        d = d_true(xs)
        return d.abs().flatten(0, -2).amax(0), 0.0, 0.0, "the true d (sampled)"
    mu, eta = model(xs)
    eta = torch.zeros_like(mu) if eta is None else eta
    sup = (mu.abs() + eta).flatten(0, -2).amax(0)
    grads_mu, grads_eta = [], []
    for i in range(m):  # the GP input is q (x_1)
        e = torch.zeros(xs.shape[-1], dtype=xs.dtype)
        e[i] = step
        mp, ep = model(xs + e)
        mm, em = model(xs - e)
        grads_mu.append((mp - mm) / (2 * step))
        if ep is not None:
            grads_eta.append((ep - em) / (2 * step))
    L_mu = float(torch.stack(grads_mu, -1).norm(dim=-1).max())
    L_eta = float(torch.stack(grads_eta, -1).norm(dim=-1).max()) if grads_eta else 0.0
    return sup, L_mu, L_eta, "|mu| + eta and the gradients of mu and eta (the GP)"
