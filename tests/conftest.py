import pytest
from hydra import compose, initialize_config_dir

from ptsf_torch.config import config_dir


@pytest.fixture
def compose_cfg():
    """Compose the packaged config with overrides (Hydra's global state is reset each call)."""

    def _compose(overrides=()):
        with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides))

    return _compose
