"""The deterministic reference problem (σ = 0, λ = 0) that gives v_ref and x_ref (docs/method.md §5).

    min_v  c_v ∫|v|² dt + w_obs ∫ P(p) dt + w_goal |x(T) − x_goal|²_G

The problem is non-convex: plain descent from v = 0 can stall behind an obstacle.
We use continuation on the obstacle weight (obstacles off first, then raised),
each stage solved by L-BFGS from the previous one.

Each L-BFGS evaluation takes its gradient from the discrete adjoint of the Euler
scheme x_{k+1} = x_k + b(x_k, v_k) Δt (:func:`reference_cost_and_grad`), not from
autograd through the 200-step loop: the loop's per-step tape of tiny tensors
costs more than the arithmetic. The linearisations A_k = ∂_x b, B_k = ∂_u b come
from autograd on one batched call over all steps (per step for a system that is
not ``autonomous``), and the backward recursion is one matrix-vector product per step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from .systems.base import System


@dataclass
class Reference:
    """feedforward: v_ref (S, m); states: x_ref (S+1, n); figures of the solution's quality."""

    feedforward: Tensor
    states: Tensor
    cost: float
    miss_distance: float      # |p(T) − p_goal| (the whole state without obstacles)
    min_clearance: float      # min over time and discs of distance / radius (> 1: no contact)
    min_wall_gap: float       # min over time of y_max − |p_y| (> 0: inside the corridor)
    collision_free: bool

    def summary(self) -> str:
        return (f"reference: cost {self.cost:.4g}, terminal miss {self.miss_distance:.3g} m, "
                f"min clearance {self.min_clearance:.3f} r, min wall gap {self.min_wall_gap:.3f} m, "
                f"{'collision-free' if self.collision_free else 'COLLIDES'}")


def deterministic_states(system: System, feedforward: Tensor) -> Tensor:
    """States (S+1, n) of the noiseless system under the open-loop control v (S, m)."""
    x = system.x0[None]
    states = [x]
    controls = feedforward[:, None].unbind(0)  # (1, m) views: no indexing op per step
    for k in range(system.steps):
        x = x + system.drift(k * system.dt, x, controls[k]) * system.dt
        states.append(x)
    return torch.cat(states)


def reference_cost(system: System, feedforward: Tensor, obstacle_scale: float = 1.0) -> tuple[Tensor, Tensor]:
    """(cost, states) of the reference problem, with the obstacle term scaled by ``obstacle_scale``."""
    states = deterministic_states(system, feedforward)
    dt = system.dt
    running = system.reference_running_cost(states[:-1]).sum() * dt
    cost = (system.feedforward_weight * dt * feedforward.square().sum()
            + obstacle_scale * running + system.reference_terminal_cost(states[-1]))
    return cost, states


def _linearisation(system: System, states: Tensor, feedforward: Tensor) -> tuple[Tensor, Tensor]:
    """A_k = ∂_x b (S, n, n) and B_k = ∂_u b (S, n, m) at (x_k, v_k), k < S, by autograd."""
    x = states[:-1].detach().requires_grad_(True)
    u = feedforward.detach().requires_grad_(True)
    n, steps = system.state_dim, system.steps
    with torch.enable_grad():
        if system.autonomous:  # each row depends on its own step only: one call for all steps
            drift = system.drift(0.0, x, u)
        else:
            drift = torch.cat([system.drift(k * system.dt, x[k:k + 1], u[k:k + 1]) for k in range(steps)])
        rows_x, rows_u = [], []
        for i in range(n):
            grad_x, grad_u = torch.autograd.grad(drift[:, i].sum(), (x, u), retain_graph=i < n - 1,
                                                 allow_unused=True)
            rows_x.append(torch.zeros_like(x) if grad_x is None else grad_x)
            rows_u.append(torch.zeros_like(u) if grad_u is None else grad_u)
    return torch.stack(rows_x, 1), torch.stack(rows_u, 1)


def reference_cost_and_grad(system: System, feedforward: Tensor, obstacle_scale: float = 1.0
                            ) -> tuple[Tensor, Tensor, Tensor]:
    """(cost, ∂cost/∂v (S, m), states) of :func:`reference_cost`, by the discrete adjoint::

        p_S = ∂_x g(x_S),   p_k = ∂_x c_k + (I + Δt A_k)ᵀ p_{k+1},   ∂/∂v_k = 2 c_v Δt v_k + Δt B_kᵀ p_{k+1}

    with c_k the running term of step k. Equal to autograd through :func:`reference_cost`
    to rounding (tests/test_reference.py).
    """
    v = feedforward.detach()
    dt = system.dt
    with torch.no_grad():
        states = deterministic_states(system, v)
    A, B = _linearisation(system, states, v)
    with torch.enable_grad():
        x = states.detach().requires_grad_(True)
        running = system.reference_running_cost(x[:-1]).sum() * dt
        terminal = system.reference_terminal_cost(x[-1])
        state_cost = obstacle_scale * running + terminal
        # a system whose reference costs ignore the state (no obstacles, no goal weight) has none
        state_grad = torch.autograd.grad(state_cost, x)[0] if state_cost.requires_grad else torch.zeros_like(x)
    with torch.no_grad():  # the sum in reference_cost's order, so that the two agree bit for bit
        cost = system.feedforward_weight * dt * v.square().sum() + obstacle_scale * running + terminal
        step = (torch.eye(system.state_dim, dtype=v.dtype, device=v.device) + dt * A).transpose(1, 2).contiguous()
        adjoint = torch.empty_like(states)
        adjoint[-1] = state_grad[-1]
        rows, steps, grads = adjoint.unbind(0), step.unbind(0), state_grad.unbind(0)
        for k in range(system.steps - 1, -1, -1):
            torch.addmv(grads[k], steps[k], rows[k + 1], out=rows[k])
        grad = (2.0 * system.feedforward_weight * dt) * v + dt * torch.einsum("kim,ki->km", B, adjoint[1:])
    return cost, grad, states


def solve_reference(system: System, *, continuation: Sequence[float] = (0.0, 0.1, 1.0),
                    iterations: int = 100, initial_feedforward: Tensor | None = None,
                    tolerance: float = 1e-10) -> Reference:
    """Solve the reference problem in the system's dtype; returns v_ref, x_ref and its quality.

    Each continuation stage runs L-BFGS for at most ``iterations`` iterations, with the
    gradient of :func:`reference_cost_and_grad`.
    """
    if not continuation or continuation[-1] != 1.0:
        raise ValueError(f"continuation={list(continuation)} must end at 1.0 (the real obstacle weight)")
    v = (torch.zeros(system.steps, system.control_dim, dtype=system.dtype, device=system.device)
         if initial_feedforward is None else initial_feedforward.detach().clone().to(system.x0))
    v.requires_grad_(True)
    for scale in continuation:
        opt = torch.optim.LBFGS([v], lr=1.0, max_iter=iterations, tolerance_grad=tolerance,
                                tolerance_change=tolerance * 1e-2, history_size=50, line_search_fn="strong_wolfe")

        def closure(scale=scale):
            cost, v.grad, _ = reference_cost_and_grad(system, v, scale)
            return cost

        opt.step(closure)
    v = v.detach()
    with torch.no_grad():
        cost, states = reference_cost(system, v)
        if system.obstacles is None:
            miss = float((states[-1] - system.goal).norm())
            clearance = wall = math.inf
        else:
            pos = system.position(states)
            miss = float((pos[-1] - system.goal[list(system.position_indices)]).norm())
            clearance = float(system.obstacles.clearance(pos).min())
            wall = float(system.obstacles.wall_gap(pos).min())
        free = not bool(system.collides(states).any())
    if not math.isfinite(float(cost)):
        raise RuntimeError(f"reference solve diverged: cost {float(cost)}")
    return Reference(v, states, float(cost), miss, clearance, wall, free)
