"""The buffered forward sweep: the fast rollout that evaluation runs and the adjoint engine starts from.

It makes simulate's float operations on the states (:mod:`.scheme`), without autograd: the
states are kept component-major, (n, N), each component one contiguous vector that the
system's methods see as an (N, n) view; paths go through in cache-sized blocks, which bounds the
memory; and buffers are reused from step to step. With ``keep`` it stores what the adjoint's
backward sweep reads (x_k, u_k and, where the system computes it with f, ∂_x f_k); without, it
ping-pongs two state buffers, O(N) memory, and :func:`fast_rollout` returns the costs and
collision flags of :func:`.sde.simulate` (to float rounding).

Speed comes from the system's optional fast methods (``drift_columns``, ``running_cost_terms``
and the others of systems/base.py), used only where :func:`fast_method` finds them valid: a
subclass that overrides a method a fast one reproduces makes the fast one stale. May import the
simulation's other modules and the foundations.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from ..checks import is_int
from ..policy import Policy
from ..systems.base import System
from ..systems.obstacles import ClosestApproach
from .noise import chunk_bounds
from .scheme import additive_diffusions, diffusion_term, euler_step
from .sde import Rollout, check_inputs

__all__ = ["BLOCK_ELEMENTS", "fast_method", "Methods", "Sweep", "forward_sweep", "finish", "path_blocks",
           "fast_rollout"]

# Paths per block × state dimension: one (n, block) float32 tensor is 768 KiB, and a step keeps a
# few of them alive, so a block's working set stays in the caches instead of streaming from memory.
# It is a speed setting only: paths are independent, so the results do not depend on it.
BLOCK_ELEMENTS = 6 * 32768

# fast method -> the methods whose values or derivatives it reproduces
_SYSTEM_PRIMALS = {
    "drift_columns": ("drift", "b0", "control_fields"),
    "drift_vjp": ("drift", "b0", "control_fields"),
    "running_cost_terms": ("running_cost", "obstacle_cost", "position", "collides"),
    "running_cost_grad": ("running_cost", "obstacle_cost", "position"),
    "terminal_cost_grad": ("terminal_cost",),
}
_OBSTACLE_PRIMALS = {
    "potential_terms": ("potential", "collides", "_normalised_sq_distance", "effective_radii"),
    "potential_grad": ("potential", "_normalised_sq_distance", "effective_radii"),
}
_NEEDS_OBSTACLES = {"running_cost_terms": "potential_terms", "running_cost_grad": "potential_grad"}


def _owner_index(mro: tuple[type, ...], name: str) -> int | None:
    for index, klass in enumerate(mro):
        if name in vars(klass):
            return index
    return None


def _valid(module: object, name: str, primals: tuple[str, ...]) -> bool:
    """True if ``name`` is defined at or below every class that defines one of ``primals``."""
    mro = type(module).__mro__
    own = _owner_index(mro, name)
    if own is None:
        return False
    return all(i is None or own <= i for i in (_owner_index(mro, p) for p in primals))


def fast_method(system: System, name: str) -> Callable | None:
    """The system's bound fast method ``name``, or None where it is missing or stale.

    Stale: a subclass below the class that defines ``name`` overrides a method that
    ``name`` reproduces (say ``running_cost``), so its values would no longer agree.
    """
    if name not in _SYSTEM_PRIMALS:
        raise ValueError(f"fast method {name!r}; expected one of {tuple(_SYSTEM_PRIMALS)}")
    if not _valid(system, name, _SYSTEM_PRIMALS[name]):
        return None
    needed = _NEEDS_OBSTACLES.get(name)
    if needed is not None and system.obstacles is not None \
            and not _valid(system.obstacles, needed, _OBSTACLE_PRIMALS[needed]):
        return None
    return getattr(system, name)


@dataclass
class Methods:
    """What one run calls: each fast method, or None where autograd stands in."""

    drift_columns: Callable | None
    cost_terms: Callable | None
    drift_vjp: Callable | None
    cost_grad: Callable | None
    terminal_grad: Callable | None

    @classmethod
    def of(cls, system: System) -> "Methods":
        return cls(fast_method(system, "drift_columns"),
                   fast_method(system, "running_cost_terms"),
                   fast_method(system, "drift_vjp"), fast_method(system, "running_cost_grad"),
                   fast_method(system, "terminal_cost_grad"))


@dataclass
class Sweep:
    """What the forward sweep leaves: states (S+1, n, N), or only x_S as (1, n, N);
    controls (S, m, N) (the saturated ones) and ∂_x f (S of (n, N)) when kept; Σ_k f_k (N,);
    collisions at t_0..t_{S−1} (N,); with control limits and ``keep``, the saturation's
    derivative at each control (S, m, N), 1 inside the box and 0 outside; with ``closest``, the
    tracker of each path's closest approach to a disc at t_0..t_{S−1} (finish adds t_S)."""

    states: Tensor
    controls: Tensor | None
    cost_grads: list[Tensor] | None
    running: Tensor
    collided: Tensor
    masks: Tensor | None = None
    closest: "ClosestApproach | None" = None


class _Views:
    """One state buffer (n, N) as ``rows``, as ``paths`` (its (N, n) transpose, what the system's
    methods take) and as ``components`` (its n rows)."""

    __slots__ = ("rows", "paths", "components")

    def __init__(self, rows: Tensor):
        self.rows, self.paths, self.components = rows, rows.T, rows.unbind(0)


def forward_sweep(system: System, policy: Policy, noise: Tensor, scheme: str, methods: Methods,
                  keep: bool, gains: Tensor | None, closest: bool = False) -> Sweep:
    """The Euler/Milstein sweep under no_grad; ``keep`` stores what the adjoint sweep needs;
    ``closest`` tracks each path's smallest disc clearance (a system with obstacles only).

    ``gains``: ``policy.gain_schedule()`` (detached: Λ (m, n) or Λ(t_k) (S, m, n)), applied by one
    fused matrix product per step; None calls the policy's feedback module at every step.
    """
    steps, n_paths, _ = noise.shape
    n, dt = system.state_dim, system.dt
    # per-step operands as single selects: (S, m, 1), (S+1, n, 1), (S, d, N) views
    feedforward, reference = policy.feedforward.detach()[..., None], policy.reference[..., None]
    noise_columns = noise.transpose(1, 2)
    step = torch.tensor(dt, dtype=noise.dtype)  # a 0-dim operand: Δt without a scalar-to-tensor copy per op
    # ping-pong buffers when nothing is kept: memory O(N)
    states = noise.new_empty(steps + 1 if keep else 2, n, n_paths)
    controls = noise.new_empty(steps if keep else 1, system.control_dim, n_paths)
    # the actuator's box as (m, 1) columns, and ∂sat/∂u per kept control for the adjoint sweep
    limits = system.control_limits
    lower, upper = (None, None) if limits is None else (limits[:, :1].to(noise), limits[:, 1:].to(noise))
    masks = noise.new_empty(steps, system.control_dim, n_paths) if keep and limits is not None else None
    # ∂_x f comes almost free with f (shared distances), so the adjoint sweep reads it back
    cost_grads = [] if keep and methods.cost_terms is not None else None
    states[0] = system.x0[:, None]
    additive = system.noise_type == "additive"
    if additive:
        sigmas = additive_diffusions(system, system.x0.expand(n_paths, n))  # (S, n, d)
    running, scratch = noise.new_zeros(n_paths), noise.new_empty(n_paths)
    deviation = noise.new_empty(n, n_paths)  # reused: a fresh (n, N) tensor per step costs its page faults
    collided = torch.zeros(n_paths, dtype=torch.bool, device=noise.device)
    with_discs = system.obstacles is not None and system.obstacles.radii.numel() > 0
    nearest = system.obstacles.closest_approach(n_paths, noise) if closest and with_discs else None
    coordinates = _coordinates(system) if nearest is not None else None
    # each buffer's views are taken once (the ping-pong pair up front), not op by op at every step
    pair = None if keep else (_Views(states[0]), _Views(states[1]))
    views = (lambda k: pair[k % 2]) if pair else (lambda k: _Views(states[k]))
    x, deviation_t = views(0), deviation.T
    for k in range(steps):
        t = k * dt
        u = controls[k if keep else 0]
        u_t = u.T
        torch.sub(x.rows, reference[k], out=deviation)
        if gains is None:
            torch.add(feedforward[k], policy.feedback(t, deviation_t).T, out=u)
        else:
            torch.addmm(feedforward[k], gains if gains.dim() == 2 else gains[k], deviation, out=u)
        if lower is not None:  # the actuator applies sat(u) (systems/limits.py)
            if masks is not None:
                torch.logical_and(u >= lower, u <= upper, out=masks[k])
            torch.clamp(u, lower, upper, out=u)
        if methods.cost_terms is not None:
            cost, hit, grad_x, _ = methods.cost_terms(t, x.paths, u_t, policy.reference[k], cost_grads is not None,
                                                      deviation=deviation_t)
            if cost_grads is not None:
                cost_grads.append(grad_x.T)  # a list, not a buffer: no copy
        else:
            cost, hit = system.running_cost(t, x.paths, u_t, policy.reference[k]), system.collides(x.paths)
        running += cost
        collided |= hit
        if nearest is not None:
            nearest.update(*coordinates(x))
        nxt = views(k + 1)
        # the scheme's step: b Δt, then + x (a fused alpha-add would round once, not twice), then the noise
        if methods.drift_columns is not None:  # per component: no (n, N) temporaries
            for i, column in enumerate(methods.drift_columns(t, x.paths, u_t)):
                euler_step(x.components[i], column, step, out=nxt.components[i], scratch=scratch)
        else:
            euler_step(x.rows, system.drift(t, x.paths, u_t).T, dt, out=nxt.rows)
        if additive:
            nxt.rows.addmm_(sigmas[k], noise_columns[k])  # + σ(t_k) ΔW_k, fused: the increment with no temporary
        else:
            nxt.rows += diffusion_term(system, t, x.paths, noise[k], scheme, dt).T
        x = nxt
    return Sweep(states if keep else states[steps % 2][None], controls if keep else None,
                  cost_grads, running, collided, masks, nearest)


def _coordinates(system: System) -> Callable[[_Views], tuple[Tensor, Tensor]]:
    """The position (p_x, p_y) of a state buffer's paths as two vectors (N,): the buffer's own rows
    where the system keeps the default :meth:`~risk_control.systems.base.System.position`."""
    if type(system).position is System.position:
        i, j = system.position_indices
        return lambda views: (views.components[i], views.components[j])

    def columns(views: _Views) -> tuple[Tensor, Tensor]:
        position = system.position(views.paths)
        return position[..., 0], position[..., 1]
    return columns


def finish(system: System, policy: Policy, sweep: Sweep) -> Rollout:
    """Collision at x_S, the terminal cost and the penalty: the Rollout that simulate returns."""
    x_final = sweep.states[-1].T
    collided = sweep.collided | system.collides(x_final)
    running = sweep.running * system.dt
    terminal = system.terminal_cost(x_final, policy.reference[-1])
    penalty = policy.regularization(system.feedforward_weight, system.gain_weight).detach()
    closest = None
    if sweep.closest is not None:  # the last state too, as the collision flags count it
        sweep.closest.update(*_coordinates(system)(_Views(sweep.states[-1])))
        closest = sweep.closest.value()
    return Rollout(costs=running + terminal + penalty, running=running, terminal=terminal, collided=collided,
                   closest=closest)


def path_blocks(system: System, n_paths: int, chunk_size: int | None) -> list[slice]:
    """Path blocks of ``chunk_size`` paths; by default ~BLOCK_ELEMENTS state entries each."""
    if chunk_size is None:
        chunk_size = max(1024, BLOCK_ELEMENTS // system.state_dim)
    if not is_int(chunk_size) or chunk_size <= 0:
        raise ValueError(f"chunk_size={chunk_size!r} must be a positive integer or None")
    return [slice(lo, hi) for lo, hi in chunk_bounds(n_paths, chunk_size)] or [slice(0, 0)]  # 0 paths: one empty


def fast_rollout(system: System, policy: Policy, noise: Tensor, scheme: str = "euler", *,
                 chunk_size: int | None = None, closest: bool = False) -> Rollout:
    """Forward-only simulation of the paths whose increments are ``noise`` (S, N, d).

    The same costs (N,) and collision flags (N,) as :func:`simulate` (up to float
    rounding), without autograd and in O(chunk) memory; states are not kept.
    ``chunk_size`` paths go through at once (default: a cache-sized block). ``closest``
    (a system with obstacles) also returns each path's closest approach to a disc
    (``Rollout.closest``, in radii, over every grid time).
    """
    check_inputs(system, policy, noise, scheme)
    methods = Methods.of(system)
    with torch.no_grad():
        gains = policy.gain_schedule()
        return Rollout.concatenate([finish(system, policy, forward_sweep(system, policy, noise[:, block], scheme,
                                                                         methods, keep=False, gains=gains,
                                                                         closest=closest))
                                    for block in path_blocks(system, noise.shape[1], chunk_size)])
