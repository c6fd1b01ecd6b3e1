"""Batched fixed-step rollouts of R Monte Carlo runs at once.

The control is computed once per step from the sampled state and held over the step (zero-order
hold, control period = dt), then the true plant x' = F(x, u) (known model + unknown d) is
integrated with classical RK4 (or explicit Euler):

    k1 = F(x, u), k2 = F(x + dt/2 k1, u), k3 = F(x + dt/2 k2, u), k4 = F(x + dt k3, u)
    x+ = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)

All runs advance together as one tensor program; the only Python loop is over time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import torch

from ptsf_torch.core.checks import check_last_dim, check_positive
from ptsf_torch.core.exceptions import ConfigError, ShapeError, SimulationError, expected
from ptsf_torch.core.progress import progress as progress_bar

__all__ = [
    "Controller",
    "Fault",
    "Rollout",
    "SteppedPlant",
    "rollout",
    "concat_rollouts",
    "initial_states",
    "integrator_step",
    "between_samples",
]

ON_FAULT = ("raise", "isolate")


class SteppedPlant(Protocol):
    """A true plant that advances the state itself (another simulator, e.g.
    sim.mujoco_plant.MujocoPlant) instead of being integrated by :data:`INTEGRATORS`:
    ``step(x (R, m*n), u (R, m), dt) -> x (R, m*n)`` under u held over dt. :func:`rollout`
    calls ``reset(t0, x0)`` first; ``fine_states()`` (optional) returns the states it passed
    between the samples ``(R, T, s - 1, m*n)`` (or None), kept as ``Rollout.derived["x_fine"]``
    for the between-samples re-check."""

    def reset(self, t0: float, x0: torch.Tensor) -> None: ...

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor: ...

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor: ...


class Controller(Protocol):
    """``u, info = controller(t, x)`` with ``x (R, m*n)``, ``u (R, m)`` and ``info`` a dict of
    per-run diagnostics ``(R, ...)`` (``"u_nom"`` among them for filters). ``reset`` is called
    once before the first step."""

    def reset(self, t0: float, x0: torch.Tensor) -> None: ...

    def __call__(
        self, t: float, x: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]: ...


@dataclass(frozen=True)
class Fault:
    """A run that turned non-finite (``on_fault="isolate"``): run index, time [s] and what."""

    run: int
    time: float
    what: str

    def __str__(self) -> str:
        return f"run {self.run} at t = {self.time:.6g} s: {self.what}"

    def as_dict(self) -> dict[str, object]:
        return {"run": self.run, "time": self.time, "what": self.what}


@dataclass
class Rollout:
    """Recorded trajectories. ``t (T+1,)``, ``x (R, T+1, m*n)``, ``u (R, T, m)``; ``info[k]
    (R, T, ...)`` holds the controller's diagnostics at the start of each step, and with
    ``on_fault="isolate"`` the per-run fault record ``info["fault"] (R,)`` bool and
    ``info["fault_time"] (R,)`` (the time the run was frozen, NaN if never; see
    :func:`rollout`). ``faults`` lists them readably."""

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    info: dict[str, torch.Tensor] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)
    #: quantities derived from the record where it was simulated (a study's worker process:
    #: the barrier values and the between-samples facts, study.experiment); not saved
    derived: dict[str, object] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return self.x.shape[0]

    def to_numpy(self, prefix: str = "") -> dict[str, object]:
        arrays = {f"{prefix}t": self.t, f"{prefix}x": self.x, f"{prefix}u": self.u}
        arrays.update({f"{prefix}{k}": v for k, v in self.info.items()})
        return {k: v.detach().cpu().numpy() for k, v in arrays.items()}


def rk4_step(dynamics, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """Classical Runge-Kutta 4 with u held over the step."""
    k1 = dynamics(x, u)
    k2 = dynamics(x + 0.5 * dt * k1, u)
    k3 = dynamics(x + 0.5 * dt * k2, u)
    k4 = dynamics(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(dynamics, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """Forward Euler."""
    return x + dt * dynamics(x, u)


#: integrator name -> step(dynamics, x, u, dt) (a new scheme is one function and one entry)
INTEGRATORS: dict[str, Callable[..., torch.Tensor]] = {"rk4": rk4_step, "euler": euler_step}


def integrator_step(
    dynamics: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    u: torch.Tensor,
    dt: float,
    method: str = "rk4",
) -> torch.Tensor:
    """One step of ``x' = dynamics(x, u)`` with ``u`` held constant; ``x (..., mn)``;
    ``method`` a key of :data:`INTEGRATORS`. A plant with a ``<method>_step(x, u, dt)`` (e.g.
    robots.two_link_plant's scripted RK4, the same operations) takes the step itself; a
    :class:`SteppedPlant` (``step(x, u, dt)``, e.g. sim.mujoco_plant's) takes every step, with
    its own integrator whatever ``method``."""
    step = INTEGRATORS.get(method)
    if step is None:
        raise ConfigError(expected("method", f"one of {sorted(INTEGRATORS)}", method))
    own = getattr(dynamics, "step", None)  # a simulator that advances the state itself
    if own is not None:
        return own(x, u, dt)
    fused = getattr(dynamics, f"{method}_step", None)  # a plant's own (scripted) step
    return fused(x, u, dt) if fused is not None else step(dynamics, x, u, dt)


def _check_sampling_period(controller, dt: float) -> None:
    """One dt: a controller built for a sampling period (``controller.dt``, e.g. the safety
    filter's BarrierChain) runs only in a rollout with that step. A mismatch changed results
    silently before (min h 6.98e-4 -> 3.81e-3 with the chain at 1e-3 and the rollout at 2e-3)."""
    period = getattr(controller, "dt", None)
    if period is not None and not math.isclose(float(period), float(dt), rel_tol=1e-12):
        raise ConfigError(
            expected(
                "dt",
                f"the controller's sampling period {period} (the dt its BarrierChain was built "
                "with; build the chain and the rollout with one dt)",
                dt,
            )
        )


def _check_finite(name: str, value: torch.Tensor, t: float, what: str, info=None) -> None:
    finite = torch.isfinite(value.reshape(value.shape[0], -1)).all(dim=1)
    if not bool(finite.all()):
        runs = (~finite).nonzero().flatten().tolist()
        causes = _causes(info, runs[0], value.shape[0]) if info else []
        cause = f" ({', '.join(causes)})" if causes else ""
        raise SimulationError(
            f"non-finite {what} '{name}' in run {runs[0]} at t = {t:.6g} s{cause} "
            f"({len(runs)} run(s) affected: {runs[:10]}; sim.on_fault=isolate freezes such "
            "runs and keeps the others)"
        )


def _causes(info: dict, r: int, R: int) -> list[str]:
    """The controller's diagnostics of run ``r`` that are non-finite or a set ``*failed`` flag."""
    causes = []
    for name, value in info.items():
        if not (isinstance(value, torch.Tensor) and value.ndim and value.shape[0] == R):
            continue
        if value.dtype == torch.bool:
            if name.endswith("failed") and bool(value[r].any()):
                causes.append(name)
        elif not bool(torch.isfinite(value[r].detach()).all()):
            causes.append(f"non-finite {name}")
    return causes


#: the rollout's progress bar: removed when done, redrawn at most twice a second
_BAR = dict(leave=False, mininterval=0.5)


def rollout(
    plant: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    controller: Controller,
    x0: torch.Tensor,
    horizon: float,
    dt: float,
    method: str = "rk4",
    t0: float = 0.0,
    progress: bool = False,
    desc: str = "rollout",
    keep_graph: bool = False,
    on_fault: str = "raise",
) -> Rollout:
    """Simulate ``R`` runs from ``x0 (R, m*n)`` for ``horizon`` seconds with step ``dt``.

    ``plant(x, u)`` is the true state derivative. ``keep_graph`` keeps autograd history through
    time (differentiable rollouts). ``on_fault`` decides what a non-finite control input (at the
    step's time t) or state (at t + dt) of a run does:

    - ``"raise"`` (default): raise :class:`SimulationError` naming the run index, time and
      quantity as soon as it happens;
    - ``"isolate"``: freeze that run and go on with the others. From that step on the run's
      input is recorded and applied as zero and its state stays at its last finite value (the
      controller still sees the frozen state; its diagnostics for the run are recorded as
      returned and are not meaningful after the fault). Every operation of a step is per run,
      so the other runs are unaffected.

    With ``"isolate"``, ``info["fault"] (R,)`` (bool) and ``info["fault_time"] (R,)`` (NaN
    where none) record the frozen runs and ``Rollout.faults`` lists them, sorted by (time, run),
    with the quantity and the controller's diagnostics that were non-finite (or a ``*failed``
    flag set) for the run at that step.
    """
    steps = _check_rollout_inputs(controller, x0, horizon, dt, on_fault)
    t_grid = t0 + dt * torch.arange(steps + 1, dtype=x0.dtype, device=x0.device)
    record = _Record(x0, steps, keep_graph)
    guard = _FaultGuard(x0, isolate=on_fault == "isolate")
    controller.reset(t0, x0)
    if getattr(plant, "step", None) is not None:  # a SteppedPlant: its own state (a delay line)
        plant.reset(t0, x0)
    max_sub = int(getattr(controller, "max_substeps", 1))

    def control(t: float, x: torch.Tensor):
        u, info = controller(t, x)
        return guard.input(u, info, t), info

    x = x0
    with torch.enable_grad() if keep_graph else torch.no_grad():
        for k in progress_bar(range(steps), desc=desc, disable=not progress, **_BAR):
            t = t0 + k * dt
            n_sub = controller.control_substeps(t) if max_sub > 1 else 1
            u, info = control(t, x)
            if max_sub > 1:
                x_next, info = _substeps(plant, control, x, u, info, t, dt, n_sub, max_sub, method)
            else:
                x_next = integrator_step(plant, x, u, dt, method)
            record.step(k, u, info)
            x = guard.state(x, x_next, t + dt)
            record.state(k + 1, x)
    x_rec, u_rec, info_rec = record.finish()
    out = Rollout(t=t_grid, x=x_rec, u=u_rec, info=guard.finish(info_rec), faults=guard.sorted())
    fine = getattr(plant, "fine_states", None)
    x_fine = fine() if fine is not None else None
    if x_fine is not None:
        out.derived["x_fine"] = x_fine
    return out


def _check_rollout_inputs(controller, x0: torch.Tensor, horizon: float, dt: float, on_fault):
    """The arguments of :func:`rollout`, before any step; returns the number of steps."""
    if on_fault not in ON_FAULT:
        raise ConfigError(expected("on_fault", f"one of {list(ON_FAULT)}", on_fault))
    check_positive("dt", dt)
    check_positive("horizon", horizon)
    _check_sampling_period(controller, dt)
    if x0.ndim != 2:
        raise ConfigError(expected("x0", "a tensor of shape (R, m*n)", tuple(x0.shape)))
    steps = int(round(horizon / dt))
    if steps < 1:
        raise ConfigError(expected("horizon", f">= dt = {dt}", horizon))
    return steps


class _FaultGuard:
    """What a non-finite input or state does (``on_fault``): raise at once, or freeze the run
    (``isolate``) and record ``fault (R,)``, ``fault_time (R,)`` and the :class:`Fault` list."""

    def __init__(self, x0: torch.Tensor, *, isolate: bool) -> None:
        R = x0.shape[0]
        self.isolate = isolate
        self.fault = torch.zeros(R, dtype=torch.bool, device=x0.device)
        self.fault_time = torch.full((R,), math.nan, dtype=x0.dtype, device=x0.device)
        self.faults: list[Fault] = []

    def input(self, u: torch.Tensor, info: dict, t: float) -> torch.Tensor:
        if self.isolate:
            return _isolate_input(u, info, t, self.fault, self.fault_time, self.faults)
        _check_finite("u", u, t, "control input", info)
        return u

    def state(self, x: torch.Tensor, x_next: torch.Tensor, t: float) -> torch.Tensor:
        if self.isolate:
            return _isolate_state(x, x_next, t, self.fault, self.fault_time, self.faults)
        _check_finite("x", x_next, t, "state")
        return x_next

    def finish(self, info: dict) -> dict:
        if self.isolate:
            info["fault"], info["fault_time"] = self.fault, self.fault_time
        return info

    def sorted(self) -> list[Fault]:
        return sorted(self.faults, key=lambda f: (f.time, f.run))


class _Record:
    """The states, inputs and diagnostics of a rollout: preallocated ``(R, T, ...)`` tensors, or
    lists stacked at the end when autograd history is kept (``keep_graph``)."""

    def __init__(self, x0: torch.Tensor, steps: int, keep_graph: bool) -> None:
        self.steps, self.keep_graph = steps, keep_graph
        self.u: list | torch.Tensor | None = [] if keep_graph else None
        self.info: dict = {}
        if keep_graph:
            self.x: list | torch.Tensor = [x0]
        else:
            self.x = x0.new_empty(x0.shape[0], steps + 1, x0.shape[1])
            self.x[:, 0] = x0

    def step(self, k: int, u: torch.Tensor, info: dict[str, torch.Tensor]) -> None:
        if self.keep_graph:
            self.u.append(u)
            for name, value in info.items():
                self.info.setdefault(name, []).append(value)
            return
        if self.u is None:
            R = u.shape[0]
            self.u = u.new_empty(R, self.steps, u.shape[-1])
            self.info = {n: v.new_empty(R, self.steps, *v.shape[1:]) for n, v in info.items()}
        self.u[:, k] = u
        for name, value in info.items():
            self.info[name][:, k] = value

    def state(self, k: int, x: torch.Tensor) -> None:
        if self.keep_graph:
            self.x.append(x)
        else:
            self.x[:, k] = x

    def finish(self):
        """(x ``(R, T+1, n)``, u ``(R, T, m)``, info ``{name: (R, T, ...)}``)."""
        if not self.keep_graph:
            return self.x, self.u, self.info
        info = {k: torch.stack(v, dim=1) for k, v in self.info.items()}
        return torch.stack(self.x, dim=1), torch.stack(self.u, dim=1), info


def _substeps(plant, control, x, u, info, t, dt, n_sub, max_sub, method):
    """One nominal step of ``dt`` with ``n_sub`` control updates (1 or ``max_sub``; a controller
    asks for them near a window's end, safety.blowup.PhiCap). Returns the state at t + dt and the
    step's diagnostics: those of the first update, boolean flags OR-ed over the updates, and
    ``u_sub (R, max_sub, m)``: the input held on each of the max_sub equal parts of the step."""
    h = dt / n_sub
    inputs = [u]
    x = integrator_step(plant, x, u, h, method)
    for j in range(1, n_sub):
        u_j, info_j = control(t + j * h, x)
        for name, value in info_j.items():
            if value.dtype == torch.bool and name in info:
                info[name] = info[name] | value
        inputs.append(u_j)
        x = integrator_step(plant, x, u_j, h, method)
    u_sub = torch.stack(inputs, 1) if n_sub == max_sub else u.unsqueeze(1).expand(-1, max_sub, -1)
    return x, {**info, "u_sub": u_sub}


def _finite_rows(value: torch.Tensor) -> torch.Tensor:
    """``(R,)``: every entry of the run is finite."""
    return torch.isfinite(value.detach().reshape(value.shape[0], -1)).all(dim=1)


def _isolate_input(u, info, t, fault, fault_time, faults) -> torch.Tensor:
    """``on_fault="isolate"``: record runs whose input is non-finite (in place on ``fault``,
    ``fault_time``, ``faults``) and return the input with every faulted run's row set to zero."""
    new = ~_finite_rows(u) & ~fault
    if bool(new.any()):
        for r in new.nonzero().flatten().tolist():
            causes = _causes(info, r, u.shape[0])
            what = "non-finite control input 'u'"
            faults.append(Fault(r, float(t), what + (f" ({', '.join(causes)})" if causes else "")))
        fault_time[new] = t
        fault |= new
    if not bool(fault.any()):
        return u
    return torch.where(fault.unsqueeze(-1), torch.zeros_like(u), u)


def _isolate_state(x, x_next, t, fault, fault_time, faults) -> torch.Tensor:
    """``on_fault="isolate"``: record runs whose next state is non-finite; faulted runs keep
    their last (finite) state ``x``."""
    new = ~_finite_rows(x_next) & ~fault
    if bool(new.any()):
        for r in new.nonzero().flatten().tolist():
            faults.append(Fault(r, float(t), "non-finite state 'x'"))
        fault_time[new] = t
        fault |= new
    if not bool(fault.any()):
        return x_next
    return torch.where(fault.unsqueeze(-1), x, x_next)


def concat_rollouts(parts: Sequence[Rollout]) -> Rollout:
    """Rollouts of disjoint run sets on the same time grid as one rollout with the runs in the
    given order (fault run indices renumbered accordingly)."""
    if not parts:
        raise ShapeError(expected("parts", "at least one Rollout", parts))
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    for p in parts[1:]:
        if not torch.equal(p.t, first.t) or p.info.keys() != first.info.keys():
            raise ShapeError(
                expected("parts", "rollouts on the same time grid with the same diagnostics", p)
            )
    faults, start = [], 0
    for p in parts:
        faults += [Fault(f.run + start, f.time, f.what) for f in p.faults]
        start += p.runs
    faults.sort(key=lambda f: (f.time, f.run))
    return Rollout(
        t=first.t,
        x=torch.cat([p.x for p in parts]),
        u=torch.cat([p.u for p in parts]),
        info={k: torch.cat([p.info[k] for p in parts]) for k in first.info},
        faults=faults,
    )


def initial_states(
    q_ref0: torch.Tensor,
    runs: int,
    order: int,
    spread: float,
    generator: torch.Generator | None = None,
    randomize: bool = True,
) -> torch.Tensor:
    """Initial states ``(runs, m*order)``: q(0) ~ U[q_d(0) - spread, q_d(0)] per joint (paper:
    spread 1) or exactly q_d(0) when ``randomize`` is false; all higher blocks zero."""
    check_last_dim("q_ref0", q_ref0, q_ref0.shape[-1])
    m = q_ref0.shape[-1]
    q = q_ref0.expand(runs, m).clone()
    if randomize:
        if spread < 0:
            raise ConfigError(expected("spread", "a number >= 0", spread))
        q = q - spread * torch.rand(runs, m, generator=generator, dtype=q.dtype).to(q.device)
    rest = torch.zeros(runs, m * (order - 1), dtype=q.dtype, device=q.device)
    return torch.cat([q, rest], dim=-1)


def between_samples(
    plant: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    u: torch.Tensor,
    dt: float,
    substeps: int = 10,
    method: str = "rk4",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The states between the samples of a recorded rollout under its held inputs: every hold
    interval [t_k, t_k + dt] is re-integrated from the recorded ``x (R, T+1, n)`` with
    ``u (R, T, m)`` held (or ``u (R, T, k, m)``: k inputs held in turn, a controller that updates
    k times per step, ``info["u_sub"]``), in ``substeps`` steps of dt / substeps, all intervals
    at once.

    Returns ``(x_mid (R, T, substeps - 1, n), end_error (R,))``: the states at t_k + j dt /
    substeps, j = 1 .. substeps - 1, and the largest |x_fine(t_k + dt) - x_{k+1}| per run (the
    recorded integrator's error against the finer one; ~1e-8 for the two-link arm under
    PTSGPC with RK4 at 1 ms, measured). A 10x finer
    simulation of the same held inputs, restarted at each recorded sample.
    """
    if not (isinstance(substeps, int) and not isinstance(substeps, bool) and substeps >= 1):
        raise ConfigError(expected("substeps", "an integer >= 1", substeps))
    if u.ndim == 4 and substeps % u.shape[2]:  # u_sub (R, T, k, m): k inputs per step
        raise ConfigError(
            expected(
                "substeps", f"a multiple of the {u.shape[2]} control updates per step", substeps
            )
        )
    h = dt / substeps
    xi, mids = x[:, :-1], []
    with torch.no_grad():
        for j in range(substeps):
            uj = u if u.ndim == 3 else u[:, :, (j * u.shape[2]) // substeps]
            xi = integrator_step(plant, xi, uj, h, method)
            if j < substeps - 1:
                mids.append(xi)
        end_error = (xi - x[:, 1:]).abs().reshape(x.shape[0], -1).amax(-1)
    x_mid = torch.stack(mids, dim=2) if mids else x.new_empty(*u.shape[:2], 0, x.shape[-1])
    return x_mid, end_error
