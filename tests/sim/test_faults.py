"""Fault injection in the rollout (issue 9): a NaN GP prediction, a singular g(x) and a QP solver
failure in one run are reported with run index and time; with ``on_fault="isolate"`` the other
runs' results are kept (bit-identical to a clean rollout) and the faulted run is frozen and
marked; the QP never crashes the batch."""

from __future__ import annotations

import dataclasses
import functools
import json
import math

import pytest
import torch
from hydra import compose, initialize_config_dir

import ptsf_torch.control.controllers as controllers
from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.runs import load_arrays
from ptsf_torch.app.train import run
from ptsf_torch.core.exceptions import SimulationError
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.robots.base import Manipulator
from ptsf_torch.dynamics.systems import ControlAffineSystem
from ptsf_torch.safety import SafetyQP
from ptsf_torch.sim.metrics import ptsf_metrics, rollout_summary
from ptsf_torch.sim.rollout import Fault, Rollout, concat_rollouts
from ptsf_torch.study.experiment import MonteCarloSetup, run_controllers

D = torch.float64
DT = 1e-3
K_FAULT = 20  # the fault starts at step 20, t = 0.02 s
T_FAULT = K_FAULT * DT
TINY = [
    "+experiment=two_link",
    "runs=3",
    "sim.horizon=0.05",
    "output.figures=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
    "sim.fused_step=false",  # the faults are injected into the library's Python step
]


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=TINY + list(overrides))


@pytest.fixture(scope="module")
def study():
    """A trained tiny study and its clean rollouts (no fault), with the paper's filter (Theorem 1
    gains, no sampled-data margin): its PTSGPC QP is infeasible at window starts, which the
    solver-failure tests need."""
    cfg = _cfg(
        "safety.gains.kind=theorem1",
        "safety.sampled_data.constant=0.0",
        "safety.sampled_data.drift_factor=0.0",
    )
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    clean = run_controllers(setup, specs)
    return setup, specs, clean


@pytest.fixture
def clock(monkeypatch):
    """Every controller built by MonteCarloSetup publishes the current step time in clock["t"]
    (the injected faults switch on at T_FAULT) and the controller itself in clock["ctrl"]."""
    state = {"t": -1.0}
    build = MonteCarloSetup.controller

    class Clocked:
        def __init__(self, ctrl):
            self.ctrl = ctrl

        def reset(self, t0, x0):
            self.ctrl.reset(t0, x0)

        def __call__(self, t, x):
            state["t"] = t
            return self.ctrl(t, x)

    def controller(self, spec):
        ctrl = build(self, spec)
        state["ctrl"] = ctrl
        return Clocked(ctrl)

    monkeypatch.setattr(MonteCarloSetup, "controller", controller)
    return state


def _isolating(setup):
    return dataclasses.replace(setup, on_fault="isolate", timings={})


def _assert_isolated(ro: Rollout, clean: Rollout, run: int, k: int, what: str):
    """Run ``run`` frozen from step k (input 0, state at its last finite value), recorded; every
    other run and run ``run`` before the fault bit-identical to the clean rollout."""
    R = ro.runs
    expect = torch.zeros(R, dtype=torch.bool)
    expect[run] = True
    assert torch.equal(ro.info["fault"], expect)
    assert ro.info["fault_time"][run] == pytest.approx(ro.t[k].item(), abs=1e-12)
    assert torch.isnan(ro.info["fault_time"][~expect]).all()
    assert len(ro.faults) == 1 and ro.faults[0].run == run and what in ro.faults[0].what
    assert f"run {run} at t = " in str(ro.faults[0])
    others = ~expect
    assert torch.equal(ro.x[others], clean.x[others]) and torch.equal(ro.u[others], clean.u[others])
    assert torch.equal(ro.x[run, : k + 1], clean.x[run, : k + 1])
    assert torch.equal(ro.u[run, :k], clean.u[run, :k])
    assert (ro.u[run, k:] == 0).all()
    assert (ro.x[run, k:] == ro.x[run, k]).all() and torch.isfinite(ro.x).all()


# ----------------------------------------------------------------------------- NaN GP prediction
def _nan_gp(monkeypatch, gp, clock, run=1):
    posterior = gp.posterior

    def patched(x, return_var=True):
        mean, var = posterior(x, return_var)
        if clock["t"] >= T_FAULT - 1e-12 and mean.shape[0] == 3:
            mean = mean.clone()
            mean[run] = math.nan
        return mean, var

    monkeypatch.setattr(gp, "posterior", patched)


def test_nan_gp_prediction_raises_naming_run_and_time(study, clock, monkeypatch):
    setup, specs, _ = study
    _nan_gp(monkeypatch, setup.gp, clock)
    with pytest.raises(SimulationError, match=r"run 1 at t = 0\.02 s"):
        run_controllers(dataclasses.replace(setup, timings={}), {"ptsgpc": specs["ptsgpc"]})


def test_nan_gp_prediction_isolated(study, clock, monkeypatch):
    setup, specs, clean = study
    _nan_gp(monkeypatch, setup.gp, clock)
    ro = run_controllers(_isolating(setup), {"ptsgpc": specs["ptsgpc"]})["ptsgpc"]
    _assert_isolated(ro, clean["ptsgpc"], 1, K_FAULT, "qp_failed")
    assert ro.info["qp_failed"][1, K_FAULT] and not ro.info["qp_failed"][[0, 2]].any()


# ----------------------------------------------------------------------------- singular g(x)
def _singular_mass_matrix(monkeypatch, robot, clock, run=2):
    terms = robot.dynamics_terms

    def patched(q, dq):
        M, C, G = terms(q, dq)
        if clock["t"] >= T_FAULT - 1e-12 and M.shape[0] == 3:
            M = M.clone()
            M[run] = torch.ones(2, 2, dtype=M.dtype)  # singular: g = M^-1 does not exist
        return M, C, G

    monkeypatch.setattr(robot, "dynamics_terms", patched)
    # the plant's closed-form TwoLinkArm.dynamics does not call dynamics_terms: the faulted run's
    # row comes from the generic f + g u + d, which does (the others stay the closed form)
    closed, generic = robot.dynamics, functools.partial(ControlAffineSystem.dynamics, robot)

    def dynamics(x, u, d=None):
        out = closed(x, u, d)
        if clock["t"] >= T_FAULT - 1e-12 and x.shape[0] == 3:
            out = out.clone()
            out[run] = generic(x, u, d)[run]
        return out

    monkeypatch.setattr(robot, "dynamics", dynamics)
    # the same for the controllers' f and g: the closed form (robots.two_link_terms) does not
    # call dynamics_terms either; the faulted run's row comes from the Cholesky form, which does
    closed_fg, generic_fg = robot.f_and_g, functools.partial(Manipulator.f_and_g, robot)

    def f_and_g(x):
        f, g = closed_fg(x)
        if clock["t"] >= T_FAULT - 1e-12 and x.shape[0] == 3:
            bad_f, bad_g = generic_fg(x)
            f, g = f.clone(), g.clone()
            f[run], g[run] = bad_f[run], bad_g[run]
        return f, g

    monkeypatch.setattr(robot, "f_and_g", f_and_g)


def test_singular_g_in_filter_isolated(study, clock, monkeypatch):
    setup, specs, clean = study
    _singular_mass_matrix(monkeypatch, setup.system, clock)
    with pytest.raises(SimulationError, match=r"run 2 at t = 0\.02 s"):
        run_controllers(dataclasses.replace(setup, timings={}), {"ptsc": specs["ptsc"]})
    ro = run_controllers(_isolating(setup), {"ptsc": specs["ptsc"]})["ptsc"]
    _assert_isolated(ro, clean["ptsc"], 2, K_FAULT, "qp_failed")


def test_singular_g_without_filter_is_a_state_fault(study, clock, monkeypatch):
    """The nominal controller's input stays finite: the plant's next state is the fault."""
    setup, specs, clean = study
    _singular_mass_matrix(monkeypatch, setup.system, clock)
    ro = run_controllers(_isolating(setup), {"nominal": specs["nominal"]})["nominal"]
    assert ro.faults == [Fault(2, pytest.approx(T_FAULT + DT), "non-finite state 'x'")]
    assert ro.info["fault_time"][2] == pytest.approx(T_FAULT + DT)
    others = torch.tensor([True, True, False])
    assert torch.equal(ro.x[others], clean["nominal"].x[others])
    assert (ro.x[2, K_FAULT:] == clean["nominal"].x[2, K_FAULT]).all()  # frozen at t_fault


def test_generic_manipulator_singular_mass_matrix_does_not_raise():
    """Manipulator.f_and_g (one Cholesky of M per run): a singular M in one run gives NaN there
    only, instead of a LinAlgError for the whole batch."""
    arm = TwoLinkArm()
    x = torch.randn(3, 4, dtype=D, generator=torch.Generator().manual_seed(0))
    terms = arm.dynamics_terms

    def singular(q, dq):
        M, C, G = terms(q, dq)
        M = M.clone()
        M[1] = torch.ones(2, 2, dtype=D)
        return M, C, G

    f0, g0 = Manipulator.f_and_g(arm, x)
    arm.dynamics_terms = singular
    f, g = Manipulator.f_and_g(arm, x)
    assert torch.isnan(f[1]).all() and torch.isnan(g[1]).all()
    assert torch.equal(f[[0, 2]], f0[[0, 2]]) and torch.equal(g[[0, 2]], g0[[0, 2]])


# ----------------------------------------------------------------------------- solver failure
def _problems(B=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(B, 3, 2, generator=gen, dtype=D)
    b = torch.randn(B, 3, generator=gen, dtype=D)
    u_nom = 3 * torch.randn(B, 2, generator=gen, dtype=D)
    # problem 1: infeasible (a u >= 1 and -a u >= 1)
    A[1, 0], A[1, 1], b[1, :2] = torch.tensor([1.0, 0.5]), torch.tensor([-1.0, -0.5]), 1.0
    return A, b, u_nom


def _failing_layer(qp, bad_u_nom, mode):
    """Wrap qp.layer: any call containing the problem whose u_nom is ``bad_u_nom`` raises
    (mode "raise") or returns NaN for that problem (mode "nan")."""
    qp.method = "active_set"  # the solver path (the default enumeration calls no solver)
    layer = qp.layer

    def patched(A, b, u_nom):
        hit = (u_nom == bad_u_nom).all(-1)
        if hit.any() and mode == "raise":
            raise RuntimeError("injected solver failure")
        sol, slack = layer(A, b, u_nom)
        if hit.any():
            sol = torch.where(hit[:, None], torch.full_like(sol, math.nan), sol)
        return sol, slack

    qp.layer = patched


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_qp_solver_failure_on_infeasible_problem_is_marked_not_raised(mode):
    A, b, u_nom = _problems()
    ref = SafetyQP(num_inputs=2, num_constraints=3, method="active_set")(A, b, u_nom)
    assert ref.infeasible[1] and not ref.failed.any()
    qp = SafetyQP(num_inputs=2, num_constraints=3)
    _failing_layer(qp, u_nom[1], mode)
    with pytest.warns(RuntimeWarning, match="one at a time") if mode == "raise" else _nothing():
        res = qp(A, b, u_nom)
    assert res.failed.tolist() == [False, True, False, False, False, False]
    assert res.infeasible[1] and torch.isnan(res.u[1]).all() and torch.isnan(res.slack[1]).all()
    keep = torch.tensor([True, False, True, True, True, True])
    assert torch.equal(res.u[keep], ref.u[keep]) and torch.equal(res.infeasible, ref.infeasible)


def test_qp_solver_failure_on_feasible_problem_is_recovered_exactly():
    """The active-set fallback solves a feasible problem the solver failed on exactly."""
    A, b, u_nom = _problems()
    ref = SafetyQP(num_inputs=2, num_constraints=3, method="active_set")(A, b, u_nom)
    j = int((~ref.infeasible).nonzero()[0])
    qp = SafetyQP(num_inputs=2, num_constraints=3)
    _failing_layer(qp, u_nom[j], "nan")
    res = qp(A, b, u_nom)
    assert not res.failed.any() and not res.infeasible[j]
    assert torch.allclose(res.u[j], ref.u[j], rtol=1e-10, atol=1e-10)


def test_qp_non_finite_problem_is_never_passed_to_the_solver():
    A, b, u_nom = _problems()
    ref = SafetyQP(num_inputs=2, num_constraints=3, method="active_set")(A, b, u_nom)
    A = A.clone()
    A[3, 0, 0] = math.nan
    b = b.clone()
    b[4, 1] = math.inf
    qp = SafetyQP(num_inputs=2, num_constraints=3, method="active_set")
    seen = []
    layer = qp.layer

    def spy(A_, b_, u_):
        seen.append(bool(torch.isfinite(A_).all() and torch.isfinite(b_).all()))
        return layer(A_, b_, u_)

    qp.layer = spy
    res = qp(A, b, u_nom)
    assert all(seen)
    assert res.failed.tolist() == [False, False, False, True, True, False]
    assert res.infeasible[3] and res.infeasible[4] and torch.isnan(res.u[[3, 4]]).all()
    keep = torch.tensor([True, True, True, False, False, True])
    assert torch.equal(res.u[keep], ref.u[keep])


def test_solver_failure_in_rollout_isolated(study, clock, monkeypatch):
    """The layer fails (raises for any batch holding the problem) for one run from a step where
    that run's QP is infeasible (so the active-set fallback cannot rescue it)."""
    setup, specs, clean = study
    build = MonteCarloSetup.controller  # the clock's patched builder

    def solver_path(self, spec):  # the clean reference on the same (solver) path
        wrapped = build(self, spec)
        clock["ctrl"].qp.method = "active_set"
        return wrapped

    monkeypatch.setattr(MonteCarloSetup, "controller", solver_path)
    clean = run_controllers(setup, {"ptsgpc": specs["ptsgpc"]})
    infeasible = clean["ptsgpc"].info["infeasible"]
    run, k = (int(v) for v in infeasible[:, K_FAULT:].nonzero()[0])
    k += K_FAULT
    t_k = float(clean["ptsgpc"].t[k])

    def controller(self, spec):
        wrapped = build(self, spec)
        ctrl = clock["ctrl"]
        nominal, state = ctrl.nominal, {}

        def spy(t, x):
            u = nominal(t, x)
            state["u"] = u[run].clone() if t >= t_k - 1e-12 else torch.full((2,), math.nan)
            return u

        ctrl.nominal = spy
        ctrl.qp.method = "active_set"  # the solver path (the default enumeration calls no solver)
        qp_layer = ctrl.qp.layer

        def layer(A, b, u_nom):
            if (u_nom == state["u"]).all(-1).any():
                raise RuntimeError("injected solver failure")
            return qp_layer(A, b, u_nom)

        ctrl.qp.layer = layer
        return wrapped

    monkeypatch.setattr(MonteCarloSetup, "controller", controller)
    with pytest.warns(RuntimeWarning, match="solving them one at a time"):
        ro = run_controllers(_isolating(setup), {"ptsgpc": specs["ptsgpc"]})["ptsgpc"]
    _assert_isolated(ro, clean["ptsgpc"], run, k, "qp_failed")


# ----------------------------------------------------------------------------- metrics, run()
def _nothing():
    import contextlib

    return contextlib.nullcontext()


def test_metrics_count_faulted_runs_as_not_satisfied():
    t = torch.linspace(0, 2, 21, dtype=D)
    h = torch.ones(4, 21, 1, dtype=D)  # every run safe throughout
    from ptsf_torch.safety import WindowSchedule

    sched = WindowSchedule([(0.0, 1.0), (1.0, 1.0)], 1.0)
    fault_time = torch.tensor([math.nan, 1.5, 0.5, math.nan], dtype=D)
    m = ptsf_metrics(h, t, sched, 1e-3, fault_time)
    # run 2 faulted in window 1, run 1 in window 2: window 1 keeps run 1's result
    assert m["ptsf_rate"] == [0.75, 0.5]
    assert any("2 run(s) faulted" in n for n in m["notes"])
    h[2, 10:] = -5.0  # the faulted run's frozen values are not in min_h
    assert ptsf_metrics(h, t, sched, 1e-3, fault_time)["min_h"] == [1.0]


def test_rollout_summary_reports_faulted_runs():
    R, T = 3, 5
    t = torch.linspace(0, 0.5, T + 1, dtype=D)
    x = torch.zeros(R, T + 1, 4, dtype=D)
    u = torch.ones(R, T, 2, dtype=D)
    u[1, 2:] = 0.0
    x[1] = 100.0  # frozen junk of the faulted run, not in the RMSE
    info = {
        "infeasible": torch.zeros(R, T, dtype=torch.bool),
        "fault": torch.tensor([False, True, False]),
        "fault_time": torch.tensor([math.nan, 0.2, math.nan], dtype=D),
    }
    ro = Rollout(t, x, u, info, [Fault(1, 0.2, "non-finite control input 'u'")])
    from ptsf_torch.safety import WindowSchedule

    s = rollout_summary(
        ro, x[..., :1] + 1, torch.zeros(T + 1, 2, dtype=D), 2, WindowSchedule([(0.0, 0.3)]), 1e-3
    )
    assert s["faulted_runs"] == [{"run": 1, "time": 0.2, "what": "non-finite control input 'u'"}]
    assert s["tracking_rmse"] == 0.0 and s["max_abs_u"] == 1.0
    assert s["ptsf_rate"] == [2 / 3]


def test_concat_rollouts_renumbers_faults():
    t = torch.arange(3, dtype=D)

    def part(R, faults):
        info = {"fault": torch.zeros(R, dtype=torch.bool), "fault_time": torch.zeros(R, dtype=D)}
        return Rollout(
            t, torch.zeros(R, 3, 1, dtype=D), torch.zeros(R, 2, 1, dtype=D), info, faults
        )

    ro = concat_rollouts([part(2, [Fault(1, 1.0, "a")]), part(3, [Fault(0, 0.0, "b")])])
    assert ro.runs == 5 and [(f.run, f.time) for f in ro.faults] == [(2, 0.0), (1, 1.0)]


def test_train_run_reports_faulted_runs_in_metrics_json(tmp_path, monkeypatch):
    """End to end: on_fault=isolate, a NaN GP prediction for run 1 of ptsgpc from step 20."""
    call = controllers.GPModel.__call__

    def patched(self, x):
        self.calls = getattr(self, "calls", 0) + 1
        mean, eta = call(self, x)
        if self.calls > K_FAULT:
            mean = mean.clone()
            mean[1] = math.nan
        return mean, eta

    monkeypatch.setattr(controllers.GPModel, "__call__", patched)
    metrics = run(_cfg("sim.on_fault=isolate"), tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    faulted = saved["controllers"]["ptsgpc"]["faulted_runs"]
    assert [(f["run"], f["time"]) for f in faulted] == [(1, pytest.approx(T_FAULT))]
    assert all(not saved["controllers"][c]["faulted_runs"] for c in ("nominal", "ptsc", "oracle"))
    arrays = load_arrays(tmp_path / "rollouts.npz")
    assert arrays["ptsgpc/fault"].tolist() == [False, True, False]
    assert arrays["ptsgpc/qp_failed"].sum() == saved["controllers"]["ptsgpc"]["qp_failed_steps"]
    assert metrics["controllers"]["ptsgpc"]["faulted_runs"] == faulted


def test_fused_step_isolates_a_faulted_run():
    """With sim.fused_step (the default) a run whose state turns non-finite (d NaN in run 2 in
    the step from T_FAULT) is frozen and recorded; the fused controller's other runs stay
    bit-identical to the clean fused rollout (every operation of the scripted step is per run)."""
    from ptsf_torch.control.fused import FusedFilterController

    cfg = _cfg("sim.fused_step=true")
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    chosen = {"ptsgpc": specs["ptsgpc"]}
    assert isinstance(setup.simulated_controller(chosen["ptsgpc"]), FusedFilterController)
    clean = run_controllers(setup, chosen)["ptsgpc"]
    d_true, calls = setup.d_true, {"n": 0}

    def faulty(x):  # the plant's 4 RK4 evaluations per step: step K_FAULT is calls 80-83
        d = d_true(x)
        calls["n"] += 1
        if calls["n"] > 4 * K_FAULT:
            d = d.clone()
            d[2] = math.nan
        return d

    ro = run_controllers(dataclasses.replace(_isolating(setup), d_true=faulty), chosen)["ptsgpc"]
    assert ro.faults == [Fault(2, pytest.approx(T_FAULT + DT), "non-finite state 'x'")]
    others = torch.tensor([True, True, False])
    assert torch.equal(ro.x[others], clean.x[others]) and torch.equal(ro.u[others], clean.u[others])
    assert torch.equal(ro.x[2, : K_FAULT + 1], clean.x[2, : K_FAULT + 1])
    assert (ro.x[2, K_FAULT:] == clean.x[2, K_FAULT]).all()  # frozen at t_fault
