from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from ptsf_torch.app.config import config_dir


@pytest.fixture
def compose_cfg():
    """Compose the packaged config with overrides (Hydra's global state is reset each call)."""

    def _compose(overrides=()):
        with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides))

    return _compose


@pytest.fixture(scope="session")
def log_overrides(tmp_path_factory):
    """``overrides(name)``: the overrides that give experiment ``name`` logs to read where it
    learns from logs (data.source: logs; tiny ones written by ptsf_torch.collect from its own
    MuJoCo plant, once per experiment and session), else none."""
    from omegaconf import OmegaConf

    folders: dict[str, Path] = {}

    def _overrides(name: str) -> list[str]:
        with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
            cfg = compose(config_name="collect", overrides=[f"+experiment={name}"])
        if OmegaConf.select(cfg, "data.source") != "logs":
            return []
        if name not in folders:
            pytest.importorskip("mujoco")
            from ptsf_torch.app.collect import collect

            out = tmp_path_factory.mktemp(f"logs_{name}")
            small = ["collect.trajectories=2", "collect.duration=0.4", f"collect.output_dir={out}"]
            with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
                collect(compose(config_name="collect", overrides=[f"+experiment={name}", *small]))
            folders[name] = out
        return [f"data.path={folders[name]}"]

    return _overrides


@pytest.fixture(autouse=True, scope="module")  # module scope: set up before other module fixtures
def _single_thread():
    """Every test runs single-threaded: on the 2-core CI machine torch's intra-op threads spin
    against each other for the tests' tiny batches (small solves took ~12 ms instead of ~15 us)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


#: modules whose tests compare results across batch shapes, processes, code paths or with stored
#: golden values: marked ``reproducibility``, which CI runs a second time under another CPU code
#: path (docs/reproducibility.md)
REPRODUCIBILITY_MODULES = (
    "app/test_golden_metrics.py",
    "app/test_reproducibility.py",
    "study/test_streaming.py",
    "study/test_parallel_study.py",
    "learning/test_gp_posterior.py",
    "learning/test_coverage.py",
    "dynamics/robots/test_two_link_plant.py",
    "control/test_fused.py",
    "control/test_export.py",
    "core/test_parallel.py",
)


def pytest_collection_modifyitems(config, items):
    root = Path(__file__).parent
    marked = {root / m for m in REPRODUCIBILITY_MODULES}
    missing = sorted(str(m) for m in marked if not m.is_file())
    if missing:
        raise pytest.UsageError(f"REPRODUCIBILITY_MODULES names missing files: {missing}")
    for item in items:
        if Path(item.fspath) in marked:
            item.add_marker(pytest.mark.reproducibility)
