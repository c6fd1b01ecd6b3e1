"""Input (torque) limits of the safety QP from the robot or the config.

    u_min <= u <= u_max      (the QP's box, safety.filter.SafetyQP)

``robot.torque_limits: urdf`` takes u_max = effort and u_min = -effort from each joint's
``<limit effort>`` in the URDF (``robot.effort_limits (m,)``); null keeps ``qp.u_min/u_max``
(null, a number for every joint, or one number per joint).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = ["TORQUE_LIMIT_SOURCES", "resolve_input_limits"]

#: values of ``robot.torque_limits``
TORQUE_LIMIT_SOURCES = (None, "urdf")

Bound = float | Sequence[float] | None


def _per_joint(name: str, value: Bound, m: int) -> list[float] | None:
    if value is None:
        return None
    values = [value] * m if isinstance(value, int | float) else list(value)
    if len(values) != m or not all(isinstance(v, int | float) for v in values):
        raise ConfigError(expected(name, f"null, a number or {m} numbers (robot dof)", value))
    return [float(v) for v in values]


def _from_urdf(robot, u_min: Bound, u_max: Bound) -> tuple[list[float], list[float]]:
    if u_min is not None or u_max is not None:
        raise ConfigError(
            expected(
                "u_min/u_max",
                "null with torque_limits='urdf' (the limits come from the URDF; set "
                "torque_limits=None to give them here)",
                (u_min, u_max),
            )
        )
    effort = getattr(robot, "effort_limits", None)
    if effort is None:
        raise ConfigError(
            expected(
                "torque_limits",
                "null for a robot without a URDF (give u_min/u_max instead)",
                "urdf",
            )
        )
    effort = [float(e) for e in effort]
    missing = [n for n, e in zip(robot.joint_names, effort) if not math.isfinite(e)]
    if missing:
        raise ConfigError(
            expected("torque_limits", "urdf only for joints with <limit effort> > 0", missing)
        )
    return [-e for e in effort], effort


def resolve_input_limits(
    robot, *, u_min: Bound = None, u_max: Bound = None
) -> tuple[list[float] | None, list[float] | None]:
    """``(u_min, u_max)``, each ``None`` or one number per joint ``(m,)``, from the URDF when
    ``robot.torque_limits == "urdf"``, else from the arguments; u_min < u_max per joint is
    checked here, before any work."""
    source = getattr(robot, "torque_limits", None)
    if source not in TORQUE_LIMIT_SOURCES:
        raise ConfigError(expected("torque_limits", f"one of {list(TORQUE_LIMIT_SOURCES)}", source))
    m = robot.block_dim
    if source == "urdf":
        lo, hi = _from_urdf(robot, u_min, u_max)
    else:
        lo, hi = _per_joint("u_min", u_min, m), _per_joint("u_max", u_max, m)
    if lo is not None and hi is not None:
        bad = [j for j in range(m) if not lo[j] < hi[j]]
        if bad:
            raise ConfigError(
                expected(
                    "u_min/u_max",
                    f"u_min < u_max for every joint (fails for joints {bad})",
                    (lo, hi),
                )
            )
    return lo, hi
