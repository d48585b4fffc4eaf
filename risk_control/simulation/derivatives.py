"""The derivatives a second-order solve needs, from a system's own torch functions: ∂b/∂(x, u),
∇²(p · b) and the Hessians of scalar costs, by autograd on replicated copies of each point's
inputs (one copy per derivative row), so one backward pass gives a whole Jacobian or Hessian.
Used by the stagewise Newton solve (:mod:`.newton`) and the linearised start (:mod:`.linearised`).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..systems.base import System
from .sweep import fast_method

__all__ = ["derivative_rows", "drift_fn", "drift_jacobian", "dynamics_hessian", "psd_part", "second_derivatives"]


def derivative_rows(z: Tensor, copies: int) -> Tensor:
    """A leaf (..., copies, len) holding ``copies`` copies of z (..., len): one per derivative row."""
    return z.detach().unsqueeze(-2).expand(*z.shape[:-1], copies, z.shape[-1]).clone().requires_grad_(True)


def second_derivatives(total: Tensor, leaves: list[Tensor], second: bool = True):
    """The gradients G of ``total`` w.r.t. each leaf (..., R, q) and, when ``second``, the
    gradients of Σ_r G[..., r, r] (row r of each Hessian); zeros where a leaf is unused."""
    if not total.requires_grad:   # a constant (e.g. no obstacles)
        return [torch.zeros_like(z) for z in leaves], [torch.zeros_like(z) for z in leaves] if second else None
    grads = torch.autograd.grad(total, leaves, create_graph=second, allow_unused=True)
    grads = [torch.zeros_like(z) if g is None else g for g, z in zip(grads, leaves)]
    if not second:
        return grads, None
    picked = sum(g.diagonal(dim1=-2, dim2=-1).sum() for g in grads)
    seconds = (torch.autograd.grad(picked, leaves, allow_unused=True) if picked.requires_grad
               else [None] * len(leaves))          # every second derivative is zero (a linear function)
    return [g.detach() for g in grads], [torch.zeros_like(z) if h is None else h for h, z in zip(seconds, leaves)]


def drift_fn(system: System) -> Callable[[float, Tensor, Tensor], Tensor]:
    """b(t, x, u) (N, n): the system's ``drift_columns`` fast path where it is valid, else drift."""
    columns = fast_method(system, "drift_columns")
    return system.drift if columns is None else lambda t, x, u: torch.stack(columns(t, x, u), dim=-1)


def _per_point(system: System, x: Tensor, v: Tensor, copies: int, scalar: Callable[[Tensor, slice | int], Tensor],
               second: bool) -> tuple[Tensor, Tensor | None]:
    """:func:`second_derivatives` of ``scalar`` over ``copies`` copies of each z_k = (x_k, v_k)
    (B, S, q): (B, S, copies, q) each. ``scalar(b, k)`` gets the drift b (B, S, copies, n) at all
    times (k a slice) for an autonomous system (``system.autonomous``: b ignores t), else
    b (B, copies, n) at step k, one call per step at its own t_k."""
    drift, n, m = drift_fn(system), x.shape[-1], v.shape[-1]
    with torch.enable_grad():
        if getattr(system, "autonomous", False):
            z = [derivative_rows(torch.cat([x, v], dim=-1), copies)]                          # (B, S, R, q)
            total = scalar(drift(0.0, z[0][..., :n].reshape(-1, n), z[0][..., n:].reshape(-1, m)).reshape(
                z[0].shape[:-1] + (n,)), slice(None))
        else:
            z = [derivative_rows(torch.cat([x[:, k], v[:, k]], dim=-1), copies)             # (B, R, q)
                 for k in range(x.shape[1])]
            total = sum(scalar(drift(k * system.dt, zk[..., :n].reshape(-1, n), zk[..., n:].reshape(-1, m)).reshape(
                zk.shape[:-1] + (n,)), k) for k, zk in enumerate(z))
        grads, seconds = second_derivatives(total, z, second)
    join = (lambda t: t[0]) if len(z) == 1 else (lambda t: torch.stack(t, dim=1))  # noqa: E731
    return join(grads).detach(), None if seconds is None else join(seconds)


def drift_jacobian(system: System, x: Tensor, v: Tensor) -> Tensor:
    """∂b/∂(x, u) (B, S, n, q) at x_k (B, S, n), v_k (B, S, m): copy i picks output b_i."""
    eye = torch.eye(x.shape[-1], dtype=v.dtype, device=v.device)
    return _per_point(system, x, v, x.shape[-1], lambda b, k: (b * eye).sum(), second=False)[0]


def dynamics_hessian(system: System, x: Tensor, v: Tensor, p_next: Tensor) -> Tensor:
    """∇²_z (p_{k+1} · b(t_k, z)) (B, S, q, q) at z_k = (x_k, v_k), for costates p_{k+1} (B, S, n)."""
    scalar = lambda b, k: (b * p_next[:, k].unsqueeze(-2)).sum()  # noqa: E731
    return _per_point(system, x, v, x.shape[-1] + v.shape[-1], scalar, second=True)[1]


def psd_part(blocks: np.ndarray) -> np.ndarray:
    """The nearest positive semidefinite matrices (negative eigenvalues set to 0) of (..., q, q)."""
    values, vectors = np.linalg.eigh(blocks)
    return (vectors * np.maximum(values, 0.0)[..., None, :]) @ np.swapaxes(vectors, -1, -2)
