"""ptsf_torch: learning-based prescribed-time safety (GP + control barrier functions) in PyTorch.

Implements Huang et al., "Learning-based Prescribed-Time Safety for Control of Unknown Systems with
Control Barrier Functions" (PTSGPC) and its no-learning baseline PTSC (Abel et al.).
"""

from ._version import __version__
from .controllers import (
    ControllerSpec,
    GPModel,
    NominalController,
    OracleModel,
    SafetyFilterController,
    ZeroModel,
)
from .exceptions import ConfigError, PTSFError, ShapeError, SimulationError, ValueRangeError
from .systems import ControlAffineSystem, IntegratorChain, Plant

__all__ = [
    "ControllerSpec",
    "GPModel",
    "NominalController",
    "OracleModel",
    "SafetyFilterController",
    "ZeroModel",
    "ConfigError",
    "PTSFError",
    "ShapeError",
    "SimulationError",
    "ValueRangeError",
    "ControlAffineSystem",
    "IntegratorChain",
    "Plant",
    "__version__",
    "load_run",
    "export_controller",
    "load_controller",
]


def __getattr__(name: str):
    """``load_run`` (ptsf_torch.runs), ``export_controller`` / ``load_controller``
    (ptsf_torch.export) on first use: importing the package stays light."""
    if name == "load_run":
        from .runs import load_run

        return load_run
    if name in ("export_controller", "load_controller"):
        from . import export

        return getattr(export, name)
    raise AttributeError(f"module 'ptsf_torch' has no attribute {name!r}")
