"""The differentiable rollout: a controlled SDE simulated over many sample paths (docs/method.md §4).

:func:`simulate` steps N paths through the scheme of :mod:`.scheme` with autograd on, so the
reverse engine can differentiate it, and returns their costs and collision flags
(:class:`Rollout`); :func:`check_inputs` is the one contract check every simulator and engine
runs at its entry point.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..policy import Policy
from ..systems.base import System
from .scheme import additive_diffusions, check_scheme, diffusion_term, euler_step

__all__ = ["Rollout", "check_inputs", "simulate"]


@dataclass
class Rollout:
    """Result of simulating N paths.

    costs: (N,) J per path, including the policy penalty c_v∫|v|² + c_λ|λ|².
    running: (N,) ∫ f dt; terminal: (N,) g(X_T); collided: (N,) bool, any grid time.
    states: (S+1, N, n) and controls: (S, N, m) when ``keep_states``.
    closest: (N,) each path's closest approach to a disc over the grid times t_0..t_S, in radii
    (min over k of ``obstacles.clearance``: < 1 inside a disc), when the fast rollout is asked for it.
    """

    costs: Tensor
    running: Tensor
    terminal: Tensor
    collided: Tensor
    states: Tensor | None = None
    controls: Tensor | None = None
    closest: Tensor | None = None
    margins: Tensor | None = None   # G (N,): each path's collision margin, where a chance constraint asks for it

    def detach(self) -> "Rollout":
        d = lambda t: None if t is None else t.detach()  # noqa: E731
        return Rollout(d(self.costs), d(self.running), d(self.terminal), self.collided,
                       d(self.states), d(self.controls))

    @staticmethod
    def concatenate(parts: "list[Rollout]") -> "Rollout":
        """One rollout of the paths of ``parts`` (path blocks or chunks), in order; states are not kept."""
        if len(parts) == 1:
            return parts[0]
        closest = None if parts[0].closest is None else torch.cat([r.closest for r in parts])
        return Rollout(*(torch.cat([getattr(r, name) for r in parts])
                         for name in ("costs", "running", "terminal", "collided")), closest=closest)


def check_inputs(system: System, policy: Policy, noise: Tensor, scheme: str) -> None:
    """The one contract check at the simulator's entry point."""
    check_scheme(system, scheme)
    expected = (system.steps, system.noise_dim)
    if noise.dim() != 3 or (noise.shape[0], noise.shape[2]) != expected:
        raise ValueError(f"noise must be (S, N, d) = ({expected[0]}, N, {expected[1]}), got {tuple(noise.shape)}")
    if policy.steps != system.steps or policy.reference.shape[1] != system.state_dim \
            or policy.feedforward.shape[1] != system.control_dim:
        raise ValueError(f"policy (S={policy.steps}, m={policy.feedforward.shape[1]}, n={policy.reference.shape[1]})"
                         f" does not match system (S={system.steps}, m={system.control_dim}, n={system.state_dim})")
    if abs(policy.horizon - system.horizon) > 1e-12 * system.horizon:
        raise ValueError(f"policy horizon {policy.horizon} != system horizon {system.horizon}")
    if noise.dtype != system.dtype or policy.feedforward.dtype != system.dtype:
        raise ValueError(f"dtype mismatch: system {system.dtype}, policy {policy.feedforward.dtype}, "
                         f"noise {noise.dtype}")


def simulate(system: System, policy: Policy, noise: Tensor, *, scheme: str = "euler",
             keep_states: bool = False) -> Rollout:
    """Simulate the paths whose Brownian increments are ``noise`` (S, N, d).

    Differentiable in the policy parameters; call under ``torch.no_grad()`` for
    evaluation. Memory without ``keep_states`` is the noise itself plus, for
    additive noise, σΔW of the same size (S, N, n); chunk the paths to bound it.
    """
    check_inputs(system, policy, noise, scheme)
    steps, n_paths, _ = noise.shape
    dt = system.dt
    # A real copy: a zero-stride expand breaks forward-mode AD in the Milstein term.
    x = system.x0.expand(n_paths, system.state_dim).clone()
    additive = system.noise_type == "additive"
    if additive:
        # σ(t) ΔW for every step in one batched matmul: no per-step diffusion work.
        shocks = noise @ additive_diffusions(system, x).transpose(-1, -2)  # (S, N, n)
    running = x.new_zeros(n_paths)
    collided = system.collides(x)
    states = [x] if keep_states else None
    controls = [] if keep_states else None
    for k in range(steps):
        t = k * dt
        u = system.saturate(policy(k, x))  # what the actuator applies (u itself without control_limits)
        running = running + system.running_cost(t, x, u, policy.reference[k])
        drift = system.drift(t, x, u)
        x = euler_step(x, drift, dt, shocks[k] if additive else diffusion_term(system, t, x, noise[k], scheme, dt))
        collided = collided | system.collides(x)
        if keep_states:
            states.append(x)
            controls.append(u)
    running = running * dt
    terminal = system.terminal_cost(x, policy.reference[-1])
    penalty = policy.regularization(system.feedforward_weight, system.gain_weight)
    return Rollout(
        costs=running + terminal + penalty, running=running, terminal=terminal, collided=collided,
        states=torch.stack(states) if keep_states else None,
        controls=torch.stack(controls) if keep_states else None,
    )
