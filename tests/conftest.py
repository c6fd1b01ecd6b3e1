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


@pytest.fixture(autouse=True, scope="module")  # module scope: set up before other module fixtures
def _single_thread():
    """Every test runs single-threaded: on the 2-core CI machine torch's intra-op threads spin
    against each other for the tests' tiny batches (small solves took ~12 ms instead of ~15 us)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
