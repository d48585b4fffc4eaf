"""The reference solve: its noiseless Euler recursion and its first-order optimality.

``deterministic_states`` is the loop x_{k+1} = x_k + b(t_k, x_k, v_k) Δt that the reference cost
and x_ref rest on, checked step by step on a time-dependent, nonlinear system; the solve's
L-BFGS must end at a stationary point of the reference problem where it converges (the unicycle).
"""
from __future__ import annotations

import torch
from torch import Tensor

from problems import DoubleIntegrator
from risk_control.reference import deterministic_states, reference_cost, solve_reference
from risk_control.systems import Unicycle


class DrivenIntegrator(DoubleIntegrator):
    """A double integrator pushed by a force that changes in time and with the state."""

    name = "driven_integrator"

    def drift(self, t: float, x: Tensor, u: Tensor) -> Tensor:
        push = 0.3 * torch.sin(2.0 * t + x[..., :1]) * torch.tanh(x[..., 1:2])
        return torch.cat([x[..., 2:4], u + push], dim=-1)


def test_deterministic_states_are_the_euler_recursion():
    """x_{k+1} = x_k + b(t_k, x_k, v_k) Δt written out step by step: the same states bit for bit."""
    system = DrivenIntegrator(steps=30)
    gen = torch.Generator().manual_seed(0)
    v = 0.3 * torch.randn(system.steps, system.control_dim, generator=gen, dtype=torch.float64)
    x, want = system.x0, [system.x0]
    for k in range(system.steps):
        x = x + system.drift(k * system.dt, x[None], v[k][None])[0] * system.dt
        want.append(x)
    assert torch.equal(deterministic_states(system, v), torch.stack(want))


def _gradient(system, v: Tensor) -> Tensor:
    v = v.clone().requires_grad_(True)
    cost, _ = reference_cost(system, v)
    return torch.autograd.grad(cost, v)[0]


def test_solve_reaches_a_stationary_point_of_the_unicycle_problem():
    """On the 50-step unicycle L-BFGS converges: the gradient at the solution is below 1e-4 of
    its size at v = 0, the cost is below the cost at v = 0, and the path is collision-free."""
    system = Unicycle(steps=50)
    ref = solve_reference(system)
    zero = torch.zeros(system.steps, system.control_dim, dtype=torch.float64)
    assert float(_gradient(system, ref.feedforward).norm()) < 1e-4 * float(_gradient(system, zero).norm())
    assert ref.cost < float(reference_cost(system, zero)[0]) and ref.collision_free
