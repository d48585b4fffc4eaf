"""The deterministic reference problem (σ = 0, λ = 0) that gives v_ref and x_ref (docs/method.md §5).

    min_v  c_v ∫|v|² dt + w_obs ∫ P(p) dt + w_goal |x(T) − x_goal|²_G

The problem is non-convex: plain descent from v = 0 can stall behind an obstacle.
We use continuation on the obstacle weight (obstacles off first, then raised),
each stage solved by L-BFGS from the previous one.
"""
from __future__ import annotations

import math
import dataclasses
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from ..systems.base import System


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

    def record(self) -> dict:
        """The solve as checkpoints and the cache store it: v_ref, x_ref (float64, CPU) and the
        figures, under the field names (:data:`RECORD_KEYS`)."""
        return {"feedforward": self.feedforward.detach().cpu().double(), "states": self.states.detach().cpu().double(),
                "cost": float(self.cost), "miss_distance": float(self.miss_distance),
                "min_clearance": float(self.min_clearance), "min_wall_gap": float(self.min_wall_gap),
                "collision_free": bool(self.collision_free)}

    def summary(self) -> str:
        return (f"reference: cost {self.cost:.4g}, terminal miss {self.miss_distance:.3g} m, "
                f"min clearance {self.min_clearance:.3f} r, min wall gap {self.min_wall_gap:.3f} m, "
                f"{'collision-free' if self.collision_free else 'COLLIDES'}")


RECORD_KEYS = tuple(f.name for f in dataclasses.fields(Reference))  # the keys of Reference.record()


def deterministic_states(system: System, feedforward: Tensor) -> Tensor:
    """States (S+1, n) of the noiseless system under the open-loop control v (S, m)."""
    x = system.x0
    states = [x]
    for k in range(system.steps):
        x = x + system.drift(k * system.dt, x[None], feedforward[k][None])[0] * system.dt
        states.append(x)
    return torch.stack(states)


def reference_cost(system: System, feedforward: Tensor, obstacle_scale: float = 1.0) -> tuple[Tensor, Tensor]:
    """(cost, states) of the reference problem, with the obstacle term scaled by ``obstacle_scale``."""
    states = deterministic_states(system, feedforward)
    dt = system.dt
    running = system.reference_running_cost(states[:-1]).sum() * dt
    cost = (system.feedforward_weight * dt * feedforward.square().sum()
            + obstacle_scale * running + system.reference_terminal_cost(states[-1]))
    return cost, states


def solve_reference(system: System, *, continuation: Sequence[float] = (0.0, 0.1, 1.0),
                    iterations: int = 100, initial_feedforward: Tensor | None = None,
                    tolerance: float = 1e-10) -> Reference:
    """Solve the reference problem in the system's dtype; returns v_ref, x_ref and its quality."""
    if not continuation or continuation[-1] != 1.0:
        raise ValueError(f"continuation={list(continuation)} must end at 1.0 (the real obstacle weight)")
    v = (torch.zeros(system.steps, system.control_dim, dtype=system.dtype, device=system.device)
         if initial_feedforward is None else initial_feedforward.detach().clone().to(system.x0))
    v.requires_grad_(True)
    for scale in continuation:
        opt = torch.optim.LBFGS([v], lr=1.0, max_iter=iterations, tolerance_grad=tolerance,
                                tolerance_change=tolerance * 1e-2, history_size=50, line_search_fn="strong_wolfe")

        def closure(scale=scale):
            opt.zero_grad()
            cost, _ = reference_cost(system, v, scale)
            cost.backward()
            return cost

        opt.step(closure)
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
    return Reference(v.detach(), states, float(cost), miss, clearance, wall, free)
