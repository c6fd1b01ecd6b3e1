"""Online learning (the paper's future work): measured (x, y) pairs are added to the GP during the
rollout, by extending the cached Cholesky factor one point at a time instead of refitting.

**Factor.** The offline data (N0 points, shared by the runs when they share inputs and
hyperparameters) keep their factor L0 of K00 + (sigma_n^2 + jitter) I; each run r appends its own
n_r <= budget points. With K the Gram matrix of all N0 + n_r points,

    K + (sigma_n^2 + jitter) I = L L^T,   L = [[L0, 0], [B, L1]],   B = K_n0 L0^-T,
    L1 L1^T = K_nn + (sigma_n^2 + jitter) I - B B^T,

and w = L^-1 y (w0 = L0^-1 y0, w1 = L1^-1 (y_n - B w0)). A new point x_s with target y_s appends
one row to B and to L1 (a rank-one block update of the factor):

    b = L0^-1 k_0(x_s),   c = L1^-1 (k_n(x_s) - B b),   d = sqrt(k(x_s, x_s) + sigma_n^2 + jitter - |b|^2 - |c|^2)
    B <- [B; b^T],   L1 <- [[L1, 0], [c^T, d]],   w1 <- [w1; (y_s - b.w0 - c.w1) / d]

(O(N0^2 + n^2) per point instead of O((N0 + n)^3) for a refit). The posterior at x (eqs. 3-4) is

    v0 = L0^-1 k_0(x),   v1 = L1^-1 (k_n(x) - B v0),   mu = v0.w0 + v1.w1,   sigma^2 = k(x, x) - |v0|^2 - |v1|^2

Runs add points at different times; unused slots of L1 are identity rows with zero kernel
entries, which is an exact no-op (tested against a full refit to 1e-8).

**Update rule** (:class:`OnlineGPModel`, called by the safety filter at every control step):

1. Measurement: from consecutive steps (x_k, u_k) -> x_{k+1} over dt, at the midpoint state
   xbar = (x_k + x_{k+1}) / 2 (``target="residual"``, default)

       y = (x_n(k+1) - x_n(k)) / dt - f(xbar) - g(xbar) u_k          (+ noise)

   the observed acceleration residual; second-order accurate in dt because u is held over the
   step. The one-sided version y = (x_n(k+1) - x_n(k))/dt - f(x_k) - g(x_k) u_k has an O(dt)
   bias: on the two-link arm at dt = 1 ms, |y - d| was 7e-2 one-sided and 7e-4 at the midpoint
   (|d| ~ 30; tests/learning/test_online.py), and the one-sided bias exceeds the data noise.
   ``target="exact"``: y = d(xbar) + noise from the simulator's d (Assumption 2's measurement
   model, as for the offline data). Noise: N(0, noise_std^2) per output, by default the offline
   data's noise std, so the GP's noise model stays correct.
2. Every ``every``-th step a run's measurement is a candidate; it is added if the run has used
   less than ``budget`` points and the posterior std at xbar exceeds ``min_std`` (for some
   output): only informative points are kept. There is no forgetting: once the budget is spent
   the model stays fixed for that run. Hyperparameters stay those of the offline model.
3. The error bound (Lemma 1) uses the grown data set: gamma_j is recomputed per run with
   N = N0 + n_r, ||alpha_j|| of the current data and ||(K + sigma_n^2 I)^-1|| <= 1 / sigma_n^2
   (beta, L_d and tau are the offline bound's); eta = sqrt(beta) sigma + gamma as offline.

``reset`` (called by the controller at every rollout start) drops the online points.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ptsf_torch.core.exceptions import ConfigError, ShapeError, ValueRangeError, expected
from ptsf_torch.core.settings import GP_JITTER
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.gp import MultiOutputGP
from ptsf_torch.learning.kernels import kernel_matrix, lipschitz_constant

__all__ = ["OnlineGP", "OnlineGPModel"]


def _all_equal(t: torch.Tensor) -> bool:
    return bool((t == t.reshape(-1)[0]).all())


class OnlineGP:
    """Exact GP posterior of a trained :class:`MultiOutputGP` (fixed hyperparameters) plus up to
    ``budget`` points per run appended online. Shapes as ``MultiOutputGP.posterior``."""

    def __init__(self, gp: MultiOutputGP, budget: int = 200) -> None:
        if not (isinstance(budget, int) and budget >= 1):
            raise ValueRangeError(expected("budget", "an integer >= 1", budget))
        self.gp = gp
        self.kernel = gp.kernel_name
        self.runs, self.m, self.d = gp.runs, gp.num_outputs, gp.input_dim
        self.budget = budget
        with torch.no_grad():
            ls, os_, noise = gp.lengthscale, gp.outputscale, gp.noise
            alpha = gp.rq_alpha
            shared = all(_all_equal(t) for t in (ls, os_, noise)) and (
                alpha is None or _all_equal(alpha)
            )
            if shared:
                ls, os_, noise = ls[:1, :1], os_[:1, :1], noise[:1, :1]
                alpha = None if alpha is None else alpha[:1, :1]
            self.ls, self.os, self.noise = (
                ls.detach(),
                os_.detach(),
                noise.detach(),
            )  # (Hr, Hm, ...)
            self.rq_alpha = None if alpha is None else alpha.detach()
            self.X0 = gp.data.inputs.detach().unsqueeze(1)  # (Ri, 1, N0, d)
            self.N0 = self.X0.shape[-2]
            K = self._k(self.X0, self.X0)  # (A, Hm, N0, N0)
            eye = torch.eye(self.N0, dtype=K.dtype, device=K.device)
            self.L0 = torch.linalg.cholesky(K + self._diag().unsqueeze(-1) * eye)
            y0 = gp.residual_targets().detach().permute(0, 2, 1)  # y - m(X), (R, m, N0)
            self.w0 = self._solve0(y0.unsqueeze(-1)).squeeze(-1)  # (R, m, N0)
        self.Hm = self.os.shape[1]
        self.dtype, self.device = y0.dtype, y0.device
        self.reset()

    # --------------------------------------------------------------------------- helpers
    def _k(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """k(a, b) ``(..., Hm, Qa, Qb)`` for ``a (.., 1, Qa, d)``, ``b (.., 1, Qb, d)``."""
        return kernel_matrix(self.kernel, a, b, self.ls, self.os, self.rq_alpha)

    def _diag(self) -> torch.Tensor:
        """sigma_n^2 + jitter ``(Hr, Hm, 1)``, as MultiOutputGP adds it."""
        return (self.noise + GP_JITTER).unsqueeze(-1)

    def _solve0(self, rhs: torch.Tensor) -> torch.Tensor:
        """L0^-1 rhs for ``rhs (R, Hm or m, N0, Q)`` (one solve with folded columns when L0 is
        shared)."""
        L0 = self.L0
        if L0.shape[0] == 1 and L0.shape[1] == 1:
            R, J, N, Q = rhs.shape
            cols = rhs.permute(2, 0, 1, 3).reshape(N, R * J * Q)
            out = torch.linalg.solve_triangular(L0[0, 0], cols, upper=False)
            return out.reshape(N, R, J, Q).permute(1, 2, 0, 3)
        return torch.linalg.solve_triangular(L0, rhs, upper=False)

    def reset(self) -> None:
        """Forget every online point (back to the offline posterior)."""
        R, n, H, N0 = self.runs, self.budget, self.Hm, self.N0
        kw = dict(dtype=self.dtype, device=self.device)
        self.Xn = torch.zeros(R, n, self.d, **kw)
        self.yn = torch.zeros(R, n, self.m, **kw)
        self.mask = torch.zeros(R, n, dtype=torch.bool, device=self.device)
        self.count = torch.zeros(R, dtype=torch.long, device=self.device)
        self.B = torch.zeros(R, H, n, N0, **kw)
        self.L1 = torch.eye(n, **kw).expand(R, H, n, n).clone()
        self.w1 = torch.zeros(R, self.m, n, **kw)
        self._gamma = None

    # ------------------------------------------------------------------------- posterior
    def posterior(
        self, x: torch.Tensor, return_var: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean and variance ``(R, ..., m)`` at ``x (R or 1, ..., d)`` from offline + online data."""
        if x.ndim < 2 or x.shape[-1] != self.d or x.shape[0] not in (1, self.runs):
            raise ShapeError(
                expected("x", f"a tensor of shape ({self.runs}, ..., {self.d})", tuple(x.shape))
            )
        R = self.runs
        x = x.expand(R, *x.shape[1:])
        inner = x.shape[1:-1]
        xq = x.reshape(R, 1, -1, self.d)
        v0 = self._solve0(self._k(xq, self.X0).transpose(-1, -2))  # (R, Hm, N0, Q)
        k1 = self._k(xq, self.Xn.unsqueeze(1)) * self.mask[:, None, None, :]  # (R, Hm, Q, n)
        v1 = torch.linalg.solve_triangular(
            self.L1, k1.transpose(-1, -2) - self.B @ v0, upper=False
        )  # (R, Hm, n, Q)
        Q = xq.shape[2]
        mean = torch.einsum(
            "rjnq,rjn->rqj", v0.expand(R, self.m, self.N0, Q), self.w0
        ) + torch.einsum("rjnq,rjn->rqj", v1.expand(R, self.m, self.budget, Q), self.w1)
        mean = mean.reshape(R, *inner, self.m)
        if not self.gp.prior_mean.is_zero:
            mean = mean + self.gp.prior_mean.values(x).detach()
        if not return_var:
            return mean, None
        var = self.os.unsqueeze(-1) - v0.pow(2).sum(-2) - v1.pow(2).sum(-2)  # (R, Hm, Q)
        var = var.clamp_min(0.0).transpose(1, 2).expand(R, Q, self.m)
        return mean, var.reshape(R, *inner, self.m)

    # ---------------------------------------------------------------------------- update
    def add(self, x: torch.Tensor, y: torch.Tensor, accept: torch.Tensor | None = None) -> int:
        """Append one point ``x (R, d)`` with targets ``y (R, m)`` to every run where ``accept
        (R,)`` holds and the budget is not spent; returns the number of points added."""
        if x.shape != (self.runs, self.d) or y.shape != (self.runs, self.m):
            raise ShapeError(
                expected(
                    "x, y",
                    f"({self.runs}, {self.d}) and ({self.runs}, {self.m})",
                    (x.shape, y.shape),
                )
            )
        ok = self.count < self.budget
        if accept is not None:
            ok = ok & accept.to(self.device)
        rr = ok.nonzero().flatten()
        if rr.numel() == 0:
            return 0
        K = rr.numel()
        xs = x[rr].detach().to(self.dtype)
        ys = y[rr].detach().to(self.dtype)
        b, c, d = self._factor_row(rr, xs)
        bw = (b.squeeze(-1) * self.w0[rr]).sum(-1)  # (K, m) (Hm broadcast)
        cw = (c.squeeze(-1) * self.w1[rr]).sum(-1)
        res = ys  # the new target minus the prior mean (the zero-mean part fits the residual)
        if not self.gp.prior_mean.is_zero:
            prior = self.gp.prior_mean.values(x.detach().to(self.dtype).unsqueeze(1)).squeeze(1)
            res = ys - prior[rr].detach()
        w_new = (res - bw - cw) / d.expand(K, self.m)
        self._append(rr, xs, ys, b, c, d, w_new)
        return K

    def _factor_row(
        self, rr: torch.Tensor, xs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The factor's new row for x_s (K, d): b = L0^-1 k_0, c = L1^-1 (k_n - B b) and d."""
        K = rr.numel()
        X0 = self.X0 if self.X0.shape[0] == 1 else self.X0[rr]
        hyper_r = rr if self.os.shape[0] > 1 else torch.zeros_like(rr)
        ls = self.ls[hyper_r]
        os_ = self.os[hyper_r]
        alpha = None if self.rq_alpha is None else self.rq_alpha[hyper_r]
        xq = xs.reshape(K, 1, 1, self.d)
        k0 = kernel_matrix(self.kernel, xq, X0, ls, os_, alpha)  # (K, Hm, 1, N0)
        L0 = self.L0 if self.L0.shape[0] == 1 else self.L0[rr]
        b = torch.linalg.solve_triangular(L0, k0.transpose(-1, -2), upper=False)  # (K, Hm, N0, 1)
        k1 = kernel_matrix(self.kernel, xq, self.Xn[rr].unsqueeze(1), ls, os_, alpha)
        k1 = k1 * self.mask[rr][:, None, None, :]  # (K, Hm, 1, n)
        rhs = k1.transpose(-1, -2) - self.B[rr] @ b  # (K, Hm, n, 1)
        c = torch.linalg.solve_triangular(self.L1[rr], rhs, upper=False)  # zero beyond slot s
        kss = os_ + (self.noise[hyper_r] + GP_JITTER)  # (K, Hm)
        d2 = kss - b.pow(2).sum((-1, -2)) - c.pow(2).sum((-1, -2))
        return b, c, d2.clamp_min(1e-300).sqrt()  # (K, Hm, N0, 1), (K, Hm, n, 1), (K, Hm)

    def _append(self, rr, xs, ys, b, c, d, w_new) -> None:
        """Write row s (the next free slot) of B, L1 and w1 and the point (x_s, y_s) of runs rr."""
        K, s = rr.numel(), self.count[rr]
        row = c.squeeze(-1).clone()  # (K, Hm, n)
        row.scatter_(-1, s.view(K, 1, 1).expand(K, self.Hm, 1), d.unsqueeze(-1))
        ar = torch.arange(K, device=self.device)
        L1 = self.L1[rr]
        L1[ar, :, s, :] = row
        B = self.B[rr]
        B[ar, :, s, :] = b.squeeze(-1)
        w1 = self.w1[rr]
        w1[ar, :, s] = w_new
        self.L1[rr], self.B[rr], self.w1[rr] = L1, B, w1
        self.Xn[rr, s] = xs
        self.yn[rr, s] = ys
        self.mask[rr, s] = True
        self.count[rr] += 1
        self._gamma = None

    def data(self, run: int) -> tuple[torch.Tensor, torch.Tensor]:
        """All inputs ``(N0 + n_r, d)`` and targets ``(N0 + n_r, m)`` of one run (for refits)."""
        X0 = self.X0[0 if self.X0.shape[0] == 1 else run, 0]
        y0 = self.gp.data.targets[run]
        n = int(self.count[run])
        return torch.cat([X0, self.Xn[run, :n]]), torch.cat([y0, self.yn[run, :n]])

    # ----------------------------------------------------------------------------- bound
    def gamma(self, bound: ErrorBound) -> torch.Tensor:
        """gamma ``(R, m)`` of Lemma 1 for the current data (the offline gamma where a run has
        no online point; see the module docstring)."""
        if self._gamma is not None:
            return self._gamma
        with torch.no_grad():
            gp = self.gp
            alpha1 = torch.linalg.solve_triangular(
                self.L1.transpose(-1, -2).expand(self.runs, self.m, self.budget, self.budget)
                if self.Hm == 1
                else self.L1.transpose(-1, -2),
                self.w1.unsqueeze(-1),
                upper=True,
            )  # (R, m, n, 1)
            Bt_a = (
                (self.B.transpose(-1, -2) @ alpha1)
                if self.Hm == self.m
                else (self.B[:, 0].transpose(-1, -2).unsqueeze(1) @ alpha1)
            )  # (R, m, N0, 1)
            rhs = self.w0.unsqueeze(-1) - Bt_a
            L0t = self.L0.transpose(-1, -2)
            if L0t.shape[0] == 1 and L0t.shape[1] == 1:
                R, J, N, _ = rhs.shape
                cols = rhs.permute(2, 0, 1, 3).reshape(N, R * J)
                a0 = torch.linalg.solve_triangular(L0t[0, 0], cols, upper=True)
                alpha0 = a0.reshape(N, R, J).permute(1, 2, 0)
            else:
                alpha0 = torch.linalg.solve_triangular(L0t, rhs, upper=True).squeeze(-1)
            norm = (alpha0.pow(2).sum(-1) + alpha1.squeeze(-1).pow(2).sum(-1)).sqrt()  # (R, m)
            N = (self.N0 + self.count).to(self.dtype).unsqueeze(-1)  # (R, 1)
            L_k = lipschitz_constant(gp.kernel_name, gp.lengthscale, gp.outputscale, gp.rq_alpha)
            L_mu = L_k * N.sqrt() * norm
            inv_norm = 1.0 / (gp.noise + GP_JITTER)
            tau = bound.tau
            omega = torch.sqrt(2 * tau * L_k * (1 + N * inv_norm * gp.outputscale))
            gamma = (bound.L_d.to(L_mu) + math.sqrt(bound.beta) * omega / tau + L_mu) * tau
            self._gamma = torch.where((self.count > 0).unsqueeze(-1), gamma, bound.gamma.to(gamma))
        return self._gamma


class OnlineGPModel:
    """Disturbance model (``mu, eta = model(x)``, as controllers.GPModel) that learns online; see
    the module docstring for the measurement and update rule.

    ``system``: the known model (f, g) for the residual; ``d_true``: the simulator's d (only for
    ``target="exact"``). The safety filter calls :meth:`record` with every step's (t, x, u) and
    :meth:`reset` at the start of a rollout.
    """

    def __init__(
        self,
        gp: MultiOutputGP,
        bound: ErrorBound,
        input_map: InputMap,
        system,
        budget: int = 200,
        every: int = 5,
        min_std: float = 0.02,
        target: str = "residual",
        noise_std: float | None = None,
        d_true: Callable[[torch.Tensor], torch.Tensor] | None = None,
        seed: int = 0,
    ) -> None:
        if target not in ("residual", "exact"):
            raise ConfigError(expected("target", "'residual' or 'exact'", target))
        if target == "exact" and d_true is None:
            raise ConfigError(expected("target", "'residual' without d_true", target))
        if not (isinstance(every, int) and every >= 1):
            raise ValueRangeError(expected("every", "an integer >= 1", every))
        if not min_std >= 0:
            raise ValueRangeError(expected("min_std", "a number >= 0", min_std))
        self.online = OnlineGP(gp, budget)
        self.bound, self.input_map, self.system = bound, input_map, system
        self.every, self.min_std, self.target = every, float(min_std), target
        self.d_true = d_true
        std = gp.data.noise_std if noise_std is None else torch.as_tensor(noise_std)
        self.noise_std = std.to(dtype=self.online.dtype, device=self.online.device)
        self.seed = int(seed)
        self.reset()

    def reset(self, *_) -> None:
        self.online.reset()
        self._last = None
        self._step = 0
        self.generator = torch.Generator().manual_seed(self.seed)
        self.added = 0

    def __call__(self, x: torch.Tensor):
        mean, var = self.online.posterior(self.input_map(x).unsqueeze(1))
        mean, var = mean.squeeze(1), var.squeeze(1)
        gamma = self.online.gamma(self.bound)
        eta = math.sqrt(self.bound.beta) * var.sqrt() + gamma.to(var)
        return mean, eta

    def measurement(
        self, x0: torch.Tensor, u: torch.Tensor, x1: torch.Tensor, dt: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(xbar, y): GP input state and target ``(R, m)`` of one step (module docstring)."""
        m = self.system.block_dim
        xbar = 0.5 * (x0 + x1)
        if self.target == "exact":
            y = self.d_true(xbar)
        else:
            f, g = self.system.f_and_g(xbar)
            acc = (x1[..., -m:] - x0[..., -m:]) / dt
            y = acc - f - (g @ u.unsqueeze(-1)).squeeze(-1)
        noise = torch.randn(y.shape, generator=self.generator, dtype=y.dtype).to(y.device)
        return xbar, y + noise * self.noise_std.to(y)

    def record(self, t: float, x: torch.Tensor, u: torch.Tensor) -> None:
        """Called once per control step with the state and the applied input."""
        last, self._last = self._last, (float(t), x.detach().clone(), u.detach().clone())
        if last is None:
            return
        self._step += 1
        if self._step % self.every:
            return
        if bool((self.online.count >= self.online.budget).all()):
            return
        t0, x0, u0 = last
        dt = float(t) - t0
        if not dt > 0:
            return
        with torch.no_grad():
            xbar, y = self.measurement(x0, u0, x.detach(), dt)
            z = self.input_map(xbar)
            _, var = self.online.posterior(z.unsqueeze(1))
            accept = var.squeeze(1).sqrt().amax(-1) > self.min_std
            self.added += self.online.add(z, y, accept)
