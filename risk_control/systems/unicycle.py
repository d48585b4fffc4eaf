"""System A of docs/method.md §5: unicycle steering at constant speed (Setting A, not control-affine)."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .base import System, stack_components
from .obstacles import Obstacles

DISCS = ((2.5, -0.15, 0.5), (5.5, 0.3, 0.5), (8.0, -0.25, 0.45))


class Unicycle(System):
    """x = (p_x, p_y, θ), u = angular-rate command; b = (V cos θ, V sin θ, ω_max tanh(u/ω_max))."""

    name = "unicycle"
    autonomous = True    # b ignores t
    state_names = ("p_x", "p_y", "θ")
    control_names = ("ω",)
    state_dim = 3
    control_dim = 1
    noise_dim = 3
    noise_type = "additive"

    def __init__(
        self,
        *,
        speed: float = 1.0,
        max_turn_rate: float = 1.5,
        noise_scale: Sequence[float] = (0.01, 0.01, 0.02),
        horizon: float = 10.0,
        steps: int = 200,
        x0: Sequence[float] = (0.0, 0.0, 0.0),
        goal: Sequence[float] = (10.0, 0.0),
        discs: Sequence[Sequence[float]] = DISCS,
        y_max: float = 1.5,
        margin: float = 1.2,
        wall_weight: float = 100.0,
        wall_offset: float = 0.1,
        inflation: float = 0.0,
        obstacle_weight: float = 50.0,
        goal_weight: float = 20.0,
        goal_metric: Sequence[float] = (1.0, 1.0, 0.0),
        tracking_weight: Sequence[float] | float = 1.0,
        feedforward_weight: float = 1.0,
        gain_weight: float = 1.0,
        control_limits: Sequence[Sequence[float | None]] | None = None,
    ):
        obstacles = Obstacles(discs, y_max, margin, wall_weight, wall_offset, inflation)
        super().__init__(horizon=horizon, steps=steps, x0=x0, goal=goal, obstacles=obstacles,
                         obstacle_weight=obstacle_weight, goal_weight=goal_weight, goal_metric=goal_metric,
                         tracking_weight=tracking_weight, feedforward_weight=feedforward_weight,
                         gain_weight=gain_weight, control_limits=control_limits)
        if not max_turn_rate > 0:
            raise ValueError(f"max_turn_rate={max_turn_rate} must be > 0")
        self.speed = float(speed)
        self.max_turn_rate = float(max_turn_rate)
        noise = torch.as_tensor(noise_scale, dtype=torch.float64)
        if noise.shape != (3,) or (noise < 0).any():
            raise ValueError(f"noise_scale={list(noise.flatten().tolist())} must be 3 non-negative numbers")
        self.register_buffer("sigma", torch.diag(noise))

    def drift(self, t: float, x: Tensor, u: Tensor) -> Tensor:
        theta = x[..., 2]
        turn = self.max_turn_rate * torch.tanh(u[..., 0] / self.max_turn_rate)
        return torch.stack([self.speed * torch.cos(theta), self.speed * torch.sin(theta), turn], dim=-1)

    def diffusion(self, t: float, x: Tensor) -> Tensor:
        return self.sigma

    # ----- fast paths for risk_control.engines.adjoint (same values as drift, analytic derivative) ----
    def drift_columns(self, t: float, x: Tensor, u: Tensor) -> tuple[Tensor, ...]:
        """The 3 components of :meth:`drift`, each (N,)."""
        theta = x[..., 2]
        turn = self.max_turn_rate * torch.tanh(u[..., 0] / self.max_turn_rate)
        return self.speed * torch.cos(theta), self.speed * torch.sin(theta), turn

    def drift_vjp(self, t: float, x: Tensor, u: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        """``(p ∂_x b (N, 3), p ∂_u b (N, 1))`` for row vectors p (N, 3)."""
        theta = x[..., 2]
        heading = self.speed * (p[..., 1] * torch.cos(theta) - p[..., 0] * torch.sin(theta))
        zero = torch.zeros_like(heading)
        # d/du ω_max tanh(u/ω_max) = 1 − tanh²(u/ω_max)
        slope = 1.0 - torch.tanh(u[..., 0] / self.max_turn_rate).square()
        return stack_components(zero, zero, heading), (p[..., 2] * slope)[..., None]
