"""ptsf_torch.core.checks.check_finite: the sum shortcut never hides a bad value and never
rejects finite values whose sum overflows."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.core.checks import check_finite
from ptsf_torch.core.exceptions import NonFiniteError


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_single_bad_value_is_found_with_its_index(bad, dtype):
    t = torch.ones(3, 4, 5, dtype=dtype)
    t[2, 1, 3] = bad
    with pytest.raises(NonFiniteError, match=r"targets.*\[2, 1, 3\]"):
        check_finite("targets", t)


def test_inf_and_minus_inf_that_cancel_in_a_sum_are_still_found():
    t = torch.tensor([1.0, math.inf, -math.inf], dtype=torch.float64)
    with pytest.raises(NonFiniteError, match=r"\[1\]"):
        check_finite("x", t)


def test_finite_values_whose_sum_overflows_pass():
    t = torch.full((4,), 1e308, dtype=torch.float64)
    assert not math.isfinite(float(t.sum()))
    assert check_finite("x", t) is t


def test_integer_and_grad_tensors():
    assert check_finite("n", torch.arange(5)).dtype == torch.int64
    t = torch.ones(3, dtype=torch.float64, requires_grad=True)
    assert check_finite("p", t) is t
