"""Controllers: the nominal controller and the prescribed-time safety filter with a model of d.

- ``nominal``: u = u_nom (no filter).
- ``ptsc``: the filter with no learning (mu = 0, eta = 0): the baseline of Abel et al. 2024.
- ``ptsgpc``: the filter with the GP mean and the uniform error bound (Theorem 1).
- ``oracle``: the filter with the exact d and no bound (an ablation: perfect model knowledge).

Every controller follows ``simulate.Controller``: ``u, info = controller(t, x)`` with ``x (R, m*n)``,
``u (R, m)``; ``info`` holds per-run diagnostics ``(R, ...)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ptsf_torch.control.models import MODELS, DisturbanceModel, GPModel, OracleModel, ZeroModel
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.dynamics.systems import ControlAffineSystem
from ptsf_torch.safety.chain import BarrierChain
from ptsf_torch.safety.filter import SafetyQP
from ptsf_torch.safety.sampled_data import SampledDataMargin

__all__ = [
    "CONTROLLERS",
    "ControllerSpec",
    "NOMINAL",
    "NominalController",
    "ORACLE",
    "PTSC",
    "PTSGPC",
    "SafetyFilterController",
    # the models of d live in control.models; re-exported for `from ...controllers import`
    "DisturbanceModel",
    "GPModel",
    "OracleModel",
    "ZeroModel",
]


@dataclass(frozen=True)
class ControllerSpec:
    """What a ``controller/`` config selects: a name, whether the safety filter is on and which
    model of d it uses (``none`` | ``gp`` | ``oracle``).

    ``assumed_disturbance_bound`` (model ``none`` only): a user-declared bound |d_j(x)| <= B_j
    (one number or one per output) that the filter then robustifies against (eta = B, mu = 0,
    control.models.DeclaredBoundModel); its certified rate requires the bound at every visited
    state. Without it a model-free filter assumes d = 0 (known dynamics)."""

    name: str
    filter: bool = True
    model: str = "none"
    #: options of learning.online.OnlineGPModel (budget, every, min_std, target, noise_std,
    #: seed): the GP model additionally learns online during the rollout (model "gp" only)
    online: dict | None = None
    assumed_disturbance_bound: float | list[float] | None = None

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ConfigError(expected("model", f"one of {sorted(MODELS)}", self.model))
        if self.online is not None:
            if self.model != "gp":
                raise ConfigError(expected("online", "null unless model is 'gp'", self.online))
            object.__setattr__(self, "online", dict(self.online))  # frozen: a private copy
        if not self.filter and self.model != "none":
            raise ConfigError(expected("model", "'none' without a filter", self.model))
        bound = self.assumed_disturbance_bound
        if bound is not None:
            if self.model != "none" or not self.filter:
                raise ConfigError(
                    expected(
                        "assumed_disturbance_bound",
                        "null unless the controller is a filter with model 'none'",
                        bound,
                    )
                )
            values = [bound] if isinstance(bound, int | float) else list(bound)
            if not values or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and v >= 0 for v in values
            ):
                raise ConfigError(
                    expected("assumed_disturbance_bound", "a number >= 0 or a list of them", bound)
                )
            object.__setattr__(self, "assumed_disturbance_bound", [float(v) for v in values])

    def certificate(self) -> dict[str, object]:
        """What this controller's certified rate rests on: ``result`` (the theorem, as the paper
        numbers it, and the model assumption it is used with) and ``checked`` (the
        assumptions checked per run for it; sim.metrics names their failures)."""
        common = ["QP feasible at every step", "gain condition at each window start"]
        between = "strict definitions between samples (re-simulated, where enabled)"
        if not self.filter:
            return {"result": None, "checked": ["none: no safety filter, no result applies"]}
        if self.model == "oracle":
            result = "Theorem 1 with known d (mu = d, eta = 0; Abel et al. 2024)"
            model = "mu = d by construction"
        elif self.model == "none" and self.assumed_disturbance_bound is None:
            result = "Theorem 1 with known d (mu = 0, eta = 0: needs d = 0; Abel et al. 2024)"
            model = "d = 0 at every visited state"
        elif self.model == "none":
            result = "Theorem 1 with mu = 0, eta = the declared bound"
            model = "|d| <= assumed_disturbance_bound at every visited state"
        elif self.online is not None:
            result = "Theorem 1 with a GP that learns online (bound not checked per run)"
            model = "none: the online bound is not recorded per run (never certified)"
        else:
            result = "Theorem 1 given Lemma 1's event |d - mu| <= eta (checked, not assumed)"
            model = "|d - mu| <= eta at every visited state"
        return {"result": result, "checked": [*common, model, between]}


#: the four controllers of the paper's study (conf/controller/*.yaml build the same specs)
NOMINAL = ControllerSpec(name="nominal", filter=False, model="none")
PTSC = ControllerSpec(name="ptsc", filter=True, model="none")
PTSGPC = ControllerSpec(name="ptsgpc", filter=True, model="gp")
ORACLE = ControllerSpec(name="oracle", filter=True, model="oracle")
#: name -> spec of the named controllers
CONTROLLERS: dict[str, ControllerSpec] = {c.name: c for c in (NOMINAL, PTSC, PTSGPC, ORACLE)}


class NominalController:
    def __init__(self, nominal: Callable[[float, torch.Tensor], torch.Tensor]) -> None:
        self.nominal = nominal

    def reset(self, t0: float, x0: torch.Tensor) -> None:
        pass

    def __call__(self, t, x):
        u = self.nominal(t, x)
        return u, {"u_nom": u}


class SafetyFilterController:
    """u = QP filter of u_nom subject to the chain constraint of the active window (eq. 13-14).

    Diagnostics per step: ``u_nom (R, m)``, ``h (R, d_h)`` (h_1 values), ``slack (R, d_h)``,
    ``infeasible (R,)``, ``cap_active (R, d_h)``, ``eta (R, m)`` (zeros without a bound),
    ``gain_violated (R, d_h)`` (Theorem 1 condition not met by a capped/fixed gain),
    ``qp_failed (R,)`` (no QP answer: u is NaN for that run, see safety.filter),
    ``no_feasible_gains (R,)`` and ``farkas (R, rows)`` (the feasible gain policy found no gains
    that make the window-start QP feasible, and the Farkas certificate; safety.feasibility).
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        *,
        nominal: Callable[[float, torch.Tensor], torch.Tensor],
        chain: BarrierChain,
        qp: SafetyQP,
        model: DisturbanceModel,
        margin: SampledDataMargin | None = None,
    ) -> None:
        if qp.k != chain.barrier.dim or qp.m != system.block_dim:
            raise ConfigError(
                expected(
                    "qp", f"{chain.barrier.dim} rows and {system.block_dim} inputs", (qp.k, qp.m)
                )
            )
        self.system, self.nominal, self.chain, self.qp, self.model = (
            system,
            nominal,
            chain,
            qp,
            model,
        )
        #: sampled-data margin on the last link (safety.sampled_data; None: the paper's filter)
        self.margin = margin if margin is not None and margin.active else None

    @property
    def dt(self) -> float:
        """The sampling period the filter was built for (its BarrierChain's ``dt``: the gain
        ceiling kappa / dt and the phi cap depend on it); sim.rollout.rollout requires its dt."""
        return self.chain.dt

    def reset(self, t0: float, x0: torch.Tensor) -> None:
        self.chain.window = -1
        self.chain.gains_feasible = self.chain.infeasibility_certificate = None
        self.qp.reset()
        if self.margin is not None:
            self.margin.reset()
        if hasattr(self.model, "reset"):  # e.g. learning.online.OnlineGPModel
            self.model.reset()

    def __call__(self, t, x):
        u_nom = self.nominal(t, x)
        R, m, dh = x.shape[0], self.system.block_dim, self.chain.barrier.dim
        k = self.chain.schedule.index(t)
        if k < 0:  # before the first window: no constraint
            h1 = self.chain.barrier(x[..., :m])
            self._record(t, x, u_nom)
            zeros = torch.zeros(R, dh, dtype=x.dtype, device=x.device)
            return u_nom, {
                "u_nom": u_nom,
                "h": h1,
                "slack": zeros,
                "infeasible": torch.zeros(R, dtype=torch.bool, device=x.device),
                "cap_active": zeros.bool(),
                "eta": torch.zeros_like(u_nom),
                "gain_violated": zeros.bool(),
                "qp_failed": torch.zeros(R, dtype=torch.bool, device=x.device),
                **self._window_diagnostics(R, x),
            }
        f, g = self.system.f_and_g(x)
        mu, eta = self.model(x)
        if k != self.chain.window:
            self.chain.start_window(
                k,
                t,
                x,
                f=f,
                g=g,
                mu=mu,
                eta=eta,
                u_min=self.qp.u_min,
                u_max=self.qp.u_max,
                link_margin=0.0 if self.margin is None else self.margin.constant,
            )
            self._window_diag = self._window_diagnostics(R, x)
        A, b, h1 = self.chain.constraint(t, x, f, g, mu, eta)
        if self.margin is None:
            res = self.qp(A, b, u_nom)
        else:
            res = self.qp(A, b + self.margin.margin(A, b, k), u_nom)
            self.margin.update(A, b, res.u)
        self._record(t, x, res.u)
        return res.u, {
            "u_nom": u_nom,
            "h": h1,
            "slack": res.slack,
            "infeasible": res.infeasible,
            "cap_active": self.chain.cap_active(t),
            "eta": torch.zeros_like(u_nom) if eta is None else eta,
            "gain_violated": self.chain.gain_violated,
            "qp_failed": res.failed,
            **self._window_diag,  # fixed within a window: computed at its start
        }

    @property
    def max_substeps(self) -> int:
        """Control updates per nominal step near a window's end (safety.blowup.PhiCap)."""
        return self.chain.cap.substeps

    def control_substeps(self, t: float) -> int:
        """Updates in the step starting at ``t`` (sim.rollout.rollout asks before the step)."""
        k = self.chain.schedule.index(t)
        return self.chain.control_substeps(t) if k == self.chain.window and k >= 0 else 1

    def _window_diagnostics(self, R: int, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """``no_feasible_gains (R,)`` and the window's Farkas vectors ``farkas (R, d_h +
        input-bound rows)`` (float32; zero where the window-start QP is feasible or the gain
        policy does not check, see safety.feasibility)."""
        rows = (
            self.chain.barrier.dim
            + sum(b is not None for b in (self.qp.u_min, self.qp.u_max)) * self.system.block_dim
        )
        feasible, cert = self.chain.gains_feasible, self.chain.infeasibility_certificate
        none = torch.zeros(R, dtype=torch.bool, device=x.device)
        return {
            "no_feasible_gains": none if feasible is None else ~feasible.to(x.device),
            "farkas": torch.zeros(R, rows, dtype=torch.float32, device=x.device)
            if cert is None
            else cert.to(device=x.device, dtype=torch.float32),
        }

    def _record(self, t: float, x: torch.Tensor, u: torch.Tensor) -> None:
        """Hand the applied (t, x, u) to a model that learns online (it pairs consecutive
        steps into measurements)."""
        if hasattr(self.model, "record"):
            self.model.record(t, x, u)
