"""The reference solve ends at a first-order stationary point of the reference problem where
its L-BFGS converges (the unicycle; Astrobee's stages end at the iteration cap: docs/method.md §5)."""
from __future__ import annotations

import torch
from torch import Tensor

from risk_control.simulation.reference import reference_cost, solve_reference
from risk_control.systems import Unicycle


def _gradient(system, v: Tensor) -> Tensor:
    v = v.clone().requires_grad_(True)
    cost, _ = reference_cost(system, v)
    return torch.autograd.grad(cost, v)[0]


def test_solve_reaches_a_stationary_point_of_the_unicycle_problem():
    """On the 50-step unicycle L-BFGS converges: the gradient at the solution is below 1e-4 of
    its size at v = 0, the cost is below the cost at v = 0, and the path is collision-free."""
    system = Unicycle(steps=50)
    ref = solve_reference(system, solver="lbfgs")
    zero = torch.zeros(system.steps, system.control_dim, dtype=torch.float64)
    assert float(_gradient(system, ref.feedforward).norm()) < 1e-4 * float(_gradient(system, zero).norm())
    assert ref.cost < float(reference_cost(system, zero)[0]) and ref.collision_free
