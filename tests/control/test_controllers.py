"""Controllers (ptsf_torch.control.controllers) on their own, against references written by hand
(issue 16, item 6): the spec's validation, the disturbance models (the GP against its closed-form
posterior and eta = sqrt(beta) sigma + gamma), the nominal controller and the safety filter.

The filter's constraint is recomputed here from the barrier chain formula of safety.chain's
module docstring for n = 2 and a linear barrier h = N q + o (J = N, zero curvature):

    h_2   = J dq + c_1 phi h,        L h_2 = c_1 dphi h + c_1 phi J dq
    A     = J g,                     b     = -(L h_2 + c_2 phi h_2 + J (f + mu) - |J| eta)

with phi = (T / (T - s))^2 + alpha s^2, dphi = 2 T^2 / (T - s)^3 + 2 alpha s at s = t - t0, and
the QP's solution is checked by its KKT conditions (u - u_nom = A^T lambda, lambda >= 0,
lambda_i (A u - b)_i = 0), built into the chosen u_nom.
"""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.control.controllers import (
    ControllerSpec,
    DisturbanceModel,
    GPModel,
    NominalController,
    OracleModel,
    SafetyFilterController,
    ZeroModel,
)
from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.dynamics.robots import TwoLinkArm
from ptsf_torch.dynamics.systems import IntegratorChain
from ptsf_torch.learning import ErrorBound, MultiOutputGP, TrainingData
from ptsf_torch.learning.data import InputMap
from ptsf_torch.safety import BarrierChain, GainPolicy, LinearBarrier, SafetyQP, WindowSchedule
from ptsf_torch.safety.sampled_data import SampledDataMargin

D = torch.float64


# ------------------------------------------------------------------------------ ControllerSpec
def test_spec_defaults_and_a_valid_gp_spec():
    spec = ControllerSpec(name="ptsc")
    assert (spec.filter, spec.model, spec.online) == (True, "none", None)
    options = {"budget": 10}
    gp = ControllerSpec(name="ptsgpc", filter=True, model="gp", online=options)
    assert gp.online == options and gp.online is not options  # a copy, not the caller's dict
    assert ControllerSpec(name="nominal", filter=False).model == "none"


def test_named_specs_of_the_paper_study():
    from ptsf_torch.control import controllers as module

    expected = {
        "nominal": (False, "none"),  # u = u_nom
        "ptsc": (True, "none"),  # the filter with mu = 0, eta = 0
        "ptsgpc": (True, "gp"),  # the filter with the GP mean and bound (Theorem 1)
        "oracle": (True, "oracle"),  # the filter with the exact d
    }
    assert set(module.CONTROLLERS) == set(expected)
    for name, (filter_on, model) in expected.items():
        spec = module.CONTROLLERS[name]
        assert (spec.name, spec.filter, spec.model, spec.online) == (name, filter_on, model, None)
    assert module.PTSGPC == ControllerSpec(name="ptsgpc", filter=True, model="gp")
    assert module.CONTROLLERS["ptsc"] is module.PTSC and module.ORACLE.model == "oracle"
    assert module.NOMINAL.filter is False


@pytest.mark.parametrize(
    "kwargs, value",
    [
        (dict(model="exact"), "'exact'"),  # not one of none | gp | oracle
        (dict(model="oracle", online={"budget": 3}), "{'budget': 3}"),  # online needs "gp"
        (dict(model="none", online={}), "{}"),
        (dict(filter=False, model="gp"), "'gp'"),  # a model is only used by the filter
        (dict(filter=False, model="oracle"), "'oracle'"),
    ],
)
def test_spec_rejects_inconsistent_fields(kwargs, value):
    with pytest.raises(ConfigError, match=f"got {value}"):
        ControllerSpec(name="c", **kwargs)


# --------------------------------------------------------------------------- disturbance models
def test_zero_and_oracle_models():
    x = torch.randn(3, 4, dtype=D)
    assert ZeroModel()(x) == (None, None)
    mu, eta = OracleModel(lambda z: 2.0 * z[..., 2:] - 1.0)(x)
    torch.testing.assert_close(mu, 2.0 * x[..., 2:] - 1.0, rtol=0, atol=0)
    assert eta is None
    with pytest.raises(NotImplementedError):
        DisturbanceModel()(x)


LS, SIGNAL, NOISE = 0.7, 1.3, 0.1


def _gp_setup(kind: str):
    """Two runs, two outputs, five shared inputs in R^2 (the positions of x (R, 4), or the full
    state for ``kind = "state"``)."""
    gen = torch.Generator().manual_seed(3)
    d_in = 2 if kind == "x1" else 4
    X = 2 * torch.rand(1, 5, d_in, generator=gen, dtype=D) - 1
    Y = torch.randn(2, 5, 2, generator=gen, dtype=D)
    box = torch.tensor([[-1.0, 1.0]] * d_in, dtype=D)
    data = TrainingData(X, Y, torch.full((2,), NOISE, dtype=D), box)
    gp = MultiOutputGP(data, kernel="rbf", lengthscale=LS, signal_std=SIGNAL, noise_std=NOISE)
    gamma = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=D)
    z = torch.zeros(2, 2, dtype=D)
    bound = ErrorBound(4.0, gamma, z, z, z, z, 0.01, 1e-10)  # sqrt(beta) = 2
    return gp, bound, X[0], Y, gamma


def _rbf(a, b):
    return SIGNAL**2 * torch.exp(-0.5 * ((a[:, None] - b[None]) / LS).pow(2).sum(-1))


@pytest.mark.parametrize("kind", ["x1", "state"])
def test_gp_model_is_the_closed_form_posterior_and_bound(kind):
    """mu_j = k(x)^T (K + s_n^2 I)^-1 y_j, sigma_j^2 = k(x, x) - k(x)^T (K + s_n^2 I)^-1 k(x),
    eta_j = sqrt(beta) sigma_j + gamma_j (paper eqs. 3-5) per run, written with torch.linalg."""
    gp, bound, X, Y, gamma = _gp_setup(kind)
    x = torch.tensor([[0.2, -0.3, 5.0, 6.0], [-0.5, 0.4, -7.0, 8.0]], dtype=D)
    imap = InputMap(kind, 2, 4)
    mu, eta = GPModel(gp, bound, imap)(x)
    assert mu.shape == eta.shape == (2, 2)
    K = _rbf(X, X) + NOISE**2 * torch.eye(5, dtype=D)
    for r in range(2):
        z = imap(x[r : r + 1])
        k = _rbf(X, z)[:, 0]  # (5,)
        mean_ref = k @ torch.linalg.solve(K, Y[r])  # (2,) both outputs share the kernel
        var_ref = SIGNAL**2 - k @ torch.linalg.solve(K, k)
        torch.testing.assert_close(mu[r], mean_ref, rtol=1e-9, atol=1e-12)
        eta_ref = 2.0 * math.sqrt(float(var_ref)) + gamma[r]
        torch.testing.assert_close(eta[r], eta_ref, rtol=1e-8, atol=1e-12)
    mean_only, none = GPModel(gp, bound, imap, use_bound=False)(x)
    assert none is None
    torch.testing.assert_close(mean_only, mu, rtol=0, atol=0)


def test_gp_model_x1_ignores_the_velocities():
    gp, bound, *_ = _gp_setup("x1")
    model = GPModel(gp, bound, InputMap("x1", 2, 4))
    x = torch.tensor([[0.2, -0.3, 0.0, 0.0], [-0.5, 0.4, 0.0, 0.0]], dtype=D)
    moved = x.clone()
    moved[:, 2:] = 9.0
    for a, b in zip(model(x), model(moved)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


# --------------------------------------------------------------------------- NominalController
def test_nominal_controller_passes_its_law_through():
    calls = []

    def law(t, x):
        calls.append(t)
        return -3.0 * x[..., :2] + t

    ctrl = NominalController(law)
    x = torch.randn(4, 4, dtype=D)
    assert ctrl.reset(0.0, x) is None
    u, info = ctrl(0.25, x)
    torch.testing.assert_close(u, -3.0 * x[..., :2] + 0.25, rtol=0, atol=0)
    assert set(info) == {"u_nom"} and info["u_nom"] is u
    assert calls == [0.25]


# ---------------------------------------------------------------------- SafetyFilterController
T0, T_PRE, ALPHA, DT = 0.5, 1.0, 2.0, 0.01
C1, C2 = 2.0, (3.0, 1.5)
NORMALS, OFFSETS = [[1.0, 0.0], [-1.0, -1.0]], [0.2, 1.5]  # q1 >= -0.2, q1 + q2 <= 1.5
MU, ETA = (0.5, -1.0), (0.2, 0.1)


class ConstantModel(DisturbanceModel):
    """mu, eta constant; counts reset() and record() calls like an online model."""

    def __init__(self, with_bound=True):
        self.with_bound, self.resets, self.records = with_bound, 0, []

    def __call__(self, x):
        mu = torch.tensor(MU, dtype=x.dtype).expand(x.shape[0], 2)
        eta = torch.tensor(ETA, dtype=x.dtype).expand(x.shape[0], 2)
        return mu, eta if self.with_bound else None

    def reset(self):
        self.resets += 1

    def record(self, t, x, u):
        self.records.append((t, x.clone(), u.clone()))


class HookedZeroModel(DisturbanceModel):
    """mu = 0, no bound; forwards reset()/record() to a ConstantModel's counters."""

    def __init__(self, hooks: ConstantModel):
        self.hooks = hooks

    def __call__(self, x):
        return torch.zeros(x.shape[0], 1, dtype=x.dtype), None

    def reset(self):
        self.hooks.reset()

    def record(self, t, x, u):
        self.hooks.record(t, x, u)


def _states():
    return torch.tensor(
        [[0.3, 0.4, 0.5, -0.2], [0.1, 0.9, -0.4, 0.6], [0.6, 0.2, 0.3, 0.3]], dtype=D
    )


def _reference_constraint(robot, x, t, with_bound=True):
    """A, b of the docstring's formula (independent of safety.chain)."""
    s = t - T0
    phi = (T_PRE / (T_PRE - s)) ** 2 + ALPHA * s**2
    dphi = 2 * T_PRE**2 / (T_PRE - s) ** 3 + 2 * ALPHA * s
    N, o = torch.tensor(NORMALS, dtype=D), torch.tensor(OFFSETS, dtype=D)
    c2 = torch.tensor(C2, dtype=D)
    q, dq = x[:, :2], x[:, 2:]
    f, g = robot.f_and_g(x)
    h, Jdq = q @ N.T + o, dq @ N.T
    h2 = Jdq + C1 * phi * h
    Lh2 = C1 * dphi * h + C1 * phi * Jdq
    known = Lh2 + c2 * phi * h2 + (f + torch.tensor(MU, dtype=D)) @ N.T
    if with_bound:
        known = known - N.abs() @ torch.tensor(ETA, dtype=D)
    return N @ g, -known, h


def _filter(u_nom, model=None, margin=None, policy=None):
    robot = TwoLinkArm()
    barrier = LinearBarrier(NORMALS, OFFSETS)
    chain = BarrierChain(
        barrier,
        order=2,
        dof=2,
        schedule=WindowSchedule([(T0, T_PRE)], ALPHA),
        gains=policy or GainPolicy(fixed=[C1], c_last=list(C2)),
        dt=DT,
    )
    ctrl = SafetyFilterController(
        robot,
        nominal=lambda t, x: u_nom,
        chain=chain,
        qp=SafetyQP(num_inputs=2, num_constraints=2),
        model=model or ConstantModel(),
        margin=margin,
    )
    return ctrl, robot


def _u_nom_by_kkt(A, b):
    """u_nom per run with a known QP solution u* (KKT built in):
    run 0: both rows slack by 1 (u* = u_nom); run 1: u* on row 0, row 1 slack by 5, lambda =
    (0.3, 0); run 2: u* on both rows, lambda = (0.5, 0.5)."""
    u_star = torch.stack(
        [
            torch.linalg.solve(A[0], b[0] + 1.0),
            torch.linalg.solve(A[1], b[1] + torch.tensor([0.0, 5.0], dtype=D)),
            torch.linalg.solve(A[2], b[2]),
        ]
    )
    lam = torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.5, 0.5]], dtype=D)
    u_nom = u_star - (A.mT @ lam.unsqueeze(-1)).squeeze(-1)
    return u_nom, u_star


def test_filter_inside_a_window_solves_the_qp_of_the_hand_computed_constraint():
    t = T0 + 0.3
    x = _states()
    A, b, h = _reference_constraint(TwoLinkArm(), x, t)
    u_nom, u_star = _u_nom_by_kkt(A, b)
    ctrl, _ = _filter(u_nom)
    u, info = ctrl(t, x)
    torch.testing.assert_close(u, u_star, rtol=1e-9, atol=1e-9)
    assert torch.equal(u[0], u_nom[0])  # inactive constraint: u_nom itself
    assert bool(((A @ u.unsqueeze(-1)).squeeze(-1) >= b - 1e-9).all())  # A u >= b
    assert not torch.allclose(u[1:], u_nom[1:])
    torch.testing.assert_close(info["h"], h, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(info["u_nom"], u_nom, rtol=0, atol=0)
    torch.testing.assert_close(info["eta"], torch.tensor(ETA, dtype=D).expand(3, 2))
    assert not info["infeasible"].any() and not info["qp_failed"].any()
    assert (info["slack"] == 0).all()
    assert not info["cap_active"].any()  # c phi = 3 * 2.22 << kappa / dt = 50 at s = 0.3
    assert ctrl.chain.window == 0


def test_filter_without_a_bound_drops_the_eta_term():
    t = T0 + 0.2
    x = _states()
    A, b, _ = _reference_constraint(TwoLinkArm(), x, t, with_bound=False)
    u_nom, u_star = _u_nom_by_kkt(A, b)
    ctrl, _ = _filter(u_nom, model=ConstantModel(with_bound=False))
    u, info = ctrl(t, x)
    torch.testing.assert_close(u, u_star, rtol=1e-9, atol=1e-9)
    assert (info["eta"] == 0).all()


def test_sampled_data_margin_tightens_b():
    """A constant margin nu: the filter solves A u >= b + nu (safety.sampled_data)."""
    t = T0 + 0.3
    x = _states()
    A, b, _ = _reference_constraint(TwoLinkArm(), x, t)
    u_nom, u_star = _u_nom_by_kkt(A, b + 0.5)
    ctrl, _ = _filter(u_nom, margin=SampledDataMargin(constant=0.5))
    torch.testing.assert_close(ctrl(t, x)[0], u_star, rtol=1e-9, atol=1e-9)
    assert _filter(u_nom, margin=SampledDataMargin())[0].margin is None  # inactive: the paper's


def test_filter_before_the_first_window_passes_u_nom_through():
    x = _states()
    u_nom = torch.tensor([[1e3, -1e3]], dtype=D).expand(3, 2)  # would violate any constraint
    model = ConstantModel()
    ctrl, _ = _filter(u_nom, model=model)
    u, info = ctrl(T0 - 0.2, x)
    assert torch.equal(u, u_nom)
    assert ctrl.chain.window == -1  # no window started, no gains chosen
    N, o = torch.tensor(NORMALS, dtype=D), torch.tensor(OFFSETS, dtype=D)
    torch.testing.assert_close(info["h"], x[:, :2] @ N.T + o, rtol=1e-15, atol=1e-15)
    for key in ("slack", "eta"):
        assert (info[key] == 0).all(), key
    for key in ("infeasible", "qp_failed", "cap_active", "gain_violated", "no_feasible_gains"):
        assert not info[key].any(), key
    assert len(model.records) == 1 and torch.equal(model.records[0][2], u_nom)


def test_diagnostics_shapes():
    x = _states()
    for t in (T0 - 0.1, T0 + 0.1):
        _, info = _filter(torch.zeros(3, 2, dtype=D))[0](t, x)
        shapes = {k: tuple(v.shape) for k, v in info.items()}
        assert shapes == {
            "u_nom": (3, 2),
            "h": (3, 2),
            "slack": (3, 2),
            "infeasible": (3,),
            "cap_active": (3, 2),
            "eta": (3, 2),
            "gain_violated": (3, 2),
            "qp_failed": (3,),
            "no_feasible_gains": (3,),
            "farkas": (3, 2),  # d_h rows, no input bounds
        }, t
        assert info["farkas"].dtype == torch.float32
        for key in ("infeasible", "cap_active", "gain_violated", "qp_failed"):
            assert info[key].dtype == torch.bool, key


def test_gains_are_chosen_at_the_window_start_and_reset_starts_over():
    """Theorem-1 gains on q'' = u, h = 1 - q: c_1 = max(1, 1.1 v / (1 - q) + 0.1), chosen when
    the window starts; a later state in the same window does not change them until reset()."""
    model = ConstantModel()
    chain = BarrierChain(
        LinearBarrier([[-1.0]], [1.0]),
        order=2,
        dof=1,
        schedule=WindowSchedule([(0.0, 1.0)], 0.0),
        gains=GainPolicy(),
        dt=DT,
    )
    ctrl = SafetyFilterController(
        IntegratorChain(2, 1),
        nominal=lambda t, x: torch.zeros(x.shape[0], 1, dtype=x.dtype),
        chain=chain,
        qp=SafetyQP(num_inputs=1, num_constraints=1),
        model=HookedZeroModel(model),
    )
    xa = torch.tensor([[0.5, 1.0]], dtype=D)  # bound v / (1 - q) = 2: c_1 = 2.3
    xb = torch.tensor([[0.5, 2.0]], dtype=D)  # bound 4: c_1 = 4.5
    ctrl(0.0, xa)
    assert chain.gains[0].item() == pytest.approx(2.3, rel=1e-14)
    ctrl(0.1, xb)
    assert chain.gains[0].item() == pytest.approx(2.3, rel=1e-14)  # same window: kept
    ctrl.reset(0.1, xb)
    assert chain.window == -1 and model.resets == 1
    assert chain.gains_feasible is None and chain.infeasibility_certificate is None
    ctrl(0.1, xb)
    assert chain.gains[0].item() == pytest.approx(4.5, rel=1e-14)
    assert [r[0] for r in model.records] == [0.0, 0.1, 0.1]


def test_dt_and_substeps_come_from_the_chain():
    ctrl, _ = _filter(torch.zeros(3, 2, dtype=D))
    assert ctrl.dt == DT == ctrl.chain.dt
    assert ctrl.max_substeps == 1
    assert ctrl.control_substeps(T0 - 0.1) == 1 and ctrl.control_substeps(T0 + 0.1) == 1


@pytest.mark.parametrize("k, m", [(3, 2), (2, 1)])
def test_filter_rejects_a_qp_of_the_wrong_size(k, m):
    chain = BarrierChain(
        LinearBarrier(NORMALS, OFFSETS),
        order=2,
        dof=2,
        schedule=WindowSchedule([(T0, T_PRE)], ALPHA),
        gains=GainPolicy(),
        dt=DT,
    )
    with pytest.raises(ConfigError, match=rf"got \({k}, {m}\)"):
        SafetyFilterController(
            TwoLinkArm(),
            nominal=lambda t, x: x[..., :2],
            chain=chain,
            qp=SafetyQP(num_inputs=m, num_constraints=k),
            model=ZeroModel(),
        )


# ------------------------------------------------------------- what a certificate rests on
def test_certificate_names_the_result_and_model_assumption():
    from ptsf_torch.control.controllers import ControllerSpec

    ptsc = ControllerSpec(name="ptsc", filter=True, model="none").certificate()
    assert "known d" in ptsc["result"] and "d = 0" in ptsc["result"]
    declared = ControllerSpec(name="p", model="none", assumed_disturbance_bound=[40, 50])
    assert declared.assumed_disturbance_bound == [40.0, 50.0]
    assert "declared bound" in declared.certificate()["result"]
    assert "Lemma 1" in ControllerSpec(name="g", model="gp").certificate()["result"]
    assert ControllerSpec(name="n", filter=False).certificate()["result"] is None


@pytest.mark.parametrize(
    "kwargs",
    [
        {"model": "gp", "assumed_disturbance_bound": 1.0},
        {"filter": False, "assumed_disturbance_bound": 1.0},
        {"assumed_disturbance_bound": -1.0},
        {"assumed_disturbance_bound": []},
        {"assumed_disturbance_bound": [True]},
    ],
)
def test_assumed_disturbance_bound_rejected_where_meaningless(kwargs):
    from ptsf_torch.control.controllers import ControllerSpec
    from ptsf_torch.core.exceptions import ConfigError

    with pytest.raises(ConfigError, match="assumed_disturbance_bound"):
        ControllerSpec(name="x", **kwargs)


def test_declared_bound_model_is_mu_zero_eta_bound():
    from ptsf_torch.control.models import DeclaredBoundModel

    mu, eta = DeclaredBoundModel(torch.tensor([2.0, 3.0], dtype=torch.float64))(
        torch.zeros(4, 4, dtype=torch.float64)
    )
    assert mu is None and eta.shape == (4, 2) and eta[:, 1].eq(3.0).all()
