"""The fused control step: a SafetyFilterController whose steps inside a window
run as one TorchScript call of the exported controller (ptsf_torch.control.export).

Window starts (and steps before the first window) keep the library's Python step: the gain policy
(the feasible policy's LP included), the phi cap and the window diagnostics are computed there, and
the gains c_1 are handed to the scripted module (``start_window(k, t, x, c1)``), which then also
takes that step once so that its sampled-data margin history is the library's. Inside a window
:class:`FusedFilterController` calls ``window_step`` of the scripted module: nominal PD, two-link
f and g, the Kronecker GP mean and bound, the n = 2 chain, the margin and the enumerated QP, with
no Python in between. The math is the library's operation for operation (bit-identical u and
diagnostics along rollouts, tests/control/test_fused.py).

Only for what the artefact holds (ptsf_torch.control.export: two-link arm, linear barrier,
Kronecker GP, no model or the oracle's sinusoidal d, ...) and without gradients: the GP factors
are frozen buffers, so a differentiable rollout (fine-tuning through the filter) must use the
library controller. :func:`fuse` returns the fused controller where possible and the library
controller otherwise. Studies use it by default (``sim.fused_step``,
``MonteCarloSetup.simulated_controller``).

``backend="numba"`` (``sim.step_backend``) runs the in-window steps in the numba kernel of
control.numba_step instead (the window starts as above): u and diagnostics equal the TorchScript
step's to round-off (<= 1e-9 N m along rollouts, tests/control/test_numba_step.py), not bit for
bit, so the default stays ``"torchscript"``. Without numba (the ``[fast]`` extra) :func:`fuse`
warns and uses the TorchScript step.

Shapes: ``x (R, 4)``, ``u (R, 2)``; ``info`` as SafetyFilterController's.
"""

from __future__ import annotations

import logging
import warnings

import torch

from ptsf_torch.control.controllers import SafetyFilterController
from ptsf_torch.control.export import ExportedController, warm_up
from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = ["FusedFilterController", "STEP_BACKENDS", "fuse"]

log = logging.getLogger(__name__)

#: the in-window kernels (sim.step_backend)
STEP_BACKENDS = ("torchscript", "numba")


class FusedFilterController:
    """``u, info = controller(t, x)`` of the wrapped SafetyFilterController, fused inside windows
    (module docstring)."""

    def __init__(self, controller: SafetyFilterController, *, backend: str = "torchscript") -> None:
        if backend not in STEP_BACKENDS:
            raise ConfigError(expected("step_backend", f"one of {STEP_BACKENDS}", backend))
        self.library = controller
        with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.13 (it works)
            warnings.simplefilter("ignore", DeprecationWarning)
            self.module = torch.jit.script(ExportedController(controller))
        warm_up(self.module)
        self.backend, self.fast = backend, None
        if backend == "numba":
            from ptsf_torch.control.numba_step import NumbaController

            self.fast = NumbaController(self.module, checked=False)

    @property
    def dt(self) -> float:
        return self.library.dt

    @property
    def max_substeps(self) -> int:
        return self.library.max_substeps

    def control_substeps(self, t: float) -> int:
        return self.library.control_substeps(t)

    def reset(self, t0: float, x0: torch.Tensor) -> None:
        self.library.reset(t0, x0)
        if self.fast is not None:
            self.fast.reset()  # resets the module too
        else:
            self.module.reset()

    def __call__(self, t: float, x: torch.Tensor):
        lib = self.library
        k = lib.chain.schedule.index(t)
        if k < 0 or k != lib.chain.window:  # window start: the library's step (gains, LP)
            u, info = lib(t, x)
            if k >= 0 and self.fast is not None:
                self.fast.start_window(k, float(t), x, lib.chain.gains[0])
                self.fast.window_step(float(t), x)  # its margin history
            elif k >= 0:
                self.module.start_window(k, float(t), x, lib.chain.gains[0])
                self.module.window_step(float(t), x, info["u_nom"])  # its margin history
            return u, info
        if self.fast is not None:
            u, slack, infeasible, failed, h1, eta, u_nom = self.fast.window_step(float(t), x)
        else:
            u_nom = self.module.nominal(float(t), x)
            u, slack, infeasible, failed, h1, eta = self.module.window_step(float(t), x, u_nom)
        return u, {
            "u_nom": u_nom,
            "h": h1,
            "slack": slack,
            "infeasible": infeasible,
            "cap_active": lib.chain.cap_active(t),
            "eta": eta,
            "gain_violated": lib.chain.gain_violated,
            "qp_failed": failed,
            **lib._window_diag,
        }


def fuse(controller, *, backend: str = "torchscript"):
    """:class:`FusedFilterController` of ``controller`` if the artefact can hold it and no
    gradient is needed (autograd off), else ``controller`` itself. ``backend="numba"`` without
    numba installed: a warning and the TorchScript step (module docstring)."""
    if backend not in STEP_BACKENDS:
        raise ConfigError(expected("step_backend", f"one of {STEP_BACKENDS}", backend))
    if not isinstance(controller, SafetyFilterController) or torch.is_grad_enabled():
        return controller
    if backend == "numba":
        from ptsf_torch.control.numba_step import numba_available

        if not numba_available():
            log.warning(
                "step_backend=numba: numba is not installed ([fast] extra); TorchScript step"
            )
            backend = "torchscript"
    try:
        return FusedFilterController(controller, backend=backend)
    except ConfigError:
        return controller
