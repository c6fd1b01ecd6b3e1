"""Nominal laws (control.nominal) and the ``nominal`` config group."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.app.compose import build_setup
from ptsf_torch.control.nominal import CascadedPD, linear_feedback
from ptsf_torch.control.reference import LinearFeedbackController, SinusoidalReference
from ptsf_torch.core.exceptions import ConfigError

F64 = torch.float64
REF = SinusoidalReference([1.0, 0.5], [1.0, 2.0], [0.3, -0.2], [0.1, 0.0])


def _x(seed=0, n=2):
    return torch.randn(5, 2 * n, generator=torch.Generator().manual_seed(seed), dtype=F64)


def test_linear_feedback_is_the_pd_law():
    """u = Kp (q_d - q) + Kd (dq_d - dq), recomputed by hand."""
    law = linear_feedback(REF, order=2, kp=[50.0, 40.0], kd=[25.0, 20.0])
    x, t = _x(), 0.7
    q_d, dq_d = REF.derivative(t), REF.derivative(t, 1)
    expected = torch.tensor([50.0, 40.0], dtype=F64) * (q_d - x[:, :2]) + torch.tensor(
        [25.0, 20.0], dtype=F64
    ) * (dq_d - x[:, 2:])
    assert torch.allclose(law(t, x), expected, rtol=1e-14, atol=1e-12)
    assert isinstance(law, LinearFeedbackController)


def test_gains_take_precedence_and_any_order():
    law = linear_feedback(REF, order=3, kp=[1.0, 1.0], gains=[[8.0, 8.0], [12.0, 12.0], [6.0, 6.0]])
    x, t = _x(1, n=3), 0.2
    target = REF(t, 3)
    expected = (
        (target - x).reshape(5, 3, 2) * torch.tensor([8.0, 12.0, 6.0], dtype=F64)[:, None]
    ).sum(1)
    assert torch.allclose(law(t, x), expected, rtol=1e-14)


def test_wrong_number_of_gain_lists_names_the_argument():
    with pytest.raises(ConfigError, match=r"^gains: expected 3 gain lists"):
        linear_feedback(REF, order=3, kp=[1.0, 1.0], kd=[1.0, 1.0])


def test_cascaded_pd_formula():
    """u = Kp e + Kv (Kp e - dq), e = q_d - q: no dq_d feedforward."""
    law = CascadedPD(REF, order=2, kp=2.0, kv=[25.0, 10.0])
    x, t = _x(2), 1.3
    e = REF.derivative(t) - x[:, :2]
    v = 2.0 * e
    expected = v + torch.tensor([25.0, 10.0], dtype=F64) * (v - x[:, 2:])
    assert torch.allclose(law(t, x), expected, rtol=1e-14)
    with pytest.raises(ConfigError, match=r"^order: expected 2"):
        CascadedPD(REF, order=3, kp=1.0, kv=1.0)


def test_config_group_selects_the_law(compose_cfg):
    setup, _ = build_setup(compose_cfg(["nominal=cascaded_pd", "runs=2"]))
    assert isinstance(setup.nominal, CascadedPD)
    assert torch.equal(setup.nominal.kp, torch.tensor([2.0, 2.0], dtype=F64))
    default, _ = build_setup(compose_cfg(["runs=2"]))
    assert isinstance(default.nominal, LinearFeedbackController)


def test_config_error_carries_the_config_path(compose_cfg):
    with pytest.raises(ConfigError, match=r"^nominal\.gains: expected 2 gain lists"):
        build_setup(compose_cfg(["runs=2", "nominal.gains=[[1.0,1.0]]"]))


def test_a_users_own_law_by_target(compose_cfg):
    cfg = compose_cfg(["runs=2"])
    cfg.nominal = {"_target_": f"{__name__}.zero_law", "gain": 3.0}
    setup, _ = build_setup(cfg)
    assert torch.equal(setup.nominal(0.0, _x()), torch.zeros(5, 2, dtype=F64))


def zero_law(reference, *, order, gain, dtype=F64, device="cpu"):
    """A user's law: u = 0 (any callable (t, x) -> u with these keyword arguments)."""
    assert order == 2 and math.isfinite(gain)
    return lambda t, x: torch.zeros(*x.shape[:-1], reference.dim, dtype=x.dtype)
