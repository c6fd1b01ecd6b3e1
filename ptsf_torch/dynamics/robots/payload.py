"""Unknown dynamics of a real arm: an unmodelled payload and joint friction (Pinocchio backend).

A point-like payload of mass m_p (centre of mass p_c in the frame of link ``payload_link``) and
viscous + Coulomb friction act on the arm; the nominal model (the URDF) knows neither. As an
acceleration d(x) entering x2' = f + g u + d (eq. 1):

    d(x) = M(q)^-1 [ -G_p(q) - F_v dq - F_c tanh(dq / v_c) ] + offset          (..., m)

G_p(q) = -J_p(q)^T m_p g_vec is the payload's gravity torque (RNEA of a model holding only the
payload); M(q)^-1 tau is one ABA of the gravity-free nominal model at dq = 0. The payload's own
inertia (m_p |p_c|^2 on the last joints) and its Coriolis terms are left out: d depends on x
only, not on u, as the paper's d must. ``offset (R, m)`` per Monte Carlo run (uniform on
[-w, w]^m, uncertainty.offset_width), as in uncertainty.SinusoidalUncertainty.

Values only: d is computed by Pinocchio in float64 without a torch graph (gradients w.r.t. x are
zero; fine-tuning through d is not supported with this family).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.dynamics.uncertainty import as_offset

__all__ = ["PayloadFrictionUncertainty", "PayloadPlant"]


def _per_joint(name: str, value, m: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (m,)) if np.ndim(value) == 0 else None
    arr = np.asarray(value, dtype=float) if arr is None else arr
    if arr.shape != (m,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ConfigError(expected(name, f"a number >= 0 or {m} such numbers", value))
    return arr.copy()


class PayloadFrictionUncertainty:
    """d(x) of the module docstring for ``robot`` (a :class:`~.pinocchio_arm.PinocchioArm`,
    e.g. ``robot: ${robot}`` in conf/uncertainty/panda.yaml)."""

    def __init__(
        self,
        robot,
        *,
        payload_mass: float,
        payload_link: str,
        payload_com: Sequence[float] = (0.0, 0.0, 0.0),
        viscous: float | Sequence[float] = 0.0,
        coulomb: float | Sequence[float] = 0.0,
        coulomb_velocity: float = 0.05,
        offset: torch.Tensor | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        engine = getattr(robot, "engine", None)
        if engine is None:
            raise ConfigError(expected("robot", "a robot with backend: pinocchio", robot))
        m = robot.dof
        if not payload_mass >= 0:
            raise ConfigError(expected("payload_mass", ">= 0", payload_mass))
        if not coulomb_velocity > 0:
            raise ConfigError(expected("coulomb_velocity", "> 0", coulomb_velocity))
        self.robot, self.m, self.state_dim = robot, m, 2 * m
        self.dtype, self.device = dtype, torch.device(device)
        self.viscous = _per_joint("viscous", viscous, m)
        self.coulomb = _per_joint("coulomb", coulomb, m)
        self.coulomb_velocity = float(coulomb_velocity)
        self.spec = dict(
            payload_mass=float(payload_mass),
            payload_link=payload_link,
            payload_com=tuple(float(v) for v in payload_com),
            viscous=self.viscous,
            coulomb=self.coulomb,
            coulomb_velocity=self.coulomb_velocity,
        )
        self._pools = _payload_pools(engine, payload_link, float(payload_mass), payload_com)
        self.offset = as_offset(offset, m, dtype=dtype, device=device)

    def _copy(self, offset) -> PayloadFrictionUncertainty:
        new = object.__new__(PayloadFrictionUncertainty)
        new.__dict__.update(self.__dict__)
        new.offset = offset
        return new

    def with_offset(self, offset: torch.Tensor) -> PayloadFrictionUncertainty:
        """Same d plus a per-run ``offset (R, m)``."""
        return self._copy(torch.as_tensor(offset, dtype=self.dtype, device=self.device))

    def subset(self, index) -> PayloadFrictionUncertainty:
        """The members of the runs ``index`` (see SinusoidalUncertainty.subset)."""
        if self.offset is None or self.offset.ndim < 2:
            return self
        idx = torch.as_tensor(index, dtype=torch.long, device=self.offset.device).reshape(-1)
        return self._copy(self.offset[idx])

    def nominal(self) -> PayloadFrictionUncertainty:
        return self._copy(None)

    def fused_plant(self, system, *, exact: bool = False) -> PayloadPlant | None:
        """:class:`PayloadPlant` of ``system`` with this d if ``system`` is this d's Pinocchio arm
        (serial joint order), else None; None for ``exact`` too: it equals ``Plant`` to round-off
        only (``dynamics.systems.plant_for``)."""
        return PayloadPlant(system, self) if not exact and _same_arm(self.robot, system) else None

    def friction(self, dq: np.ndarray) -> np.ndarray:
        """Friction torques ``(B, m)``: F_v dq + F_c tanh(dq / v_c)."""
        return self.viscous * dq + self.coulomb * np.tanh(dq / self.coulomb_velocity)

    def torques(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Unmodelled joint torques ``(B, m)``: -G_p(q) - F_v dq - F_c tanh(dq / v_c)."""
        pin, pool_p, *_ = self._pools
        Q = np.asfortranarray(q.T)
        Z = np.zeros_like(Q, order="F")
        Gp = np.zeros_like(Q, order="F")
        pin.rneaInParallel(1, pool_p, Q, Z, Z, Gp)
        return -Gp.T - self.friction(dq)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``d(x) (..., m)`` for states ``x (..., 2m)`` (runs leading when offsets are set)."""
        check_last_dim("x", x, self.state_dim)
        pin, _, pool0, _ = self._pools
        m = self.m
        flat = x.detach().reshape(-1, 2 * m).to("cpu", torch.float64).numpy()
        q, dq = flat[:, :m], flat[:, m:]
        tau = np.asfortranarray(self.torques(q, dq).T)
        Q = np.asfortranarray(q.T)
        acc = np.zeros_like(Q, order="F")
        pin.abaInParallel(1, pool0, Q, np.zeros_like(Q, order="F"), tau, acc)
        d = torch.from_numpy(np.ascontiguousarray(acc.T)).to(x.device, x.dtype)
        return self.add_offset(d.reshape(*x.shape[:-1], m))

    def add_offset(self, d: torch.Tensor) -> torch.Tensor:
        """``d (R or 1, ..., m)`` plus the per-run offset (broadcast over the inner dims)."""
        if self.offset is not None:
            off = self.offset.to(d)
            if off.ndim == 2 and d.ndim > 2:
                off = off.reshape(off.shape[0], *([1] * (d.ndim - 2)), off.shape[1])
            d = d + off
        return d


def _payload_pools(engine, link: str, mass: float, com: Sequence[float]):
    """(pinocchio, pool of a model holding only the payload, gravity-free nominal pool, pool of
    the nominal model plus the payload: its RNEA at dq = ddq = 0 is G(q) + G_p(q))."""
    pin = engine.pin
    model = engine.model
    if not model.existFrame(link):
        names = [f.name for f in model.frames]
        raise ConfigError(expected("payload_link", f"one of {names}", link))
    frame = model.frames[model.getFrameId(link)]
    only = model.copy()
    for j in range(only.njoints):  # RNEA of this model at dq = ddq = 0 is G_p(q) alone
        only.inertias[j] = pin.Inertia.Zero()
    lever = np.asarray(com, dtype=float)
    body = pin.Inertia(mass, lever, np.zeros((3, 3)))
    only.appendBodyToJoint(frame.parentJoint, body, frame.placement)
    loaded = model.copy()
    loaded.appendBodyToJoint(frame.parentJoint, body, frame.placement)
    return pin, pin.ModelPool(only, 1), engine.pool0, pin.ModelPool(loaded, 1)


class PayloadPlant:
    """The true plant ``x' = F(x, u)`` of ``robot`` with ``d`` (a PayloadFrictionUncertainty of
    it) in one pass: with tau_f = F_v dq + F_c tanh(dq / v_c),

        x2' = M^-1 (u - C - (G + G_p) - tau_f) + offset

    the same function as ``dynamics.systems.Plant(robot, d)`` (f + g u + d with f = M^-1 (-C - G),
    g = M^-1, d = M^-1 (-G_p - tau_f) + offset), evaluated with G + G_p from one RNEA of the arm
    carrying the payload (gravity torques add over bodies), and M^-1 applied once by a Cholesky
    solve instead of the explicit inverse and d's ABA: 2 RNEA + CRBA per state instead of 4 RNEA +
    CRBA + ABA. Equal to Plant to round-off (~1e-15 relative, tests); values only (no graph),
    NaN where M is not positive definite (as ``Manipulator.f_and_g``). For many evaluations
    without a graph: the between-samples re-check (``dynamics.systems.plant_for`` via
    :meth:`PayloadFrictionUncertainty.fused_plant`)."""

    def __init__(self, robot, d: PayloadFrictionUncertainty) -> None:
        self.robot, self.d, self.m = robot, d, robot.dof

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x' (..., 2m)`` for ``x (..., 2m)`` and ``u (..., m)`` (broadcast to x's batch)."""
        check_last_dim("x", x, 2 * self.m)
        check_last_dim("u", u, self.m)
        m, engine = self.m, self.robot.engine
        pin, _, pool0, pool_loaded = self.d._pools  # built from d.robot (plant_for: same arm)
        flat = x.detach().reshape(-1, 2 * m).to("cpu", torch.float64).numpy()
        q, dq = flat[:, :m], flat[:, m:]
        Q, V = np.asfortranarray(q.T), np.asfortranarray(dq.T)
        Z = np.zeros_like(Q, order="F")
        C, G = np.zeros_like(Q, order="F"), np.zeros_like(Q, order="F")
        pin.rneaInParallel(1, pool0, Q, V, Z, C)
        pin.rneaInParallel(1, pool_loaded, Q, Z, Z, G)  # G + G_p
        rest = torch.from_numpy(C.T + G.T + self.d.friction(dq))  # C + G + G_p + tau_f
        M = torch.from_numpy(engine.mass_matrices(q))
        uf = u.detach().expand(*x.shape[:-1], m).reshape(-1, m).to("cpu", torch.float64)
        L, info = torch.linalg.cholesky_ex(M)
        acc = torch.cholesky_solve((uf - rest).unsqueeze(-1), L).squeeze(-1)
        if bool((info != 0).any()):
            acc = torch.where((info != 0).unsqueeze(-1), torch.full_like(acc, float("nan")), acc)
        acc = self.d.add_offset(acc.to(x.device, x.dtype).reshape(*x.shape[:-1], m))
        return torch.cat([x[..., m:], acc], dim=-1)


def _same_arm(a, b) -> bool:
    """``a`` and ``b`` are one Pinocchio arm, or two built from the same URDF text and gravity
    (e.g. the config's ``robot: ${robot}`` instantiated twice), in Pinocchio's joint order."""
    if a is not b and not (
        type(a) is type(b)
        and getattr(a, "urdf_xml", None) == getattr(b, "urdf_xml", 0)
        and torch.equal(a.gravity_vector, b.gravity_vector)
    ):
        return False
    return getattr(b, "engine", None) is not None and getattr(b, "_order", 0) is None
