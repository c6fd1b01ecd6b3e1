"""MuJoCo as an independent true plant of a URDF arm (the ``[mujoco]`` extra, PyPI ``mujoco``).

The library's own plant integrates the nominal model plus a hand-written d(x) (dynamics.systems);
here the true dynamics are MuJoCo's, built from the SAME URDF text the nominal model uses
(``robot.urdf_xml``: the panda's fingers already locked by urdf_xml.lock_joints), so the filter
is tested on dynamics it did not write. Conventions matched to the Pinocchio model:

- ``<visual>`` / ``<collision>`` removed (no geoms, contacts disabled), gravity = the robot's;
- joints mapped by name (MuJoCo's qpos order need not be the robot's);
- joint limits off by default (Pinocchio has none; ``joint_limits: true`` adds MuJoCo's);
- the URDF's ``<dynamics damping>`` (0.5 on every iiwa joint; Pinocchio ignores it) replaced by
  ``effects.damping`` (default 0), and armature and friction loss set from ``effects`` likewise;
- a link with mass 0 and a (rotational) inertia fixed to a moving body (the panda's
  ``panda_link8`` and ``panda_grasptarget``, 0.1 kg m^2 isotropic each) is dropped by MuJoCo
  but kept by Pinocchio: that is the 0.2 on the panda's M diagonal (off-diagonals 0.2 z_i.z_j,
  measured); its isotropic inertia is added to the MuJoCo body it is fused into.

Effects beyond the nominal model (``effects``, :class:`Effects`): joint damping ``b`` (N m s/rad;
qfrc = -b dq), friction loss (MuJoCo's dry-friction constraint, N m), armature (rotor inertia
added to M's diagonal, kg m^2), a payload (a point mass at ``payload_com`` [m] in the frame of
``payload_link``, fixed to it: a link added to the URDF MuJoCo reads) and an input delay of
``delay`` control steps (the torque applied on [t_k, t_k+1) is u_{k-delay}; u_0 before).

Time stepping (:class:`MujocoPlant`): MuJoCo at its own ``timestep`` (``integrator``: RK4 by
default) with the torque held over each control period dt (zero-order hold); all runs of a step
go through one ``mujoco.rollout`` call (C loop). The states at MuJoCo's substeps are recorded
(``fine_states``) for the study's between-samples re-check.

Ground truth: ``d_true(x, u) = qacc_MuJoCo(x, u) - (f(x) + g(x) u)`` (``mj_forward`` per state).
The library models d as a function of x alone; :class:`MujocoUncertainty` evaluates it at the
torque the nominal model needs to hold still, u_b(x) = C(q, dq) + G(q) (so f + g u_b = 0):
``d(x) = qacc_MuJoCo(x, u_b(x))``. Armature, a payload (both change M) and friction loss make
the true d depend on u (and a delay on the input history): :meth:`MujocoUncertainty.
misspecification` measures by how much.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE

__all__ = [
    "Effects",
    "MujocoArm",
    "MujocoPlant",
    "MujocoUncertainty",
    "import_mujoco",
    "mujoco_xml",
]

EXTRA_HINT = 'install it with pip install -e ".[mujoco]" (or pip install "ptsf_torch[mujoco]")'

#: ``integrator`` names -> MuJoCo's mjtIntegrator member
INTEGRATORS = {
    "RK4": "mjINT_RK4",
    "Euler": "mjINT_EULER",
    "implicit": "mjINT_IMPLICIT",
    "implicitfast": "mjINT_IMPLICITFAST",
}

PAYLOAD_LINK = "ptsf_payload"


def import_mujoco():
    """The ``mujoco`` module, or a ConfigError naming the ``[mujoco]`` extra."""
    try:
        import mujoco
    except ImportError as err:
        raise ConfigError(
            "plant: the MuJoCo plant (ptsf_torch.sim.mujoco_plant) needs MuJoCo (PyPI package "
            "'mujoco', 4.2 tested); " + EXTRA_HINT
        ) from err
    return mujoco


def _per_joint(name: str, value, m: int) -> list[float]:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ConfigError(expected(name, f"a number >= 0 or {m} numbers >= 0", value))
    return arr.tolist()


@dataclass(frozen=True)
class Effects:
    """What the MuJoCo plant has that the nominal model lacks (module docstring); all zero: the
    nominal rigid-body model. Per-joint values are lists of m numbers (a scalar is broadcast by
    :meth:`checked`)."""

    damping: float | Sequence[float] = 0.0
    frictionloss: float | Sequence[float] = 0.0
    armature: float | Sequence[float] = 0.0
    payload_mass: float = 0.0
    payload_com: Sequence[float] = (0.0, 0.0, 0.0)
    payload_link: str | None = None
    delay: int = 0

    def checked(self, m: int) -> Effects:
        """The effects with per-joint values as m floats; a ConfigError naming the key."""
        if not (isinstance(self.delay, int) and not isinstance(self.delay, bool)):
            raise ConfigError(expected("effects.delay", "an integer >= 0", self.delay))
        if self.delay < 0:
            raise ConfigError(expected("effects.delay", "an integer >= 0", self.delay))
        if not (math.isfinite(float(self.payload_mass)) and float(self.payload_mass) >= 0):
            raise ConfigError(expected("effects.payload_mass", "a number >= 0", self.payload_mass))
        com = np.asarray(self.payload_com, dtype=float)
        if com.shape != (3,) or not np.all(np.isfinite(com)):
            raise ConfigError(expected("effects.payload_com", "3 finite numbers", self.payload_com))
        return Effects(
            damping=_per_joint("effects.damping", self.damping, m),
            frictionloss=_per_joint("effects.frictionloss", self.frictionloss, m),
            armature=_per_joint("effects.armature", self.armature, m),
            payload_mass=float(self.payload_mass),
            payload_com=com.tolist(),
            payload_link=self.payload_link,
            delay=self.delay,
        )

    def as_dict(self) -> dict:
        return asdict(self)


def _strip(xml: str) -> str:
    return re.sub(r"<(visual|collision)\b[^>]*>.*?</\1>", "", xml, flags=re.S)


def _add_payload(xml: str, effects: Effects, end_link: str) -> str:
    """URDF text with the payload as a link fixed to ``payload_link`` (default ``end_link``)."""
    if effects.payload_mass <= 0:
        return xml
    root = ET.fromstring(xml)
    parent = effects.payload_link or end_link
    links = [link.get("name") for link in root.findall("link")]
    if parent not in links:
        raise ConfigError(expected("effects.payload_link", f"a link of the URDF {links}", parent))
    x, y, z = effects.payload_com
    link = ET.SubElement(root, "link", name=PAYLOAD_LINK)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=f"{x!r} {y!r} {z!r}", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=repr(effects.payload_mass))
    zero = dict(ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")
    ET.SubElement(inertial, "inertia", **zero)  # a point mass
    joint = ET.SubElement(root, "joint", name=PAYLOAD_LINK + "_joint", type="fixed")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=PAYLOAD_LINK)
    ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
    return ET.tostring(root, encoding="unicode")


def mujoco_xml(urdf_xml: str, effects: Effects, end_link: str) -> str:
    """The URDF text MuJoCo loads: visuals and collisions removed, the payload link added
    (also what a Pinocchio model with the same payload is built from, in the tests)."""
    return _add_payload(_strip(urdf_xml), effects, end_link)


def _massless_inertias(xml: str) -> dict[str, tuple[float, bool]]:
    """URDF link -> (inertia, isotropic) of the mass-0 links with a rotational inertia (kept by
    Pinocchio, dropped by MuJoCo)."""
    out = {}
    for link in ET.fromstring(xml).findall("link"):
        inertial = link.find("inertial")
        if inertial is None or inertial.find("mass") is None or inertial.find("inertia") is None:
            continue
        if float(inertial.find("mass").get("value", "0")) != 0.0:
            continue
        i = {k: float(inertial.find("inertia").get(k, "0")) for k in ("ixx", "iyy", "izz")}
        off = [float(inertial.find("inertia").get(k, "0")) for k in ("ixy", "ixz", "iyz")]
        if not any(i.values()) and not any(off):
            continue
        out[link.get("name")] = (i["ixx"], not any(off) and len(set(i.values())) == 1)
    return out


def _fixed_parents(xml: str) -> dict[str, str]:
    """child link -> parent link of every fixed joint."""
    out = {}
    for joint in ET.fromstring(xml).findall("joint"):
        if joint.get("type") == "fixed":
            out[joint.find("child").get("link")] = joint.find("parent").get("link")
    return out


class MujocoArm:
    """The MuJoCo model of ``robot`` (a URDF arm: ``urdf_xml``, ``joint_names``,
    ``gravity_vector``) with ``effects``, and state-wise queries (numpy, float64, rows ``(B,
    m)`` in the robot's joint order): inertia, bias forces, forward dynamics."""

    def __init__(
        self,
        robot,
        effects: Effects | dict | None = None,
        *,
        timestep: float = 5e-4,
        integrator: str = "RK4",
        joint_limits: bool = False,
    ) -> None:
        mujoco = import_mujoco()
        self.mujoco = mujoco
        self.names = list(robot.joint_names)
        m = self.dof = len(self.names)
        effects = Effects(**effects) if isinstance(effects, dict) else effects or Effects()
        self.effects = effects.checked(m)
        if not (isinstance(timestep, int | float) and timestep > 0):
            raise ConfigError(expected("timestep", "a number > 0 [s]", timestep))
        if integrator not in INTEGRATORS:
            raise ConfigError(expected("integrator", f"one of {sorted(INTEGRATORS)}", integrator))
        self.timestep, self.integrator = float(timestep), integrator
        end_link = self._end_link(robot.urdf_xml)
        self.xml = mujoco_xml(robot.urdf_xml, self.effects, end_link)
        self.model = self._compile(self.xml, robot, joint_limits)
        self.data = mujoco.MjData(self.model)
        self.qadr = np.array([self.model.joint(n).qposadr[0] for n in self.names])
        self.dadr = np.array([self.model.joint(n).dofadr[0] for n in self.names])
        if self.model.nq != m or self.model.nv != m:
            raise ConfigError(expected("urdf", f"{m} movable joints in MuJoCo", self.model.nv))

    @staticmethod
    def _end_link(xml: str) -> str:
        """The child link of the last movable joint (the flange of a serial arm)."""
        movable = [j for j in ET.fromstring(xml).findall("joint") if j.get("type") != "fixed"]
        return movable[-1].find("child").get("link")

    def _compile(self, xml: str, robot, joint_limits: bool):
        mujoco = self.mujoco
        model = mujoco.MjModel.from_xml_string(xml)
        opt = model.opt
        opt.timestep = self.timestep
        opt.integrator = getattr(mujoco.mjtIntegrator, INTEGRATORS[self.integrator])
        opt.gravity[:] = robot.gravity_vector.detach().cpu().double().numpy()
        opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        if not joint_limits:
            model.jnt_limited[:] = 0
        bodies = {model.body(i).name for i in range(model.nbody)}
        parents = _fixed_parents(xml)
        for link, (inertia, isotropic) in _massless_inertias(xml).items():
            body = link
            while body not in bodies and body in parents:
                body = parents[body]
            if body not in bodies or body == model.body(0).name:
                continue  # fused into the world: no effect on the dynamics
            if not isotropic:  # its principal axes would need the fused body's re-diagonalised
                raise ConfigError(
                    expected("urdf", "mass-0 moving links with no or an isotropic inertia", link)
                )
            model.body_inertia[model.body(body).id] += inertia
        for k, name in enumerate(self.names):
            dof = model.joint(name).dofadr[0]
            model.dof_damping[dof] = self.effects.damping[k]
            model.dof_frictionloss[dof] = self.effects.frictionloss[k]
            model.dof_armature[dof] = self.effects.armature[k]
        mujoco.mj_setConst(model, mujoco.MjData(model))  # derived constants (invweight0, ...)
        return model

    def _set(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray | None = None) -> None:
        d = self.data
        d.qpos[self.qadr], d.qvel[self.dadr] = q, dq
        d.qfrc_applied[:] = 0.0
        if tau is not None:
            d.qfrc_applied[self.dadr] = tau
        d.qacc_warmstart[:] = 0.0  # each state's solve on its own (friction loss: deterministic)

    def qacc(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """MuJoCo's joint accelerations ``(B, m)`` (mj_forward) at ``q, dq`` under torques
        ``tau (B, m)``."""
        out = np.empty((q.shape[0], self.dof))
        for b in range(q.shape[0]):
            self._set(q[b], dq[b], tau[b])
            self.mujoco.mj_forward(self.model, self.data)
            out[b] = self.data.qacc[self.dadr]
        return out

    def terms(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``M (B, m, m)`` (armature included) and the bias forces ``C dq + G (B, m)``
        (qfrc_bias: damping and friction loss are not in it) at ``q, dq (B, m)``."""
        B, m = q.shape
        M, bias, full = np.empty((B, m, m)), np.empty((B, m)), np.empty((m, m))
        ix = np.ix_(self.dadr, self.dadr)
        for b in range(B):
            self._set(q[b], dq[b])
            self.mujoco.mj_forward(self.model, self.data)
            self.mujoco.mj_fullM(self.model, self.data, full)
            M[b], bias[b] = full[ix], self.data.qfrc_bias[self.dadr]
        return M, bias

    def describe(self) -> dict:
        """metrics.json's ``plant`` record (version, timestep, integrator, effects)."""
        return {
            "kind": "mujoco",
            "version": self.mujoco.__version__,
            "timestep": self.timestep,
            "integrator": self.integrator,
            "joint_limits": bool(self.model.jnt_limited.any()),
            "effects": self.effects.as_dict(),
        }


def _rows(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).reshape(-1, x.shape[-1]).numpy()


class MujocoPlant:
    """The true plant for sim.rollout: ``step(x, u, dt) -> x_next`` advances every run by one
    control period (``dt / timestep`` MuJoCo steps with ``u`` held, or the delayed input; one
    ``mujoco.rollout`` call) and records the substep states; ``plant(x, u)`` is the state
    derivative ``[dq, qacc]`` (mj_forward, no delay) for code that integrates a derivative."""

    def __init__(self, arm: MujocoArm, dt: float) -> None:
        self.arm, self.dt = arm, float(dt)
        self.substeps = self._substeps(dt)
        self.block_dim = arm.dof
        self.reset(0.0, None)

    def _substeps(self, h: float) -> int:
        s = round(h / self.arm.timestep)
        if s < 1 or not math.isclose(s * self.arm.timestep, h, rel_tol=1e-9):
            raise ConfigError(
                expected("sim.dt", f"a multiple of the MuJoCo timestep {self.arm.timestep}", h)
            )
        return s

    def reset(self, t0: float, x0: torch.Tensor | None) -> None:
        """Forget the recorded substeps and the delay line (called by sim.rollout)."""
        self._fine: list[torch.Tensor] = []
        self._pending: list[np.ndarray] = []

    def _applied(self, u: np.ndarray) -> np.ndarray:
        """The torque MuJoCo applies on this period: u itself, or u of ``delay`` steps ago (the
        first command before that)."""
        delay = self.arm.effects.delay
        if not delay:
            return u
        if not self._pending:
            self._pending = [u] * delay
        self._pending.append(u)
        return self._pending.pop(0)

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """``x (R, 2m)`` after ``dt`` under ``u (R, m)`` (zero-order hold)."""
        from mujoco import rollout as mj_rollout

        arm, m = self.arm, self.arm.dof
        check_last_dim("x", x, 2 * m)
        S = self.substeps if math.isclose(dt, self.dt, rel_tol=1e-12) else self._substeps(dt)
        xs, tau = _rows(x), self._applied(_rows(u))
        model, nq = arm.model, arm.model.nq
        state = np.zeros((xs.shape[0], 1 + 2 * nq))
        state[:, 1 + arm.qadr], state[:, 1 + nq + arm.dadr] = xs[:, :m], xs[:, m:]
        ctrl = np.zeros((xs.shape[0], S, nq))
        ctrl[:, :, arm.dadr] = tau[:, None, :]
        spec = int(arm.mujoco.mjtState.mjSTATE_QFRC_APPLIED)
        out, _ = mj_rollout.rollout(model, [arm.data], state, ctrl, control_spec=spec)
        fine = np.concatenate([out[:, :, 1 + arm.qadr], out[:, :, 1 + nq + arm.dadr]], axis=-1)
        fine_t = torch.from_numpy(fine).to(dtype=x.dtype, device=x.device)
        self._fine.append(fine_t[:, :-1])
        return fine_t[:, -1]

    def fine_states(self) -> torch.Tensor | None:
        """The recorded states at MuJoCo's substeps ``(R, T, substeps - 1, 2m)`` (between the
        samples of the last rollout), or None when a step was not one control period."""
        if not self._fine or any(f.shape[1] != self.substeps - 1 for f in self._fine):
            return None
        return torch.stack(self._fine, dim=1)

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        m = self.arm.dof
        u = u.expand(*x.shape[:-1], m)
        qdd = self.arm.qacc(_rows(x[..., :m]), _rows(x[..., m:]), _rows(u))
        qdd_t = torch.from_numpy(qdd).to(dtype=x.dtype, device=x.device)
        return torch.cat([x[..., m:], qdd_t.reshape(*x.shape[:-1], m)], dim=-1)


@dataclass
class _Spread:
    """|d(x, u) - d(x)| (norms over the joints, rad/s^2) at many states, against the scale of d:
    the RMS of |d(x)| over the same states (a per-state ratio is meaningless where d(x) = 0,
    e.g. armature alone: d(x) = qacc at u = C + G = 0)."""

    gaps: list = field(default_factory=list)

    def add(self, diff: torch.Tensor) -> None:
        self.gaps.append(diff.norm(dim=-1).flatten().double())

    def summary(self, scale: float) -> dict:
        r = torch.cat(self.gaps)
        out = {
            "median": float(r.median()),
            "p95": float(torch.quantile(r, 0.95)),
            "max": float(r.max()),
        }
        rel = {f"relative_{k}": v / scale if scale > 0 else math.inf for k, v in out.items()}
        return {**out, **rel}


class MujocoUncertainty:
    """The unknown dynamics d of a study whose true plant is MuJoCo (``uncertainty.model``):
    ``d(x) = qacc_MuJoCo(x, u_b(x))`` with u_b = C + G (module docstring) for ``x (..., 2m)``;
    :meth:`true_plant` is the plant sim.rollout steps (MonteCarloSetup.plant). The same d for
    every run: ``offset_width`` must be 0."""

    #: d is the same in every run (study.experiment.gp_quality checks one run of a shared GP)
    same_in_every_run = True

    def __init__(
        self,
        robot,
        *,
        effects: dict | None = None,
        timestep: float = 5e-4,
        integrator: str = "RK4",
        joint_limits: bool = False,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        if getattr(robot, "urdf_xml", None) is None:
            raise ConfigError(expected("robot", "a URDF arm (robot.urdf_xml)", robot))
        effects = dict(effects or {})
        self.robot, self.m = robot, robot.dof
        self.arm = MujocoArm(
            robot, effects, timestep=timestep, integrator=integrator, joint_limits=joint_limits
        )
        self.dtype, self.device = dtype, torch.device(device)

    # -- the uncertainty protocol of compose._runs / MonteCarloSetup.subset ----------------
    def with_offset(self, offsets: torch.Tensor) -> MujocoUncertainty:
        if bool((offsets != 0).any()):
            raise ConfigError(
                expected("uncertainty.offset_width", "0 (the MuJoCo plant has no offsets)", "> 0")
            )
        return self

    def subset(self, index: torch.Tensor) -> MujocoUncertainty:
        return self

    def true_plant(self, dt: float) -> MujocoPlant:
        return MujocoPlant(self.arm, dt)

    # -- ground truth -----------------------------------------------------------------------
    def _nominal(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Nominal ``M (B, m, m)``, ``C + G (B, m)`` at the rows of ``x (B, 2m)`` (float64)."""
        m = self.m
        M, C, G = self.robot.dynamics_terms(x[:, :m], x[:, m:])
        return M, C + G, x

    def d_true(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``qacc_MuJoCo(x, u) - (f(x) + g(x) u)`` ``(..., m)`` for ``x (..., 2m)``, ``u (...,
        m)`` (no delay: a delay acts on the input history, see :meth:`d_along`)."""
        m = self.m
        check_last_dim("x", x, 2 * m)
        u = u.expand(*x.shape[:-1], m)
        xr = torch.from_numpy(_rows(x))
        ur = torch.from_numpy(_rows(u))
        qdd = torch.from_numpy(self.arm.qacc(xr[:, :m].numpy(), xr[:, m:].numpy(), ur.numpy()))
        M, bias, _ = self._nominal(xr)
        nominal = torch.linalg.solve(M, (ur - bias).unsqueeze(-1)).squeeze(-1)
        return (qdd - nominal).reshape(*x.shape[:-1], m).to(dtype=x.dtype, device=x.device)

    def bias_input(self, x: torch.Tensor) -> torch.Tensor:
        """u_b(x) = C(q, dq) + G(q) ``(..., m)`` of the nominal model (f + g u_b = 0)."""
        m = self.m
        _, bias, _ = self._nominal(torch.from_numpy(_rows(x)))
        return bias.reshape(*x.shape[:-1], m).to(dtype=x.dtype, device=x.device)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """d(x) ``(..., m)`` = d_true(x, u_b(x)) = qacc_MuJoCo(x, u_b(x)). States ``(R, Q, 2m)``
        equal in every run (the uniform check's points, expanded over the runs) are evaluated
        once: d is the same in every run, and each state costs one mj_forward."""
        check_last_dim("x", x, 2 * self.m)
        if x.ndim >= 3 and x.shape[0] > 1 and bool((x == x[:1]).all()):
            return self.d_true(x[:1], self.bias_input(x[:1])).expand(*x.shape[:-1], self.m)
        return self.d_true(x, self.bias_input(x))

    def d_along(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """d along recorded trajectories ``x (R, T, 2m)``, commanded ``u (R, T, m)``: MuJoCo's
        acceleration under the torque actually applied (``delay`` steps late) minus the nominal
        model's under the commanded one ``(R, T, m)``."""
        delay = self.arm.effects.delay
        applied = u
        if delay:
            first = u[:, :1].expand(-1, min(delay, u.shape[1]), -1)
            applied = torch.cat([first, u[:, : u.shape[1] - delay]], dim=1)[:, : u.shape[1]]
        return self.d_true(x, applied) + self._input_gap(x, applied, u)

    def _input_gap(self, x: torch.Tensor, applied: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """g(x) (applied - u): what the nominal model's acceleration misses by the delay."""
        if torch.equal(applied, u):
            return torch.zeros_like(u)
        xr = torch.from_numpy(_rows(x))
        M, _, _ = self._nominal(xr)
        gap = torch.from_numpy(_rows(applied - u)).unsqueeze(-1)
        out = torch.linalg.solve(M, gap).squeeze(-1)
        return out.reshape(u.shape).to(dtype=u.dtype, device=u.device)

    def misspecification(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        *,
        u_box: tuple[torch.Tensor, torch.Tensor] | None = None,
        samples: int = 16,
        generator: torch.Generator | None = None,
    ) -> dict:
        """How far the library's d(x) is from the true d(x, u) (module docstring):

        - ``along``: |d_along(x_k, u_k) - d(x_k)| on recorded ``x (R, T, 2m)``, ``u (R, T, m)``
          (the inputs the loop applied, delay included);
        - ``over_u``: |d(x, u') - d(x)| for ``samples`` inputs u' uniform in ``u_box`` (the
          torque limits) at each state (skipped without a box).

        Each as median, 95th percentile and max over the states (norms over the joints,
        rad/s^2) and the same divided by ``d_rms``, the RMS of |d(x)| over the states."""
        d_x = self(x)
        scale = float(d_x.norm(dim=-1).pow(2).mean().sqrt())
        along = _Spread()
        along.add(self.d_along(x, u) - d_x)
        out = {"d_rms": scale, "along": along.summary(scale), "states": int(d_x[..., 0].numel())}
        if u_box is not None:
            lo, hi = (b.to(dtype=x.dtype) for b in u_box)
            over = _Spread()
            for _ in range(samples):
                r = torch.rand(*x.shape[:-1], self.m, generator=generator, dtype=x.dtype)
                over.add(self.d_true(x, lo + (hi - lo) * r) - d_x)
            out["over_u"] = over.summary(scale)
            out["over_u_samples"] = samples
        return out

    def describe(self) -> dict:
        return self.arm.describe()
