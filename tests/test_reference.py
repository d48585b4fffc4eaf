"""The reference solve's hand-written adjoint gradient against autograd and finite differences.

``reference_cost_and_grad`` replaces autograd through the 200-step Euler loop. Its gradient must
be the gradient of ``reference_cost`` (the definition, differentiated by autograd) to rounding, on
each preset, on a system that is not control-affine, and on a time-dependent system that is not
``autonomous`` (its steps are linearised one at a time); and it must match central finite
differences in float64, which checks both against the cost itself.
"""
from __future__ import annotations

import pytest
import torch
from torch import Tensor

from problems import DoubleIntegrator
from risk_control.reference import deterministic_states, reference_cost, reference_cost_and_grad, solve_reference
from risk_control.systems import Astrobee, Unicycle


class DrivenIntegrator(DoubleIntegrator):
    """A double integrator pushed by a force that changes in time and with the state: b depends
    on t, so it is not ``autonomous``, and on x nonlinearly."""

    name = "driven_integrator"

    def drift(self, t: float, x: Tensor, u: Tensor) -> Tensor:
        push = 0.3 * torch.sin(2.0 * t + x[..., :1]) * torch.tanh(x[..., 1:2])
        return torch.cat([x[..., 2:4], u + push], dim=-1)


SYSTEMS = {"unicycle": lambda: Unicycle(steps=60), "astrobee": lambda: Astrobee(steps=60),
           "driven": lambda: DrivenIntegrator(steps=40)}


def _controls(system, seed: int = 0) -> Tensor:
    gen = torch.Generator().manual_seed(seed)
    return 0.3 * torch.randn(system.steps, system.control_dim, generator=gen, dtype=torch.float64)


def _autograd(system, v: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    v = v.clone().requires_grad_(True)
    cost, _ = reference_cost(system, v, scale)
    (grad,) = torch.autograd.grad(cost, v)
    return cost.detach(), grad


@pytest.mark.parametrize("name", sorted(SYSTEMS))
@pytest.mark.parametrize("scale", [0.0, 0.1, 1.0])
def test_adjoint_gradient_is_autograd_through_the_loop(name, scale):
    """Same cost bit for bit, same gradient to 1e-12 relative, same states."""
    system = SYSTEMS[name]()
    v = _controls(system)
    cost, grad, states = reference_cost_and_grad(system, v, scale)
    want_cost, want_grad = _autograd(system, v, scale)
    assert cost.item() == want_cost.item()
    assert torch.allclose(grad, want_grad, rtol=0.0, atol=1e-12 * float(want_grad.abs().max()))
    assert torch.equal(states, deterministic_states(system, v))


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_adjoint_gradient_matches_central_differences(name):
    """Directional derivatives along 4 random directions against (J(v + h d) − J(v − h d)) / 2h."""
    system = SYSTEMS[name]()
    v = _controls(system, seed=1)
    _, grad, _ = reference_cost_and_grad(system, v, 1.0)
    gen = torch.Generator().manual_seed(2)
    for _ in range(4):
        d = torch.randn(v.shape, generator=gen, dtype=torch.float64)
        h = 1e-6
        fd = (reference_cost(system, v + h * d)[0] - reference_cost(system, v - h * d)[0]) / (2 * h)
        assert float((grad * d).sum()) == pytest.approx(float(fd), rel=1e-6, abs=1e-8)


def test_deterministic_states_are_the_euler_recursion():
    """x_{k+1} = x_k + b(t_k, x_k, v_k) Δt written out step by step, on the time-dependent system."""
    system = DrivenIntegrator(steps=30)
    v = _controls(system)
    x, want = system.x0, [system.x0]
    for k in range(system.steps):
        x = x + system.drift(k * system.dt, x[None], v[k][None])[0] * system.dt
        want.append(x)
    assert torch.equal(deterministic_states(system, v), torch.stack(want))


def test_solve_reaches_a_stationary_point_of_the_unicycle_problem():
    """L-BFGS with the adjoint gradient converges on the 50-step unicycle: the gradient at the
    solution is below 1e-4 of its size at v = 0, and the cost below the cost at v = 0."""
    system = Unicycle(steps=50)
    ref = solve_reference(system)
    zero = torch.zeros(system.steps, system.control_dim, dtype=torch.float64)
    start_cost, start_grad, _ = reference_cost_and_grad(system, zero)
    _, grad, _ = reference_cost_and_grad(system, ref.feedforward)
    assert float(grad.norm()) < 1e-4 * float(start_grad.norm())
    assert ref.cost < float(start_cost) and ref.collision_free


def test_known_answer_without_state_costs():
    """With no obstacles and no goal weight the cost is c_v Δt Σ|v_k|², whose gradient is
    2 c_v Δt v: the adjoint recursion must add nothing."""
    system = DoubleIntegrator(steps=10, goal_weight=0.0, feedforward_weight=3.0)
    system.obstacles = None
    v = _controls(system)
    cost, grad, _ = reference_cost_and_grad(system, v)
    assert cost.item() == pytest.approx(3.0 * system.dt * float(v.square().sum()), rel=1e-14)
    torch.testing.assert_close(grad, 2.0 * 3.0 * system.dt * v, rtol=1e-14, atol=0)
