"""System B of docs/method.md §5: NASA's Astrobee free-flyer in the plane (Setting B, control-affine)."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .base import ControlAffineSystem, stack_components
from .obstacles import Obstacles

DISCS = ((1.5, 0.25, 0.45), (3.0, -0.3, 0.45), (4.5, 0.25, 0.45))


class Astrobee(ControlAffineSystem):
    """x = (p_x, p_y, θ, v_x, v_y, ω), u = (F_x, F_y, τ) in the body frame.

    Cabin air gusts act on (v_x, v_y, ω): σ is additive, (6, 3).
    Mass 9.58 kg and inertia 0.162 kg·m² are NASA's measured values.
    """

    name = "astrobee"
    autonomous = True    # b ignores t
    state_names = ("p_x", "p_y", "θ", "v_x", "v_y", "ω")
    control_names = ("F_x", "F_y", "τ")
    state_dim = 6
    control_dim = 3
    noise_dim = 3
    noise_type = "additive"

    def __init__(
        self,
        *,
        mass: float = 9.58,
        inertia: float = 0.162,
        velocity_noise: float = 1e-3,
        rate_noise: float = 1e-3,
        horizon: float = 60.0,
        steps: int = 200,
        x0: Sequence[float] = (0.0,) * 6,
        goal: Sequence[float] = (6.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        discs: Sequence[Sequence[float]] = DISCS,
        y_max: float = 0.85,
        margin: float = 1.5,
        wall_weight: float = 100.0,
        wall_offset: float = 0.1,
        inflation: float = 0.0,
        obstacle_weight: float = 50.0,
        goal_weight: float = 50.0,
        goal_metric: Sequence[float] = (1.0, 1.0, 1.0, 100.0, 100.0, 10.0),
        tracking_weight: Sequence[float] = (1.0, 1.0, 0.1, 10.0, 10.0, 1.0),
        feedforward_weight: float = 30.0,
        gain_weight: float = 10.0,  # c_λ: the paper starts at 1e-3; see conf/system/astrobee.yaml
        control_limits: Sequence[Sequence[float | None]] | None = None,
    ):
        obstacles = Obstacles(discs, y_max, margin, wall_weight, wall_offset, inflation)
        super().__init__(horizon=horizon, steps=steps, x0=x0, goal=goal, obstacles=obstacles,
                         obstacle_weight=obstacle_weight, goal_weight=goal_weight, goal_metric=goal_metric,
                         tracking_weight=tracking_weight, feedforward_weight=feedforward_weight,
                         gain_weight=gain_weight, control_limits=control_limits)
        if not (mass > 0 and inertia > 0):
            raise ValueError(f"mass={mass} and inertia={inertia} must be > 0")
        if not (velocity_noise >= 0 and rate_noise >= 0):
            raise ValueError(f"velocity_noise={velocity_noise} and rate_noise={rate_noise} must be >= 0")
        self.mass = float(mass)
        self.inertia = float(inertia)
        sigma = torch.zeros(6, 3, dtype=torch.float64)
        sigma[3, 0] = sigma[4, 1] = velocity_noise
        sigma[5, 2] = rate_noise
        self.register_buffer("sigma", sigma)

    def b0(self, t: float, x: Tensor) -> Tensor:
        return torch.cat([x[..., 3:6], torch.zeros_like(x[..., 3:6])], dim=-1)

    def control_fields(self, t: float, x: Tensor) -> Tensor:
        theta = x[..., 2]
        c, s = torch.cos(theta) / self.mass, torch.sin(theta) / self.mass
        fields = x.new_zeros(x.shape[:-1] + (6, 3))
        fields[..., 3, 0], fields[..., 3, 1] = c, -s
        fields[..., 4, 0], fields[..., 4, 1] = s, c
        fields[..., 5, 2] = 1.0 / self.inertia
        return fields

    def diffusion(self, t: float, x: Tensor) -> Tensor:
        return self.sigma

    # ----- fast paths for risk_control.engines.adjoint (same values as drift, analytic derivative) ----
    def drift_columns(self, t: float, x: Tensor, u: Tensor) -> tuple[Tensor, ...]:
        """The 6 components of :meth:`drift` = b0 + Σ u_i b_i, each (N,), without the (N, 6, 3) fields."""
        theta = x[..., 2]
        c, s = torch.cos(theta) / self.mass, torch.sin(theta) / self.mass
        force_x, force_y = u[..., 0], u[..., 1]
        return (x[..., 3], x[..., 4], x[..., 5], c * force_x - s * force_y, s * force_x + c * force_y,
                u[..., 2] * (1.0 / self.inertia))

    def drift_vjp(self, t: float, x: Tensor, u: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        """``(p ∂_x b (N, 6), p ∂_u b (N, 3))`` for row vectors p (N, 6)."""
        theta = x[..., 2]
        c, s = torch.cos(theta) / self.mass, torch.sin(theta) / self.mass
        force_x, force_y = u[..., 0], u[..., 1]
        p_vx, p_vy = p[..., 3], p[..., 4]
        # the body-to-world rotation is the only x-dependence of the control fields
        turn = p_vy * (c * force_x - s * force_y) - p_vx * (s * force_x + c * force_y)
        zero = torch.zeros_like(turn)
        grad_x = stack_components(zero, zero, turn, p[..., 0], p[..., 1], p[..., 2])
        grad_u = stack_components(p_vx * c + p_vy * s, p_vy * c - p_vx * s, p[..., 5] * (1.0 / self.inertia))
        return grad_x, grad_u
