"""Helpers shared by the robot tests (imported by name; tests/robots is on sys.path)."""

from __future__ import annotations

import torch

from ptsf_torch.dynamics.robots import TwoLinkArm, URDFArm, urdf_robot

try:  # the pinocchio backend (the [robots] extra): its contract runs wherever it is installed
    import pinocchio  # noqa: F401

    HAVE_PINOCCHIO = True
except ImportError:
    HAVE_PINOCCHIO = False

F64 = torch.float64
PLANAR_GRAVITY = (0.0, -9.81, 0.0)

#: (id -> factory) of every robot the contract tests run on.
ROBOT_FACTORIES = {
    "two_link_analytic": lambda: TwoLinkArm(),
    "two_link_urdf": lambda: URDFArm("two_link.urdf", gravity=PLANAR_GRAVITY),
    "planar3_urdf": lambda: URDFArm("planar3.urdf", gravity=PLANAR_GRAVITY),
}
if HAVE_PINOCCHIO:
    ROBOT_FACTORIES["two_link_pinocchio"] = lambda: urdf_robot(
        "two_link.urdf", backend="pinocchio", gravity=PLANAR_GRAVITY
    )
    ROBOT_FACTORIES["planar3_pinocchio"] = lambda: urdf_robot(
        "planar3.urdf", backend="pinocchio", gravity=PLANAR_GRAVITY
    )
ROBOT_NAMES = sorted(ROBOT_FACTORIES)

_CACHE: dict[str, object] = {}


def make_robot(name: str):
    """One instance per robot per session."""
    if name not in _CACHE:
        _CACHE[name] = ROBOT_FACTORIES[name]()
    return _CACHE[name]


def random_states(m: int, batch=(4,), seed: int = 0, q_range: float = 3.0, dq_scale: float = 1.5):
    """Seeded ``q ~ U[-q_range, q_range]``, ``dq ~ N(0, dq_scale^2)``, each ``(*batch, m)``."""
    gen = torch.Generator().manual_seed(seed)
    q = (2 * torch.rand(*batch, m, generator=gen, dtype=F64) - 1) * q_range
    dq = dq_scale * torch.randn(*batch, m, generator=gen, dtype=F64)
    return q, dq


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (max-norm relative error)."""
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


class ZeroController:
    """u = 0 for every run."""

    def __init__(self, m: int):
        self.m = m

    def reset(self, t0, x0):
        pass

    def __call__(self, t, x):
        return torch.zeros(x.shape[0], self.m, dtype=x.dtype, device=x.device), {}
