"""A deployable PTSGPC / PTSC filter: one self-contained TorchScript program.

:func:`export_controller` turns a trained :class:`~ptsf_torch.control.controllers.SafetyFilterController`
into an :class:`ExportedController` (a ``torch.nn.Module``), compiles it with
``torch.jit.script`` and saves it with ``torch.jit.save``. The artefact holds, as tensors and
TorchScript code only (no Python pickles of library objects, no Hydra, cvxpy or gpytorch):

- the nominal controller u_nom = K_p (q_d - q) + K_d (dq_d - dq) and the sinusoidal reference;
- the analytic two-link arm f(x), g(x) (robots.TwoLinkArm, 2 x 2 adjugate);
- the GP posterior in its cached Kronecker form (eigenvectors Q_i of the axis kernels,
  D = (Lambda + sigma_n^2 + jitter)^-1, alpha; mean = s^2 sum k_1 k_2 alpha,
  var = s^2 - s^4 sum (k_1 Q_1)^2 (k_2 Q_2)^2 D), the constant prior mean, and the bound
  eta = sqrt(beta) sigma + gamma (or the per-run scale of the rkhs bound); or no model (PTSC);
  or, for simulation only, the oracle's exact sinusoidal d (mu = d, eta = 0: the fused step of
  the oracle ablation, control.fused);
- the barrier chain for n = 2 in closed form (a linear barrier h = N q + o): the window
  schedule, the blow-up phi with its cap (relative: kappa / dt, or absolute), the gain policy
  (theorem1 or feasible, below);
- the sampled-data margin (constant + drift factor) and the QP solved exactly by enumeration
  (safety.qp_enumerate).

**Window starts.** At the first step of a window the artefact chooses the gains itself, by the
controller's gain policy (safety.gains): c_1 by Theorem 1's closed-form rule (c_1 = clamp((1 +
margin) max(0, -dh/h) + margin, floor, ceiling)), c_2 = c_last, and for ``kind="feasible"``
the LP of safety.feasibility (:meth:`policy_gains`): c_1 is kept where the window-start QP has
a solution with margin rho and raised by the least amount where it has not, solved by the exact
simplex of safety.lp, the function the library calls (one implementation: the same gains).
Then the phi cap by the same 80-step bisection as the library. A host may pass gains of its own
at the window start: ``start_window(k, t, x, c1)`` (c1 ``(R, d_h)``), then keep calling
``forward``. After the last window ends (t >= t0 + T_pre of the last window) the artefact,
like the library, stays in the last window with phi frozen at its cap: the constraint of the
capped chain keeps being enforced.

**Runs.** A GP (and the oracle's per-run offset) holds one posterior per Monte Carlo run, so
the artefact of an R-run study filters exactly R robots, row r with run r's GP (``runs``; an
``x`` with another number of rows is refused). ``export_controller(..., run=r)`` exports run r
alone: a one-robot artefact (``runs = 1``). Without per-run data (PTSC, an oracle with a shared
offset) any number of rows is accepted (``any_runs``), the same from a window start until
:meth:`reset` (the window's gains are per row).

**Inputs (forward, the guarded entry point).**

- Wrong form: ``x`` not a float64 CPU tensor of shape ``(R, 4)`` with the artefact's R raises a
  ``ValueError`` inside the scripted code, phrased ``"x: expected ... (got (3, 4) float32 on
  cpu)"``; after ``torch.jit.load`` Python sees a ``torch.jit.Error`` whose last line is
  ``builtins.ValueError: x: expected ...`` (C++: an exception with the same text). The same
  for ``start_window``'s ``k``, ``x`` and ``c1`` and for ``nominal`` and ``window_step``.
- Non-finite t: every row ``failed``, the fallback u, and the controller state (window, gains,
  margin history) is left untouched.
- Non-finite x in a row, or a non-finite computed u (e.g. overflow) for finite inputs: that row
  is ``failed`` and gets the fallback u. A row whose state is non-finite at a window's first
  step has no gains yet: it is failed until its first finite state in that window, where its
  c_1 is chosen by the gain policy from that (t, x) (phi then already grown: c_1 phi(s) >=
  c_1). Rows with finite inputs are computed exactly as without the checks. With the
  sampled-data margin's drift term on, the step after a failed step of a row is failed
  too (the margin's history is the failed step's constraint, as in the library).
- Fallback: ``u_fallback`` = 0 clipped to the input bounds (zero torque where 0 is allowed),
  ``slack`` NaN and ``infeasible`` True for a failed row (the library's failed QP returns u =
  NaN; a deployed controller returns a finite input and the flag, the host decides). ``u`` is
  finite wherever ``failed`` is False.

``window_step`` is the raw in-window step the fused library controller calls (control.fused):
the library's convention, failed rows with u = NaN (non-finite x flagged by the QP), no
fallback and no check of t.

Use from Python (``torch.jit.load`` reads TorchScript code and tensors, it does not unpickle
arbitrary Python objects)::

    ctrl = torch.jit.load("ptsgpc.pt")
    ctrl.reset()
    u, slack, infeasible, failed = ctrl(t, x)      # t float, x (R, 4) float64 -> u (R, 2)

and from C++ (libtorch) the same calls: ``torch::jit::load``, ``module.run_method("reset")``,
``module.forward({t, x})`` (README snippet).

Shapes: ``x (R, 4)`` (q, dq), R the number of runs the controller was built for (or any R where
``any_runs``).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import torch

from ptsf_torch.core.exceptions import ConfigError, ValueRangeError, expected
from ptsf_torch.dynamics.robots.two_link_terms import f_and_g as closed_f_and_g
from ptsf_torch.safety.blowup import dphi_tensor, phi_tensor
from ptsf_torch.safety.feasibility import raise_gains
from ptsf_torch.safety.gains import theorem1_gains
from ptsf_torch.safety.qp_enumerate import EnumeratedQP

__all__ = ["ExportedController", "export_controller", "load_controller", "warm_up"]


def _dtype_name(x: torch.Tensor) -> str:
    """``"float64"`` etc. for an error message (``str(x.dtype)`` is a number in TorchScript)."""
    if x.dtype == torch.float64:
        return "float64"
    if x.dtype == torch.float32:
        return "float32"
    if x.dtype == torch.float16:
        return "float16"
    if x.dtype == torch.bfloat16:
        return "bfloat16"
    if x.dtype == torch.int64:
        return "int64"
    if x.dtype == torch.int32:
        return "int32"
    if x.dtype == torch.bool:
        return "bool"
    return "dtype " + str(x.dtype)


def _describe(x: torch.Tensor) -> str:
    """``"(3, 4) float32 on cpu"``: what a refused tensor argument was."""
    dims = "(" + ", ".join([str(d) for d in x.shape]) + ")"
    return dims + " " + _dtype_name(x) + " on " + x.device.type


def _matches(x: torch.Tensor, rows: int, cols: int) -> bool:
    """``x`` is a float64 CPU tensor of shape ``(rows, cols)`` (``rows < 0``: any >= 1)."""
    if x.dim() != 2 or x.dtype != torch.float64 or x.device.type != "cpu":
        return False
    return x.shape[1] == cols and (x.shape[0] == rows if rows >= 0 else x.shape[0] >= 1)


class ExportedController(torch.nn.Module):
    """The filter step of a SafetyFilterController as one scriptable module (module docstring).
    Build it with :func:`export_controller`; its state (window, gains, phi cap, margin history)
    is reset by :meth:`reset`."""

    def __init__(self, controller, *, run: int | None = None) -> None:
        super().__init__()
        _check_supported(controller)
        dt = torch.float64
        nominal, chain = controller.nominal, controller.chain
        ref = nominal.reference
        for name in ("amplitude", "frequency", "phase", "offset"):
            self.register_buffer(f"ref_{name}", getattr(ref, name).detach().clone())
        self.register_buffer("kgains", nominal.gains.detach().clone())  # (2, m)
        self.k = [float(v) for v in controller.system._constants()]
        self.register_buffer("normals", chain.barrier.normals.detach().clone())
        self.register_buffer("offsets", chain.barrier.offsets.detach().clone())
        self._gp_buffers(controller.model, controller.qp.m, chain.barrier.dim)
        sched = chain.schedule
        self.t0s = [float(t0) for t0, _ in sched.windows]
        self.Ts = [float(T) for _, T in sched.windows]
        self.alpha = float(sched.alpha)
        pol = chain.policy
        self.floor, self.gain_margin = float(pol.floor), float(pol.margin)
        self.ceiling = float(chain.ceiling())
        self.default_ceiling = float(chain.kappa / chain.dt)
        fixed = [] if pol.fixed is None else torch.as_tensor(pol.fixed, dtype=dt).reshape(-1)
        self.has_fixed = pol.fixed is not None
        self.register_buffer("fixed", torch.as_tensor(fixed, dtype=dt).reshape(-1))
        self.register_buffer("c_last", torch.as_tensor(pol.c_last, dtype=dt))
        self.feasible_policy = pol.kind == "feasible"
        self.feasibility_margin = float(pol.feasibility_margin)
        cap = chain.cap
        self.cap_relative = cap.kind == "relative"
        self.kappa, self.cap_dt = float(cap.kappa), float(cap.effective_dt(chain.dt))
        self.phi_max, self.dphi_max = float(cap.phi_max), float(cap.dphi_max)
        margin = controller.margin
        self.margin_on = margin is not None
        self.nu0 = 0.0 if margin is None else float(margin.constant)
        self.drift = 0.0 if margin is None else float(margin.drift_factor)
        qp = controller.qp
        self.qp = EnumeratedQP(
            num_inputs=qp.m,
            num_constraints=qp.k,
            u_min=qp.u_min,
            u_max=qp.u_max,
            slack_weight=qp.slack_weight,
        )
        self.m, self.dh = int(qp.m), int(qp.k)
        self.register_buffer(
            "u_fallback", torch.zeros(self.m, dtype=dt).clamp(self.qp.lo, self.qp.hi)
        )
        self.has_u_min, self.has_u_max = qp.u_min is not None, qp.u_max is not None
        for name in ("u_min", "u_max"):
            bound = getattr(qp, name)
            value = torch.zeros(self.m, dtype=dt) if bound is None else bound.to(dt).clone()
            self.register_buffer(name + "_bound", value.expand(self.m).clone())
        self._select_run(run)
        R = self.runs
        zeros = torch.zeros(R, self.dh, dtype=dt)
        self.window = -1
        self.margin_window = -1
        self.has_last = False
        self.has_pending = False
        self.register_buffer("pending", torch.zeros(R, dtype=torch.bool))
        self.register_buffer("c1", zeros.clone())
        self.register_buffer("c2", zeros.clone())
        self.register_buffer("s_cap", zeros.clone())
        self.register_buffer("A_last", torch.zeros(R, self.dh, self.m, dtype=dt))
        self.register_buffer("b_last", zeros.clone())
        self.register_buffer("u_last", torch.zeros(R, self.m, dtype=dt))

    def _per_run(self) -> list[str]:
        """The buffers with a leading run axis: the GP's alpha, prior mean and bound, or the
        oracle's per-run offset (none for PTSC)."""
        if self.has_gp:
            return ["alpha_gp", "prior", "gamma"] + (["scale"] if self.has_scale else [])
        if self.has_offset and self.d_offset.ndim == 2 and self.d_offset.shape[0] > 1:
            return ["d_offset"]
        return []

    def _select_run(self, run: int | None) -> None:
        """``runs`` (the rows ``x`` must have) and ``any_runs``; with ``run`` the per-run
        buffers keep that run alone (a one-robot artefact, module docstring "Runs")."""
        names = self._per_run()
        self.any_runs = not names
        self.runs = 1 if not names else int(getattr(self, names[0]).shape[0])
        if run is None or not names:
            return
        if isinstance(run, bool) or not (isinstance(run, int) and 0 <= run < self.runs):
            raise ValueRangeError(expected("run", f"a run index in [0, {self.runs})", run))
        for name in names:
            setattr(self, name, getattr(self, name)[run : run + 1].clone())
        self.runs = 1

    def _oracle_buffers(self, model) -> None:
        """The exact d of an OracleModel (a SinusoidalUncertainty: sin(q) S^T + cos(q) C^T + c +
        offset; mu = d, eta = 0), for simulation: the fused step of the oracle ablation."""
        from ptsf_torch.control.models import OracleModel

        dt = torch.float64
        self.has_oracle = isinstance(model, OracleModel)
        d = model.d_true if self.has_oracle else None
        none = torch.zeros(1, dtype=dt)
        self.has_offset = d is not None and d.offset is not None
        for name, value in (("d_S", "S"), ("d_C", "C"), ("d_c", "c"), ("d_offset", "offset")):
            v = getattr(d, value) if d is not None else None
            self.register_buffer(name, none.clone() if v is None else v.detach().to(dt).clone())

    def _gp_buffers(self, model, m: int, dh: int) -> None:
        """GP factors and bound (GPModel) or none (ZeroModel: mu = 0, eta = 0; OracleModel:
        mu = d, eta = 0)."""
        dt = torch.float64
        self._oracle_buffers(model)
        self.has_gp = model is not None and hasattr(model, "gp")
        self.use_bound = self.has_gp and bool(model.use_bound)
        self.x1_input = True
        if not self.has_gp:
            self.ls = [1.0, 1.0]
            for name in ("axis0", "axis1", "Q0", "Q1", "D", "prior", "scale", "gamma"):
                self.register_buffer(name, torch.zeros(1, dtype=dt))
            self.register_buffer("alpha_gp", torch.zeros(1, dtype=dt))
            self.s2 = 0.0
            self.sqrt_beta, self.has_scale = 0.0, False
            return
        gp, bound = model.gp, model.bound
        self.x1_input = model.input_map.kind == "x1"
        with torch.no_grad():
            kron = gp.posterior_cache()["kron"]
        self.register_buffer("axis0", kron.axes[0].detach().clone())
        self.register_buffer("axis1", kron.axes[1].detach().clone())
        self.ls = [float(v) for v in kron.ls]
        self.s2 = float(kron.s2)
        self.register_buffer("Q0", kron.Q[0].detach().clone())
        self.register_buffer("Q1", kron.Q[1].detach().clone())
        self.register_buffer("D", kron.D.detach().clone())
        self.register_buffer("alpha_gp", kron.alpha.detach().clone())  # (R, m, n0, n1)
        prior = torch.zeros(gp.runs, m, dtype=dt)
        if not gp.prior_mean.is_zero:
            prior = gp.prior_mean.constant.detach().to(dt).reshape(gp.runs, m).clone()
        self.register_buffer("prior", prior)
        self.has_scale = bound.scale is not None
        self.sqrt_beta = 0.0 if self.has_scale else math.sqrt(bound.beta)
        scale = bound.scale if self.has_scale else torch.zeros(1, dtype=dt)
        self.register_buffer("scale", scale.detach().to(dt).clone())
        self.register_buffer("gamma", bound.gamma.detach().to(dt).clone())

    @torch.jit.export
    def reset(self) -> None:
        """Forget the window, its gains and the margin history (call at a rollout start)."""
        self.window = -1
        self.margin_window = -1
        self.has_last = False
        self.has_pending = False

    def _check_state(self, name: str, x: torch.Tensor) -> None:
        """Refuse an ``x`` that is not a float64 CPU ``(R, 2 m)`` tensor with the artefact's R
        (``any_runs``: any R, fixed from a window start until :meth:`reset`); a ValueError from
        inside the scripted code (module docstring "Inputs")."""
        n = 2 * self.m
        R = self.runs if not self.any_runs else (self.c1.shape[0] if self.window >= 0 else -1)
        if not _matches(x, R, n):
            rows = "(R, " + str(n) + ") with any R >= 1"
            hint = ""
            if self.any_runs and R >= 0:
                rows = "(R, " + str(n) + ") with the R of the current window, " + str(R)
                hint = "; reset() to change R"
            elif not self.any_runs:
                rows = "(R, n) = (" + str(self.runs) + ", " + str(n) + ")"
                hint = "; one robot of a study: export_controller(..., run=r)"
            form = "a float64 cpu tensor of shape " + rows
            raise ValueError(name + ": expected " + form + " (got " + _describe(x) + ")" + hint)

    def _check_rows(self, name: str, v: torch.Tensor, x: torch.Tensor, cols: int) -> None:
        """Refuse a per-row argument ``v`` that is not float64 CPU ``(R, cols)`` with x's R."""
        if not _matches(v, x.shape[0], cols):
            form = "a float64 cpu tensor of shape (" + str(x.shape[0]) + ", " + str(cols) + ")"
            raise ValueError(name + ": expected " + form + " (got " + _describe(v) + ")")

    @torch.jit.export
    def index(self, t: float) -> int:
        """Active window at time ``t`` (-1 before the first), as WindowSchedule.index."""
        k = -1
        for i in range(len(self.t0s)):
            if t >= self.t0s[i] - 1e-12:
                k = i
        return k

    @torch.jit.export
    def nominal(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """u_nom ``(R, m)`` = sum_i K_i (q_d^(i-1)(t) - x_i) (reference.LinearFeedbackController)."""
        self._check_state("x", x)
        return self._nominal(t, x)

    def _nominal(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """:meth:`nominal` without the check of ``x``."""
        tt = torch.full(
            [], t, dtype=x.dtype
        )  # (torch.tensor(float) in TorchScript rounds to float32)
        parts = []
        for order in range(2):
            arg = tt.unsqueeze(-1) * self.ref_frequency + self.ref_phase + order * math.pi / 2
            out = self.ref_amplitude * self.ref_frequency**order * torch.sin(arg)
            parts.append(out + self.ref_offset if order == 0 else out)
        target = torch.cat(parts, dim=-1)
        err = (target - x).reshape(x.shape[0], 2, self.m)
        return (err * self.kgains).sum(-2)

    @torch.jit.export
    def f_and_g(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f ``(R, 2)``, g ``(R, 2, 2)`` of the two-link arm (robots.two_link_terms.f_and_g, the
        function robots.TwoLinkArm.f_and_g calls)."""
        return closed_f_and_g(x, self.k)

    @torch.jit.export
    def model(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """mu, eta ``(R, m)``: the Kronecker GP posterior mean and the bound (zeros without GP)."""
        R = x.shape[0]
        if self.has_oracle:  # as dynamics.uncertainty.SinusoidalUncertainty, op for op
            q = x[..., : self.m]
            d = torch.sin(q) @ self.d_S.T + torch.cos(q) @ self.d_C.T + self.d_c
            if self.has_offset:
                d = d + self.d_offset
            return d, torch.zeros(R, self.m, dtype=x.dtype)
        if not self.has_gp:
            z = torch.zeros(R, self.m, dtype=x.dtype)
            return z, z
        xq = (x[..., : self.m] if self.x1_input else x).reshape(R, 1, -1)
        k0 = torch.exp(-0.5 * ((xq[..., 0:1] - self.axis0) / self.ls[0]) ** 2)
        k1 = torch.exp(-0.5 * ((xq[..., 1:2] - self.axis1) / self.ls[1]) ** 2)
        n0, n1 = self.axis0.shape[0], self.axis1.shape[0]
        t = torch.bmm(self.alpha_gp.reshape(R, -1, n1), k1.mT)
        t = (t.reshape(R, -1, n0, 1) * k0.mT.unsqueeze(1)).sum(-2)
        mean = self.s2 * t.reshape(R, self.m, 1).transpose(1, 2)
        mean = mean.reshape(R, self.m) + self.prior
        v0 = torch.bmm(k0, self.Q0.expand(R, n0, n0)).pow(2)
        v1 = torch.bmm(k1, self.Q1.expand(R, n1, n1)).pow(2)
        D1 = self.D.reshape(n0, -1)
        quad = torch.bmm(v0, D1.expand(R, n0, n1))
        quad = (quad.reshape(R, 1, n1, -1) * v1.unsqueeze(-1)).sum(-2).reshape(R, 1)
        var = (self.s2 - self.s2**2 * quad).clamp_min(0.0)
        var = var.unsqueeze(-1).expand(R, 1, self.m).reshape(R, self.m)
        if not self.use_bound:
            return mean, torch.zeros_like(mean)
        if self.has_scale:
            return mean, self.scale * var.sqrt() + self.gamma
        return mean, self.sqrt_beta * var.sqrt() + self.gamma

    def _cap_over(self, s: torch.Tensor, T: float, c_max: torch.Tensor) -> torch.Tensor:
        """The bisection predicate of safety.blowup.PhiCap.time."""
        if self.cap_relative:
            rate = self.kappa / self.cap_dt
            return (c_max * phi_tensor(s, T, self.alpha) >= rate) | (
                c_max * dphi_tensor(s, T, self.alpha) >= rate**2
            )
        return (phi_tensor(s, T, self.alpha) >= self.phi_max) | (
            dphi_tensor(s, T, self.alpha) >= self.dphi_max
        )

    @torch.jit.export
    def window_gains(self, x: torch.Tensor) -> torch.Tensor:
        """Theorem 1's c_1 ``(R, d_h)`` at state ``x`` (safety.gains.GainPolicy.choose)."""
        q, dq = x[..., : self.m], x[..., self.m :]
        h = q @ self.normals.T + self.offsets
        dh = dq @ self.normals.T
        if self.has_fixed:
            return self.fixed[0].expand_as(h).clone()
        c, _ = theorem1_gains(h, dh, self.gain_margin, self.floor, self.ceiling)
        return c

    @torch.jit.export
    def policy_gains(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """c_1 ``(R, d_h)`` of the controller's gain policy at ``(t, x)`` in the current window:
        Theorem 1's rule (:meth:`window_gains`), raised by the ``feasible`` policy's LP where
        the rule's gains leave the QP at (t, x) without a solution with margin rho
        (safety.feasibility.raise_gains, the function the library calls). The LP's data are
        the last link at c_1 = 0 and c_1 = 1 with phi uncapped (phi(t0) = 1 at a window
        start), as BarrierChain._feasible_first_gains."""
        rule = self.window_gains(x)
        if not self.feasible_policy:
            return rule
        f, g = self.f_and_g(x)
        mu, eta = self.model(x)
        keep = (self.c1, self.c2, self.s_cap)
        self.c2 = self.c_last.expand_as(rule).clone()
        self.s_cap = torch.full_like(rule, math.inf)
        self.c1 = torch.zeros_like(rule)
        A, b0, _ = self.constraint(t, x, f, g, mu, eta)
        self.c1 = torch.ones_like(rule)
        _, b1, _ = self.constraint(t, x, f, g, mu, eta)
        self.c1, self.c2, self.s_cap = keep
        u_min: torch.Tensor | None = None
        u_max: torch.Tensor | None = None
        if self.has_u_min:
            u_min = self.u_min_bound
        if self.has_u_max:
            u_max = self.u_max_bound
        c, _ = raise_gains(
            A, -b0, b0 - b1, rule, self.ceiling, self.feasibility_margin, self.nu0, u_min, u_max
        )
        return c

    @torch.jit.export
    def start_window(self, k: int, t: float, x: torch.Tensor, c1: torch.Tensor | None = None):
        """Enter window ``k`` at time ``t``: c_1 from the gain policy (:meth:`policy_gains`)
        or the host's ``c1 (R, d_h)``, c_2 = c_last, and the phi cap s_cap by bisection
        (safety.chain). Rows with a non-finite state get c_1 = NaN (failed) until
        :meth:`_engage` gives them gains (only for the policy's gains; the host's ``c1`` is
        used as given)."""
        if k < 0 or k >= len(self.Ts):
            form = "a window index in [0, " + str(len(self.Ts)) + ")"
            raise ValueError("k: expected " + form + " (got " + str(k) + ")")
        self._check_state("x", x)
        if c1 is not None:
            self._check_rows("c1", c1, x, self.dh)
        self.window = k
        if c1 is None:
            gain = self.policy_gains(t, x)
            pending = ~(torch.isfinite(x).all(-1) & torch.isfinite(gain).all(-1))
            self.has_pending = bool(pending.any())
            if self.has_pending:
                gain = torch.where(pending.unsqueeze(-1), torch.full_like(gain, math.nan), gain)
            self.pending = pending
        else:
            self.has_pending = False
            gain = c1
        self.c1 = gain
        self.c2 = self.c_last.expand_as(gain).clone()
        self._phi_cap()

    def _engage(self, t: float, x: torch.Tensor) -> None:
        """Rows still without gains in this window (non-finite state at its start) whose state
        is now finite: c_1 by the gain policy from this (t, x) (:meth:`policy_gains`), and
        their phi cap."""
        ready = self.pending & torch.isfinite(x).all(-1)
        if bool(ready.any()):
            gain = self.policy_gains(t, x)
            self.c1 = torch.where(ready.unsqueeze(-1), gain, self.c1)
            self._phi_cap()
            self.pending = self.pending & ~ready
            self.has_pending = bool(self.pending.any())

    def _phi_cap(self) -> None:
        """s_cap ``(R, d_h)`` of the current window for the gains c1, c2 (elementwise: a row's
        cap depends on its gains only)."""
        c_max = torch.stack([self.c1, self.c2]).amax(0)
        T = self.Ts[self.window]
        lo = torch.zeros_like(c_max)
        hi = torch.full_like(c_max, T)
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            hit = self._cap_over(mid, T, c_max)
            hi = torch.where(hit, mid, hi)
            lo = torch.where(hit, lo, mid)
        self.s_cap = lo

    @torch.jit.export
    def constraint(
        self, t: float, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor, mu, eta
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A ``(R, d_h, m)``, b ``(R, d_h)`` of eq. (14), n = 2 closed form (safety.chain), and
        h_1 ``(R, d_h)``."""
        q, dq = x[..., : self.m], x[..., self.m :]
        R = x.shape[0]
        h1 = q @ self.normals.T + self.offsets
        J = self.normals.expand(R, self.dh, self.m)
        Jdq = (J @ dq.unsqueeze(-1)).squeeze(-1)
        t0, T = self.t0s[self.window], self.Ts[self.window]
        s = torch.full([], t - t0, dtype=x.dtype)
        s_eff = torch.minimum(s, self.s_cap)
        frozen = s >= self.s_cap
        dp = torch.where(frozen, torch.zeros_like(s_eff), dphi_tensor(s_eff, T, self.alpha))
        p = phi_tensor(s_eff, T, self.alpha)
        c1, c2 = self.c1, self.c2
        h_n = Jdq + c1 * p * h1
        Lh = torch.zeros(R, self.dh, dtype=x.dtype) + c1 * dp * h1 + c1 * p * Jdq
        cp = c2 * p
        drift = f + mu if self.has_gp or self.has_oracle else f
        known = Lh + cp * h_n + (J @ drift.unsqueeze(-1)).squeeze(-1)
        if self.use_bound:
            known = known - (J.abs() @ eta.unsqueeze(-1)).squeeze(-1)
        return J @ g, -known, h1

    def _margin(self, A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """nu ``(R, d_h)`` of safety.sampled_data.SampledDataMargin.margin."""
        nu = torch.full_like(b, self.nu0)
        if self.drift > 0 and self.has_last and self.window == self.margin_window:
            u = self.u_last.unsqueeze(-1)
            psi_then = (self.A_last @ u).squeeze(-1) - self.b_last
            psi_now = (A @ u).squeeze(-1) - b
            nu = nu + self.drift * (psi_then - psi_now).clamp_min(0.0)
        self.margin_window = self.window
        return nu

    def forward(
        self, t: float, x: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One control step: ``u (R, m)``, ``slack (R, d_h)``, ``infeasible (R,)``,
        ``failed (R,)`` for the state ``x (R, 2 m)`` at time ``t`` (seconds). A wrong form
        of ``x`` raises; non-finite t or x and a non-finite u are failed rows with the
        fallback u (module docstring "Inputs")."""
        self._check_state("x", x)
        R = x.shape[0]
        if not math.isfinite(t):  # no window, no state change: every row failed
            failed = torch.ones(R, dtype=torch.bool)
            u = self.u_fallback.expand(R, self.m).clone()
            return u, torch.full([R, self.dh], math.nan, dtype=x.dtype), failed, failed
        u_nom = self._nominal(t, x)
        k = self.index(t)
        if k < 0:
            no = torch.zeros(R, dtype=torch.bool)
            u, slack, infeasible, failed = u_nom, torch.zeros(R, self.dh, dtype=x.dtype), no, no
        else:
            if k != self.window:
                self.start_window(k, t, x, None)
            elif self.has_pending:
                self._engage(t, x)
            u, slack, infeasible, failed, _, _ = self._window_step(t, x, u_nom)
        return self._fallback(x, u, slack, infeasible, failed)

    def _fallback(
        self, x: torch.Tensor, u: torch.Tensor, slack, infeasible, failed
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Flag the rows with a non-finite x or u as failed and give every failed row
        ``u_fallback``, slack NaN and infeasible True; other rows pass unchanged."""
        failed = failed | ~torch.isfinite(torch.cat([x, u], -1)).all(-1)  # one reduction
        if not bool(failed.any()):
            return u, slack, infeasible, failed
        rows = failed.unsqueeze(-1)
        u = torch.where(rows, self.u_fallback.expand_as(u), u)
        slack = torch.where(rows, torch.full_like(slack, math.nan), slack)
        return u, slack, infeasible | failed, failed

    @torch.jit.export
    def window_step(
        self, t: float, x: torch.Tensor, u_nom: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The step inside the current window (after :meth:`start_window`): dynamics, GP,
        chain, margin and QP; no branch on tensor values but the QP's relaxed-solve gate.
        ``(u, slack, infeasible, failed, h_1 (R, d_h), eta (R, m))``; the library's convention
        for failed rows (u NaN, no fallback: module docstring)."""
        self._check_state("x", x)
        self._check_rows("u_nom", u_nom, x, self.m)
        if self.window < 0:
            raise ValueError("window_step: expected a window started by start_window (got none)")
        return self._window_step(t, x, u_nom)

    def _window_step(
        self, t: float, x: torch.Tensor, u_nom: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`window_step` without the argument checks."""
        f, g = self.f_and_g(x)
        mu, eta = self.model(x)
        A, b, h1 = self.constraint(t, x, f, g, mu, eta)
        if self.margin_on:
            u, slack, infeasible, active, failed = self.qp(A, b + self._margin(A, b), u_nom)
            if self.drift > 0:
                finite = torch.isfinite(u).all(-1, keepdim=True)
                self.A_last, self.b_last = A, b
                self.u_last = torch.where(finite, u, torch.zeros_like(u))
                self.has_last = True
        else:
            u, slack, infeasible, active, failed = self.qp(A, b, u_nom)
        return u, slack, infeasible, failed, h1, eta


def _check_supported(controller) -> None:
    """What the artefact can hold (module docstring); a clear error for anything else."""
    from ptsf_torch.control.controllers import GPModel, SafetyFilterController, ZeroModel
    from ptsf_torch.control.models import OracleModel
    from ptsf_torch.control.reference import LinearFeedbackController, SinusoidalReference
    from ptsf_torch.dynamics.robots.two_link import TwoLinkArm
    from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
    from ptsf_torch.safety.barriers import LinearBarrier

    if not isinstance(controller, SafetyFilterController):
        raise ConfigError(
            expected("controller", "a SafetyFilterController (export_controller)", controller)
        )
    # the artefact's buffers are float64 CPU tensors (a non-linear barrier fails its own check)
    ref = getattr(controller.chain.barrier, "normals", torch.zeros(1, dtype=torch.float64))
    checks = [
        ("dtype", ref.dtype == torch.float64, "float64"),
        ("device", ref.device.type == "cpu", "cpu"),
        ("system", isinstance(controller.system, TwoLinkArm), "robots.TwoLinkArm"),
        (
            "nominal",
            isinstance(controller.nominal, LinearFeedbackController)
            and isinstance(controller.nominal.reference, SinusoidalReference)
            and controller.nominal.order == 2,
            "a PD LinearFeedbackController on a SinusoidalReference",
        ),
        ("barrier", isinstance(controller.chain.barrier, LinearBarrier), "a LinearBarrier"),
        ("chain", controller.chain.n == 2 and controller.chain.fast, "order 2 (fast path)"),
        (
            "model",
            isinstance(controller.model, GPModel | ZeroModel)
            or (
                isinstance(controller.model, OracleModel)
                and isinstance(controller.model.d_true, SinusoidalUncertainty)
            ),
            "a GPModel, ZeroModel or OracleModel of a SinusoidalUncertainty",
        ),
        ("safety.cap.substeps", controller.chain.cap.substeps == 1, "1"),
    ]
    if isinstance(controller.model, GPModel):
        gp = controller.model.gp
        with torch.no_grad():
            cache = gp.posterior_cache()
        form = "kronecker" if "kron" in cache else "sparse" if cache.get("sparse") else "dense"
        kind = f"{type(gp).__name__} (gp.model={gp.gp_model}, {form} posterior, {gp.input_dim}-D)"
        ok = "kron" in cache and gp.input_dim == 2
        checks.append(("gp", ok, "an exact Kronecker (2-D grid) GP", kind))
        checks.append(("gp.prior_mean", gp.prior_mean.function is None, "a constant prior mean"))
    for name, ok, what, *got in checks:
        if not ok:
            found = got[0] if got else "something else"
            raise ConfigError(expected(name, f"{what} (export_controller)", found))


def export_controller(controller, path: str | Path, *, run: int | None = None) -> Path:
    """Script ``controller`` (an :class:`ExportedController` of it) and save it to ``path`` with
    ``torch.jit.save``; returns the path. ``run``: export that run's GP alone, a one-robot
    artefact (``runs = 1``; module docstring "Runs"). Raises ConfigError for a controller the
    artefact cannot hold (module docstring), ValueRangeError for a ``run`` outside the study."""
    with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.13 (README)
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.script(ExportedController(controller, run=run))
        path = Path(path)
        torch.jit.save(module, str(path))
    return path


def load_controller(path: str | Path, *, warmup: bool = True) -> torch.jit.ScriptModule:
    """``torch.jit.load(path)`` (TorchScript code and tensors; no arbitrary unpickling), reset.

    ``warmup``: run a few steps on a dummy state first (both window starts and steps inside a
    window, the QP's relaxed branch included), then reset: TorchScript's profiling executor
    optimises a method on its first calls (~0.1-0.2 s measured), which would otherwise land on
    the first control steps. A C++ host does the same before its loop (README)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(str(path))
    if warmup:
        warm_up(module)
    module.reset()
    return module


def warm_up(module) -> None:
    """Three steps at the first and at the last window's start on a zero, a unit and a NaN
    state of the module's shape (``R = module.runs``; the NaN one also with t = NaN: the
    fallback paths), through ``forward`` and through the methods a host calls directly
    (``start_window`` with given gains, ``nominal``, ``window_step``; the profiling executor
    optimises each entry point separately), then :meth:`reset`."""
    x = torch.zeros(module.runs, 2 * module.m, dtype=torch.float64)
    gains = torch.ones(module.runs, module.dh, dtype=torch.float64)
    for k, t0 in enumerate(module.t0s):
        module.reset()
        for i in range(3):
            module(t0 + i * 1e-3, x + math.nan if i == 0 else x)
        module(math.nan, x)
        for state in (x, x + 1.0):
            module.reset()
            for i in range(3):
                module(t0 + i * 1e-3, state)
            module.reset()
            for i in range(3):
                module.start_window(k, t0, state, gains)
                module.window_step(t0 + i * 1e-3, state, module.nominal(t0, state))
    module.reset()
