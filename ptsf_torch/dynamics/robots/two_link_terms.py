"""The two-link arm's state derivative and its control-affine terms in closed form, one function
each for the eager arm (``TwoLinkArm.dynamics``, ``TwoLinkArm.f_and_g``), its TorchScript plant
(robots.two_link_plant compiles it) and the exported controller (control.export), so all are the
same operations by construction.

With the lumped constants k = (a1, a2, a3, g1, g2) of ``TwoLinkArm._constants`` (M11 = a1 +
2 a2 cos q2, M12 = a3 + a2 cos q2, M22 = a3, G = [g1 cos q1 + g2 cos(q1 + q2), g2 cos(q1 + q2)]),
v = u - C - G and det = M11 M22 - M12^2:

    x' = [dq, [M22 v1 - M12 v2, M11 v2 - M12 v1] / det (+ d)]

and, for the filter, x' = f(x) + g(x) u with g = M^-1 by the 2 x 2 adjugate and f = -g (C + G).

Shapes: ``x (..., 4)``, ``u (..., 2)``, ``d (..., 2)`` or None -> ``(..., 4)``; ``f (..., 2)``,
``g (..., 2, 2)``.
"""

from __future__ import annotations

import torch

__all__ = ["f_and_g", "state_derivative"]


def state_derivative(
    x: torch.Tensor, u: torch.Tensor, k: list[float], d: torch.Tensor | None
) -> torch.Tensor:
    """x' of eq. 1 for the two-link arm (module docstring); TorchScript-compatible."""
    a1, a2, a3, g1, g2 = k[0], k[1], k[2], k[3], k[4]
    q1, q2, dq1, dq2 = x.unbind(-1)
    u1, u2 = u.unbind(-1)
    c2 = torch.cos(q2)
    m11, m12 = a1 + 2 * a2 * c2, a3 + a2 * c2
    h = a2 * torch.sin(q2)
    gc12 = g2 * torch.cos(q1 + q2)
    v1 = u1 + h * dq2 * (2 * dq1 + dq2) - g1 * torch.cos(q1) - gc12
    v2 = u2 - h * dq1 * dq1 - gc12
    acc = torch.stack([a3 * v1 - m12 * v2, m11 * v2 - m12 * v1], -1) / (
        m11 * a3 - m12 * m12
    ).unsqueeze(-1)
    if d is not None:
        acc = acc + d
    return torch.cat([x[..., 2:], acc], dim=-1)


def f_and_g(x: torch.Tensor, k: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """f ``(..., 2)``, g ``(..., 2, 2)`` of the two-link arm (module docstring): no LAPACK call
    per control step; TorchScript-compatible."""
    a1, a2, a3, g1, g2 = k[0], k[1], k[2], k[3], k[4]
    q1, q2, dq1, dq2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    c2 = torch.cos(q2)
    m12 = a3 + a2 * c2
    m11 = a1 + 2 * a2 * c2
    m22 = torch.full_like(c2, a3)
    h = a2 * torch.sin(q2)
    C0, C1 = -h * dq2 * (2 * dq1 + dq2), h * dq1 * dq1
    c12 = torch.cos(q1 + q2)
    G0, G1 = g1 * torch.cos(q1) + g2 * c12, g2 * c12
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    g = torch.stack([m22, -m12, -m12, m11], -1).mul(inv_det.unsqueeze(-1)).unflatten(-1, (2, 2))
    w0, w1 = C0 + G0, C1 + G1
    f = -torch.stack(
        [g[..., 0, 0] * w0 + g[..., 0, 1] * w1, g[..., 1, 0] * w0 + g[..., 1, 1] * w1], -1
    )
    return f, g
