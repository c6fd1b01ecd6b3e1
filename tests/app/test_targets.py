"""ptsf_torch.app.targets: the allow-list of ``_target_`` for configs read from folders. It
checks the whole tree, as written and resolved, and names each refused target's config path."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf

from ptsf_torch.app import targets
from ptsf_torch.app.targets import TargetNotAllowed, allow_target, check_targets, is_allowed
from ptsf_torch.core.exceptions import ConfigError


@pytest.fixture(autouse=True)
def _empty_registry(monkeypatch):
    monkeypatch.setattr(targets, "_registered", set())


def test_own_targets_are_allowed_and_lookalikes_are_not():
    assert is_allowed("ptsf_torch.dynamics.robots.TwoLinkArm")
    for bad in ("ptsf_torch_evil.x", "ptsf_torch", "torch.load", "builtins.open", "os.system"):
        assert not is_allowed(bad), bad
    for bad in ("ptsf_torch.${x}", "ptsf_torch..x", " ptsf_torch.x", 3, None):
        assert not is_allowed(bad), bad


def test_every_refused_target_is_named_with_its_config_path():
    config = {
        "robot": {"_target_": "ptsf_torch.dynamics.robots.TwoLinkArm"},
        "safety": {"windows": [{"t0": 0.0}, {"_target_": "shutil.copyfile", "src": "a"}]},
        "gp": {"mean": {"function": {"_target_": "builtins.open", "mode": "w"}}},
    }
    with pytest.raises(TargetNotAllowed) as info:
        check_targets(config, source="run folder X")
    text = str(info.value)
    assert text.startswith("run folder X: refused")
    assert "safety.windows[1]: _target_ 'shutil.copyfile'" in text
    assert "gp.mean.function: _target_ 'builtins.open'" in text
    assert "TwoLinkArm" not in text and "allow_target" in text
    assert isinstance(info.value, ConfigError)


def test_a_target_made_by_a_resolver_is_refused():
    """oc.create builds a node from a string: as written there is no _target_ key."""
    cfg = OmegaConf.create({"robot": "${oc.create:'{_target_: os.system, command: touch x}'}"})
    with pytest.raises(TargetNotAllowed, match="robot: _target_ 'os.system'"):
        check_targets(cfg, source="s")


def test_registered_targets_are_allowed():
    with pytest.raises(TargetNotAllowed):
        check_targets({"robot": {"_target_": "mypkg.MyRobot"}}, source="s")
    allow_target("mypkg.MyRobot")
    allow_target("otherpkg.robots.*")
    check_targets({"robot": {"_target_": "mypkg.MyRobot"}}, source="s")
    assert is_allowed("otherpkg.robots.Arm") and is_allowed("otherpkg.robots.sub.Arm")
    assert not is_allowed("otherpkg.robotsX.Arm") and not is_allowed("mypkg.MyRobot2")
    assert targets.allowed_targets() == ["mypkg.MyRobot", "otherpkg.robots.*"]
    for bad in ("mypkg.", "*", "a b", "", 3):
        with pytest.raises(ConfigError, match="name: expected a dotted Python path"):
            allow_target(bad)


def test_the_robot_report_refuses_a_foreign_target_in_a_run_folder(tmp_path):
    """bench_robots.study_report reads .hydra/config.yaml and built its robot node."""
    from ptsf_torch.app.bench_robots import _study_bounds

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(
        f"robot:\n  _target_: builtins.open\n  file: {victim}\n  mode: w\nqp: {{}}\n"
    )
    with pytest.raises(TargetNotAllowed, match="robot: _target_ 'builtins.open'"):
        _study_bounds(tmp_path)
    assert victim.read_text() == "precious"
