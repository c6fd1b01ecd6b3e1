"""The enumerated QP (safety.qp_enumerate) against the reference solver path and Clarabel."""

import math

import cvxpy as cp
import numpy as np
import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.core.settings import QP_ACTIVE_TOL
from ptsf_torch.safety import SafetyQP
from ptsf_torch.safety.qp_enumerate import EnumeratedQP, enumeration_size, hard_sets

D = torch.float64
BOXES = {"none": (None, None), "both": (-20.0, 20.0), "lower": (-15.0, None)}


def _problems(seed, B=1000, k=4, m=2, degenerate=True):
    """Random problems over 4 decades of scale; with ``degenerate`` a quarter get duplicated,
    scaled-duplicate or opposite rows (an equality), or rows exactly active at u_nom."""
    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(B, k, m, generator=gen, dtype=D)
    A = A * torch.logspace(-1, 2, B, dtype=D)[torch.randperm(B, generator=gen)][:, None, None]
    b = torch.randn(B, k, generator=gen, dtype=D)
    b = b * torch.logspace(-1, 3, B, dtype=D)[torch.randperm(B, generator=gen)][:, None]
    u_nom = 5 * torch.randn(B, m, generator=gen, dtype=D)
    if degenerate:
        q = B // 8
        A[:q, 1], b[:q, 1] = 3 * A[:q, 0], 3 * b[:q, 0]  # the same constraint twice
        A[q : 2 * q, 1], b[q : 2 * q, 1] = -A[q : 2 * q, 0], -b[q : 2 * q, 0]  # a u = b
        # rows exactly active at u_nom (zero multipliers: degenerate)
        act = (A[2 * q : 3 * q] @ u_nom[2 * q : 3 * q].unsqueeze(-1)).squeeze(-1)
        b[2 * q : 3 * q, :2] = act[:, :2]
        A[3 * q : 4 * q, 2] = A[3 * q : 4 * q, 0] * (1 + 1e-3)  # nearly parallel
    return A, b, u_nom


def _relaxed_objective(A, b, u_nom, u, rho=1e6):
    """||u - u_nom||^2 + rho ||max(0, b_n - A_n u)||^2 on the unit-norm rows ``(B,)``."""
    scale = A.norm(dim=-1)
    s = ((b - (A @ u.unsqueeze(-1)).squeeze(-1)) / scale).clamp_min(0)
    return ((u - u_nom) ** 2).sum(-1) + rho * (s**2).sum(-1)


def _qp(box, method, k=4, m=2):
    lo, hi = BOXES[box]
    return SafetyQP(num_inputs=m, num_constraints=k, u_min=lo, u_max=hi, method=method)


def _clarabel(A, b, u_nom, lo, hi, relaxed, rho=1e6):
    """Independent Clarabel solves (one parametrised cvxpy problem) on the unit-norm rows: the
    hard problem or the quadratic-slack relaxation: ``u (B, m)`` (NaN unless optimal) and the
    status ``(B,)``: 1 optimal, 0 infeasible, -1 not solved (Clarabel's own failure, e.g.
    "inaccurate" on a nearly degenerate problem)."""
    k, m = A.shape[-2:]
    u, s = cp.Variable(m), cp.Variable(k)
    An_p, bn_p, u0_p = cp.Parameter((k, m)), cp.Parameter(k), cp.Parameter(m)
    cons = [An_p @ u + s >= bn_p] if relaxed else [An_p @ u >= bn_p]
    if lo is not None:
        cons.append(u >= lo)
    if hi is not None:
        cons.append(u <= hi)
    obj = cp.sum_squares(u - u0_p) + (rho * cp.sum_squares(s) if relaxed else 0)
    prob = cp.Problem(cp.Minimize(obj), cons)
    out, status = [], []
    for i in range(A.shape[0]):
        scale = np.linalg.norm(A[i].numpy(), axis=1)
        An_p.value, bn_p.value = A[i].numpy() / scale[:, None], b[i].numpy() / scale
        u0_p.value = u_nom[i].numpy()
        try:
            prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        except cp.error.SolverError:
            prob.solve(solver="CLARABEL")
        if prob.status not in ("optimal", "infeasible"):  # inaccurate at tight tolerances
            prob.solve(solver="CLARABEL")
        out.append(u.value if prob.status == "optimal" else np.full(m, np.nan))
        status.append({"optimal": 1, "infeasible": 0}.get(prob.status, -1))
    return torch.tensor(np.stack(out)), torch.tensor(status)


@pytest.mark.parametrize("box", list(BOXES))
@pytest.mark.parametrize("seed", [0, 1])
def test_equals_the_reference_path_on_feasible_and_infeasible_problems(box, seed):
    A, b, u_nom = _problems(seed)
    fast, ref = _qp(box, "enumerate")(A, b, u_nom), _qp(box, "active_set")(A, b, u_nom)
    feasible = ~ref.infeasible
    assert feasible.sum() > 300 and (~feasible).sum() > 100  # both cases exercised
    assert torch.equal(fast.infeasible, ref.infeasible)
    assert not fast.failed.any() and not ref.failed.any()
    err = (fast.u - ref.u).abs() / (1 + ref.u.abs())
    assert err[feasible].max() < 1e-9
    assert (fast.slack[feasible] == 0).all()
    # non-degenerate feasible problems: the same active set
    plain = feasible.clone()
    plain[: A.shape[0] // 2] = False
    assert torch.equal(fast.active[plain], ref.active[plain])
    # infeasible: the exact relaxed optimum. The reference's interior point agrees to ~1e-6 on
    # most; where it does not, it is the worse point of the relaxation (checked against Clarabel
    # in the next test): the enumerated objective is never larger
    lo, hi = BOXES[box]
    assert err[~feasible].median() < 1e-6
    f_fast, f_ref = _relaxed_objective(A, b, u_nom, fast.u), _relaxed_objective(A, b, u_nom, ref.u)
    assert (f_fast[~feasible] <= f_ref[~feasible] * (1 + 1e-12) + 1e-12).all()
    viol = (b - (A @ fast.u.unsqueeze(-1)).squeeze(-1)).clamp_min(0)
    torch.testing.assert_close(fast.slack[~feasible], viol[~feasible], rtol=1e-12, atol=1e-12)
    assert (fast.slack[~feasible].amax(-1) > 0).all()


@pytest.mark.parametrize("box", list(BOXES))
def test_equals_clarabel_on_hard_and_relaxed_problems(box):
    lo, hi = BOXES[box]
    A, b, u_nom = _problems(2, B=240)
    fast = _qp(box, "enumerate")(A, b, u_nom)
    hard, status = _clarabel(A, b, u_nom, lo, hi, relaxed=False)
    feasible = ~fast.infeasible
    # Clarabel fails or wrongly reports infeasibility on at most 2 of 240 (badly scaled,
    # e.g. an optimum near 4e4); there the enumerated u is checked feasible directly
    solved = (status >= 0) & ((status == 1) == feasible)
    assert (~solved).sum() <= 2
    resid = (A @ fast.u.unsqueeze(-1)).squeeze(-1) - b
    assert (resid[feasible & ~solved] >= -1e-9 * (1 + b[feasible & ~solved].abs())).all()
    feasible &= solved
    err = ((fast.u - hard).abs() / (1 + hard.abs())).amax(-1)
    plain = torch.arange(A.shape[0]) >= A.shape[0] // 2  # the non-degenerate half
    assert err[feasible & plain].max() < 1e-9
    assert err[feasible].max() < 1e-6  # Clarabel's own accuracy on degenerate problems
    infeasible = fast.infeasible & solved
    relaxed, status = _clarabel(
        A[infeasible], b[infeasible], u_nom[infeasible], lo, hi, relaxed=True
    )
    assert (status == 1).sum() >= infeasible.sum() - 2
    err = ((fast.u[infeasible] - relaxed).abs() / (1 + relaxed.abs())).amax(-1)[status == 1]
    assert err[plain[infeasible][status == 1]].max() < 1e-9
    assert err.max() < 1e-6


def test_closed_form_cases():
    """u1 >= 2 from u_nom = (0, 3): (2, 3); two rows meeting at a corner; u1 >= 1, u1 <= -1
    (infeasible, rho = 1): u = u_nom / (1 + 2 rho) per the relaxation."""
    qp = SafetyQP(num_inputs=2, num_constraints=2, method="enumerate")
    A = torch.tensor([[[1.0, 0.0], [0.0, -1.0]], [[1.0, 0.0], [0.0, 1.0]]], dtype=D)
    b = torch.tensor([[2.0, -10.0], [2.0, 5.0]], dtype=D)
    res = qp(A, b, torch.tensor([[0.0, 3.0], [0.0, 3.0]], dtype=D))
    assert torch.equal(res.u, torch.tensor([[2.0, 3.0], [2.0, 5.0]], dtype=D))
    assert res.active.tolist() == [[True, False], [True, True]]
    qp1 = SafetyQP(num_inputs=1, num_constraints=2, slack_weight=1.0, method="enumerate")
    res = qp1(
        torch.tensor([[[2.0], [-3.0]]], dtype=D),
        torch.tensor([[2.0, 3.0]], dtype=D),
        torch.tensor([[1.5]], dtype=D),
    )
    assert res.infeasible.tolist() == [True]
    torch.testing.assert_close(res.u, torch.tensor([[0.5]], dtype=D), rtol=0, atol=1e-15)
    torch.testing.assert_close(res.slack, torch.tensor([[1.0, 4.5]], dtype=D), rtol=0, atol=1e-14)
    # u >= 2 with u <= 0.8 (rho = 1): min u^2 + (2 - u)^2 has its free optimum u = 1 outside
    # the box, so u = 0.8 (bound multiplier -(2 u - 2 (2 - u)) = 0.8 > 0), slack 1.2
    qpb = SafetyQP(num_inputs=1, num_constraints=1, u_max=0.8, slack_weight=1.0, method="enumerate")
    res = qpb(
        torch.ones(1, 1, 1, dtype=D), torch.full((1, 1), 2.0, dtype=D), torch.zeros(1, 1, dtype=D)
    )
    assert res.infeasible.tolist() == [True] and not res.failed.any()
    torch.testing.assert_close(res.u, torch.tensor([[0.8]], dtype=D), rtol=0, atol=1e-15)
    torch.testing.assert_close(res.slack, torch.tensor([[1.2]], dtype=D), rtol=0, atol=1e-15)


def test_batched_equals_looped_and_batch_shapes():
    A, b, u_nom = _problems(3, B=40)
    qp = _qp("both", "enumerate")
    full = qp(A, b, u_nom)
    for i in range(A.shape[0]):
        one = qp(A[i], b[i], u_nom[i])
        torch.testing.assert_close(one.u, full.u[i], rtol=1e-13, atol=1e-13)
        assert one.infeasible == full.infeasible[i] and torch.equal(one.active, full.active[i])
    nested = qp(A.reshape(4, 10, 4, 2), b.reshape(4, 10, 4), u_nom.reshape(4, 10, 2))
    assert nested.u.shape == (4, 10, 2) and torch.equal(nested.u.reshape(40, 2), full.u)


@pytest.mark.parametrize("box", ["none", "both"])
def test_script_and_branch_free_variants_are_identical(box):
    lo, hi = BOXES[box]
    A, b, u_nom = _problems(4, B=300)
    kw = dict(
        num_inputs=2,
        num_constraints=4,
        u_min=None if lo is None else torch.tensor(lo, dtype=D),
        u_max=None if hi is None else torch.tensor(hi, dtype=D),
    )
    eager = EnumeratedQP(**kw)
    out = eager(A, b, u_nom)
    assert out[2].any() and (~out[2]).any()
    for other in (torch.jit.script(eager), EnumeratedQP(branch_free=True, **kw)):
        for x, y in zip(other(A, b, u_nom), out, strict=True):
            assert torch.equal(x, y)


def test_gradients_through_the_enumeration_match_finite_differences():
    """The chosen candidate's closed form is the polish formula: gradcheck with one barrier row
    active, a bound active (u2 <= 1), nothing active, and an infeasible (relaxed) problem."""
    A = torch.tensor(
        [
            [[1.0, 0.5], [0.2, -1.0]],
            [[0.3, 1.0], [1.0, -0.2]],
            [[1.0, 0.0], [0.0, 1.0]],
            [[1.0, 0.0], [-1.0, 0.0]],
        ],
        dtype=D,
    )
    b = torch.tensor([[1.2, -5.0], [0.5, -9.0], [-9.0, -9.0], [1.0, 1.0]], dtype=D)
    u_nom = torch.tensor([[0.0, 0.0], [0.0, 3.0], [0.1, 0.2], [0.3, 0.0]], dtype=D)
    qp = SafetyQP(num_inputs=2, num_constraints=2, u_max=1.0, slack_weight=10.0)
    assert qp.method == "enumerate"
    res = qp(A, b, u_nom)
    assert res.active[0].tolist() == [True, False] and res.u[1, 1] == 1.0
    assert not res.active[2].any() and res.infeasible.tolist() == [False, False, False, True]
    inputs = tuple(t.clone().requires_grad_() for t in (A, b, u_nom))
    assert torch.autograd.gradcheck(lambda *a: qp(*a).u, inputs, eps=1e-6, atol=1e-7)


def test_non_finite_problem_fails_alone():
    A, b, u_nom = _problems(5, B=6, degenerate=False)
    ref = _qp("none", "enumerate")(A, b, u_nom)
    A, b = A.clone(), b.clone()
    A[3, 0, 0], b[4, 1] = math.nan, math.inf
    res = _qp("none", "enumerate")(A, b, u_nom)
    assert res.failed.tolist() == [False, False, False, True, True, False]
    assert res.infeasible[[3, 4]].all() and torch.isnan(res.u[[3, 4]]).all()
    assert torch.isnan(res.slack[[3, 4]]).all() and not res.active[[3, 4]].any()
    keep = ~res.failed
    assert torch.equal(res.u[keep], ref.u[keep])


def test_method_selection_and_validation():
    assert _qp("both", "auto").method == "enumerate"
    assert len(hard_sets(8, 2)[0]) == 37 and enumeration_size(4, 2, True, True) == 37 + 144
    big = SafetyQP(num_inputs=7, num_constraints=14, u_min=-1.0, u_max=1.0)
    assert big.method == "active_set"  # too many candidate sets
    assert SafetyQP(num_inputs=2, num_constraints=4, gradient="layer", polish=False).method == (
        "layer"
    )
    with pytest.raises(ConfigError, match="^method: expected one of"):
        SafetyQP(num_inputs=2, num_constraints=4, method="nope")
    with pytest.raises(ConfigError, match="^method: expected not 'enumerate' for"):
        SafetyQP(num_inputs=7, num_constraints=14, u_min=-1.0, u_max=1.0, method="enumerate")
    with pytest.raises(ConfigError, match="^method: expected not 'enumerate' with polish"):
        SafetyQP(
            num_inputs=2, num_constraints=4, gradient="layer", polish=False, method="enumerate"
        )
    with pytest.raises(ConfigError, match="^u_min, u_max: expected u_min < u_max"):
        SafetyQP(num_inputs=2, num_constraints=4, u_min=1.0, u_max=0.0)


class _Both:
    """The controller's QP on the solver path, with the enumeration run on the same problem at
    every step: the worst relative input difference of feasible problems, the flags."""

    def __init__(self, qp):
        self.qp, self.worst, self.flags_equal, self.infeasible = qp, 0.0, True, 0
        self.enumerated = SafetyQP(
            num_inputs=qp.m, num_constraints=qp.k, u_min=qp.u_min, u_max=qp.u_max
        )
        qp.method = "active_set"

    def __getattr__(self, name):
        return getattr(self.qp, name)

    def __call__(self, A, b, u_nom):
        ref, fast = self.qp(A, b, u_nom), self.enumerated(A, b, u_nom)
        ok = ~ref.infeasible
        err = (fast.u - ref.u).abs() / (1 + ref.u.abs())
        self.worst = max(self.worst, float(err[ok].max()) if ok.any() else 0.0)
        self.flags_equal &= bool(torch.equal(fast.infeasible, ref.infeasible))
        self.infeasible += int(ref.infeasible.sum())
        return ref


EXPERIMENTS = {
    "two_link": [],
    "two_link_paper_literal": ["data.num_points=100"],
    "planar3": [],
    "integrator3": [],
}


@pytest.mark.parametrize(
    "experiment",
    [e if e == "two_link" else pytest.param(e, marks=pytest.mark.slow) for e in EXPERIMENTS],
)
def test_rollouts_with_enumeration_equal_the_solver_path(experiment):
    """Every filtered controller of an experiment config, 2 runs over both windows: at every step
    of the solver path's rollout the enumerated QP gives the same input (1e-9) and flags on the
    same problem. (Free rollouts of PTSC drift apart from round-off at the phi cap, e.g. planar3
    to 1e-4 in 1000 steps from per-step differences below 1e-13; the default experiment's
    metrics are compared in the README.) For two_link, the free PTSGPC rollouts agree too."""
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.compose import build_setup, train_gp
    from ptsf_torch.app.config import config_dir
    from ptsf_torch.dynamics.systems import Plant
    from ptsf_torch.sim.rollout import rollout

    overrides = [f"+experiment={experiment}", "runs=2", "output.figures=false", "progress=false"]
    overrides += ["bound.test_points=50", "sim.horizon=1.03"] + EXPERIMENTS[experiment]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    plant, horizon = Plant(setup.system, setup.d_true), float(cfg.sim.horizon)
    for name, spec in specs.items():
        if not spec.filter:
            continue
        ctrl = setup.controller(spec)
        ctrl.qp = both = _Both(ctrl.qp)
        with torch.no_grad():
            rollout(plant, ctrl, setup.x0, horizon, setup.dt)
        assert both.flags_equal and both.worst <= 1e-9, (name, both.worst)
    if experiment == "two_link":
        us = []
        for method in ("enumerate", "active_set"):
            ctrl = setup.controller(specs["ptsgpc"])
            ctrl.qp.method = method
            with torch.no_grad():
                us.append(rollout(plant, ctrl, setup.x0, horizon, setup.dt).u)
        assert ((us[0] - us[1]).abs() / (1 + us[1].abs())).max() <= 1e-9


def test_infeasible_active_rows_include_those_within_the_active_tolerance():
    """For an infeasible problem ``active`` marks the barrier rows with b_n - A_n u > -tol
    (violated, tight, or satisfied by less than tol = QP_ACTIVE_TOL) at the relaxed solution.
    3 u1 + 4 u2 >= 20 with |u_i| <= 1 is infeasible and puts u at the corner (1, 1) (the bounds
    are hard, so u is exactly 1 there); four unit rows u1 <= 1 + r leave residuals b_n - A_n u
    = 0, -tol/2, +tol/2 (violated by less than tol, penalised) and -2 tol (not active)."""
    tol = QP_ACTIVE_TOL
    A = torch.tensor([[[3.0, 4.0], [-1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]]], dtype=D)
    b = torch.tensor([[20.0, -1.0, -1.0 - tol / 2, -1.0 + tol / 2, -1.0 - 2 * tol]], dtype=D)
    qp = SafetyQP(num_inputs=2, num_constraints=5, u_min=-1.0, u_max=1.0, method="enumerate")
    res = qp(A, b, torch.zeros(1, 2, dtype=D))
    assert res.infeasible.tolist() == [True] and not res.failed.any()
    assert torch.equal(res.u, torch.ones(1, 2, dtype=D))
    residual = b - (A @ res.u.unsqueeze(-1)).squeeze(-1)
    assert (residual[0, 1:4].abs() < tol).all() and residual[0, 4] < -tol
    assert res.active.tolist() == [[True, True, True, True, False]]
    torch.testing.assert_close(
        res.slack, torch.tensor([[13.0, 0.0, 0.0, tol / 2, 0.0]], dtype=D), rtol=1e-8, atol=1e-15
    )


def test_a_nearly_singular_candidate_set_is_skipped_two_inputs():
    """a u >= b0 twice (the second row 3.7 times the first): after normalisation the two rows
    agree only to round-off, so the pair's Gram determinant is 2e-16 instead of 0 (sin^2 of
    their angle far below QP_ENUMERATE_SINGULAR_TOL). Solving that pair gives multipliers of
    size 1 / det and a point that passes the primal and dual checks without lying on the rows;
    the singular set must be skipped. Reference: the projection of u_nom onto the half-plane."""
    a = torch.tensor([1.0, -1.9], dtype=D)
    b0, f = -1.3, 3.7
    A = torch.stack([a, f * a]).unsqueeze(0)
    b = torch.tensor([[b0, f * b0]], dtype=D)
    u_nom = torch.tensor([[3.8, 2.0]], dtype=D) - 3.0 * a / (a @ a)  # a u_nom = -3 < b0
    An = A / A.norm(dim=-1, keepdim=True)
    k00, k11, k01 = (An[0, 0] ** 2).sum(), (An[0, 1] ** 2).sum(), (An[0, 0] * An[0, 1]).sum()
    assert 0 < float(k00 * k11 - k01**2) < 1e-15  # singular, but not exactly to round-off
    ref = u_nom + (b0 - a @ u_nom[0]) / (a @ a) * a
    res = SafetyQP(num_inputs=2, num_constraints=2, method="enumerate")(A, b, u_nom)
    assert not res.infeasible.any()
    torch.testing.assert_close(res.u, ref, rtol=0, atol=1e-12)
    assert res.active.any()
    residual = (An @ res.u.unsqueeze(-1)).squeeze(-1) - b / A.norm(dim=-1)
    assert (residual[res.active].abs() < 1e-12).all()  # flagged rows are tight


def test_rank_deficient_candidate_sets_with_three_inputs_against_clarabel():
    """m = 3 (the Cholesky branch of the candidate solve): the third row is a combination of the
    first two (coplanar normals, an inconsistent or consistent right-hand side) and in a third
    of the problems the fourth row duplicates the first (scaled): every 3-set containing rows
    0, 1, 2 (and the duplicate pairs) is singular. The enumeration equals Clarabel."""
    g = torch.Generator().manual_seed(0)
    B = 300
    A = torch.randn(B, 4, 3, generator=g, dtype=D)
    b = torch.randn(B, 4, generator=g, dtype=D)
    u_nom = 3 * torch.randn(B, 3, generator=g, dtype=D)
    A[:, 2] = 0.7 * A[:, 0] + 1.3 * A[:, 1]
    b[:, 2] = 0.7 * b[:, 0] + 1.3 * b[:, 1]
    b[B // 2 :, 2] += 0.1 * torch.randn(B - B // 2, generator=g, dtype=D)
    A[: B // 3, 3], b[: B // 3, 3] = 2.3 * A[: B // 3, 0], 2.3 * b[: B // 3, 0]
    res = SafetyQP(num_inputs=3, num_constraints=4, method="enumerate")(A, b, u_nom)
    assert not res.infeasible.any()
    ref = _projection_reference(A, b, u_nom)
    solved = torch.isfinite(ref).all(-1)
    assert solved.sum() >= 0.95 * B  # Clarabel fails on a few of these degenerate problems
    err = (res.u - ref).abs().amax(-1) / (1 + ref.abs().amax(-1))
    assert err[solved].max() < 1e-7


def _projection_reference(A, b, u_nom):
    """min ||u - u_nom||^2 s.t. A_n u >= b_n by Clarabel, at tight tolerances and else at its
    defaults (rank-deficient rows make the tight solve fail at times): ``(B, m)``, NaN where
    neither solve is optimal."""
    out = []
    for i in range(A.shape[0]):
        scale = np.linalg.norm(A[i].numpy(), axis=1)
        u = cp.Variable(A.shape[-1])
        cons = [(A[i].numpy() / scale[:, None]) @ u >= b[i].numpy() / scale]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_nom[i].numpy())), cons)
        for tight in ({"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}, {}):
            try:
                prob.solve(solver="CLARABEL", **tight)
            except cp.error.SolverError:
                continue
            if prob.status == "optimal":
                break
        ok = prob.status == "optimal" and u.value is not None
        out.append(u.value if ok else np.full(A.shape[-1], np.nan))
    return torch.tensor(np.stack(out))


def test_relaxed_bound_multiplier_uses_the_pull_towards_u_nom():
    """u >= 2 with 1.2 <= u <= 1.5 (infeasible), rho = 1, u_nom = 3: the relaxation
    min (u - 3)^2 + (2 - u)^2 has its free optimum 2.5 above the box and decreases on it, so
    u = 1.5 (upper bound multiplier -(2 (u - 3) - 2 (2 - u)) = 4 > 0), slack 0.5. At the lower
    bound the objective's gradient 2 (1.2 - 3) - 2 (2 - 1.2) = -5.2 < 0: not optimal (it would
    look optimal if the pull 2 (u - u_nom) were taken from 0 instead of u_nom)."""
    qp = SafetyQP(
        num_inputs=1, num_constraints=1, u_min=1.2, u_max=1.5, slack_weight=1.0, method="enumerate"
    )
    res = qp(
        torch.ones(1, 1, 1, dtype=D),
        torch.full((1, 1), 2.0, dtype=D),
        torch.full((1, 1), 3.0, dtype=D),
    )
    assert res.infeasible.tolist() == [True] and not res.failed.any()
    torch.testing.assert_close(res.u, torch.tensor([[1.5]], dtype=D), rtol=0, atol=1e-15)
    torch.testing.assert_close(res.slack, torch.tensor([[0.5]], dtype=D), rtol=0, atol=1e-15)
