"""Split-conformal calibration of the bound's scale (learning.calibration), on synthetic cases
whose answer is known: i.i.d. scores of a known distribution (the conformal quantile's coverage
is exactly k / (n + 1) in expectation), and d planted at mu + k_r sigma (each run's score is
k_r, so the calibrated scale and the uniform coverage at it are known exactly)."""

from __future__ import annotations

import math

import pytest
import torch

from ptsf_torch.core.exceptions import ValueRangeError
from ptsf_torch.learning import ErrorBound, MultiOutputGP, TrainingData
from ptsf_torch.learning.calibration import (
    calibrate,
    conformal_rank,
    conformal_scale,
    run_scores,
    scores_at,
    with_scale,
)
from ptsf_torch.learning.coverage import check_points, uniform_check
from ptsf_torch.learning.data import InputMap

F64 = torch.float64


def test_conformal_quantile_has_its_exact_expected_coverage():
    """Exp(1) scores: F(s) = 1 - exp(-s); E[F(s_(k))] = k / (n + 1) (= 0.9 for n = 99, a = 0.1)
    and every draw covers >= 1 - a of its own calibration scores."""
    gen = torch.Generator().manual_seed(0)
    n, a, trials = 99, 0.1, 4000
    scores = -torch.log(torch.rand(trials, n, generator=gen, dtype=F64))
    k = conformal_rank(n, a)
    assert k == 90
    s = torch.stack([conformal_scale(row, a) for row in scores])
    coverage = 1 - torch.exp(-s)  # true coverage of a new score
    assert abs(float(coverage.mean()) - k / (n + 1)) < 0.003
    assert float(coverage.mean()) >= 1 - a - 0.003
    assert bool(((scores <= s[:, None]).double().mean(-1) >= 1 - a).all())


def test_too_few_runs_is_an_error_naming_the_need():
    with pytest.raises(ValueRangeError, match="calibration runs: expected at least 49"):
        conformal_rank(48, 0.02)
    assert conformal_rank(49, 0.02) == 49
    short = torch.arange(10, dtype=F64)
    assert float(conformal_scale(short, 0.02, clip=True)) == 9.0  # clipped to the largest


def _planted(runs: int, k: torch.Tensor):
    """GPs on a shared 1-D grid and d = mu + k_r sigma (k_r > 0 per run): score of run r = k_r."""
    X = torch.linspace(-1, 1, 7, dtype=F64).reshape(1, 7, 1)
    y = torch.sin(3 * X).expand(runs, 7, 1).clone()
    box = torch.tensor([[-1.5, 1.5]], dtype=F64)
    data = TrainingData(X, y, torch.full((1,), 0.05, dtype=F64), box)
    gp = MultiOutputGP(data, lengthscale=0.4, prior_mean="zero", structure="dense")
    bound = ErrorBound.from_gp(gp, generator=torch.Generator().manual_seed(1))
    bound.gamma = torch.zeros_like(bound.gamma)  # the score is then exactly |d - mu| / sigma

    def d_true(x):  # states (R, Q, 1) -> (R, Q, 1)
        with torch.no_grad():
            mean, var = gp.posterior(x[..., :1])
        return mean + k.reshape(-1, 1, 1) * var.sqrt()

    return gp, bound, d_true, InputMap("x1", 1, 1)


def test_scores_and_calibrated_coverage_are_the_planted_values():
    runs = 60
    k = torch.linspace(0.5, 3.0, runs, dtype=F64)[torch.randperm(runs)]
    gp, bound, d_true, imap = _planted(runs, k)
    scores = run_scores(gp, bound, d_true, imap, resolution=101)
    assert torch.allclose(scores, k, rtol=1e-9)
    grid = check_points(gp.data.box, resolution=31)[0]
    assert torch.allclose(scores_at(gp, bound, d_true, imap, grid), k, rtol=1e-9)
    a = 0.05
    cal = calibrate(scores, a)
    rank = math.ceil((runs + 1) * (1 - a))  # 58
    assert cal.rank == rank and cal.scale == pytest.approx(
        float(k.sort().values[rank - 1]), rel=1e-8
    )
    assert cal.coverage == pytest.approx(rank / runs) and cal.coverage >= 1 - a
    # the uniform check (learning.coverage) at the calibrated scale agrees
    uniform = uniform_check(gp, with_scale(bound, cal.scale), d_true, imap, resolution=101)
    assert uniform["coverage"] == pytest.approx(rank / runs)
    below = uniform_check(gp, with_scale(bound, 0.4), d_true, imap, resolution=101)
    assert below["coverage"] == 0.0  # every run's k_r > 0.4: the check can fail


def test_scale_gradient_flows_to_the_lengthscale():
    runs = 4
    gp, bound, d_true, imap = _planted(runs, torch.ones(runs, dtype=F64))
    ls = torch.tensor(0.5, dtype=F64, requires_grad=True)
    gp.set_hyperparameters(lengthscale=ls)  # mu, sigma carry the gradient; d is data (none)
    grid = check_points(gp.data.box, resolution=31)[0]
    s = conformal_scale(scores_at(gp, bound, d_true, imap, grid), 0.2, clip=True)
    (g,) = torch.autograd.grad(s, ls)
    assert torch.isfinite(g) and float(g.abs()) > 0
    # its value: d s / d lengthscale with d held fixed (data), against central finite
    # differences and gradcheck in float64. At the planted d every check point ties for the
    # maximum (score k_r everywhere: a kink of the max); with d frozen at lengthscale 0.5 and
    # s evaluated at 0.6 the maximum is at one point and s is smooth (all runs share the data)
    frozen = d_true(imap.to_state(grid.unsqueeze(0).expand(runs, -1, -1)))

    def scale(value):
        gp.set_hyperparameters(lengthscale=value)
        return conformal_scale(scores_at(gp, bound, lambda x: frozen, imap, grid), 0.2, clip=True)

    ls = torch.tensor(0.6, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(scale(ls), ls)
    step = 1e-6
    with torch.no_grad():
        fd = (scale(ls + step) - scale(ls - step)) / (2 * step)
    assert abs(float(g - fd)) <= 1e-6 * abs(float(fd)), (float(g), float(fd))
    assert torch.autograd.gradcheck(scale, (ls,), eps=1e-6, atol=1e-8, rtol=1e-5)
