"""Packaging: the command list of ``python -m ptsf_torch``, console scripts, one version source,
LICENSE / py.typed / CHANGELOG.md, and the pybullet error naming the extra to install."""

from __future__ import annotations

import importlib
import importlib.metadata
import re
import subprocess
import sys
from pathlib import Path

import pytest

import ptsf_torch
from ptsf_torch.__main__ import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(ptsf_torch.__file__).resolve().parent


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ptsf_torch", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_listing_names_every_command_and_script():
    out = _run()
    assert out.returncode == 0, out.stderr
    for name, (script, *_rest) in COMMANDS.items():
        line = next(ln for ln in out.stdout.splitlines() if ln.strip().startswith(name + " "))
        assert script in line
    assert set(COMMANDS) == {"train", "report", "bench", "feasibility", "collect"}
    assert _run("--help").stdout == out.stdout


def test_unknown_command_exits_2_with_the_choices():
    out = _run("tarin")
    assert out.returncode == 2
    assert (
        "unknown command 'tarin' (expected one of train, report, bench, feasibility, collect)"
        in (out.stderr)
    )
    assert "ptsf-train" in out.stderr  # the list comes with it


def test_report_help_dispatches():
    out = _run("report", "--help")
    assert out.returncode == 0, out.stderr
    assert "sweep_dir" in out.stdout and "--metric" in out.stdout


def test_report_exit_status_is_passed_on(tmp_path):
    out = _run("report", str(tmp_path / "missing"))
    assert out.returncode == 2  # argparse's error status, through python -m ptsf_torch
    assert "sweep_dir" in out.stderr


def test_hydra_command_dispatches_with_its_arguments():
    out = _run("train", "--cfg", "job", "runs=3", timeout=300)
    assert out.returncode == 0, out.stderr
    assert "runs: 3" in out.stdout.splitlines()


def test_version_has_one_source():
    assert importlib.metadata.version("ptsf_torch") == ptsf_torch.__version__
    from ptsf_torch._version import __version__

    assert __version__ == ptsf_torch.__version__
    project = _pyproject()["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert _pyproject()["tool"]["hatch"]["version"]["path"] == "ptsf_torch/_version.py"


def test_license_typed_marker_and_changelog_exist():
    assert "MIT License" in (ROOT / "LICENSE").read_text()
    assert (PACKAGE / "py.typed").is_file()
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert "## 0.1.0" in changelog and "## 0.2.0" in changelog
    # the newest release heading is the package's version (one version source)
    releases = re.findall(r"^## (\d+\.\d+\.\d+) - (\d{4}-\d{2}-\d{2}|Unreleased)$", changelog, re.M)
    dated = [v for v, date in releases if date != "Unreleased"]
    assert dated and dated[0] == ptsf_torch.__version__, releases[:3]


def test_console_scripts_point_at_callables():
    scripts = _pyproject()["project"]["scripts"]
    assert scripts == {script: f"{module}:main" for script, module, _, _ in COMMANDS.values()}
    for target in scripts.values():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr))


def test_extras():
    extras = _pyproject()["project"]["optional-dependencies"]
    assert any(dep.startswith("pybullet") for dep in extras["robots"])
    # pybullet, launchers, tensorboard, mkdocs, mujoco, numba
    assert "ptsf_torch[robots,sweep,tracking,docs,mujoco,fast]" in extras["test"]
    assert any(dep.startswith("mujoco") for dep in extras["mujoco"])
    assert any(dep.startswith("numba") for dep in extras["fast"])
    assert any(dep.startswith("pytest-xdist") for dep in extras["test"])  # pytest -n 2
    assert any(dep.startswith("mkdocstrings-python") for dep in extras["docs"])
    assert any(dep.startswith("tensorboard") for dep in extras["tracking"])
    assert set(extras) == {"robots", "sweep", "tracking", "docs", "mujoco", "fast", "test", "all"}


def test_command_list_imports_no_hydra():
    # ptsf_torch/__init__.py imports torch (the package's public classes), so only Hydra is
    # checked: the listing must not import any command module.
    code = (
        "import sys, ptsf_torch.__main__ as m; m.main([]); "
        "bad = sorted(k for k in sys.modules if k.split('.')[0] in ('hydra', 'omegaconf') "
        "or k in ('ptsf_torch.app.train', 'ptsf_torch.app.bench', 'ptsf_torch.app.report', "
        "'ptsf_torch.app.feasibility')); "
        "sys.exit(f'imported {bad}' if bad else 0)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr


def test_missing_pybullet_names_the_extra(monkeypatch):
    from ptsf_torch.core.exceptions import ConfigError
    from ptsf_torch.dynamics.robots.urdf import pybullet_data_path

    monkeypatch.setitem(sys.modules, "pybullet_data", None)  # import raises ImportError
    with pytest.raises(
        ConfigError, match=r'pybullet is needed for .*pip install -e "\.\[robots\]"'
    ):
        pybullet_data_path("kuka_iiwa/model.urdf")


def test_importing_the_package_does_not_import_cvxpy():
    """cvxpy / cvxpylayers load with the first solver-path SafetyQP layer (issue 19: start-up in
    seconds)."""
    import subprocess
    import sys

    code = "import sys, ptsf_torch; print('cvxpy' in sys.modules, 'cvxpylayers' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    # the default (enumerated) QP needs no cvxpy; the solver path loads it on first use
    code = (
        "import sys; from ptsf_torch.safety import SafetyQP; q = SafetyQP(num_inputs=2, "
        "num_constraints=4); print('cvxpy' in sys.modules); q.layer; print('cvxpy' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True"]


def test_the_train_command_imports_no_robot_library_before_a_robot_needs_it():
    """`python -m ptsf_torch.train --help` (and a two-link study) import neither
    pytorch-kinematics, Pinocchio nor pybullet (issue 19: --help <= 3 s; a module-level import of
    robots.payload once added ~0.9 s); a URDF robot config loads them when it is built."""
    import subprocess
    import sys

    names = ("pytorch_kinematics", "pinocchio", "pybullet")
    code = (
        "import sys, ptsf_torch.app.train, ptsf_torch.study.experiment; "
        f"print([n for n in {names!r} if n in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_building_a_two_link_study_imports_no_robot_library_nor_dynamo():
    """Composing, validating and building the default two-link study (its config names
    ptsf_torch.dynamics.robots.two_link.TwoLinkArm, which imports the robots package) loads
    neither pytorch-kinematics (~0.7 s with matplotlib, now lazy in dynamics.robots) nor
    torch._dynamo (~1.3 s: the order-2 chain takes dh/dt from LinearBarrier.rate, no jvp)."""
    import subprocess
    import sys

    code = (
        "import sys; from ptsf_torch.app.config import compose_config; "
        "from ptsf_torch.app.compose import build_setup; "
        "build_setup(compose_config(['+experiment=two_link', 'progress=false'])); "
        "print([n for n in ('pytorch_kinematics', 'torch._dynamo', 'matplotlib') "
        "if n in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout + out.stderr
