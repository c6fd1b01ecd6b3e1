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
