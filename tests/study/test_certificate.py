"""What the certified rate of each controller checks (study.experiment._model_assumptions):
a model-free filter needs d = 0 or its declared bound at every visited state, a controller
without a filter or with an unchecked online bound is never certified."""

from types import SimpleNamespace

import torch

from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.study.experiment import MonteCarloSetup, _model_assumptions

D = torch.float64


def _part(d_value: float):
    part = SimpleNamespace(d_true=lambda x: torch.full((*x.shape[:-1], 2), d_value, dtype=D))
    part.declared_bound = lambda spec: MonteCarloSetup.declared_bound(
        SimpleNamespace(x0=torch.zeros(1, dtype=D), system=SimpleNamespace(block_dim=2)), spec
    )
    return part


def _ro(R=3, T=5):
    return SimpleNamespace(runs=R, x=torch.zeros(R, T + 1, 4, dtype=D))


def test_model_free_filter_needs_d_zero_or_the_declared_bound():
    ptsc = ControllerSpec(name="ptsc", model="none")
    assert _model_assumptions(_part(0.0), ptsc, _ro())["known_d_ok"].all()
    assert not _model_assumptions(_part(0.5), ptsc, _ro())["known_d_ok"].any()
    declared = ControllerSpec(name="p", model="none", assumed_disturbance_bound=1.0)
    assert _model_assumptions(_part(0.5), declared, _ro())["declared_bound_ok"].all()
    assert not _model_assumptions(_part(1.5), declared, _ro())["declared_bound_ok"].any()


def test_no_filter_and_online_gp_never_certified_oracle_and_gp_add_nothing():
    nominal = _model_assumptions(_part(0.0), ControllerSpec(name="n", filter=False), _ro())
    assert nominal["unchecked"]["no_safety_filter"].all()
    online = ControllerSpec(name="o", model="gp", online={"budget": 1})
    assert _model_assumptions(_part(0.0), online, _ro())["unchecked"]["bound_unchecked"].all()
    assert _model_assumptions(_part(1.0), ControllerSpec(name="g", model="gp"), _ro()) == {}
    assert _model_assumptions(_part(1.0), ControllerSpec(name="o", model="oracle"), _ro()) == {}
    assert _model_assumptions(_part(1.0), None, _ro()) == {}


def test_spot_check_volume_fraction_matches_the_exact_measure():
    """In 1-D the fraction of [0, 10] within 0.5 of three check points is the measure of the
    union of their intervals: the Monte Carlo estimate agrees within 4 standard errors."""
    from ptsf_torch.study.experiment import spot_check_volume

    box = torch.tensor([[0.0, 10.0]], dtype=D)
    x = torch.tensor([[0.0], [3.2], [3.6]], dtype=D)  # covered: [0, .5] + [2.7, 4.1] = 1.9
    out = spot_check_volume(x, box, 0.5, seed=0, samples=20000)
    assert out["points"] == 3
    assert abs(out["volume_fraction_within_lengthscale"] - 0.19) < 4 * out["standard_error"]
