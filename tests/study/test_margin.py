"""The study's sampled-data margin (study.margin): with safety.sampled_data.kind=bound the
bound of safety.sampled_data.margin_bound becomes the filters' constant margin (drift factor 0)
before any rollout, and the exported TorchScript controller carries it as its constant; the
bound needs a state box; the metrics.json report of the estimate in use."""

from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.compose import build_setup, train_gp
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.export import ExportedController
from ptsf_torch.core.exceptions import ConfigError
from ptsf_torch.study.margin import margin_report, note_visited, prepare_margin

TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=1.03",
    "output.figures=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
]
BOUND = ["safety.sampled_data.kind=bound", "safety.sampled_data.velocity_bound=20"]


def _setup(*overrides):
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + list(overrides))
    setup, specs = build_setup(cfg)
    setup.gp, setup.bound, _, _ = train_gp(cfg, setup)
    return setup, specs


def test_bound_kind_sets_a_constant_margin_that_the_artefact_exports():
    setup, specs = _setup(*BOUND, "safety.sampled_data.input_bound=400")
    assert setup.sampled_data == {"constant": 0.1, "drift_factor": 1.0}
    result = prepare_margin(setup)
    nu = result["value"]
    assert setup.sampled_data == {"constant": nu, "drift_factor": 0.0}
    assert nu == max(result["per_row"]) and result["h_units"] == pytest.approx(
        nu * (1e-3 / 0.5) ** 2
    )
    assert result["constants"]["input_bound"] == [400.0, 400.0]
    ctrl = setup.controller(specs["ptsgpc"])
    assert ctrl.margin.constant == nu and ctrl.margin.drift_factor == 0.0
    exported = ExportedController(ctrl)
    assert exported.margin_on and exported.nu0 == nu and exported.drift == 0.0
    A, b = torch.ones(2, 4, 2, dtype=torch.float64), torch.zeros(2, 4, dtype=torch.float64)
    torch.testing.assert_close(exported._margin(A, b), torch.full_like(b, nu))


def test_bound_kind_needs_the_velocity_and_input_box():
    setup, _ = _setup("safety.sampled_data.kind=bound")
    with pytest.raises(ConfigError, match=r"^safety\.sampled_data\.velocity_bound: expected"):
        prepare_margin(setup)
    setup, _ = _setup(*BOUND)  # qp.u_max null and no input_bound
    with pytest.raises(ConfigError, match=r"^safety\.sampled_data\.input_bound: expected"):
        prepare_margin(setup)


def test_estimate_report_carries_the_a_posteriori_bound_of_the_visited_box():
    setup, _ = _setup()
    assert prepare_margin(setup) is None  # the estimate stays the margin in use
    x = torch.zeros(2, 5, 4, dtype=torch.float64)
    x[..., 2:] = torch.tensor([3.0, -4.0], dtype=torch.float64)
    u = torch.full((2, 5, 2), 50.0, dtype=torch.float64)
    x[1, 2, 3] = float("nan")  # a non-finite entry (a failed run) is skipped
    note_visited(setup.visited, SimpleNamespace(x=x, u=u), 2)
    note_visited(setup.visited, SimpleNamespace(x=x / 2, u=u * 0.5), 2)  # a second batch
    out = margin_report(setup, None)
    assert out["kind"] == "estimate" and out["value"] == 0.1 and out["drift_factor"] == 1.0
    assert out["value_h_units"] == pytest.approx(0.1 * (1e-3 / 0.5) ** 2)
    consts = out["bound"]["constants"]
    assert consts["velocity_bound"] == [3.0, 4.0] and consts["input_bound"] == [50.0, 50.0]
    assert out["bound_value"] > out["value"] and "a posteriori" in out["bound"]["box_source"]
