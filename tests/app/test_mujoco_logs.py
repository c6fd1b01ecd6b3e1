"""The MuJoCo + logs route end to end: ``ptsf_torch.collect`` writes logs from the experiment's
MuJoCo plant and ``ptsf_torch.train`` learns d from them (data.source: logs) and runs the study
in MuJoCo; metrics.json records the plant, the data source, the misspecification and the bound
along the trajectories against MuJoCo's own d. Also: runs that share one data set fit one GP
(app.compose.identical_runs), and the trajectory bound check uses the plant's d(x, u)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

TINY_TRAIN = [
    "runs=2",
    "sim.horizon=0.02",
    "data.num_points=40",
    "bound.test_points=20",
    "bound.check_points=64",
    "output.figures=false",
    "output.save_arrays=false",
    "progress=false",
    "sim.workers=1",
]


def _compose(config_name: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from ptsf_torch.app.config import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name=config_name, overrides=overrides)


def test_collect_then_train_on_the_logs(tmp_path, monkeypatch):
    """The README's two commands (through the app API, tiny sizes) from one folder: the
    experiment's data.path finds the collect command's output_dir."""
    pytest.importorskip("mujoco")
    pytest.importorskip("pinocchio")
    from ptsf_torch.app.collect import collect
    from ptsf_torch.app.train import run

    monkeypatch.chdir(tmp_path)  # both commands resolve logs/<experiment_name> from here
    experiment = "+experiment=panda_mujoco"
    files = collect(
        _compose("collect", [experiment, "collect.trajectories=2", "collect.duration=0.4"])
    )
    assert [f.parent for f in files] == [tmp_path / "logs" / "panda_mujoco"] * 2
    out = tmp_path / "run"
    out.mkdir()
    run(_compose("config", [experiment, *TINY_TRAIN]), out)
    saved = json.loads((out / "metrics.json").read_text())

    plant = saved["plant"]
    assert plant["kind"] == "mujoco" and plant["version"].startswith("4.")
    assert plant["timestep"] == 0.001 and plant["effects"]["payload_mass"] == 1.0
    mis = plant["misspecification"]
    assert mis["along"]["max"] > 0 and mis["over_u"]["max"] > 0

    src = saved["data_source"]
    assert src["kind"] == "logs" and [f["path"] for f in src["files"]] == [str(f) for f in files]
    assert all(len(f["sha256"]) == 64 for f in src["files"])
    assert src["noise_std_from"] == "estimated" and src["selection"]["points"] == 40

    gp = saved["gp"]
    assert set(gp["trajectory"]) == {"ptsgpc"}
    along = gp["trajectory"]["ptsgpc"]
    assert 0 <= along["uniform_coverage"] <= 1 and along["worst_ratio"]["value"] > 0
    # one data set for both runs: one fit, the same GP in every run
    hyper = gp["hyperparameters_mean"]
    assert hyper and saved["runs"] == 2
    ratios = gp["uniform_ratio_per_run"]
    assert ratios[0] == ratios[1]
    for section in ("controllers", "gp", "windows"):
        assert "plant" not in saved[section] and "data_source" not in saved[section]


def _data(runs: int, same: bool):
    from ptsf_torch.learning.data import TrainingData

    gen = torch.Generator().manual_seed(0)
    x = torch.rand(1, 30, 2, generator=gen, dtype=torch.float64)
    freq = torch.arange(1.0, 8.0, dtype=torch.float64)  # 7 outputs, as the arms (SIMD widths)
    y = torch.sin(freq * x[..., :1] + x[..., 1:]).expand(runs, -1, -1).clone()
    if not same:
        y[1:] += 0.01 * torch.randn(runs - 1, 30, 7, generator=gen, dtype=torch.float64)
    box = torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    noise = torch.linspace(0.011, 0.017, 7, dtype=torch.float64)
    return TrainingData(x, y, noise, box)


def test_identical_runs_fit_once_and_match_separate_fits():
    """Runs with one data set: one GP fitted and expanded over the runs gives the posterior of
    R separate fits of that data (to round-off); data that differ between runs are not merged."""
    from ptsf_torch.app.compose import identical_runs
    from ptsf_torch.learning.gp import MultiOutputGP

    assert identical_runs(_data(3, same=False)) is None
    assert identical_runs(_data(1, same=True)) is None
    data = _data(3, same=True)
    one = identical_runs(data)
    assert one.runs == 1 and torch.equal(one.targets[0], data.targets[0])

    kw = dict(lengthscale=0.5, ard=True, learn_noise=False)
    separate = MultiOutputGP(data, **kw)
    separate.fit(10, 0.05)
    shared = MultiOutputGP(one, **kw)
    shared.fit(10, 0.05)
    shared = shared.repeat_runs(3)
    q = torch.rand(3, 50, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        for a, b in zip(separate.posterior(q), shared.posterior(q)):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(separate.lengthscale, shared.lengthscale, rtol=1e-10, atol=0)
        assert shared.posterior_cache()["L"].shape[0] == 1  # one factor per output, all runs
        assert separate.posterior_cache()["L"].shape[0] == 3


def test_the_trajectory_bound_uses_the_plants_d_along_the_inputs():
    """With a true plant whose d depends on u (d_along), |d - mu| along a rollout is taken from
    d_along(x, u), not from the model's d(x)."""
    from ptsf_torch.study.experiment import _trajectory_bound

    R, T, m = 2, 5, 1
    x = torch.zeros(R, T + 1, 2)
    u = torch.full((R, T, m), 3.0)
    plant_d = type(
        "PlantD",
        (),
        {
            "__call__": lambda self, x: torch.zeros(*x.shape[:-1], m),
            "d_along": lambda self, x, u: 2.0 * u,
        },  # fmt: skip
    )()
    setup = SimpleNamespace(
        system=SimpleNamespace(block_dim=m),
        input_map=lambda z: z[..., :1],
        d_true=plant_d,
        gp=SimpleNamespace(posterior=lambda z, return_var: (torch.ones(*z.shape[:-1], m), None)),
    )
    ro = SimpleNamespace(x=x, u=u, info={"eta": torch.full((R, T, m), 4.0)})
    out = _trajectory_bound(setup, ro)
    np.testing.assert_allclose(out["err"].numpy(), 5.0)  # |2 u - 1|, not |0 - 1|
    assert not bool(out["bound_ok"].any())


def test_the_uniform_check_of_identical_runs_is_one_runs():
    """A GP repeated over runs with a d the same in every run: the uniform check of run 0
    stands for all runs and equals the full check (per-run ratios, coverage, worst)."""
    from ptsf_torch.learning.bound import build_bound
    from ptsf_torch.learning.coverage import uniform_check
    from ptsf_torch.learning.gp import MultiOutputGP
    from ptsf_torch.study.experiment import _uniform_check

    one = _data(1, same=True)
    gp1 = MultiOutputGP(one, lengthscale=0.5, learn_noise=False)
    bound = build_bound("lederer", gp1, generator=torch.Generator().manual_seed(0))
    gp = gp1.repeat_runs(3)
    bound = bound.subset(torch.zeros(3, dtype=torch.long))
    freq = torch.arange(1.0, 8.0, dtype=torch.float64)

    class SameD:
        same_in_every_run = True

        def __call__(self, x):
            return torch.sin(freq * x[..., :1] + x[..., 1:2])

    imap = SimpleNamespace(to_state=lambda z: z)  # the check's inputs are the states here
    options = dict(resolution=11, points=121, seed=0, keep_maps=False, workers=1)
    full = uniform_check(gp, bound, SameD(), imap, **options)
    fast = _uniform_check(gp, bound, SameD(), imap, **options)
    torch.testing.assert_close(fast["per_run"], full["per_run"], rtol=1e-12, atol=0)
    assert fast["coverage"] == full["coverage"] and fast["worst"]["value"] == pytest.approx(
        full["worst"]["value"], rel=1e-12
    )
    assert fast["per_run"].shape == (3,)


def test_repeat_runs_needs_a_one_run_model():
    from ptsf_torch.core.exceptions import ShapeError, ValueRangeError
    from ptsf_torch.learning.gp import MultiOutputGP

    with pytest.raises(ShapeError, match=r"^repeat_runs: expected a model of one run"):
        MultiOutputGP(_data(3, same=True)).repeat_runs(2)
    with pytest.raises(ValueRangeError, match=r"^runs: expected an integer >= 1"):
        MultiOutputGP(_data(1, same=True)).repeat_runs(0)
