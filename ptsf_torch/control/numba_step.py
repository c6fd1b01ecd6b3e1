"""The exported controller's step as a numba kernel: :class:`NumbaController`.

A second implementation of the in-window step of :class:`~ptsf_torch.control.export.ExportedController`
(nominal PD, two-link f and g, the Kronecker GP mean and bound or the oracle's d, the n = 2 chain
with the capped phi, the sampled-data margin, the enumerated QP with its slack relaxation) as one
``@njit`` loop over the R robots (control.numba_kernel), held to the TorchScript step by
whole-step parity along closed-loop rollouts (<= 1e-9 N m, tests/control/test_numba_step.py).

**One source of the numbers.** :func:`pack` reads every parameter from the module's buffers and
attributes (an ``ExportedController``, its scripted form, or an artefact loaded with
``torch.jit.load``), so the kernel runs exactly what the artefact holds.

**Window starts stay on the TorchScript path**: :class:`NumbaController` calls the module's
``start_window`` (gains by the artefact's rule, or the host's ``c1``; the phi cap's bisection)
and reads the gains and cap back; the steps inside a window, the window's first step included,
run in the kernel. The sampled-data margin's history is the wrapper's own.

**Optional.** numba comes with the ``[fast]`` extra; without it :func:`require_numba` raises a
ConfigError naming it, and studies (``sim.step_backend=numba``) fall back to the TorchScript step
with a warning. Compilation is cached on disk (``cache=True``, numba's ``__pycache__``): the first
call in a fresh environment compiles for ~10-30 s on a 2-core machine, later processes load it.

Shapes: ``x (R, 4)`` float64 CPU, ``u (R, 2)``; ``slack (R, d_h)``, ``infeasible``, ``failed (R,)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ptsf_torch.core.exceptions import ConfigError, ShapeError, expected

__all__ = ["NumbaController", "KernelArgs", "numba_available", "pack", "require_numba"]

EXTRA_HINT = 'install it with pip install -e ".[fast]" (or pip install "ptsf_torch[fast]")'


def numba_available() -> bool:
    """Whether numba can be imported (the ``[fast]`` extra)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def require_numba():
    """The kernel module (control.numba_kernel), or a ConfigError naming the ``[fast]`` extra
    and the fallback."""
    try:
        from ptsf_torch.control import numba_kernel
    except ImportError as err:
        raise ConfigError(
            "step_backend: the 'numba' step needs numba; "
            + EXTRA_HINT
            + ", or use the TorchScript step (step_backend='torchscript', the exported module)"
        ) from err
    return numba_kernel


def _np(t: torch.Tensor, shape=None) -> np.ndarray:
    """A contiguous float64 (or the tensor's integer / bool) numpy copy, optionally reshaped."""
    a = np.ascontiguousarray(t.detach().cpu().numpy())
    return np.ascontiguousarray(a.reshape(shape)) if shape is not None else a.copy()


@dataclass
class KernelArgs:
    """The kernel's parameter arrays (control.numba_kernel's layout), read from a module."""

    P: np.ndarray
    F: np.ndarray
    arrays: tuple  # ref ... at_max, in the kernel's argument order
    m: int
    dh: int
    runs: int
    any_runs: bool


def _gp_arrays(module, m: int) -> tuple:
    """axis0, axis1, Q0, Q1, D (n0, n1), alpha (R, m, n0, n1), prior, gamma, scale (R, m)."""
    if not bool(module.has_gp):
        z = np.zeros(1)
        return (
            z,
            z,
            np.zeros((1, 1)),
            np.zeros((1, 1)),
            np.zeros((1, 1)),
            np.zeros((1, m, 1, 1)),
            *(np.zeros((1, m)) for _ in range(3)),
        )
    axis0, axis1 = _np(module.axis0), _np(module.axis1)
    n0, n1 = axis0.size, axis1.size
    alpha = _np(module.alpha_gp)
    R = alpha.shape[0]
    alpha = np.ascontiguousarray(alpha.reshape(R, m, n0, n1))
    per_run = [
        np.ascontiguousarray(np.broadcast_to(_np(getattr(module, n)).reshape(-1, m), (R, m)))
        if getattr(module, n).numel() > 1
        else np.full((R, m), float(getattr(module, n).reshape(-1)[0]))
        for n in ("prior", "gamma", "scale")
    ]
    return (
        axis0,
        axis1,
        _np(module.Q0),
        _np(module.Q1),
        _np(module.D, (n0, n1)),
        alpha,
        *per_run,
    )


def _oracle_arrays(module, m: int) -> tuple:
    """dS, dC (m, m), dc (m,), doff (R or 1, m)."""
    if not bool(module.has_oracle):
        return np.zeros((m, m)), np.zeros((m, m)), np.zeros(m), np.zeros((1, m))
    return (
        _np(module.d_S, (m, m)),
        _np(module.d_C, (m, m)),
        _np(module.d_c, (m,)),
        _np(module.d_offset, (-1, m)),
    )


def pack(module) -> KernelArgs:
    """The kernel's arguments from an ExportedController (eager, scripted or loaded from an
    artefact file): every number is the module's."""
    m, dh = int(module.m), int(module.dh)
    if m != 2:
        raise ConfigError(expected("module.m", "2 inputs (the two-link arm's kernel)", m))
    qp = module.qp
    windows = [v for pair in zip(module.t0s, module.Ts, strict=True) for v in pair]
    P = np.array(
        [*module.k[:5], *module.ls[:2], module.s2]
        + [module.sqrt_beta, module.nu0, module.drift, qp.rho, qp.feas_tol, qp.mult_tol]
        + [qp.singular_tol, module.alpha, *windows],
        dtype=np.float64,
    )
    flags = ("has_gp", "use_bound", "has_scale", "x1_input", "has_oracle", "has_offset")
    F = np.array([int(bool(getattr(module, f))) for f in flags + ("margin_on",)], dtype=np.int64)
    ref = np.stack(
        [_np(getattr(module, f"ref_{n}"), (m,)) for n in ("amplitude", "frequency", "phase")]
        + [_np(module.ref_offset, (m,))]
    )
    qp_arrays = (
        _np(qp.lo),
        _np(qp.hi),
        _np(qp.G_box, (-1, m)),
        _np(qp.h_box, (-1,)),
        _np(qp.index).astype(np.int64),
        _np(qp.usedf),
        _np(qp.pad),
        _np(qp.penalised).astype(np.bool_),
        _np(qp.at_min).astype(np.bool_),
        _np(qp.at_max).astype(np.bool_),
    )
    arrays = (
        ref,
        _np(module.kgains, (2, m)),
        _np(module.normals, (dh, m)),
        _np(module.offsets, (dh,)),
        *_gp_arrays(module, m),
        *_oracle_arrays(module, m),
        *qp_arrays,
    )
    return KernelArgs(P, F, arrays, m, dh, int(module.runs), bool(module.any_runs))


class NumbaController:
    """The exported controller with its in-window step in numba: ``u, slack, infeasible, failed
    = ctrl(t, x)`` as the artefact's ``forward`` (module docstring of control.export: the same
    checks, fallback u and failed rows), and ``window_step(t, x)`` for the studies' fused step.

    ``module``: an ExportedController, its scripted form or a loaded artefact (the window starts
    run there, :func:`load`); ``checked=False`` skips the form checks of ``x`` (the bench's
    floor)."""

    def __init__(self, module, *, checked: bool = True) -> None:
        self.kernel = require_numba().window_step_kernel
        self.module, self.checked = module, checked
        self.args = pack(module)
        self.u_fallback = module.u_fallback.detach().clone()
        self._u_fallback = _np(module.u_fallback)
        self.reset()

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> NumbaController:
        """The artefact at ``path`` (control.export.load_controller, warmed up) in numba."""
        from ptsf_torch.control.export import load_controller

        return cls(load_controller(path), **kwargs)

    def reset(self) -> None:
        """Forget the window, its gains and the margin history (call at a rollout start)."""
        self.module.reset()
        self.window, self.margin_window, self.has_last = -1, -1, False
        self.pending = None
        self._state_rows = -1

    def _rows(self, R: int) -> None:
        """Per-row state for R rows (margin history, gains), fresh when R changes."""
        if R != self._state_rows:
            dh, m = self.args.dh, self.args.m
            self.A_last = np.zeros((R, dh, m))
            self.b_last, self.u_last = np.zeros((R, dh)), np.zeros((R, m))
            self.has_last, self._state_rows = False, R

    def check(self, x) -> None:
        """Refuse an ``x`` that is not a float64 CPU ``(R, 4)`` tensor with the artefact's R."""
        ok = isinstance(x, torch.Tensor) and x.dim() == 2 and x.dtype == torch.float64
        ok = ok and x.device.type == "cpu" and x.shape[1] == 2 * self.args.m
        R = self.args.runs if not self.args.any_runs else (x.shape[0] if ok else -1)
        if self.args.any_runs and self.window >= 0:
            R = self._state_rows
        if not ok or x.shape[0] != R or R < 1:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            form = f"a float64 cpu tensor of shape ({R if R > 0 else 'R'}, {2 * self.args.m})"
            raise ShapeError(expected("x", form, got))

    def start_window(self, k: int, t: float, x: torch.Tensor, c1=None) -> None:
        """Enter window ``k`` through the module (gains, phi cap) and read them back."""
        self.module.start_window(int(k), float(t), x, c1)
        self._adopt(int(k), x.shape[0])
        self.pending = self.module.pending.numpy().copy() if self.module.has_pending else None

    def _adopt(self, k: int, R: int) -> None:
        self._rows(R)
        self.window = k
        self.c1 = _np(self.module.c1)
        self.c2 = _np(self.module.c2)
        self.s_cap = _np(self.module.s_cap)

    def _engage(self, t: float, x: torch.Tensor) -> None:
        """Rows without gains (non-finite state at the window start) whose state is now finite:
        the module's policy gains from this (t, x) and the cap (as the artefact's ``_engage``)."""
        ready = self.pending & np.isfinite(x.numpy()).all(-1)
        if ready.any():
            gain = self.module.policy_gains(float(t), x)
            c1 = torch.where(torch.from_numpy(ready).unsqueeze(-1), gain, torch.from_numpy(self.c1))
            self.module.start_window(self.window, float(t), x, c1)
            self._adopt(self.window, x.shape[0])
            self.pending = self.pending & ~ready
            if not self.pending.any():
                self.pending = None

    def window_step(self, t: float, x: torch.Tensor):
        """The in-window step (after :meth:`start_window`): ``(u, slack, infeasible, failed,
        h1 (R, d_h), eta (R, m), u_nom (R, m))`` with the library's convention for failed rows
        (u NaN, no fallback), as the module's ``window_step`` plus its nominal u."""
        out = self._step(t, x.detach().numpy(), guard=False)
        return tuple(torch.from_numpy(a) for a in out)

    def _step(self, t: float, xn: np.ndarray, *, guard: bool) -> tuple:
        """The kernel on ``xn (R, 4)``: numpy ``(u, slack, infeasible, failed, h1, eta, u_nom)``;
        ``guard``: the artefact's fallback for failed rows."""
        xn = np.ascontiguousarray(xn)  # one compiled layout (a rollout's x may be a view)
        R, m, dh = xn.shape[0], self.args.m, self.args.dh
        u, u_nom, eta = np.empty((R, m)), np.empty((R, m)), np.empty((R, m))
        slack, h1 = np.empty((R, dh)), np.empty((R, dh))
        infeasible, failed = np.empty(R, np.bool_), np.empty(R, np.bool_)
        use_last = self.has_last and self.window == self.margin_window
        self.kernel(
            float(t), self.window, xn, self.args.P, self.args.F, *self.args.arrays,
            self.c1, self.c2, self.s_cap, self.A_last, self.b_last, self.u_last, use_last,
            self._u_fallback, guard, u, slack, infeasible, failed, h1, eta, u_nom,
        )  # fmt: skip
        self.margin_window = self.window
        self.has_last = self.has_last or (self.args.F[6] == 1 and self.args.P[10] > 0)
        return u, slack, infeasible, failed, h1, eta, u_nom

    def __call__(self, t: float, x: torch.Tensor):
        """One control step: ``(u, slack, infeasible, failed)`` as the artefact's forward."""
        if self.checked:
            self.check(x)
        R = x.shape[0]
        if not math.isfinite(t):
            failed = torch.ones(R, dtype=torch.bool)
            slack = torch.full((R, self.args.dh), math.nan, dtype=torch.float64)
            return self.u_fallback.expand(R, self.args.m).clone(), slack, failed, failed
        k = self._index(t)
        if k < 0:
            no = torch.zeros(R, dtype=torch.bool)
            u = self.module.nominal(float(t), x)
            return u, torch.zeros(R, self.args.dh, dtype=torch.float64), no, no
        if k != self.window:
            self.start_window(k, t, x)
        elif self.pending is not None:
            self._engage(t, x)
        u, slack, infeasible, failed = self._step(t, x.numpy(), guard=True)[:4]
        return (
            torch.from_numpy(u),
            torch.from_numpy(slack),
            torch.from_numpy(infeasible),
            torch.from_numpy(failed),
        )

    def _t0(self, k: int) -> float:
        return float(self.args.P[16 + 2 * k])

    def _index(self, t: float) -> int:
        """WindowSchedule.index (as the module's ``index``) without a TorchScript call."""
        k = -1
        for i in range((self.args.P.size - 16) // 2):
            if t >= self._t0(i) - 1e-12:
                k = i
        return k
