"""Every config group instantiates, every experiment composes, bad configs fail early."""

from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate

from ptsf_torch.app.compose import build_setup
from ptsf_torch.app.config import config_dir
from ptsf_torch.control.controllers import ControllerSpec
from ptsf_torch.core.exceptions import PTSFError
from ptsf_torch.dynamics.robots import Manipulator, TwoLinkArm
from ptsf_torch.dynamics.uncertainty import SinusoidalUncertainty
from ptsf_torch.learning import InputMap, MultiOutputGP, make_dataset, paper_box
from ptsf_torch.safety import Barrier

CONF = config_dir()


def _options(group):
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def test_config_dir_found():
    assert (CONF / "config.yaml").is_file()
    assert Path(CONF).name == "conf"


@pytest.mark.parametrize("name", _options("experiment"))
def test_every_experiment_composes_and_builds(compose_cfg, log_overrides, name):
    cfg = compose_cfg([f"+experiment={name}", "runs=2", *log_overrides(name)])
    setup, specs = build_setup(cfg)
    assert setup.x0.shape[0] == 2 and specs


@pytest.mark.parametrize("name", _options("robot"))
def test_every_robot_instantiates(compose_cfg, name):
    robot = instantiate(compose_cfg([f"robot={name}"]).robot)
    assert isinstance(robot, Manipulator) and robot.order == 2


@pytest.mark.parametrize("name", _options("barrier"))
def test_every_barrier_instantiates(compose_cfg, name):
    cfg = compose_cfg([f"barrier={name}"])
    bar = instantiate(cfg.barrier, robot=TwoLinkArm())
    assert isinstance(bar, Barrier) and bar.dim >= 1


@pytest.mark.parametrize("name", _options("kernel"))
def test_every_kernel_instantiates(compose_cfg, name):
    cfg = compose_cfg([f"kernel={name}"])
    unc = SinusoidalUncertainty([[5, 0], [0, 5]], [[0, 3], [3, 0]], [0, 30])
    data = make_dataset(unc, 1, InputMap("x1", 2, 4), paper_box(), 16)
    gp = instantiate(cfg.kernel)(data=data)
    assert isinstance(gp, MultiOutputGP) and gp.kernel_name == name


@pytest.mark.parametrize("name", _options("controller"))
def test_every_controller_instantiates(compose_cfg, name):
    spec = instantiate(compose_cfg([f"+controller@controllers.x={name}"]).controllers.x)
    assert isinstance(spec, ControllerSpec) and spec.name == name


@pytest.mark.parametrize("name", _options("uncertainty"))
def test_every_uncertainty_instantiates(compose_cfg, name):
    """Every uncertainty family (with its own robot where one of that name exists: the panda's d
    is computed from the robot model) has the family contract: ``m`` outputs and
    ``with_offset``, and a member maps states (R, N, m n) to (R, N, m)."""
    own = name.removesuffix("_mujoco")  # MuJoCo's d: the plant built from that robot's URDF
    robot = [f"robot={own}"] if own in _options("robot") else []
    if own != name:
        pytest.importorskip("mujoco")
    cfg = compose_cfg([f"uncertainty={name}", *robot])
    family = instantiate(cfg.uncertainty.model)
    assert isinstance(family, SinusoidalUncertainty) or own in ("panda", "iiwa7", "gp_sample")
    if hasattr(family, "sample_runs"):  # a GP prior family draws its members first
        family = family.sample_runs(3, torch.Generator().manual_seed(0))
    member = family.with_offset(torch.zeros(3, family.m, dtype=torch.float64))
    x = torch.zeros(3, 5, 2 * family.m, dtype=torch.float64)
    assert member(x).shape == (3, 5, family.m)


@pytest.mark.parametrize(
    "override, key",
    [
        ("robot.masses=[-1.0,1.0]", "robot.masses"),
        ("robot.lengths=[1.0,1.0,1.0]", "robot.lengths"),
        ("sim.dt=0", "sim.dt"),
        ("sim.horizon=-1", "sim.horizon"),
        ("runs=0", "runs"),
        ("safety.alpha=-2", "safety.alpha"),
        ("safety.windows=[[0.0,1.0],[0.5,1.0]]", "safety.windows"),
        ("safety.windows=[[0.0,-1.0]]", "safety.windows"),
        ("safety.gains.c_last=0", "safety.gains.c_last"),
        ("reference.amplitude=[1.0,1.0,1.0]", "reference"),
        ("qp.solver=OSQP", "qp.solver"),
        ("robot=planar3", "uncertainty.model.constant"),
        ("dtype=float16", "dtype"),
    ],
)
def test_bad_config_fails_before_work_naming_the_key(compose_cfg, override, key):
    cfg = compose_cfg([override])
    with pytest.raises(PTSFError) as info:
        build_setup(cfg)
    assert key in str(info.value)


def test_unknown_key_is_rejected(compose_cfg):
    with pytest.raises(ConfigCompositionException, match="sim.dtt"):
        compose_cfg(["sim.dtt=0.1"])
