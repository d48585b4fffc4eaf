"""A path's collision margin G and its smooth maximum over time: what a chance constraint bounds (docs/method.md §7).

At a position p, each disc j and the corridor's wall give a margin, positive exactly where p collides::

    g_j(p) = 1 − |p − c_j|² / r_j²            (> 0 inside disc j; radii with the inflation)
    g_w(p) = min(p_y² / y_max² − 1, 1)         (> 0 outside the corridor; capped so that exp stays finite)

A path's margin is the smooth maximum over the grid times t_0..t_S and the margins, at temperature τ::

    G = τ log( Σ_{k=0..S} Σ_{j, w} exp(g(p_k) / τ) + exp(−1 / τ) )  ≥  max(max_{k,j} g(p_k), −1)

so a path that collides at a grid time (where the collision test looks) has G > 0, and
P(collision) ≤ P(G > 0) ≤ ε whenever CVaR_ε(G) ≤ 0. The floor term keeps G ≥ −1 (finite)
on paths far from every disc.

Σ_k exp(g/τ) is an additive functional of the path, so :func:`margin_system` turns it into the
cost of a system with the same dynamics: its running cost is Σ exp(g/τ), its terminal cost
Δt (Σ exp(g(p_S)/τ) + exp(−1/τ)), and it has no control penalties, so its J is Δt · e^{G/τ}
and every gradient engine differentiates it unchanged (∂G = τ ∂J / J: :func:`margins`).
"""
from __future__ import annotations

import copy
import math

import torch
from torch import Tensor

from .base import System

__all__ = ["FLOOR", "check_temperature", "margin_system", "margins"]

FLOOR = -1.0   # G >= FLOOR: a path that never comes within √2 radii of a disc counts as −1
WALL_CAP = 1.0  # g_w <= 1, as g_j is: the largest term is exp(1/τ)


def check_temperature(system: System, temperature: float, dtype: torch.dtype) -> float:
    """τ, checked: > 0, and small enough a sum that exp(1/τ) per term over every grid time and
    margin stays finite in ``dtype``. Raises ValueError in one line."""
    if system.obstacles is None:
        raise ValueError(f"a collision constraint needs obstacles; system {system.name} has none")
    terms = (system.steps + 1) * (system.obstacles.radii.numel() + 1) + 1
    lowest = 1.0 / (math.log(torch.finfo(dtype).max) - 1.0 - math.log(terms))
    if not (isinstance(temperature, (int, float)) and math.isfinite(temperature) and temperature >= lowest):
        raise ValueError(f"constraint.temperature={temperature!r} must be >= {lowest:.4g} "
                         f"(exp(1/τ) over {terms} terms overflows {str(dtype).removeprefix('torch.')} below it)")
    return float(temperature)


class _Margin:
    """The cost of :func:`margin_system` (mixed in before the system's own class)."""

    margin_temperature: float

    def _margin_terms(self, px: Tensor, py: Tensor, with_grad: bool, fast: bool
                      ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """Σ exp(g/τ) over the discs and the wall, flags of g > 0 somewhere, and ∂/∂p_x, ∂/∂p_y.

        ``fast`` (the buffered sweep and the adjoint, without autograd): in place, and a disc whose
        every term here is below eps² of the floor's exp(−1/τ) (eps: the dtype's) is skipped, from
        the points' bounding box; the wall's terms are never below the floor's, so the sum changes
        by less than its rounding. Otherwise (autograd, the pathwise engine's transforms) out of
        place, over every disc.
        """
        obstacles, tau = self.obstacles, self.margin_temperature
        wall = torch.exp(torch.clamp(py * py * (1.0 / obstacles.y_max ** 2) - 1.0, max=WALL_CAP) * (1.0 / tau))
        inside = wall > 1.0  # outside the corridor: g_w > 0
        grad_x = torch.zeros_like(px) if with_grad else None
        grad_y = None
        if with_grad:   # ∂ exp(g_w/τ) / ∂p_y = exp(g_w/τ) · 2 p_y / (y_max² τ), zero where g_w is capped
            grad_y = torch.where(py.abs() < obstacles.y_max * math.sqrt(1.0 + WALL_CAP),
                                 wall * py * (2.0 / (obstacles.y_max ** 2 * tau)), torch.zeros_like(py))
        total = wall
        for cx, cy, r2 in (self._near_discs(px, py) if fast else obstacles.discs()):
            dx, dy = px - cx, py - cy
            if not fast:
                term = torch.exp((1.0 - (dx * dx + dy * dy) / r2) / tau)
                total, inside = total + term, inside | (term > 1.0)
                if with_grad:
                    grad_x, grad_y = grad_x - term * dx * (2.0 / (r2 * tau)), grad_y - term * dy * (2.0 / (r2 * tau))
                continue
            term = (dx * dx).addcmul_(dy, dy).mul_(-1.0 / (r2 * tau)).add_(1.0 / tau).exp_()   # exp((1 − d²)/τ)
            total.add_(term)
            inside.logical_or_(term > 1.0)
            if with_grad:   # ∂ exp((1 − d²)/τ) / ∂p = exp(..) · (−2 (p − c) / (r² τ))
                grad_x.addcmul_(term, dx, value=-2.0 / (r2 * tau))
                grad_y.addcmul_(term, dy, value=-2.0 / (r2 * tau))
        return total, inside, grad_x, grad_y

    def _near_discs(self, px: Tensor, py: Tensor) -> list[tuple[float, float, float]]:
        """The discs (c_x, c_y, r²) with a term above eps² · exp(−1/τ) at some point (d² < 2 + 2τ ln(1/eps))."""
        discs, box = self.obstacles.discs(), self.obstacles.bounding_box(px, py)
        if box is None:
            return discs
        return self.obstacles.near_box(discs, box, 2.0 - 2.0 * self.margin_temperature * math.log(
            torch.finfo(px.dtype).eps))

    def _margin_and_grad(self, x: Tensor, with_grad: bool, fast: bool) -> tuple[Tensor, Tensor, Tensor | None]:
        position = self.position(x)
        total, inside, gx, gy = self._margin_terms(position[..., 0], position[..., 1], with_grad, fast)
        if not with_grad:
            return total, inside, None
        grad = torch.zeros_like(x)
        i, j = self.position_indices
        grad[..., i] = gx
        grad[..., j] = gy
        return total, inside, grad

    # the plain methods for autograd and the simulators; the fast ones (no autograd: the sweep, the adjoint)
    def running_cost(self, t: float, x: Tensor, u: Tensor, x_ref: Tensor) -> Tensor:
        return self._margin_and_grad(x, False, fast=False)[0]

    def running_cost_terms(self, t, x, u, x_ref, with_grad=False, deviation=None):
        cost, inside, grad = self._margin_and_grad(x, with_grad, fast=not torch.is_grad_enabled())
        return cost, inside, grad, None

    def running_cost_grad(self, t: float, x: Tensor, u: Tensor, x_ref: Tensor):
        return self._margin_and_grad(x, True, fast=not torch.is_grad_enabled())[2], None

    def terminal_cost(self, x: Tensor, x_ref: Tensor) -> Tensor:
        floor = math.exp(FLOOR / self.margin_temperature)
        return (self._margin_and_grad(x, False, fast=False)[0] + floor) * self.dt

    def terminal_cost_grad(self, x: Tensor, x_ref: Tensor) -> Tensor:
        return self._margin_and_grad(x, True, fast=not torch.is_grad_enabled())[2] * self.dt


_CLASSES: dict[type, type] = {}


def margin_system(system: System, temperature: float) -> System:
    """``system`` with the same dynamics, noise and obstacles whose path cost is Δt · e^{G/τ}
    (module docstring): its own drift and fast drift methods, the margin as its only cost."""
    base = type(system)
    if base not in _CLASSES:
        _CLASSES[base] = type(f"{base.__name__}Margin", (_Margin, base), {"__module__": __name__})
    clone = copy.copy(system)
    clone._modules = dict(system._modules)
    clone.__class__ = _CLASSES[base]
    clone.margin_temperature = float(temperature)
    clone.feedforward_weight = clone.gain_weight = 0.0
    return clone


def margins(margin_costs: Tensor, system: System) -> Tensor:
    """G (N,) from the costs Δt · e^{G/τ} of :func:`margin_system`'s paths."""
    return torch.log(margin_costs / system.dt) * system.margin_temperature
