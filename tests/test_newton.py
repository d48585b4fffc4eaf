"""The stagewise Newton solver of the reference problem (risk_control/simulation/newton.py).

Its pieces against known answers: the costate gradient against autograd, the Riccati step against
the dense shifted Newton step −(H + σI)⁻¹∇F and its count of negative pivots against H's spectrum
(H from autograd, float64), the batched line search against one rollout per step length; then the
solve: it ends at a point whose gradient, recomputed independently by autograd, passes the
first-order test, and its result does not depend on torch's thread count, on a second run, on the
other problems of the batch, or on the batched (autonomous) derivatives.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from risk_control.simulation import newton
from risk_control.simulation.derivatives import dynamics_hessian
from risk_control.simulation.reference import ReferenceWarning, reference_cost, solve_reference, starts_line
from risk_control.systems import Astrobee, Unicycle
from risk_control.systems.base import System


def _costs(system, scale=1.0):
    """The reference problem's ℓ_x, φ and ρ (the obstacle weight scaled by ``scale``)."""
    stage = lambda x, rows: system.dt * scale * system.reference_running_cost(x)  # noqa: E731
    return newton._Costs(stage, system.reference_terminal_cost, system.dt * system.feedforward_weight)


def _autograd_gradient(system, v):
    w = v.detach().clone().double().requires_grad_(True)
    cost, _ = reference_cost(system, w)
    return torch.autograd.grad(cost, w)[0]


def _model(system, v):
    """The LQ model at v (S, m): ∂b/∂z, ∇ℓ, the Lagrangian's Hessian W, ∇φ, ∇²φ and ∇F (batch of 1)."""
    with torch.no_grad():
        states = newton._rollout(system, v[None])
    jac, l_grad, l_hess, t_grad, t_hess = newton._derivatives(system, v[None], states, _costs(system),
                                                             torch.arange(1))
    p, grad = newton._costates(system.dt, system.state_dim, jac, l_grad, t_grad)
    lag = l_hess + system.dt * dynamics_hessian(system, states[:, :-1], v[None],
                                                        torch.as_tensor(p[:, 1:])).numpy()
    return jac, l_grad, lag, t_grad, t_hess, grad


def _dense_hessian(system, v):
    return torch.autograd.functional.hessian(lambda w: reference_cost(system, w)[0], v).reshape(
        v.numel(), -1).numpy()


def test_the_costates_give_the_gradient_that_autograd_gives():
    """∇_v F = 2ρv + B_kᵀ p_{k+1} from the costate recursion equals autograd's ∇F to 1e-12 (relative)."""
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


def _riccati(system, v, shift):
    jac, l_grad, lag, t_grad, t_hess, grad = _model(system, v)
    K, slope, negative = newton._riccati(newton._lq_model(system.dt, system.state_dim, jac, lag, l_grad),
                                         t_grad, t_hess, np.array([shift]))
    n, dx, steps = system.state_dim, np.zeros(system.state_dim), []
    for k in range(system.steps):   # δu_k = d_k + K_k δx_k through the linearised dynamics
        steps.append(K[0, k, :, n] + K[0, k, :, :n] @ dx)
        dx = dx + system.dt * (jac[0, k, :, :n] @ dx + jac[0, k, :, n:] @ steps[-1])
    return np.concatenate(steps), float(slope[0]), int(negative[0]), grad[0].ravel()


@pytest.mark.parametrize("shift", [0.0, 0.7])
def test_the_riccati_step_is_the_dense_shifted_newton_step(shift):
    """At a point where ∇²F ≻ 0 the recursion's step, propagated through the linearised dynamics,
    equals −(H + σI)⁻¹∇F with H the dense autograd Hessian (float64), and its slope is ∇Fᵀd."""
    system = _Pendulum()
    v = 0.3 * torch.sin(torch.arange(system.steps, dtype=torch.float64))[:, None]
    hessian = _dense_hessian(system, v) + shift * np.eye(system.steps)
    step, slope, negative, gradient = _riccati(system, v, shift)
    assert np.linalg.eigvalsh(hessian)[0] > 0 and negative == 0
    dense = -np.linalg.solve(hessian, gradient)
    assert np.abs(step - dense).max() <= 1e-9 * np.abs(dense).max()
    assert slope == pytest.approx(float(gradient @ dense), rel=1e-9)


def test_the_negative_pivots_count_the_hessians_eigenvalues_below_the_shift():
    """Sylvester's law of inertia: with the shift −c the recursion's Q_uu have as many eigenvalues
    ≤ 0 as the dense Hessian of F (an indefinite one, an Astrobee path) has eigenvalues below c."""
    system = Astrobee(steps=25, horizon=7.5)
    torch.manual_seed(1)
    v = 0.3 * torch.randn(system.steps, system.control_dim, dtype=torch.float64)
    spectrum = np.linalg.eigvalsh(_dense_hessian(system, v))
    negatives = int((spectrum < 0).sum())
    assert negatives > 0
    for k in (negatives, 5, 49):   # c halfway between the k-th and (k+1)-th eigenvalue, a clear gap
        assert spectrum[k] - spectrum[k - 1] > 1.0
        assert _riccati(system, v, -0.5 * (spectrum[k - 1] + spectrum[k]))[2] == k


def test_the_batched_line_search_is_one_rollout_per_step_length():
    """Each α's path of the batched line search is the feedback rollout u = v + α d + K (x̂ − x)
    taken alone (to rounding), its F is F of that path, and it is what a plain rollout of its
    controls gives (the next iteration's states)."""
    system = Astrobee(steps=40)
    costs = _costs(system)
    torch.manual_seed(2)
    v = 0.1 * torch.randn(2, system.steps, system.control_dim, dtype=torch.float64)
    x = newton._rollout(system, v)
    K = 0.01 * np.random.default_rng(0).normal(size=(2, system.steps, system.control_dim, system.state_dim + 1))
    K[..., :system.state_dim] *= 0.01   # a mild feedback: the closed loop stays near v
    rows = torch.arange(2)
    values, controls, states = newton._line_search(system, v, x, K, costs, rows)
    n, gains = system.state_dim, torch.as_tensor(K)
    for a, alpha in enumerate(newton.ALPHAS):
        xh, path = system.x0.expand(2, -1), [system.x0.expand(2, -1)]
        for k in range(system.steps):
            u = v[:, k] + alpha * gains[:, k, :, n] + (gains[:, k, :, :n] @ (xh - x[:, k])[..., None])[..., 0]
            xh = xh + system.dt * system.drift(k * system.dt, xh, u)
            path.append(xh)
        assert torch.allclose(states[:, a], torch.stack(path, dim=1), rtol=1e-12, atol=1e-12)
        assert torch.equal(newton._rollout(system, controls[:, a]), states[:, a])
        assert np.allclose(values[:, a], newton._total_cost(states[:, a], controls[:, a], costs, rows).numpy(),
                           rtol=1e-12)


def test_a_problems_solve_does_not_depend_on_the_others_and_margin_stops_the_far_behind():
    """Two starts solved together give each one's solve alone (bit for bit); a start whose F is
    far above the other's stops after PRUNE_AFTER iterations under ``margin`` (not converged)."""
    system = Unicycle(steps=30)
    costs = _costs(system)
    torch.manual_seed(3)
    v0 = 0.2 * torch.randn(2, system.steps, 1, dtype=torch.float64)
    solve = lambda v, **kw: newton.newton_solve(system, v, costs.state, costs.terminal, costs.weight,  # noqa: E731
                                                rtol=1e-8, max_iterations=40, **kw)
    both = solve(v0)
    for b in range(2):
        alone = solve(v0[b:b + 1])
        assert torch.equal(alone.controls[0], both.controls[b]) and alone.iterations[0] == both.iterations[b]
    behind = lambda x, rows: costs.state(x, rows) + 10.0 * (rows == 1).to(x.dtype)[:, None, None]  # noqa: E731
    pruned = newton.newton_solve(system, v0, behind, costs.terminal, costs.weight, rtol=1e-8, max_iterations=40,
                                 margin=0.25)
    assert pruned.converged[0] and not pruned.converged[1] and pruned.iterations[1] == newton.PRUNE_AFTER
    assert torch.equal(pruned.controls[0], both.controls[0])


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
        lbfgs = solve_reference(system, solver="lbfgs")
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
    """The L-BFGS solve of a short Astrobee, capped at 20 iterations a stage, is an iterate:
    the record says so (its ‖∇F‖ is autograd's at v_ref), and the solve warns in one line."""
    system = Astrobee(steps=40)
    with pytest.warns(ReferenceWarning, match="did not converge") as caught:
        ref = solve_reference(system, iterations=20, solver="lbfgs")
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
    system = Unicycle(steps=10)
    with pytest.raises(ValueError, match=r"control_weight=0\.0"):
        newton.newton_solve(system, torch.zeros(1, 10, 1, dtype=torch.float64), lambda x, rows: x[..., 0],
                            system.reference_terminal_cost, 0.0)
