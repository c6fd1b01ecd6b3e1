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
    "build",
    "compose_config",
    "Study",
    "Results",
    "export_controller",
    "load_controller",
]


#: the app-level names, imported on first use (importing the package stays light: no Hydra)
_LAZY = {
    "load_run": "ptsf_torch.app.runs",
    "build": "ptsf_torch.app.compose",
    "compose_config": "ptsf_torch.app.config",
    "Study": "ptsf_torch.study.study",
    "Results": "ptsf_torch.study.study",
    "export_controller": "ptsf_torch.control.export",
    "load_controller": "ptsf_torch.control.export",
}


def __getattr__(name: str):
    """``build``, ``compose_config``, ``load_run``, ``Study``, ``Results``,
    ``export_controller``, ``load_controller`` on first use."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ptsf_torch' has no attribute {name!r}")
