"""End-to-end parity of the exported controller with a finished study: driven only by the
recorded (t, x) of rollouts.npz, the artefact (its own gain policy at the window starts, the
feasible policy's LP included) returns the recorded u at every step of every run."""

import pytest
from control_helpers import TINY
from hydra import compose, initialize_config_dir

from ptsf_torch.app.bench_export import recorded_parity
from ptsf_torch.app.config import config_dir
from ptsf_torch.app.jobs import job_record
from ptsf_torch.app.train import run

#: CI size: 2 runs across both windows of the two-link experiments (t0 = 0 and 1 s)
CI = [o for o in TINY if not o.startswith("+experiment=")] + [
    "output.array_dtype=float64",
    "bound.check_resolution=21",
    "metrics.fine_substeps=1",
]


def _finished(tmp_path, experiment: str, *extra: str):
    overrides = [f"+experiment={experiment}", *CI, *extra]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    run(cfg, tmp_path, job=job_record(cfg, overrides))
    return tmp_path


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["two_link", "two_link_paper_literal"])
def test_artefact_reproduces_the_recorded_u_of_every_run_and_step(tmp_path, experiment):
    """two_link: feasible gains (the LP raises c_1 at both window starts), sampled-data margin;
    paper-literal: theorem1 gains, no margin, infeasible (relaxed) QP steps. Every filter
    controller (ptsc, ptsgpc, oracle) within 1e-9 N m, no failed step."""
    parity = recorded_parity(_finished(tmp_path, experiment))
    assert sorted(parity) == ["oracle", "ptsc", "ptsgpc"]
    for name, res in parity.items():
        assert res["steps"] == 2 * 1030 and res["failed"] == 0, (name, res)
        assert res["max_abs_du"] <= 1e-9, (name, res)


def test_systems_other_than_the_two_link_arm_are_refused_by_name(tmp_path):
    """integrator3 (an order-3 integrator chain) does not export: the artefact holds the
    two-link arm's closed-form dynamics and the order-2 chain (ptsf_torch.control.export)."""
    from ptsf_torch.app.compose import build_setup
    from ptsf_torch.control.export import export_controller
    from ptsf_torch.core.exceptions import ConfigError

    overrides = ["+experiment=integrator3", "runs=2", "output.figures=false", "progress=false"]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    setup, specs = build_setup(cfg)
    with pytest.raises(ConfigError, match=r"^system: expected robots.TwoLinkArm"):
        export_controller(setup.controller(specs["ptsc"]), tmp_path / "ptsc.pt")
