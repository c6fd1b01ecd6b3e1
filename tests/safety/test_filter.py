"""The QP filter against independent cvxpy solves; feasibility, minimality, slack, gradients."""

import cvxpy as cp
import numpy as np
import pytest
import torch

from ptsf_torch.core.exceptions import ConfigError, ShapeError
from ptsf_torch.safety import SafetyQP

D = torch.float64


def _reference(A, b, u_nom, u_min=None, u_max=None):
    """Independent Clarabel solve of min ||u - u_nom||^2 s.t. A u >= b (tight tolerances)."""
    out, feasible = [], []
    for i in range(A.shape[0]):
        u = cp.Variable(A.shape[-1])
        scale = np.linalg.norm(A[i].numpy(), axis=1)
        cons = [(A[i].numpy() / scale[:, None]) @ u >= b[i].numpy() / scale]
        if u_min is not None:
            cons.append(u >= u_min)
        if u_max is not None:
            cons.append(u <= u_max)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_nom[i].numpy())), cons)
        try:
            prob.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
        except cp.error.SolverError:
            prob.solve(solver="CLARABEL")
        ok = prob.status == "optimal"
        feasible.append(ok)
        out.append(u.value if ok else np.full(A.shape[-1], np.nan))
    return torch.tensor(np.stack(out)), torch.tensor(feasible)


def _relaxed_reference(A, b, u_nom, rho=1e6):
    """Independent Clarabel solve of the relaxation min ||u - u_nom||^2 + rho ||s||^2 s.t.
    A_n u + s >= b_n on the unit-norm rows (safety.filter's docstring)."""
    out = []
    for i in range(A.shape[0]):
        u, s = cp.Variable(A.shape[-1]), cp.Variable(A.shape[-2])
        scale = np.linalg.norm(A[i].numpy(), axis=1)
        cons = [(A[i].numpy() / scale[:, None]) @ u + s >= b[i].numpy() / scale]
        cp.Problem(
            cp.Minimize(cp.sum_squares(u - u_nom[i].numpy()) + rho * cp.sum_squares(s)), cons
        ).solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        out.append(u.value)
    return torch.tensor(np.stack(out))


def _problems(seed, B=120, k=4, m=2):
    gen = torch.Generator().manual_seed(seed)
    A = (
        torch.randn(B, k, m, generator=gen, dtype=D)
        * torch.logspace(-1, 2, B, dtype=D)[:, None, None]
    )
    b = torch.randn(B, k, generator=gen, dtype=D) * torch.logspace(-1, 3, B, dtype=D)[:, None]
    u_nom = 5 * torch.randn(B, m, generator=gen, dtype=D)
    return A, b, u_nom


@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_independent_cvxpy_solve(seed):
    A, b, u_nom = _problems(seed)
    res = SafetyQP(num_inputs=2, num_constraints=4)(A, b, u_nom)
    ref, feasible = _reference(A, b, u_nom)
    assert feasible.sum() > 30 and (~feasible).sum() > 5  # both cases exercised
    assert torch.equal(res.infeasible, ~feasible)
    err = (res.u[feasible] - ref[feasible]).abs() / (1 + ref[feasible].abs())
    assert err.max() < 1e-6
    # feasible: all constraints hold, slack exactly zero
    viol = b[feasible] - (A[feasible] @ res.u[feasible].unsqueeze(-1)).squeeze(-1)
    assert (viol <= 1e-6 * (1 + b[feasible].abs())).all()
    assert (res.slack[feasible] == 0).all()
    # infeasible: flagged; the input is the relaxed problem's solution (independent solve) and
    # the slack its violation b - A u in the original (unnormalised) units of each row
    assert torch.isfinite(res.u).all()
    relaxed = _relaxed_reference(A[~feasible], b[~feasible], u_nom[~feasible])
    err = (res.u[~feasible] - relaxed).abs() / (1 + relaxed.abs())
    assert err.max() < 1e-6
    viol = (b - (A @ res.u.unsqueeze(-1)).squeeze(-1)).clamp_min(0)[~feasible]
    torch.testing.assert_close(res.slack[~feasible], viol, rtol=1e-12, atol=1e-12)
    assert (res.slack[~feasible].amax(-1) > 0).all()


def test_minimal_distance_and_inactive_passthrough():
    A = torch.tensor([[[1.0, 0.0]], [[1.0, 0.0]]], dtype=D)
    b = torch.tensor([[2.0], [-5.0]], dtype=D)
    u_nom = torch.tensor([[0.0, 3.0], [0.0, 3.0]], dtype=D)
    res = SafetyQP(num_inputs=2, num_constraints=1)(A, b, u_nom)
    assert torch.allclose(res.u[0], torch.tensor([2.0, 3.0], dtype=D), atol=1e-12)  # projection
    assert torch.allclose(res.u[1], u_nom[1], atol=1e-12)  # constraint inactive: u = u_nom
    assert res.active[0, 0] and not res.active[1, 0]


def test_input_bounds_are_hard():
    A, b, u_nom = _problems(3, B=40)
    qp = SafetyQP(num_inputs=2, num_constraints=4, u_min=-20.0, u_max=20.0)
    res = qp(A, b, u_nom)
    assert (res.u.abs() <= 20 + 1e-9).all()
    ref, feasible = _reference(A, b, u_nom, -20.0, 20.0)
    assert torch.equal(res.infeasible, ~feasible)
    assert ((res.u[feasible] - ref[feasible]).abs() < 1e-6).all()


def test_batched_equals_looped():
    A, b, u_nom = _problems(4, B=8)
    qp = SafetyQP(num_inputs=2, num_constraints=4)
    full = qp(A, b, u_nom)
    for i in range(8):
        one = qp(A[i], b[i], u_nom[i])
        assert torch.allclose(one.u, full.u[i], atol=1e-10)
    nested = qp(A.reshape(2, 4, 4, 2), b.reshape(2, 4, 4), u_nom.reshape(2, 4, 2))
    assert nested.u.shape == (2, 4, 2) and torch.allclose(
        nested.u.reshape(8, 2), full.u, atol=1e-10
    )


def test_polish_gradients_match_finite_differences_active_and_inactive():
    gen = torch.Generator().manual_seed(5)
    A = torch.randn(2, 3, 2, generator=gen, dtype=D)
    u_nom = torch.randn(2, 2, generator=gen, dtype=D)
    # first problem: one active row; second: no active row
    b = torch.stack(
        [
            (A[0] @ u_nom[0]) + torch.tensor([0.7, -3.0, -3.0], dtype=D),
            (A[1] @ u_nom[1]) - 3.0,
        ]
    )
    qp = SafetyQP(num_inputs=2, num_constraints=3)
    res = qp(A, b, u_nom)
    assert res.active[0].any() and not res.active[1].any()

    def f(A_, b_, u_):
        return qp(A_, b_, u_).u

    inputs = (
        A.clone().requires_grad_(),
        b.clone().requires_grad_(),
        u_nom.clone().requires_grad_(),
    )
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


def test_layer_gradient_mode_and_validation():
    A, b, u_nom = _problems(6, B=4)
    qp = SafetyQP(num_inputs=2, num_constraints=4, gradient="layer", polish=False)
    res = qp(A.requires_grad_(), b, u_nom)
    res.u.sum().backward()
    assert A.grad is not None and torch.isfinite(A.grad).all()
    with pytest.raises(ConfigError, match="^solver: expected"):
        SafetyQP(num_inputs=2, num_constraints=4, solver="nope")
    with pytest.raises(ShapeError, match="^A, b, u_nom: expected"):
        SafetyQP(num_inputs=2, num_constraints=4)(A[:, :3], b, u_nom)


@pytest.mark.slow
def test_diffcp_reference_backend_agrees():
    A, b, u_nom = _problems(7, B=20)
    a = SafetyQP(num_inputs=2, num_constraints=4, solver="MOREAU")(A, b, u_nom)
    c = SafetyQP(num_inputs=2, num_constraints=4, solver="DIFFCP")(A, b, u_nom)
    assert torch.equal(a.infeasible, c.infeasible)
    ok = ~a.infeasible
    assert ((a.u[ok] - c.u[ok]).abs() < 1e-6 * (1 + a.u[ok].abs())).all()


def test_warm_start_changes_no_answer_and_skips_the_solver():
    A, b, u_nom = _problems(8, B=60)
    warm, cold = (
        SafetyQP(num_inputs=2, num_constraints=4),
        SafetyQP(num_inputs=2, num_constraints=4, warm_start=False),
    )
    calls = {"n": 0}
    layer = warm.layer

    def counting(*args, **kw):
        calls["n"] += args[0].shape[0]
        return layer(*args, **kw)

    warm.layer = counting
    for step in range(5):  # a slowly drifting sequence, like consecutive control steps
        Ak, bk, uk = A + 1e-3 * step, b + 1e-3 * step, u_nom - 1e-3 * step
        rw, rc = warm(Ak, bk, uk), cold(Ak, bk, uk)
        assert torch.equal(rw.infeasible, rc.infeasible)
        ok = ~rc.infeasible
        assert torch.allclose(rw.u[ok], rc.u[ok], rtol=1e-10, atol=1e-10)
    # after the first step only the infeasible problems (plus rare active-set changes) hit the solver
    infeasible = int(rc.infeasible.sum())
    assert calls["n"] <= 60 + 4 * (infeasible + 6)


def test_infeasible_1d_relaxed_solution_and_slack_in_closed_form():
    """2 u >= 2 and -3 u >= 3 (u >= 1 and u <= -1: infeasible), rows of norm 2 and 3.

    Normalised: u >= 1, -u >= 1. With slack weight rho the relaxation is, for u in (-1, 1),
    min (u - u_nom)^2 + rho ((1 - u)^2 + (1 + u)^2): u = u_nom / (1 + 2 rho), normalised slacks
    (1 - u, 1 + u), reported in the rows' own units: (2 (1 - u), 3 (1 + u)) = b - A u.
    rho = 1, u_nom = 1.5: u = 0.5, slack (1, 4.5); rho = 1e6 (default): slack ~ (2, 3)."""
    A = torch.tensor([[[2.0], [-3.0]]], dtype=D)
    b = torch.tensor([[2.0, 3.0]], dtype=D)
    u_nom = torch.tensor([[1.5]], dtype=D)
    res = SafetyQP(num_inputs=1, num_constraints=2, slack_weight=1.0)(A, b, u_nom)
    assert res.infeasible.tolist() == [True] and not res.failed.any()
    torch.testing.assert_close(res.u, torch.tensor([[0.5]], dtype=D), rtol=0, atol=1e-7)
    torch.testing.assert_close(res.slack, torch.tensor([[1.0, 4.5]], dtype=D), rtol=0, atol=1e-6)
    res = SafetyQP(num_inputs=1, num_constraints=2)(A, b, u_nom)
    u = 1.5 / (1 + 2e6)
    torch.testing.assert_close(res.u, torch.tensor([[u]], dtype=D), rtol=0, atol=1e-8)
    torch.testing.assert_close(
        res.slack, torch.tensor([[2 * (1 - u), 3 * (1 + u)]], dtype=D), rtol=0, atol=1e-7
    )


def test_infeasible_2d_row_against_input_bounds_slack_in_original_units():
    """3 u1 + 4 u2 >= 20 (norm 5) with |u_i| <= 1: at most 7 is reachable. The relaxation moves
    to the corner u = (1, 1) (the bounds are hard; rho s a_i = 1e6 * 2.6 * (0.6, 0.8) outweighs
    the pull to u_nom = 0), normalised slack 4 - 7/5 = 2.6, reported as 20 - 7 = 13. A second,
    satisfied row (norm 2) has zero slack."""
    A = torch.tensor([[[3.0, 4.0], [0.0, -2.0]]], dtype=D)
    b = torch.tensor([[20.0, -10.0]], dtype=D)  # -2 u2 >= -10: u2 <= 5, inactive
    u_nom = torch.zeros(1, 2, dtype=D)
    res = SafetyQP(num_inputs=2, num_constraints=2, u_min=-1.0, u_max=1.0)(A, b, u_nom)
    assert res.infeasible.tolist() == [True]
    torch.testing.assert_close(res.u, torch.ones(1, 2, dtype=D), rtol=0, atol=1e-7)  # ipm
    torch.testing.assert_close(res.slack, torch.tensor([[13.0, 0.0]], dtype=D), rtol=0, atol=1e-6)


SOLVER_PATHS = [
    pytest.param({"method": "active_set"}, id="active_set"),
    pytest.param({"method": "layer", "gradient": "layer", "polish": False}, id="layer"),
]


@pytest.mark.parametrize("path", SOLVER_PATHS)
def test_solver_path_slack_is_in_the_rows_own_units(path):
    """The solver paths (not the enumeration) report the slack in the rows' own units too.

    1-D: 2 u >= 2 and -3 u >= 3 (norms 2 and 3), rho = 1, u_nom = 1.5: u = u_nom / (1 + 2 rho)
    = 0.5, slack (2 (1 - u), 3 (1 + u)) = (1, 4.5); the normalised slack would be (0.5, 1.5).
    2-D: 3 u1 + 4 u2 >= 20 (norm 5) with |u_i| <= 1: u = (1, 1), slack 20 - 7 = 13 (normalised
    2.6), and a satisfied row -2 u2 >= -10 with zero slack."""
    A = torch.tensor([[[2.0], [-3.0]]], dtype=D)
    b = torch.tensor([[2.0, 3.0]], dtype=D)
    res = SafetyQP(num_inputs=1, num_constraints=2, slack_weight=1.0, **path)(
        A, b, torch.tensor([[1.5]], dtype=D)
    )
    assert res.infeasible.tolist() == [True] and not res.failed.any()
    torch.testing.assert_close(res.u.detach(), torch.tensor([[0.5]], dtype=D), rtol=0, atol=1e-6)
    slack = res.slack.detach()
    torch.testing.assert_close(slack, torch.tensor([[1.0, 4.5]], dtype=D), rtol=0, atol=1e-5)
    # the reported slack is b - A u of the returned u, in the original units
    torch.testing.assert_close(slack, b - A[..., 0] * res.u.detach(), rtol=1e-12, atol=1e-12)
    A = torch.tensor([[[3.0, 4.0], [0.0, -2.0]]], dtype=D)
    b = torch.tensor([[20.0, -10.0]], dtype=D)
    qp = SafetyQP(num_inputs=2, num_constraints=2, u_min=-1.0, u_max=1.0, **path)
    res = qp(A, b, torch.zeros(1, 2, dtype=D))
    assert res.infeasible.tolist() == [True]
    slack = res.slack.detach()
    torch.testing.assert_close(slack, torch.tensor([[13.0, 0.0]], dtype=D), rtol=0, atol=1e-5)


def test_active_set_kkt_check_rejects_a_feasible_point_with_a_negative_multiplier():
    """The KKT acceptance of the solver path's active-set iteration (SafetyQP._active_set, the
    path of problems too large to enumerate): rows u1 >= 0, u2 >= 0 from u_nom = (1, 1) (the
    optimum is u_nom, nothing active). The set {row 1} gives u = (0, 1): primal feasible, but
    its multiplier h_1 - u_nom_1 = -1 < 0: not optimal, must not be accepted; the empty set is.
    For u_nom = (-1, 1) the set {row 1} is the optimum (multiplier +1) and is accepted. The
    inconsistent set {u1 >= 1, -u1 >= 1} (pseudo-inverse point u1 = 0 violates both of its own
    rows) is rejected."""
    qp = SafetyQP(num_inputs=2, num_constraints=2, method="active_set")
    G = torch.eye(2, dtype=D).unsqueeze(0)
    h = torch.zeros(1, 2, dtype=D)
    one_row = torch.tensor([[True, False]])
    for u_nom, mask, accepted, u_expected in (
        ([1.0, 1.0], one_row, False, [0.0, 1.0]),
        ([1.0, 1.0], torch.zeros(1, 2, dtype=torch.bool), True, [1.0, 1.0]),
        ([-1.0, 1.0], one_row, True, [0.0, 1.0]),
    ):
        u_nom = torch.tensor([u_nom], dtype=D)
        _, ok, u = qp._active_set(G, h, u_nom, mask, iterations=1)
        assert ok.tolist() == [accepted]
        torch.testing.assert_close(u, torch.tensor([u_expected], dtype=D), rtol=0, atol=1e-15)
    G2 = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=D)
    h2 = torch.ones(1, 2, dtype=D)
    both = torch.ones(1, 2, dtype=torch.bool)
    _, ok, u = qp._active_set(G2, h2, torch.zeros(1, 2, dtype=D), both, iterations=1)
    assert ok.tolist() == [False] and float(u[0, 0]) == 0.0


def test_warm_start_from_a_set_with_a_negative_multiplier_gives_the_optimum():
    """A warm start from the (primal feasible, non-optimal) set {row 1} of the problem above
    returns the optimum u = u_nom, not the projection (0, 1): the warm start keeps only sets
    that pass the KKT check."""
    qp = SafetyQP(num_inputs=2, num_constraints=2, method="active_set")
    A = torch.eye(2, dtype=D).unsqueeze(0)
    b = torch.zeros(1, 2, dtype=D)
    u_nom = torch.ones(1, 2, dtype=D)
    qp._last_mask = torch.tensor([[True, False]])
    res = qp(A, b, u_nom)
    assert not res.infeasible.any() and not res.active.any()
    torch.testing.assert_close(res.u, u_nom, rtol=0, atol=1e-15)
