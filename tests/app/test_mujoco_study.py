"""+experiment=panda_mujoco / iiwa7_mujoco as studies: MuJoCo is the plant the rollouts step, the
between-samples re-check uses MuJoCo's substep states and metrics.json records the plant and
the measured misspecification of d(x) as a top-level key. The experiments learn from collected
logs (data.source: logs, a reader of another branch); here the data come from the function
source (the keys deleted), which the plant part does not depend on."""

from __future__ import annotations

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pinocchio")

SMALL = [
    "~data.source",
    "~data.path",
    "data.noise_std=0.01",  # the experiments estimate it from the logs (null)
    "runs=2",
    "sim.horizon=0.02",
    "data.num_points=20",
    "bound.test_points=20",
    "bound.check_points=64",
    "output.figures=false",
    "output.save_arrays=false",
    "progress=false",
    "sim.workers=1",
    # the function source's 20 uniform points in the 14-D box do not cover the iiwa's MuJoCo d
    # (uniform coverage 0): the plant part is tested, the logs-learned GP is not
    "health.on_failure=warn",
]


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["panda_mujoco", "iiwa7_mujoco"])
def test_mujoco_study_records_the_plant(experiment, tmp_path):
    import torch
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.config import config_dir
    from ptsf_torch.app.train import run

    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"+experiment={experiment}", *SMALL])
    metrics = run(cfg, tmp_path)
    plant = metrics["plant"]
    assert plant["kind"] == "mujoco" and plant["version"].startswith("4.")
    assert plant["timestep"] == 0.001 and plant["effects"]["payload_mass"] == 1.0
    mis = plant["misspecification"]
    assert mis["controller"] == "nominal" and mis["along"]["max"] > 0
    assert mis["over_u"]["max"] > mis["over_u"]["median"] > 0  # armature and payload: d(x, u)
    for name in ("ptsc", "ptsgpc", "oracle"):
        between = metrics["controllers"][name]["between_samples"]
        assert between["substeps"] == 4 and between["integrator_end_error_max"] == 0.0
    assert "plant" not in metrics["controllers"] and "plant" not in metrics["gp"]


def test_fine_substeps_must_match_the_plant(tmp_path):
    """metrics.fine_substeps other than sim.dt / timestep is refused before any rollout."""
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.compose import build_setup
    from ptsf_torch.app.config import config_dir
    from ptsf_torch.core.exceptions import ConfigError

    overrides = ["+experiment=iiwa7_mujoco", *SMALL, "metrics.fine_substeps=10"]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    setup, _ = build_setup(cfg)
    with pytest.raises(ConfigError, match="metrics.fine_substeps"):
        setup.plant(exact=True)
