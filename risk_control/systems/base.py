"""Base classes for controlled SDEs: Setting A (general drift) and Setting B (control-affine).

A system is an ``nn.Module``: its constants are buffers, so ``system.to(dtype, device)``
moves it. It declares its structure as class attributes, as torchsde does:
``noise_type`` is one of

- ``"additive"``: σ depends on t only; ``diffusion(t, x)`` returns (n, d) and ignores x;
- ``"diagonal"``: d = n and σ_i depends on x_i only; ``diffusion(t, x)`` returns (N, n);
- ``"general"``: ``diffusion(t, x)`` returns (N, n, d).

Costs follow docs/method.md §1, §5: the stochastic problem uses the running cost
``f = |x − x_ref|²_Q + w_obs P(p)`` and ``g = 0``; the deterministic reference
solve uses ``w_obs P(p)`` and ``w_goal |x(T) − x_goal|²_G``. The control
penalties ``c_v ∫|v|² + c_λ |λ|²`` act on the policy parameters, not on paths.
"""
from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from typing import ClassVar, Sequence

import torch
from torch import Tensor, nn

from ..checks import is_int
from .limits import check_control_limits, saturate, saturation_mask
from .obstacles import Obstacles

NOISE_TYPES = ("additive", "diagonal", "general")


def _vector(name: str, values, size: int) -> Tensor:
    t = torch.as_tensor(values, dtype=torch.float64).flatten()
    if t.numel() == 1 and size > 1:
        t = t.expand(size).clone()
    if t.numel() != size:
        raise ValueError(f"{name} must have {size} entries, got {t.numel()}")
    return t


def stack_components(*columns: Tensor) -> Tensor:
    """Stack k tensors (...,) into (..., k) stored component-major: each component stays contiguous."""
    return torch.stack(columns).movedim(0, -1)


class System(nn.Module, ABC):
    """Setting A: ``dX = b(t, X, u) dt + σ(t, X) dW``, ``X(0) = x0``; σ never depends on u.

    Subclasses set ``state_dim``, ``control_dim``, ``noise_dim``, ``noise_type`` and
    implement :meth:`drift` and :meth:`diffusion`. Shapes: x (N, n), u (N, m); t is a float.
    """

    name: ClassVar[str] = "system"
    state_dim: ClassVar[int]
    control_dim: ClassVar[int]
    noise_dim: ClassVar[int]
    noise_type: ClassVar[str] = "general"
    position_indices: ClassVar[tuple[int, int]] = (0, 1)
    state_names: ClassVar[tuple[str, ...] | None] = None    # for figures; None: x0, x1, ...
    control_names: ClassVar[tuple[str, ...] | None] = None  # for figures; None: u0, u1, ...
    # True when drift(t, x, u) does not depend on t: the reference solve then differentiates
    # b at every grid time in one batched call instead of one call per step (same numbers).
    autonomous: ClassVar[bool] = False

    def __init__(
        self,
        *,
        horizon: float,
        steps: int,
        x0: Sequence[float],
        goal: Sequence[float] | None = None,
        obstacles: Obstacles | None = None,
        obstacle_weight: float = 0.0,
        goal_weight: float = 0.0,
        goal_metric: Sequence[float] | float = 1.0,
        tracking_weight: Sequence[float] | float = 1.0,
        feedforward_weight: float = 1.0,
        gain_weight: float = 1.0,
        control_limits: Sequence[Sequence[float | None]] | None = None,
    ):
        super().__init__()
        if self.noise_type not in NOISE_TYPES:
            raise ValueError(f"{type(self).__name__}.noise_type={self.noise_type!r}; expected one of {NOISE_TYPES}")
        if not horizon > 0:
            raise ValueError(f"horizon={horizon} must be > 0")
        if not is_int(steps) or steps <= 0:
            raise ValueError(f"steps={steps!r} must be a positive integer")
        for key, value in (("obstacle_weight", obstacle_weight), ("goal_weight", goal_weight),
                           ("feedforward_weight", feedforward_weight), ("gain_weight", gain_weight)):
            if not value >= 0:
                raise ValueError(f"{key}={value} must be >= 0")
        n = self.state_dim
        self.horizon = float(horizon)
        self.steps = steps
        self.register_buffer("x0", _vector("x0", x0, n))
        # goal may name only the position: pad so that it is a full state.
        goal_t = torch.as_tensor(() if goal is None else goal, dtype=torch.float64).flatten()
        if goal_t.numel() > n:
            raise ValueError(f"goal has {goal_t.numel()} entries; the state has {n}")
        self.register_buffer("goal", torch.cat([goal_t, torch.zeros(n - goal_t.numel(), dtype=torch.float64)]))
        self.register_buffer("goal_metric", _vector("goal_metric", goal_metric, n))
        self.register_buffer("tracking_weight", _vector("tracking_weight", tracking_weight, n))
        if (self.goal_metric < 0).any() or (self.tracking_weight < 0).any():
            raise ValueError("goal_metric and tracking_weight must be >= 0")
        self.obstacles = obstacles
        self.obstacle_weight = float(obstacle_weight)
        self.goal_weight = float(goal_weight)
        self.feedforward_weight = float(feedforward_weight)
        self.gain_weight = float(gain_weight)
        # the actuator's box (m, 2) [lower, upper], ±inf where unbounded; None: no limits (systems/limits.py)
        self.register_buffer("control_limits", check_control_limits(control_limits, self.control_dim))

    # ----- grid -------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.horizon / self.steps

    @property
    def dtype(self) -> torch.dtype:
        return self.x0.dtype

    @property
    def device(self) -> torch.device:
        return self.x0.device

    # ----- dynamics ---------------------------------------------------------
    @abstractmethod
    def drift(self, t: float, x: Tensor, u: Tensor) -> Tensor:
        """b(t, x, u), shape (N, n)."""

    @abstractmethod
    def diffusion(self, t: float, x: Tensor) -> Tensor:
        """σ(t, x): (n, d) if additive, (N, n) if diagonal, (N, n, d) if general."""

    # ----- the actuator -----------------------------------------------------
    def saturate(self, u: Tensor) -> Tensor:
        """The control the actuator applies for the policy's output u (N, m): u projected onto
        ``control_limits`` (u itself without limits). The simulators call it; a subclass need not."""
        return saturate(u, self.control_limits)

    def saturation_mask(self, u: Tensor) -> Tensor:
        """∂ saturate(u) / ∂u entry by entry, for the policy's output u (..., m): 1 inside the box, 0 outside."""
        if self.control_limits is None:
            return torch.ones_like(u)
        return saturation_mask(u, self.control_limits)

    # ----- geometry ---------------------------------------------------------
    def position(self, x: Tensor) -> Tensor:
        i, j = self.position_indices
        return torch.stack([x[..., i], x[..., j]], dim=-1)

    def collides(self, x: Tensor) -> Tensor:
        """Bool (...,) for states (..., n); never true for a system without obstacles."""
        if self.obstacles is None:
            return torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)
        return self.obstacles.collides(self.position(x))

    def with_obstacles(self, obstacles: Obstacles) -> "System":
        """A shallow copy of this system facing other obstacles (e.g. inflated ones)."""
        clone = copy.copy(self)
        clone._modules = dict(self._modules)  # copy.copy shares the dict; never mutate the original
        clone.obstacles = obstacles
        return clone

    def inflated(self, inflation: float) -> "System":
        """This system facing its discs with radii × (1 + inflation), relative to the base radii
        (the paper's robustness sweep); the walls stay."""
        return self.with_obstacles(self.obstacles.inflated(float(inflation)))

    # ----- costs ------------------------------------------------------------
    def obstacle_cost(self, x: Tensor) -> Tensor:
        """w_obs P(p), shape (...,); zero without obstacles."""
        if self.obstacles is None:
            return x.new_zeros(x.shape[:-1])
        return self.obstacle_weight * self.obstacles.potential(self.position(x))

    def running_cost(self, t: float, x: Tensor, u: Tensor, x_ref: Tensor) -> Tensor:
        """f(t, x, u) = |x − x_ref|²_Q + w_obs P(p), shape (N,). x_ref is (n,)."""
        err = x - x_ref
        return (err * err * self.tracking_weight).sum(-1) + self.obstacle_cost(x)

    def terminal_cost(self, x: Tensor, x_ref: Tensor) -> Tensor:
        """g(X(T)) = 0 by default, shape (N,)."""
        return x.new_zeros(x.shape[:-1])

    def reference_running_cost(self, x: Tensor) -> Tensor:
        """Running cost of the deterministic reference problem, w_obs P(p), shape (...,).

        Time- and control-free so that the reference solve evaluates it on the
        whole trajectory (S, n) at once.
        """
        return self.obstacle_cost(x)

    def reference_terminal_cost(self, x: Tensor) -> Tensor:
        """w_goal |x(T) − x_goal|²_G."""
        err = x - self.goal
        return self.goal_weight * (err * err * self.goal_metric).sum(-1)

    # ----- optional fast paths (used by risk_control.engines.adjoint) ---------------
    # A system may implement any of ``drift_columns`` (the n components of the
    # drift, each (N,): no (N, n) tensor to assemble), ``drift_vjp``,
    # ``running_cost_terms``, ``running_cost_grad`` and ``terminal_cost_grad``;
    # other shapes follow the methods they stand for, and the returned tensors
    # may have any strides. The engine uses one only while no
    # subclass below its defining class overrides a method it reproduces
    # (``risk_control.simulation.sweep.fast_method``), so a user system that changes a
    # cost falls back to autograd instead of getting a stale derivative.
    def _position_view(self, x: Tensor) -> Tensor:
        """:meth:`position` as a view when the two indices are adjacent (no copy), (..., 2)."""
        i, j = self.position_indices
        return x[..., i:i + 2] if j == i + 1 else self.position(x)

    def running_cost_terms(self, t: float, x: Tensor, u: Tensor, x_ref: Tensor, with_grad: bool = False,
                           deviation: Tensor | None = None
                           ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """``(running_cost, collides(x), ∂_x f, ∂_u f)``: (N,), (N,), (N, n) or None, (N, m) or None.

        One pass shares the obstacle distances between the cost, the collision
        test and (``with_grad``) the gradient; ∂_u f is None: this f ignores u.
        ``deviation``: ``x − x_ref`` (N, n) if the caller has it already.
        """
        err = x - x_ref if deviation is None else deviation
        if with_grad:  # f = ½ (2Q e)·e: the gradient first, then the cost from it
            grad = (2.0 * self.tracking_weight) * err
            cost = (grad * err) @ err.new_full((err.shape[-1],), 0.5)
        else:  # component by component: no fresh (N, n) temporary, whose first touch is costly
            grad, cost = None, torch.zeros_like(err[..., 0])
            for i, weight in enumerate(self.tracking_weight.tolist()):
                cost.addcmul_(err[..., i], err[..., i], value=weight)
        hit = None
        if self.obstacles is not None:
            position = self._position_view(x)
            potential, hit, slope_x, slope_y = self.obstacles.coordinate_terms(position[..., 0], position[..., 1],
                                                                               with_grad)
            if potential is not None:
                cost = cost.add_(potential, alpha=self.obstacle_weight)
            i, j = self.position_indices
            for index, slope in ((i, slope_x), (j, slope_y)):
                if slope is not None:
                    grad[..., index].add_(slope, alpha=self.obstacle_weight)
        if hit is None:
            hit = torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)
        return cost, hit, grad, None

    def running_cost_grad(self, t: float, x: Tensor, u: Tensor, x_ref: Tensor) -> tuple[Tensor, Tensor | None]:
        """``(∂_x f (N, n), ∂_u f (N, m) or None)`` of :meth:`running_cost`; see :meth:`running_cost_terms`."""
        _, _, grad_x, grad_u = self.running_cost_terms(t, x, u, x_ref, with_grad=True)
        return grad_x, grad_u

    def terminal_cost_grad(self, x: Tensor, x_ref: Tensor) -> Tensor:
        """∂_x g (N, n) of :meth:`terminal_cost`: zero, as g is."""
        return torch.zeros_like(x)

    def extra_repr(self) -> str:
        return (f"n={self.state_dim}, m={self.control_dim}, d={self.noise_dim}, noise={self.noise_type}, "
                f"T={self.horizon}, S={self.steps}")


class ControlAffineSystem(System):
    """Setting B: ``b(t, x, u) = b0(t, x) + Σ_i u_i b_i(t, x)``.

    Subclasses implement :meth:`b0` (N, n) and :meth:`control_fields` (N, n, m),
    whose column i is b_i; the drift follows.
    """

    @abstractmethod
    def b0(self, t: float, x: Tensor) -> Tensor:
        """Uncontrolled drift b0(t, x), shape (N, n)."""

    @abstractmethod
    def control_fields(self, t: float, x: Tensor) -> Tensor:
        """Control vector fields stacked as columns [b_1 … b_m], shape (N, n, m)."""

    def drift(self, t: float, x: Tensor, u: Tensor) -> Tensor:
        fields = self.control_fields(t, x)
        return self.b0(t, x) + (fields @ u.unsqueeze(-1)).squeeze(-1)
