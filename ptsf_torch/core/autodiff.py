"""Autodiff helpers below every layer (core): used by safety.barriers and safety.chain."""

from __future__ import annotations

import torch

__all__ = ["autograd_jvp"]


def autograd_jvp(fn, primals, tangents):
    """(fn(*primals), J tangents) by two reverse-mode passes (J^T w, then d/dw . tangent); works
    for any autograd-differentiable fn and nests (create_graph) for higher orders. Called with
    autograd off (a rollout under no_grad), the outermost call returns detached tensors, so the
    QP downstream does not record a graph."""
    outer_grad = torch.is_grad_enabled()
    with torch.enable_grad():
        inputs = [p if p.requires_grad else p.detach().requires_grad_(True) for p in primals]
        out = fn(*inputs)
        w = torch.zeros_like(out, requires_grad=True)
        grads = torch.autograd.grad(
            out, inputs, grad_outputs=w, create_graph=True, allow_unused=True
        )
        terms = [(g * v).sum() for g, v in zip(grads, tangents) if g is not None]
        (jv,) = torch.autograd.grad(sum(terms), w, create_graph=True)
    if not outer_grad:
        return out.detach(), jv.detach()
    return out, jv
