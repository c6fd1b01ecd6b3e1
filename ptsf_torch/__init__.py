"""ptsf_torch: learning-based prescribed-time safety (GP + control barrier functions) in PyTorch.

Implements Huang et al., "Learning-based Prescribed-Time Safety for Control of Unknown Systems with
Control Barrier Functions" (PTSGPC) and its no-learning baseline PTSC (Abel et al.).
"""

from ptsf_torch._version import __version__
from ptsf_torch.control.controllers import (
    ControllerSpec,
    GPModel,
    NominalController,
    OracleModel,
    SafetyFilterController,
    ZeroModel,
)
from ptsf_torch.core.exceptions import (
    ConfigError,
    PTSFError,
    ShapeError,
    SimulationError,
    ValueRangeError,
)
from ptsf_torch.dynamics.systems import ControlAffineSystem, IntegratorChain, Plant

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
]


def __getattr__(name: str):
    """``load_run`` (ptsf_torch.app.runs) on first use: importing the package stays light."""
    if name == "load_run":
        from ptsf_torch.app.runs import load_run

        return load_run
    raise AttributeError(f"module 'ptsf_torch' has no attribute {name!r}")
