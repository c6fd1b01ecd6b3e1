"""URDF arms whose M, C, G come from Pinocchio (PyPI ``pin``), forward kinematics from
pytorch-kinematics (as :class:`URDFArm`, which stays the autograd reference).

With the fixed-base model of the URDF and Featherstone's algorithms (Carpentier et al. 2019):

    M(q)      = CRBA(q)                                    (..., m, m)
    C(q, dq)  = RNEA_0(q, dq, 0)     (gravity-free model)  (..., m)
    G(q)      = RNEA(q, 0, 0)                              (..., m)

Batching: C and G go through ``pinocchio.rneaInParallel`` (Pinocchio's own C++ loop over the
batch, one thread); Pinocchio 4.1's Python API has no batched CRBA, so M is a Python loop over the
batch of ``pinocchio.crba`` calls (~1.5 us per run for the iiwa, measured). This beat computing
M's columns as m batched RNEAs (rneaInParallel with a = e_j, ~2x slower for m = 7).

Gradients: :class:`RigidBodyTerms` is a ``torch.autograd.Function`` whose backward uses Pinocchio's
analytical derivatives (computeRNEADerivatives, computeGeneralizedGravityDerivatives):

    dC/dq, dC/ddq = d RNEA_0(q, dq, 0) / d(q, dq)
    dG/dq         = d RNEA(q, 0, 0) / dq
    sum_ij W_ij dM_ij/dq = sum_j W[:, j]^T d RNEA_0(q, 0, e_j)/dq      (m calls per run)

The backward is first-order only (``once_differentiable``): gradcheck passes, gradgradcheck and
second derivatives through C (not used by the filter: the barrier chain needs f and g values,
not their derivatives) need the autograd reference ``backend: autograd``. The backward loops over
the batch in Python (seconds for a long fine-tuning rollout): it is meant for fine-tuning and
checks, not for the simulation's forward pass.

Tensors may live on any device; Pinocchio computes on the CPU in float64 and the results are
moved back.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from ptsf_torch.core.checks import check_last_dim
from ptsf_torch.core.exceptions import ConfigError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE
from ptsf_torch.dynamics.robots.urdf import URDFArm
from ptsf_torch.dynamics.robots.urdf_xml import continuous_as_revolute

__all__ = ["PinocchioArm", "RigidBodyTerms", "import_pinocchio"]

EXTRA_HINT = 'install it with pip install -e ".[robots]" (or pip install "ptsf_torch[robots]")'


def import_pinocchio():
    """The ``pinocchio`` module, or a ConfigError naming the ``[robots]`` extra."""
    try:
        import pinocchio
    except ImportError as err:
        raise ConfigError(
            "backend: the 'pinocchio' backend needs Pinocchio (PyPI package 'pin'); " + EXTRA_HINT
        ) from err
    return pinocchio


@contextlib.contextmanager
def _quiet_stderr():
    """Silence the C++ parser's console output (file descriptor 2) for the block."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class _Engine:
    """Pinocchio model + data of one arm (numpy in, numpy out; batch first: ``(B, m)``)."""

    def __init__(self, xml: str, gravity: Sequence[float]) -> None:
        pin = import_pinocchio()
        self.pin = pin
        with _quiet_stderr():  # urdfdom prints "Unknown tag" for every <contact>, <material>
            self.model = pin.buildModelFromXML(continuous_as_revolute(xml))
        self.model.gravity = pin.Motion(np.asarray(gravity, dtype=float), np.zeros(3))
        self.data = self.model.createData()
        self.model0 = self.model.copy()  # gravity-free: RNEA gives C alone (and M e_j at dq = 0)
        self.model0.gravity = pin.Motion.Zero()
        self.data0 = self.model0.createData()
        self.pool = pin.ModelPool(self.model, 1)
        self.pool0 = pin.ModelPool(self.model0, 1)
        self.names = [self.model.names[i] for i in range(1, self.model.njoints)]

    def terms(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``M (B, m, m), C (B, m), G (B, m)`` at ``q, v (B, m)``."""
        pin, B, m = self.pin, q.shape[0], q.shape[1]
        Q, V = np.asfortranarray(q.T), np.asfortranarray(v.T)
        Z = np.zeros((m, B), order="F")
        # (m, B) outputs written in place (the returning overload squeezes B = 1 to (m,))
        G, C = np.zeros((m, B), order="F"), np.zeros((m, B), order="F")
        pin.rneaInParallel(1, self.pool, Q, Z, Z, G)
        pin.rneaInParallel(1, self.pool0, Q, V, Z, C)
        return self.mass_matrices(q), np.ascontiguousarray(C.T), np.ascontiguousarray(G.T)

    def mass_matrices(self, q: np.ndarray) -> np.ndarray:
        """``M (B, m, m)`` at ``q (B, m)`` (CRBA)."""
        B, m = q.shape
        M = np.empty((B, m, m))
        # no batched CRBA in Pinocchio's Python API (module docstring); the loop's attribute
        # look-ups and q[b] indexing hoisted out (~15% of the loop at R = 100, measured)
        crba, model, data = self.pin.crba, self.model, self.data
        for b, qb in enumerate(q):
            M[b] = crba(model, data, qb)
        return M

    def vjp(self, q, v, gM, gC, gG) -> tuple[np.ndarray, np.ndarray]:
        """``(dL/dq, dL/dv) (B, m)`` for output cotangents ``gM (B, m, m), gC, gG (B, m)``."""
        pin, B, m = self.pin, q.shape[0], q.shape[1]
        gq, gv = np.zeros((B, m)), np.zeros((B, m))
        zero, eye = np.zeros(m), np.eye(m)
        for b in range(B):
            dG = pin.computeGeneralizedGravityDerivatives(self.model, self.data, q[b])
            gq[b] = gG[b] @ dG
            dC_dq, dC_dv, _ = pin.computeRNEADerivatives(self.model0, self.data0, q[b], v[b], zero)
            gq[b] += gC[b] @ dC_dq
            gv[b] = gC[b] @ dC_dv
            if np.any(gM[b]):
                for j in range(m):  # d(M e_j)/dq, row i column k = dM_ij / dq_k
                    dMj = pin.computeRNEADerivatives(self.model0, self.data0, q[b], zero, eye[j])[0]
                    gq[b] += gM[b, :, j] @ dMj
        return gq, gv


def _to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float64).numpy()


def _to_torch(arrays, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(a).to(device=like.device, dtype=like.dtype) for a in arrays)


class RigidBodyTerms(torch.autograd.Function):
    """``(M, C, G) = RigidBodyTerms.apply(q, dq, engine)`` for ``q, dq (B, m)`` (float64, any
    device): Pinocchio forward, Pinocchio analytical derivatives backward (first order)."""

    @staticmethod
    def forward(ctx, q, dq, engine):
        qn, vn = _to_numpy(q), _to_numpy(dq)
        ctx.engine, ctx.qn, ctx.vn = engine, qn, vn
        return _to_torch(engine.terms(qn, vn), q)

    @staticmethod
    @once_differentiable
    def backward(ctx, gM, gC, gG):
        gq, gv = ctx.engine.vjp(ctx.qn, ctx.vn, *(_to_numpy(g) for g in (gM, gC, gG)))
        gq, gv = _to_torch((gq, gv), gC)
        return gq, gv, None


class PinocchioArm(URDFArm):
    """A URDF arm (as :class:`URDFArm`: XML, path, shipped asset or ``pybullet_data:`` path)
    whose dynamics terms come from Pinocchio; forward kinematics, potential energy, joint and
    effort limits are URDFArm's (pytorch-kinematics, differentiable to any order).

    >>> arm = PinocchioArm("planar3.urdf", gravity=(0.0, -9.81, 0.0))      # doctest: +SKIP
    >>> M, C, G = arm.dynamics_terms(torch.zeros(5, 3, dtype=torch.float64),
    ...                              torch.ones(5, 3, dtype=torch.float64))  # doctest: +SKIP
    >>> M.shape, C.shape, G.shape                                           # doctest: +SKIP
    (torch.Size([5, 3, 3]), torch.Size([5, 3]), torch.Size([5, 3]))
    """

    backend = "pinocchio"

    def __init__(
        self,
        urdf: str | Path,
        gravity: Sequence[float] = (0.0, 0.0, -9.81),
        tip_link: str | None = None,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        import_pinocchio()  # before any parsing: the missing extra is the first error
        super().__init__(urdf, gravity=gravity, tip_link=tip_link, dtype=dtype, device=device)
        self.engine = _Engine(self.urdf_xml, self.gravity_vector.tolist())
        if sorted(self.engine.names) != sorted(self.joint_names):
            raise ConfigError(
                expected(
                    "urdf",
                    f"the same movable joints in Pinocchio and pytorch-kinematics "
                    f"({self.joint_names})",
                    self.engine.names,
                )
            )
        order = [self.engine.names.index(n) for n in self.joint_names]
        # ours[k] = pinocchio[order[k]]; None when the orders agree (serial arms)
        self._order = None if order == list(range(self.dof)) else torch.tensor(order)

    def dynamics_terms(self, q, dq):
        """``(M (..., m, m), C (..., m), G (..., m))`` at ``q, dq (..., m)`` (module docstring)."""
        check_last_dim("q", q, self.dof)
        check_last_dim("dq", dq, self.dof)
        batch = torch.broadcast_shapes(q.shape[:-1], dq.shape[:-1])
        m = self.dof
        qf = q.expand(*batch, m).reshape(-1, m)
        dqf = dq.expand(*batch, m).reshape(-1, m)
        if self._order is not None:  # ours -> Pinocchio's joint order
            inv = torch.argsort(self._order)
            qf, dqf = qf[:, inv], dqf[:, inv]
        if torch.is_grad_enabled() and (qf.requires_grad or dqf.requires_grad):
            M, C, G = RigidBodyTerms.apply(qf, dqf, self.engine)
        else:  # no graph wanted: skip the autograd.Function's bookkeeping (~20 us per call)
            M, C, G = _to_torch(self.engine.terms(_to_numpy(qf), _to_numpy(dqf)), qf)
        if self._order is not None:
            idx = self._order.to(M.device)
            M, C, G = M[:, idx][:, :, idx], C[:, idx], G[:, idx]
        return M.reshape(*batch, m, m), C.reshape(*batch, m), G.reshape(*batch, m)
