"""Models of the unknown d(x) used by a safety filter: mu(x) and its error bound eta(x).

A registry, like torchdiffeq's ``SOLVERS``: ``MODELS[name](context, online=...)`` builds the
model a ``ControllerSpec(model=name)`` asks for. A new model is one factory plus one entry.

- ``none``: mu = 0, eta = 0 (PTSC, the baseline of Abel et al. 2024);
- ``gp``: the GP mean and the uniform error bound eta = sqrt(beta) sigma + gamma (Lemma 1,
  Theorem 1), optionally learning online (learning.online.OnlineGPModel);
- ``oracle``: the exact d and no bound (an ablation: perfect model knowledge).

Shapes: ``x (R, m*n)`` -> ``mu, eta (R, m)`` (None where zero).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.dynamics.systems import ControlAffineSystem
from ptsf_torch.learning.bound import ErrorBound
from ptsf_torch.learning.data import InputMap
from ptsf_torch.learning.gp import MultiOutputGP

__all__ = [
    "MODELS",
    "DeclaredBoundModel",
    "DisturbanceModel",
    "GPModel",
    "ModelContext",
    "OracleModel",
    "ZeroModel",
    "build_model",
]


class DisturbanceModel:
    """mu(x), eta(x) ``(R, m)`` each for ``x (R, m*n)`` (mean and error bound of d)."""

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        raise NotImplementedError


class ZeroModel(DisturbanceModel):
    def __call__(self, x):
        return None, None


class DeclaredBoundModel(DisturbanceModel):
    """mu = 0 and a constant eta = B ``(m,)``: a model-free filter robust to a user-declared
    bound |d_j(x)| <= B_j (ControllerSpec.assumed_disturbance_bound)."""

    def __init__(self, bound: torch.Tensor) -> None:
        self.bound = bound

    def __call__(self, x):
        return None, self.bound.to(x).expand(x.shape[0], self.bound.shape[-1])


class OracleModel(DisturbanceModel):
    def __init__(self, d_true: Callable[[torch.Tensor], torch.Tensor]) -> None:
        self.d_true = d_true

    def __call__(self, x):
        return self.d_true(x), None


class GPModel(DisturbanceModel):
    """GP mean and the Lemma 1 bound eta = sqrt(beta) sigma + gamma."""

    def __init__(
        self, gp: MultiOutputGP, bound: ErrorBound, input_map: InputMap, use_bound: bool = True
    ) -> None:
        self.gp, self.bound, self.input_map, self.use_bound = gp, bound, input_map, use_bound

    def __call__(self, x):
        mean, var = self.gp.posterior(self.input_map(x), return_var=self.use_bound)
        if not self.use_bound:
            return mean, None
        return mean, self.bound.eta(var.sqrt())


@dataclass
class ModelContext:
    """What a model factory may use: the system, the per-run true d (oracle), the trained GP,
    its bound and the map from state to GP input."""

    system: ControlAffineSystem
    d_true: Callable[[torch.Tensor], torch.Tensor]
    gp: MultiOutputGP | None = None
    bound: ErrorBound | None = None
    input_map: InputMap | None = None


def _zero(ctx: ModelContext, online: dict | None = None) -> DisturbanceModel:
    return ZeroModel()


def _oracle(ctx: ModelContext, online: dict | None = None) -> DisturbanceModel:
    return OracleModel(ctx.d_true)


def _gp(ctx: ModelContext, online: dict | None = None) -> DisturbanceModel:
    if ctx.gp is None or ctx.bound is None:
        raise ConfigError(expected("gp", "a trained GP and its bound for model 'gp'", None))
    if online is None:
        return GPModel(ctx.gp, ctx.bound, ctx.input_map)
    from ptsf_torch.learning.online import OnlineGPModel  # beyond the paper: online data

    return OnlineGPModel(ctx.gp, ctx.bound, ctx.input_map, ctx.system, d_true=ctx.d_true, **online)


#: model name -> factory(context, online=options) -> DisturbanceModel
MODELS: dict[str, Callable[..., DisturbanceModel]] = {
    "none": _zero,
    "gp": _gp,
    "oracle": _oracle,
}


def build_model(name: str, context: ModelContext, *, online: dict[str, Any] | None = None):
    """``MODELS[name](context, online=online)`` with a clear error for an unknown name."""
    if name not in MODELS:
        raise ConfigError(expected("model", f"one of {sorted(MODELS)}", name))
    return MODELS[name](context, online=online)
