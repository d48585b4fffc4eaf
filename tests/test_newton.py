"""The stagewise Newton solver of the reference problem (risk_control/simulation/newton.py).

Its pieces against known answers: the costate gradient against autograd, the Riccati step against
the dense Newton step −H⁻¹∇F (H from autograd, float64); then the solve: it ends at a point whose
gradient, recomputed independently by autograd, passes the first-order test, and its result does
not depend on torch's thread count, on a second run, or on the batched (autonomous) derivatives.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from risk_control.simulation import newton
from risk_control.simulation.reference import ReferenceWarning, reference_cost, solve_reference, starts_line
from risk_control.systems import Astrobee, Unicycle
from risk_control.systems.base import System


def _stage(system, scale=1.0):
    return lambda x, u: system.dt * (system.feedforward_weight * u.square().sum(-1)
                                     + scale * system.reference_running_cost(x))


def _autograd_gradient(system, v):
    w = v.detach().clone().double().requires_grad_(True)
    cost, _ = reference_cost(system, w)
    return torch.autograd.grad(cost, w)[0]


def _model(system, v):
    stage = _stage(system)
    with torch.no_grad():
        states = newton._rollout(system, v[None])
    jac, l_grad, l_hess, t_grad, t_hess = newton._derivatives(system, v[None], states, stage,
                                                             system.reference_terminal_cost)
    p, grad = newton._costates(system.dt, system.state_dim, jac, l_grad, t_grad)
    lag = l_hess + system.dt * newton._dynamics_hessian(system, states[:, :-1], v[None],
                                                        torch.as_tensor(p[:, 1:])).numpy()
    return jac, l_grad, lag, t_grad, t_hess, grad


def test_the_costates_give_the_gradient_that_autograd_gives():
    """∇_v F = ∇_u ℓ + B_kᵀ p_{k+1} from the costate recursion equals autograd's ∇F to 1e-12 (relative)."""
    torch.manual_seed(0)
    for system in (Unicycle(steps=30), Astrobee(steps=30)):
        v = 0.05 * torch.randn(system.steps, system.control_dim, dtype=torch.float64)
        grad = _model(system, v)[-1][0]
        expected = _autograd_gradient(system, v).numpy()
        assert np.abs(grad - expected).max() <= 1e-12 * np.abs(expected).max()


class _Pendulum(System):
    """A nonlinear 2-state system without obstacles: x' = (x_2, u + 0.3 sin x_1)."""
    name, state_dim, control_dim, noise_dim, noise_type, autonomous = "pendulum", 2, 1, 1, "additive", True

    def __init__(self):
        super().__init__(horizon=2.0, steps=20, x0=(0.0, 0.0), goal=(1.0, 0.0), goal_weight=10.0)

    def drift(self, t, x, u):
        return torch.stack([x[:, 1], u[:, 0] + 0.3 * torch.sin(x[:, 0])], dim=-1)

    def diffusion(self, t, x):
        return torch.zeros(2, 1, dtype=x.dtype)


def test_the_riccati_step_is_the_dense_newton_step():
    """At a point where ∇²F ≻ 0 the Riccati recursion's step, propagated through the linearised
    dynamics (δu_k = d_k + K_k δx_k), equals −H⁻¹∇F with H the dense autograd Hessian (float64)."""
    system = _Pendulum()
    v = 0.3 * torch.sin(torch.arange(system.steps, dtype=torch.float64))[:, None]
    jac, l_grad, lag, t_grad, t_hess, _ = _model(system, v)
    d, K, dv1, _, ok = newton._riccati(system.dt, system.state_dim, jac, lag, l_grad, t_grad, t_hess,
                                       np.zeros(1), np.ones(1, dtype=bool), np.ones(1))
    hessian = torch.autograd.functional.hessian(lambda w: reference_cost(system, w)[0], v).reshape(
        system.steps * system.control_dim, -1).numpy()
    assert np.linalg.eigvalsh(hessian)[0] > 0 and ok[0]
    gradient = _autograd_gradient(system, v).numpy().ravel()
    dense = -np.linalg.solve(hessian, gradient)
    dx, steps = np.zeros(system.state_dim), []
    for k in range(system.steps):
        du = d[0, k] + K[0, k] @ dx
        steps.append(du)
        dx = dx + system.dt * (jac[0, k, :, :system.state_dim] @ dx + jac[0, k, :, system.state_dim:] @ du)
    assert np.abs(np.concatenate(steps) - dense).max() <= 1e-9 * np.abs(dense).max()
    assert dv1[0] == pytest.approx(float(gradient @ dense), rel=1e-9)   # the model's first-order decrease


def test_the_newton_solve_passes_the_first_order_test_the_same_way_every_time():
    """On the 30-step unicycle: converged, with autograd's ‖∇F‖ at v_ref ≤ 1e-6 of its value at the
    last stage's start; collision-free and no costlier than the L-BFGS iterate; every start's cost
    reported; the same v_ref to 1e-9 with 1 and 2 threads and on a second run."""
    system = Unicycle(steps=30)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        first = solve_reference(system, solver="newton")
        again = solve_reference(system, solver="newton")
        torch.set_num_threads(2)
        two = solve_reference(system, solver="newton")
    finally:
        torch.set_num_threads(threads)
    assert first.converged and first.collision_free and first.solver == "stagewise Newton"
    assert float(_autograd_gradient(system, first.feedforward).norm()) <= 1e-6 * first.initial_gradient_norm
    assert first.gradient_norm == pytest.approx(float(_autograd_gradient(system, first.feedforward).norm()),
                                                rel=1e-6, abs=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReferenceWarning)
        lbfgs = solve_reference(system)
    assert first.cost <= lbfgs.cost + 1e-9
    assert len(first.start_costs) == len(first.start_names) == len(first.start_valid) > 1
    assert first.cost == min(c for c, ok in zip(first.start_costs, first.start_valid) if ok)
    line = starts_line(first.record())  # the run's log line: every start's cost, the chosen one marked
    assert line.count("(chosen)") == 1 and all(name in line for name in first.start_names) and "\n" not in line
    scale = float(first.feedforward.norm())
    for other in (again, two):
        assert float((other.feedforward - first.feedforward).norm()) <= 1e-9 * scale


class _TimedUnicycle(Unicycle):
    """The unicycle, not declared autonomous: its derivatives are taken step by step."""
    autonomous = False


def test_a_system_not_declared_autonomous_gets_the_same_solve():
    """The step-by-step derivatives (any drift b(t, x, u)) give the batched ones' v_ref to 1e-9."""
    batched = solve_reference(Unicycle(steps=30), solver="newton", guided=False)
    stepwise = solve_reference(_TimedUnicycle(steps=30), solver="newton", guided=False)
    assert batched.converged and stepwise.converged
    assert float((batched.feedforward - stepwise.feedforward).norm()) <= 1e-9 * float(batched.feedforward.norm())


def test_an_lbfgs_solve_stopped_by_its_cap_is_reported_as_not_converged():
    """The default L-BFGS solve of a short Astrobee, capped at 20 iterations a stage, is an iterate:
    the record says so (its ‖∇F‖ is autograd's at v_ref), and the solve warns in one line."""
    system = Astrobee(steps=40)
    with pytest.warns(ReferenceWarning, match="did not converge") as caught:
        ref = solve_reference(system, iterations=20)
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    assert not ref.converged and ref.solver == "L-BFGS" and ref.iterations > 0
    assert ref.gradient_norm == pytest.approx(float(_autograd_gradient(system, ref.feedforward).norm()), rel=1e-9)
    record = ref.record()
    assert {"gradient_norm", "initial_gradient_norm", "iterations", "solver", "converged"} <= set(record)


def test_bad_solver_settings_are_refused_in_one_line():
    with pytest.raises(ValueError, match="solver='ipopt'"):
        solve_reference(Unicycle(steps=10), solver="ipopt")
    with pytest.raises(ValueError, match=r"rtol=2\.0"):
        solve_reference(Unicycle(steps=10), rtol=2.0)
