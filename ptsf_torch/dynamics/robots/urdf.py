"""Serial arms from a URDF: kinematics from pytorch-kinematics, dynamics by the Lagrangian.

For links i with mass m_i, world-frame centre-of-mass position p_i(q), rotation R_i(q) and inertia
I_i (about the centre of mass, in the inertial frame), with centre-of-mass Jacobians J_v,i and
angular Jacobians J_w,i (column k: z_k x (p_i - o_k) and z_k for a revolute joint k that is an
ancestor of link i; z_k and 0 for a prismatic one):

    M(q) = sum_i m_i J_v,i^T J_v,i + J_w,i^T R_i I_i R_i^T J_w,i
    G(q) = dV/dq = -sum_i m_i J_v,i^T g_vec,           V(q) = -sum_i m_i g_vec . p_i(q)
    C(q, dq) = dM/dt dq - 1/2 d/dq (dq^T M dq)        (autograd; Murray, Li and Sastry eq. 4.23)

pytorch-kinematics drops ``<inertial>``; inertias are read with its bundled URDF parser. Forward
kinematics runs with ``analytical_grad=False`` so second derivatives (C, barrier chains) work.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from pathlib import Path

import pytorch_kinematics as pk
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from ptsf_torch.core.checks import as_vector, check_last_dim
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.dynamics.robots.base import Manipulator
from ptsf_torch.dynamics.robots.urdf_xml import check_structure, effort_limits

__all__ = ["URDFArm", "asset_path", "pybullet_data_path", "PYBULLET_DATA_PREFIX"]

_ASSETS = Path(__file__).parent / "assets"


def asset_path(name: str) -> Path:
    """Path of a URDF shipped with ptsf_torch (``two_link.urdf``, ``planar3.urdf``)."""
    path = _ASSETS / name
    if not path.is_file():
        available = sorted(p.name for p in _ASSETS.glob("*.urdf"))
        raise ConfigError(expected("urdf", f"one of {available} or a file path", name))
    return path


#: ``urdf: "pybullet_data:kuka_iiwa/model.urdf"`` names a file inside the ``pybullet_data`` package
#: (installed with pybullet; nothing is downloaded).
PYBULLET_DATA_PREFIX = "pybullet_data:"


def pybullet_data_path(relative: str) -> Path:
    """Path of a file shipped in pybullet's ``pybullet_data`` package (e.g.
    ``kuka_iiwa/model.urdf``, ``franka_panda/panda.urdf``)."""
    try:
        import pybullet_data
    except ImportError as err:
        raise ConfigError(
            f"pybullet is needed for robot.urdf {PYBULLET_DATA_PREFIX + relative!r} (a URDF from "
            "pybullet's data package, e.g. +experiment=iiwa7); install it with "
            'pip install -e ".[robots]" (or pip install "ptsf_torch[robots]")'
        ) from err
    path = Path(pybullet_data.getDataPath()) / relative
    if not path.is_file():
        raise ConfigError(
            expected("urdf", "a file inside pybullet_data", PYBULLET_DATA_PREFIX + relative)
        )
    return path


def _has_inertia(link) -> bool:
    inertial = link.inertial
    if inertial is None:
        return False
    tensor = inertial.inertia.to_matrix() if inertial.inertia is not None else [[0.0]]
    return inertial.mass > 0 or any(v != 0 for row in tensor for v in row)


def _rpy_matrix(rpy: Sequence[float], dtype) -> torch.Tensor:
    r, p, y = (torch.tensor(float(a), dtype=dtype) for a in rpy)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack(
        [
            torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr]),
            torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr]),
            torch.stack([-sp, cp * sr, cp * cr]),
        ]
    )


def _moving_ancestors(link: str, parent_joint: dict) -> set[str]:
    """Names of the non-fixed joints between ``link`` and the root."""
    names = set()
    while link in parent_joint:
        joint = parent_joint[link]
        if joint.type != "fixed":
            names.add(joint.name)
        link = joint.parent
    return names


class URDFArm(Manipulator):
    """Any serial (or tree) arm with revolute/prismatic joints from a URDF string or file.

    ``urdf``: XML string, file path, the name of a shipped asset, or
    ``pybullet_data:<relative path>`` (a URDF inside pybullet's data package). ``gravity``: world-frame
    gravity vector (3,) (URDF convention (0, 0, -9.81); a planar arm in the x-y plane uses
    (0, -9.81, 0)). ``tip_link``: last frame reported by :meth:`frame_positions` (default: the
    deepest frame).
    """

    #: pytorch-kinematics writes in place: not composable with torch.func transforms
    functorch = False
    #: name of the dynamics backend (robots.backends.BACKENDS)
    backend = "autograd"

    def __init__(
        self,
        urdf: str | Path,
        gravity: Sequence[float] = (0.0, 0.0, -9.81),
        tip_link: str | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        xml = self._read(urdf)
        check_structure(xml, backend=self.backend)
        self.urdf_xml = xml
        chain = pk.build_chain_from_urdf(xml).to(dtype=dtype, device=device)
        joint_names = chain.get_joint_parameter_names()
        super().__init__(dof=len(joint_names), dtype=dtype, device=device)
        self.chain = chain
        self.joint_names = joint_names
        self.gravity_vector = as_vector("gravity", gravity, 3, dtype=dtype, device=self.device)
        model = URDF.from_xml_string(xml)
        frame_index = {name: i for i, name in chain.idx_to_frame.items()}
        joints = {j.name: j for j in model.joints}
        parent_joint = {j.child: j for j in model.joints}
        self._set_joints(model, joints, parent_joint, frame_index, dtype)
        self._set_links(model, parent_joint, frame_index, dtype)
        self._set_point_frames(tip_link, joints, parent_joint, frame_index)
        lower, upper = chain.get_joint_limits()
        self.joint_limits = (
            torch.as_tensor(lower, dtype=dtype, device=self.device),
            torch.as_tensor(upper, dtype=dtype, device=self.device),
        )
        #: ``<limit effort>`` per joint ``(m,)`` [Nm or N], inf where the file gives none
        self.effort_limits = torch.tensor(
            effort_limits(xml, joint_names), dtype=dtype, device=self.device
        )

    def _set_joints(self, model, joints, parent_joint, frame_index, dtype) -> None:
        """Frame, unit axis z_k and type of every joint k; the chain's static offsets in dtype."""
        joint_names = self.joint_names
        self._joint_frames = torch.tensor([frame_index[joints[n].child] for n in joint_names])
        axes = torch.stack(
            [torch.tensor(joints[n].axis or [1.0, 0.0, 0.0], dtype=dtype) for n in joint_names]
        )
        # unit axes, as pytorch-kinematics uses them for the joint rotations
        self._joint_axes = (axes / axes.norm(dim=-1, keepdim=True)).to(self.device)
        self._exact_offsets(model, parent_joint, dtype)
        self._revolute = torch.tensor(
            [joints[n].type in ("revolute", "continuous") for n in joint_names], device=self.device
        )

    @property
    def joint_units(self) -> tuple[str, ...]:
        """``"rad"`` for a revolute or continuous joint, ``"m"`` for a prismatic one, ``(m,)``."""
        return tuple("rad" if bool(r) else "m" for r in self._revolute)

    def _set_links(self, model, parent_joint, frame_index, dtype) -> None:
        """Frame, mass m_i, centre of mass, inertia I_i and ancestor joints of each link i."""
        # A link counts if it has mass or a rotational inertia: URDF gives mass and inertia tensor
        # independently, and pybullet (like other rigid-body libraries) keeps the inertia of a
        # zero-mass link (franka_panda's panda_link8: mass 0, I = 0.1 * eye(3)). Dropping such
        # links made M differ from pybullet's by 0.2 on the panda (tests/dynamics/robots/test_iiwa.py).
        links = [link for link in model.links if _has_inertia(link)]
        if not any(link.inertial.mass > 0 for link in links):
            raise ConfigError(expected("urdf", "links with <inertial> mass > 0", "none"))
        self._link_frames = torch.tensor([frame_index[link.name] for link in links])
        self._masses = torch.tensor([link.inertial.mass for link in links], dtype=dtype).to(
            self.device
        )
        coms, inertias = [], []
        for link in links:
            origin = link.inertial.origin
            xyz = origin.xyz if origin is not None else [0.0, 0.0, 0.0]
            rpy = origin.rpy if origin is not None else [0.0, 0.0, 0.0]
            R = _rpy_matrix(rpy, dtype)
            inertia = torch.tensor(link.inertial.inertia.to_matrix(), dtype=dtype)
            coms.append(torch.tensor(xyz, dtype=dtype))
            inertias.append(R @ inertia @ R.T)
        self._coms = torch.stack(coms).to(self.device)
        self._inertias = torch.stack(inertias).to(self.device)
        self._ancestor_mask = torch.tensor(
            [
                [n in _moving_ancestors(link.name, parent_joint) for n in self.joint_names]
                for link in links
            ],
            dtype=dtype,
            device=self.device,
        )

    def _set_point_frames(self, tip_link, joints, parent_joint, frame_index) -> None:
        """The frames reported by :meth:`frame_positions`: each joint's child link, then the tip."""
        chain = self.chain
        point_links = [joints[n].child for n in self.joint_names]
        tip = tip_link or chain.idx_to_frame[max(chain.idx_to_frame)]
        if tip not in frame_index:
            raise ConfigError(expected("tip_link", f"one of {sorted(frame_index)}", tip))
        if tip not in point_links:
            point_links.append(tip)
        self._point_frames = torch.tensor([frame_index[name] for name in point_links])
        # (K, m): joint j moves point k; (m, m): joint j moves the frame of joint i (incl. j = i)
        self._point_ancestors = self._ancestors(point_links, parent_joint)
        self._joint_ancestors = self._ancestors(
            [joints[n].child for n in self.joint_names], parent_joint
        )

    def _ancestors(self, links, parent_joint) -> torch.Tensor:
        """``(len(links), m)`` bool: joint j lies between link i and the root."""
        return torch.tensor(
            [
                [n in _moving_ancestors(link, parent_joint) for n in self.joint_names]
                for link in links
            ],
            device=self.device,
        )

    def _exact_offsets(self, model, parent_joint, dtype) -> None:
        """pytorch-kinematics builds joint origins and axes in float32 (its URDF converter hard-codes
        it), so ``.to(float64)`` alone leaves e.g. a 0.8 m offset at 0.800000012 m. Rebuild the
        chain's static frame offsets (link origin @ joint origin) and axes from the URDF in
        ``dtype``."""

        def origin_matrix(origin) -> torch.Tensor:
            T = torch.eye(4, dtype=dtype)
            if origin is not None:
                T[:3, :3] = _rpy_matrix(origin.rpy or [0.0, 0.0, 0.0], dtype)
                T[:3, 3] = torch.tensor(origin.xyz or [0.0, 0.0, 0.0], dtype=dtype)
            return T

        chain = self.chain
        offsets = chain._static_offsets.clone()
        for idx, name in chain.idx_to_frame.items():
            link = model.link_map[name]
            joint = parent_joint.get(name)
            offsets[idx] = origin_matrix(getattr(link, "origin", None)) @ origin_matrix(
                None if joint is None else joint.origin
            )
        chain._static_offsets = offsets.to(device=self.device)
        chain.axes = self._joint_axes.clone()

    @staticmethod
    def _read(urdf: str | Path) -> str:
        text = str(urdf)
        if text.lstrip().startswith("<"):
            return text
        if text.startswith(PYBULLET_DATA_PREFIX):
            return pybullet_data_path(text[len(PYBULLET_DATA_PREFIX) :]).read_text()
        path = Path(text)
        if not path.is_file():
            path = asset_path(text)
        return path.read_text()

    def _transforms(self, q: torch.Tensor) -> torch.Tensor:
        """World transforms of all frames ``(F, B, 4, 4)`` for ``q (B, m)``."""
        return self.chain.forward_kinematics_tensor(q, analytical_grad=False)

    def _jacobians(self, q: torch.Tensor):
        """Centre-of-mass positions ``(B, L, 3)``, rotations ``(B, L, 3, 3)`` and Jacobians
        ``J_v, J_w (B, L, m, 3)`` (column k stored along dim -2) for ``q (B, m)``."""
        T = self._transforms(q)
        Rj = T[self._joint_frames, :, :3, :3].transpose(0, 1)  # (B, m, 3, 3)
        z = (Rj @ self._joint_axes.to(q).unsqueeze(-1)).squeeze(-1)  # (B, m, 3)
        o = T[self._joint_frames, :, :3, 3].transpose(0, 1)  # (B, m, 3)
        Rl = T[self._link_frames, :, :3, :3].transpose(0, 1)  # (B, L, 3, 3)
        p = T[self._link_frames, :, :3, 3].transpose(0, 1) + (
            Rl @ self._coms.to(q).unsqueeze(-1)
        ).squeeze(-1)
        rev = self._revolute.to(q.device).unsqueeze(-1)  # (m, 1)
        lever = p.unsqueeze(-2) - o.unsqueeze(-3)  # (B, L, m, 3)
        zb = z.unsqueeze(-3).expand_as(lever)
        mask = self._ancestor_mask.to(q).unsqueeze(-1)  # (L, m, 1)
        Jv = mask * torch.where(rev, torch.linalg.cross(zb, lever, dim=-1), zb)
        Jw = mask * torch.where(rev, zb, torch.zeros_like(zb))
        return p, Rl, Jv, Jw

    def _mass_and_gravity(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, Rl, Jv, Jw = self._jacobians(q)
        m = self._masses.to(q)
        I_world = Rl @ self._inertias.to(q) @ Rl.transpose(-1, -2)  # (B, L, 3, 3)
        M = torch.einsum("blkd,bljd,l->bkj", Jv, Jv, m) + torch.einsum(
            "blkd,blde,blje->bkj", Jw, I_world, Jw
        )
        G = -torch.einsum("blkd,l,d->bk", Jv, m, self.gravity_vector.to(q))
        return 0.5 * (M + M.transpose(-1, -2)), G

    def dynamics_terms(self, q, dq):
        check_last_dim("q", q, self.dof)
        check_last_dim("dq", dq, self.dof)
        batch = torch.broadcast_shapes(q.shape[:-1], dq.shape[:-1])
        qf = q.expand(*batch, self.dof).reshape(-1, self.dof)
        dqf = dq.expand(*batch, self.dof).reshape(-1, self.dof)
        outer_grad = torch.is_grad_enabled() and (q.requires_grad or dq.requires_grad)
        with torch.enable_grad():
            # Under no_grad a view of a tensor that requires grad reports requires_grad=True but is
            # not in any graph: differentiate a detached copy unless the caller wants gradients.
            qv = qf if outer_grad and qf.requires_grad else qf.detach().requires_grad_(True)
            M, G = self._mass_and_gravity(qv)
            Mdq = (M @ dqf.unsqueeze(-1)).squeeze(-1)
            # d/dq (dq^T M dq) and (dM/dt) dq = (d(M dq)/dq) dq by a double vector-Jacobian product.
            quad = (dqf * Mdq).sum()
            dquad = torch.autograd.grad(quad, qv, create_graph=True)[0]
            w = torch.zeros_like(Mdq, requires_grad=True)
            jtw = torch.autograd.grad(Mdq, qv, grad_outputs=w, create_graph=True)[0]
            Mdot_dq = torch.autograd.grad(jtw, w, grad_outputs=dqf, create_graph=outer_grad)[0]
            C = Mdot_dq - 0.5 * dquad
        if not outer_grad:
            M, C, G = M.detach(), C.detach(), G.detach()
        m = self.dof
        return M.reshape(*batch, m, m), C.reshape(*batch, m), G.reshape(*batch, m)

    def potential_energy(self, q):
        check_last_dim("q", q, self.dof)
        p, *_ = self._jacobians(q.reshape(-1, self.dof))
        V = -torch.einsum("bld,l,d->b", p, self._masses.to(q), self.gravity_vector.to(q))
        return V.reshape(q.shape[:-1])

    def __getstate__(self) -> dict:
        """Copies and pickles leave the kinematics memo (weak references) behind."""
        state = self.__dict__.copy()
        state.pop("_kinematics_memo", None)
        return state

    def _memoised(self, kind: str, inputs: tuple[torch.Tensor, ...], compute):
        """``compute()``, reused while the same input tensor objects come back unchanged (e.g.
        the parts of a StackedBarrier, each asking for the kinematics of the same ``x1``):
        one entry per ``kind``, hit only for identical objects (weak references) with
        unchanged in-place versions of inputs and outputs, and never while autograd records a
        graph (a shared graph could be freed by one backward and used by another)."""
        if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
            return compute()
        memo = self.__dict__.setdefault("_kinematics_memo", {})
        versions = tuple(t._version for t in inputs)
        hit = memo.get(kind)
        if (
            hit is not None
            and all(ref() is t for ref, t in zip(hit[0], inputs))
            and hit[1] == versions
            and hit[3] == tuple(o._version for o in hit[2])
        ):
            return hit[2]
        out = compute()
        memo[kind] = (
            tuple(weakref.ref(t) for t in inputs),
            versions,
            out,
            tuple(o._version for o in out),
        )
        return out

    def frame_positions(self, q):
        check_last_dim("q", q, self.dof)

        def compute():
            T = self._transforms(q.reshape(-1, self.dof))
            pts = T[self._point_frames, :, :3, 3].transpose(0, 1)
            return (pts.reshape(*q.shape[:-1], -1, 3),)

        return self._memoised("positions", (q,), compute)[0]

    def frame_kinematics(
        self, q: torch.Tensor, dq: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Positions, Jacobians and velocity-product accelerations of the frame points, in closed
        form from one forward-kinematics pass (no autograd through it):

            p_k (..., K, 3),   J_k = dp_k/dq (..., K, 3, m),   a_k = (dJ_k/dt) dq (..., K, 3)

        With z_i, o_i the world axis and origin of joint i (the origin of its child frame, on the
        axis), omega_i = sum_{j moves i, revolute} z_j dq_j the angular velocity of that frame and
        A_kj = 1 where joint j moves point k, the geometric Jacobian's columns are

            J_k[:, i] = A_ki (z_i x (p_k - o_i))   (revolute),   A_ki z_i   (prismatic)

        and, with zdot_i = omega_i x z_i, v_k = J_k dq and the joint-origin velocities
        w_i = sum_j (joint j moves i) J_{o_i}[:, j] dq_j, the acceleration at ddq = 0 is

            a_k = sum_i A_ki dq_i (zdot_i x (p_k - o_i) + z_i x (v_k - w_i))   (revolute)
                                  + A_ki dq_i zdot_i                             (prismatic)

        so that d^2/ds^2 p_k(q + s v)|_{s=0} = a_k at dq = v (the curvature of task-space
        barriers). Built from differentiable torch ops: gradients (any order) flow as usual.
        ``q, dq (..., m)``, broadcast against each other.
        """
        check_last_dim("q", q, self.dof)
        check_last_dim("dq", dq, self.dof)
        return self._memoised("kinematics", (q, dq), lambda: self._frame_kinematics(q, dq))

    def _frame_kinematics(self, q, dq):
        m = self.dof
        batch = torch.broadcast_shapes(q.shape[:-1], dq.shape[:-1])
        qf = q.expand(*batch, m).reshape(-1, m)
        v = dq.expand(*batch, m).reshape(-1, m)
        T = self._transforms(qf)
        Rj = T[self._joint_frames, :, :3, :3].transpose(0, 1)  # (B, m, 3, 3)
        z = (Rj @ self._joint_axes.to(qf).unsqueeze(-1)).squeeze(-1)  # (B, m, 3)
        o = T[self._joint_frames, :, :3, 3].transpose(0, 1)  # (B, m, 3)
        p = T[self._point_frames, :, :3, 3].transpose(0, 1)  # (B, K, 3)
        rev = self._revolute.to(qf.device).unsqueeze(-1)  # (m, 1)
        A_pt = self._point_ancestors.to(qf).unsqueeze(-1)  # (K, m, 1)
        A_jt = self._joint_ancestors.to(qf).unsqueeze(-1)  # (m, m, 1)
        dqc = v.unsqueeze(-2).unsqueeze(-1)  # (B, 1, m, 1): joint index along dim -2

        def columns(points, mask):  # (B, P, 3) -> (B, P, m, 3) geometric Jacobian columns
            lever = points.unsqueeze(-2) - o.unsqueeze(-3)
            zb = z.unsqueeze(-3).expand_as(lever)
            return mask * torch.where(rev, torch.linalg.cross(zb, lever, dim=-1), zb), lever

        Jp, lever = columns(p, A_pt)  # (B, K, m, 3)
        vel = (Jp * dqc).sum(-2)  # (B, K, 3)
        omega = ((A_jt * rev.to(qf)) * z.unsqueeze(-3) * dqc).sum(-2)  # (B, m, 3)
        zdot = torch.linalg.cross(omega, z, dim=-1)  # (B, m, 3)
        Jo, _ = columns(o, A_jt)  # (B, m, m, 3)
        w = (Jo * dqc).sum(-2)  # (B, m, 3)
        zdot_b = zdot.unsqueeze(-3).expand_as(lever)
        term_rev = torch.linalg.cross(zdot_b, lever, dim=-1) + torch.linalg.cross(
            z.unsqueeze(-3).expand_as(lever), vel.unsqueeze(-2) - w.unsqueeze(-3), dim=-1
        )
        acc = (A_pt * torch.where(rev, term_rev, zdot_b) * dqc).sum(-2)  # (B, K, 3)
        K = p.shape[-2]
        return (
            p.reshape(*batch, K, 3),
            Jp.transpose(-1, -2).reshape(*batch, K, 3, m),
            acc.reshape(*batch, K, 3),
        )
