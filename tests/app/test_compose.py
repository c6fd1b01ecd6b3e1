"""app.compose: the composition root (config -> Study) and how library errors get config paths."""

from __future__ import annotations

import pytest

from ptsf_torch.app.compose import build, config_path, with_config_path
from ptsf_torch.core.exceptions import ConfigError, ValueRangeError
from ptsf_torch.study import Results, Study


@pytest.mark.parametrize(
    "message, section, by_argument, new",
    [
        (
            "c_last: expected x (got 1)",
            "safety.gains",
            {},
            "safety.gains.c_last: expected x (got 1)",
        ),
        ("windows[0].t0: expected x", "safety", {}, "safety.windows[0].t0: expected x"),
        ("u_min/u_max: expected a", "qp", {"torque_limits": "robot"}, "qp.u_min/u_max: expected a"),
        (
            "torque_limits: expected a",
            "qp",
            {"torque_limits": "robot"},
            "robot.torque_limits: expected a",
        ),
        ("kernel: expected one of", "gp", {"kernel": "kernel"}, "kernel.kernel: expected one of"),
        (
            "weights.safety: expected x",
            None,
            {"weights": "finetune"},
            "finetune.weights.safety: expected x",
        ),
        ("it broke", "sim", {}, "sim: it broke"),
    ],
)
def test_library_errors_get_their_config_path(message, section, by_argument, new):
    err = with_config_path(ValueRangeError(message), section, by_argument)
    assert isinstance(err, ValueRangeError) and str(err) == new


@pytest.mark.parametrize(
    "message, section, by_argument",
    [
        ("bound.delta: expected x", "bound", {}),  # already a config key
        ("barrier: expected x", "safety.gains", {"barrier": ""}),  # a top-level key
        ("other: expected x", None, {"weights": "finetune"}),  # not about the config
        ("sim: it broke", "sim", {}),
    ],
)
def test_messages_already_right_are_kept(message, section, by_argument):
    err = ConfigError(message)
    assert with_config_path(err, section, by_argument) is err


def test_config_path_reraises_only_library_errors():
    with pytest.raises(ConfigError, match=r"^safety\.gains\.floor: expected"):
        with config_path("safety.gains"):
            raise ConfigError("floor: expected a number (got 0)")
    with pytest.raises(KeyError):
        with config_path("safety.gains"):
            raise KeyError("not a library error")


def test_build_is_typed_and_trains_nothing(compose_cfg, monkeypatch):
    import ptsf_torch.app.compose as compose

    monkeypatch.setattr(compose, "train_gp", lambda *a: pytest.fail("trained during build"))
    study = build(compose_cfg(["runs=2"]))
    assert isinstance(study, Study) and study.needs_gp and study.setup.gp is None
    assert set(study.controllers) == {"nominal", "ptsc", "ptsgpc", "oracle"}
    assert study.quality.check_resolution == 301 and study.output.formats == ("png", "pdf")


def test_study_run_returns_results_with_rates(compose_cfg, tmp_path):
    cfg = compose_cfg(
        ["runs=2", "sim.horizon=0.05", "output.figures=false", "data.num_points=100",
         "bound.test_points=20", "bound.check_resolution=21", "progress=false"]
    )  # fmt: skip
    results = build(cfg).run(tmp_path)
    assert isinstance(results, Results) and (tmp_path / "metrics.json").is_file()
    rates = results.rates("ptsgpc")
    assert rates["strict"] == results.metrics["controllers"]["ptsgpc"]["ptsf_rate_strict"]
    assert set(rates) == {"tolerant", "strict", "certified"}
    with pytest.raises(ConfigError, match=r"^controller: expected one of"):
        results.rates("nope")
