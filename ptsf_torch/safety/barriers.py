"""Barrier functions h(x_1): R^m -> R^{d_h} (paper eq. 9, Remark 1: d_h >= 1 constraints).

A barrier only defines h (and optionally an analytic Jacobian and curvature, e.g.
TaskSpaceBarrier from the robot's closed-form ``frame_kinematics``); the chain h_1 .. h_{n+1} is
derived in safety.chain (``Barrier.terms`` for its n = 2 fast path). Shapes: ``x1 (..., m)`` -> ``h (..., d_h)``; Jacobian
``(..., d_h, m)``.

The paper's safe set (section IV): the whole arm in the first quadrant, in joint space

    h^(1) = q1,  h^(2) = -q1 + pi/2,  h^(3) = q1 + q2,  h^(4) = -q1 - q2 + pi/2.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch
from torch.func import jacfwd, vmap

from ptsf_torch.core.autodiff import autograd_jvp
from ptsf_torch.core.exceptions import ConfigError, ShapeError, expected
from ptsf_torch.core.settings import DEFAULT_DTYPE

__all__ = [
    "Barrier",
    "LinearBarrier",
    "JointBoxBarrier",
    "TaskSpaceBarrier",
    "StackedBarrier",
    "joint_limit_barrier",
    "paper_joint_barrier",
]


class Barrier(ABC):
    """Base class: ``__call__(x1) -> h (..., d_h)``; ``jacobian`` defaults to autograd.

    ``functorch = True`` declares h composable with ``torch.func`` transforms (pure out-of-place
    torch ops); the chain then uses fast forward-mode AD. Barriers built on code that is not
    (pytorch-kinematics forward kinematics writes in place) set it to False and the chain falls
    back to reverse-mode double-backward products, which work with any autograd code.
    """

    #: names of the d_h constraints (for metrics and plots)
    names: list[str]
    functorch: bool = True

    def __init__(self, input_dim: int, names: Sequence[str], robot=None) -> None:
        self.input_dim = int(input_dim)
        self.names = list(names)
        if robot is not None and getattr(robot, "block_dim", self.input_dim) != self.input_dim:
            raise ConfigError(
                expected(
                    "barrier",
                    f"a barrier on {robot.block_dim} joint coordinates (the robot's dof)",
                    f"a barrier on {self.input_dim}",
                )
            )

    @property
    def dim(self) -> int:
        return len(self.names)

    def __init_subclass__(cls, **kwargs) -> None:
        """Every subclass's ``__call__``, ``jacobian``, ``curvature``, ``terms`` and ``rate``
        check their input's last dimension first: a full state ``x (..., m*n)`` passed for the
        positions ``x_1 (..., m)`` is a ShapeError naming the fix, not a bare broadcasting
        RuntimeError (or a silently wrong shape) from deep inside h."""
        super().__init_subclass__(**kwargs)
        for name in ("__call__", "jacobian", "curvature", "terms", "rate"):
            method = cls.__dict__.get(name)
            if method is not None and not getattr(method, "_checks_input", False):
                setattr(cls, name, _checking_input(method))

    def check_positions(self, x1: torch.Tensor) -> None:
        """``x1`` must be positions ``(..., m)`` (ShapeError naming the fix otherwise)."""
        if x1.shape[-1:] != (self.input_dim,):
            raise ShapeError(
                expected(
                    "x1",
                    f"positions of shape (..., {self.input_dim}); for a full state x pass "
                    f"x[..., :{self.input_dim}]",
                    tuple(x1.shape),
                )
            )

    @abstractmethod
    def __call__(self, x1: torch.Tensor) -> torch.Tensor:
        """h(x_1) ``(..., d_h)``."""

    #: :meth:`rate` is a closed form equal to forward-mode differentiation of ``__call__`` bit
    #: for bit: the chain's order-2 window start then needs no torch.func.jvp (whose first use
    #: imports torch._dynamo, ~1.3 s measured)
    closed_form_rate: bool = False

    def rate(self, x1: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(h, dh/dt = (dh/dx_1) v) ``(..., d_h)`` each along x_1' = ``v (..., m)``: forward mode
        (torch.func.jvp) for a ``functorch`` barrier, nested reverse mode otherwise; subclasses
        with ``closed_form_rate`` override it."""
        if self.functorch:
            return torch.func.jvp(self.__call__, (x1,), (v,))
        return autograd_jvp(self.__call__, (x1,), (v,))

    def jacobian(self, x1: torch.Tensor) -> torch.Tensor:
        """dh/dx_1 ``(..., d_h, m)`` (autograd default; override when analytic)."""
        self.check_positions(x1)
        flat = x1.reshape(-1, self.input_dim)
        if self.functorch:
            J = vmap(jacfwd(self.__call__))(flat)
        else:
            with torch.enable_grad():
                xg = flat if flat.requires_grad else flat.detach().requires_grad_(True)
                h = self(xg)
                create = torch.is_grad_enabled() and x1.requires_grad
                rows = [
                    torch.autograd.grad(h[:, k].sum(), xg, retain_graph=True, create_graph=True)[0]
                    for k in range(self.dim)
                ]
                J = torch.stack(rows, dim=1)
                if not create and not x1.requires_grad:
                    J = J.detach()
        return J.reshape(*x1.shape[:-1], self.dim, self.input_dim)

    def curvature(self, x1: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """v^T (d^2 h / dx_1^2) v per output ``(..., d_h)`` for ``x1, v (..., m)`` (the second
        directional derivative; autograd default)."""
        self.check_positions(x1)

        def jv(q):
            return (self.jacobian(q) @ v.unsqueeze(-1)).squeeze(-1)

        if self.functorch:
            return torch.func.jvp(jv, (x1,), (v,))[1]

        # Reverse mode: nest two directional derivatives of h itself (d/ds of J(x1 + s v) v)
        # instead of differentiating the row-by-row Jacobian; same value, ~3x faster for the
        # 6-row task-space barrier of planar3 (one graph for all rows).
        def dir1(q):
            return autograd_jvp(self.__call__, (q,), (v,))[1]

        return autograd_jvp(dir1, (x1,), (v,))[1]

    def terms(
        self, x1: torch.Tensor, v: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(h (..., d_h), dh/dx_1 (..., d_h, m), v^T (d^2 h) v (..., d_h))`` at ``x1, v (...,
        m)``: what the chain's n = 2 fast path needs, in one call (a barrier sharing work
        between the three, e.g. one forward-kinematics pass, overrides it; the values must be
        those of ``__call__``, :meth:`jacobian` and :meth:`curvature`)."""
        return self(x1), self.jacobian(x1), self.curvature(x1, v)


def _checking_input(method):
    """``method(self, x1, ...)`` preceded by ``self.check_positions(x1)``."""

    def checked(self, x1, *args, **kw):
        self.check_positions(x1)
        return method(self, x1, *args, **kw)

    checked._checks_input = True
    checked.__doc__, checked.__name__ = method.__doc__, method.__name__
    return checked


class LinearBarrier(Barrier):
    """h(x_1) = N x_1 + o with ``normals N (d_h, m)`` and ``offsets o (d_h,)``."""

    def __init__(
        self,
        normals: Sequence[Sequence[float]],
        offsets: Sequence[float],
        names: Sequence[str] | None = None,
        robot=None,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device: str | torch.device = "cpu",
    ) -> None:
        N = torch.as_tensor(normals, dtype=dtype, device=device)
        o = torch.as_tensor(offsets, dtype=dtype, device=device)
        if N.ndim != 2 or o.shape != (N.shape[0],):
            raise ShapeError(
                expected(
                    "normals/offsets",
                    "(d_h, m) and (d_h,)",
                    (tuple(N.shape), tuple(o.shape)),
                )
            )
        names = names or [f"h{i + 1}" for i in range(N.shape[0])]
        if len(names) != N.shape[0]:
            raise ShapeError(expected("names", f"{N.shape[0]} names", list(names)))
        super().__init__(N.shape[1], names, robot)
        self.normals, self.offsets = N, o

    def __call__(self, x1):
        return x1 @ self.normals.to(x1).T + self.offsets.to(x1)

    closed_form_rate = True

    def rate(self, x1, v):
        """(N x_1 + o, v N^T): what forward-mode differentiation of ``__call__`` gives, bit for
        bit (tested)."""
        return self(x1), v @ self.normals.to(v).T

    def jacobian(self, x1):
        return self.normals.to(x1).expand(*x1.shape[:-1], *self.normals.shape)

    def curvature(self, x1, v):
        return torch.zeros(*x1.shape[:-1], self.dim, dtype=x1.dtype, device=x1.device)


def paper_joint_barrier(robot=None, dtype=DEFAULT_DTYPE, device="cpu") -> LinearBarrier:
    """The paper's four joint-space half-planes (arm in the first quadrant)."""
    half_pi = math.pi / 2
    return LinearBarrier(
        [[1.0, 0.0], [-1.0, 0.0], [1.0, 1.0], [-1.0, -1.0]],
        [0.0, half_pi, 0.0, half_pi],
        ["q1>=0", "q1<=pi/2", "q1+q2>=0", "q1+q2<=pi/2"],
        robot=robot,
        dtype=dtype,
        device=device,
    )


class JointBoxBarrier(LinearBarrier):
    """Joint limits lower <= q <= upper as 2m half-spaces [q - lower, upper - q]."""

    def __init__(
        self,
        lower: Sequence[float],
        upper: Sequence[float],
        robot=None,
        dtype=DEFAULT_DTYPE,
        device="cpu",
    ):
        lo = torch.as_tensor(lower, dtype=dtype)
        hi = torch.as_tensor(upper, dtype=dtype)
        if lo.shape != hi.shape or lo.ndim != 1 or not (hi > lo).all():
            raise ShapeError(
                expected("lower/upper", "equal-length lists with lower < upper", (lower, upper))
            )
        m = lo.shape[0]
        eye = torch.eye(m, dtype=dtype)
        names = [f"q{i + 1}>={float(lo[i]):.3g}" for i in range(m)] + [
            f"q{i + 1}<={float(hi[i]):.3g}" for i in range(m)
        ]
        super().__init__(torch.cat([eye, -eye]), torch.cat([-lo, hi]), names, robot, dtype, device)


class TaskSpaceBarrier(Barrier):
    """Half-planes on forward-kinematics points: for every chosen frame point p_k(q) and plane
    (n_l, o_l): h = n_l . p_k(q) + o_l >= 0; optionally circular obstacles (c, r):
    h = ||p_k(q) - c||^2 - r^2 >= 0. The robot provides ``frame_positions(q) (..., K, 3)``.

    Default: the paper's safe set in task space, elbow and tip inside the first quadrant.
    """

    def __init__(
        self,
        robot,
        points: Sequence[int] = (1, 2),
        planes: Sequence[Sequence[float]] = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0)),
        circles: Sequence[Sequence[float]] = (),
        dtype=DEFAULT_DTYPE,
        device="cpu",
    ) -> None:
        if robot is None:
            raise ConfigError(expected("robot", "a robot with frame_positions", None))
        self.robot = robot
        self.points = [int(p) for p in points]
        self.planes = torch.as_tensor(planes, dtype=dtype, device=device).reshape(-1, 4)
        self.circles = torch.as_tensor(circles, dtype=dtype, device=device).reshape(-1, 4)
        names = [f"p{p}:plane{l}" for p in self.points for l in range(self.planes.shape[0])]
        names += [f"p{p}:circle{c}" for p in self.points for c in range(self.circles.shape[0])]
        if not names:
            raise ConfigError(
                expected("planes/circles", "at least one constraint", (planes, circles))
            )
        super().__init__(robot.block_dim, names, robot)
        self.functorch = bool(getattr(robot, "functorch", True))

    @property
    def analytic(self) -> bool:
        """The robot gives closed-form point kinematics (``frame_kinematics``, e.g. URDFArm):
        :meth:`jacobian` and :meth:`curvature` then use it instead of autograd through h."""
        return callable(getattr(self.robot, "frame_kinematics", None))

    def jacobian(self, x1):
        """dh/dx_1 ``(..., d_h, m)``: n_l^T J_k (planes), 2 (p_k - c)^T J_k (circles), with the
        point Jacobians J_k (..., 3, m) of ``robot.frame_kinematics``; autograd otherwise."""
        if not self.analytic:
            return super().jacobian(x1)
        pts, Jp, _ = self._kinematics(x1, torch.zeros_like(x1))
        return self._jacobian_from(x1, pts, Jp)

    def curvature(self, x1, v):
        """v^T (d^2 h) v ``(..., d_h)`` with a_k = (dJ_k/dt) v at dq = v (frame_kinematics):
        n_l . a_k (planes), 2 |J_k v|^2 + 2 (p_k - c) . a_k (circles); autograd otherwise."""
        if not self.analytic:
            return super().curvature(x1, v)
        return self._curvature_from(x1, v, *self._kinematics(x1, v))

    def terms(self, x1, v):
        """h, Jacobian and curvature from one ``frame_kinematics`` pass (the same values as the
        three separate calls, bit for bit)."""
        if not self.analytic:
            return super().terms(x1, v)
        pts, Jp, acc = self._kinematics(x1, v)
        return (
            self._value_from(x1, pts),
            self._jacobian_from(x1, pts, Jp),
            self._curvature_from(x1, v, pts, Jp, acc),
        )

    def _kinematics(self, x1, v):
        """The chosen points' ``p (..., P, 3)``, ``J (..., P, 3, m)``, ``a (..., P, 3)``."""
        pts, Jp, acc = self.robot.frame_kinematics(x1, v)
        return pts[..., self.points, :], Jp[..., self.points, :, :], acc[..., self.points, :]

    def _jacobian_from(self, x1, pts, Jp):
        out = []
        if self.planes.shape[0]:
            n = self.planes[:, :3].to(x1)  # (L, 3)
            out.append((n @ Jp).flatten(-3, -2))  # (..., P*L, m) point-major
        if self.circles.shape[0]:
            c = self.circles[:, :3].to(x1)
            diff = pts.unsqueeze(-2) - c  # (..., P, C, 3)
            out.append((2 * diff.unsqueeze(-2) @ Jp.unsqueeze(-3)).squeeze(-2).flatten(-3, -2))
        return torch.cat(out, dim=-2)

    def _curvature_from(self, x1, v, pts, Jp, acc):
        out = []
        if self.planes.shape[0]:
            out.append((acc @ self.planes[:, :3].to(x1).T).flatten(-2))  # (..., P*L)
        if self.circles.shape[0]:
            c = self.circles[:, :3].to(x1)
            vel = (Jp @ v.unsqueeze(-2).unsqueeze(-1)).squeeze(-1)  # J_k v (..., P, 3)
            d2 = 2 * vel.pow(2).sum(-1, keepdim=True) + 2 * (
                (pts.unsqueeze(-2) - c) * acc.unsqueeze(-2)
            ).sum(-1)  # (..., P, C)
            out.append(d2.flatten(-2))
        return torch.cat(out, dim=-1)

    def __call__(self, x1):
        return self._value_from(x1, self.robot.frame_positions(x1)[..., self.points, :])

    def _value_from(self, x1, pts):
        """h from the chosen points ``pts (..., P, 3)``."""
        out = []
        if self.planes.shape[0]:
            n, o = self.planes[:, :3].to(x1), self.planes[:, 3].to(x1)
            out.append((pts @ n.T + o).flatten(-2))  # point-major
        if self.circles.shape[0]:
            c, r = self.circles[:, :3].to(x1), self.circles[:, 3].to(x1)
            d2 = (pts.unsqueeze(-2) - c).pow(2).sum(-1) - r**2  # (..., P, C)
            out.append(d2.flatten(-2))
        return torch.cat(out, dim=-1)


def joint_limit_barrier(
    robot, margin: float = 0.0, dtype=DEFAULT_DTYPE, device="cpu"
) -> JointBoxBarrier:
    """The robot's own joint limits (``robot.joint_limits``, e.g. a URDF's ``<limit>``) shrunk by
    ``margin`` on each side: lower + margin <= q <= upper - margin."""
    limits = getattr(robot, "joint_limits", None)
    if limits is None:
        raise ConfigError(expected("robot", "a robot with joint_limits (a URDFArm)", robot))
    lower, upper = (torch.as_tensor(v, dtype=dtype) for v in limits)
    return JointBoxBarrier(
        (lower + margin).tolist(), (upper - margin).tolist(), robot, dtype=dtype, device=device
    )


class StackedBarrier(Barrier):
    """Several barriers on the same coordinates as one: h = [h_a(x_1), h_b(x_1), ...].

    ``parts``: Barrier instances, or callables ``part(robot=..., dtype=..., device=...)`` that
    build one (Hydra ``_partial_: true`` nodes, so that parts needing the robot get it).
    """

    def __init__(self, parts: Sequence, robot=None, dtype=DEFAULT_DTYPE, device="cpu") -> None:
        built = []
        for i, part in enumerate(parts):
            if not isinstance(part, Barrier):
                if not callable(part):
                    raise ConfigError(expected(f"parts[{i}]", "a barrier", part))
                part = part(robot=robot, dtype=dtype, device=device)
            built.append(part)
        if not built or len({b.input_dim for b in built}) != 1:
            raise ConfigError(
                expected(
                    "parts",
                    "barriers on the same coordinates",
                    [b.input_dim for b in built],
                )
            )
        super().__init__(built[0].input_dim, [n for b in built for n in b.names], robot)
        self.parts = built
        self.functorch = all(b.functorch for b in built)

    def __call__(self, x1):
        return torch.cat([b(x1) for b in self.parts], dim=-1)

    def jacobian(self, x1):
        return torch.cat([b.jacobian(x1) for b in self.parts], dim=-2)

    def curvature(self, x1, v):
        return torch.cat([b.curvature(x1, v) for b in self.parts], dim=-1)

    def terms(self, x1, v):
        h, J, curv = zip(*(b.terms(x1, v) for b in self.parts))
        return torch.cat(h, dim=-1), torch.cat(J, dim=-2), torch.cat(curv, dim=-1)
