"""The two baselines of risk_control.algorithms.baselines: Rockafellar–Uryasev joint descent and exact max."""
from __future__ import annotations

import math

import pytest
import torch

from problems import open_loop
from risk_control.algorithms.baselines import BaselineStep, ExactMax, RockafellarUryasev, value_at_risk
from risk_control.algorithms.methods import METHODS, TrainingMethod, make_method
from risk_control.engines import weighted_gradient
from risk_control.risk import Communicator, CVaR
from risk_control.simulation import NoiseSource, simulate
from risk_control.simulation.reference import solve_reference
from risk_control.systems import Unicycle

N = 100          # training paths; with ALPHA = 0.2, αN = 20 is an integer, so VaR and CVaR are exact
ALPHA = 0.2


@pytest.fixture(scope="module")
def problem():
    """A tiny unicycle (20 steps, float64) with its reference: small enough for hundreds of steps."""
    system = Unicycle(steps=20)
    ref = solve_reference(system, iterations=30, solver="lbfgs")   # the reference its steps were set on
    noise = NoiseSource.for_system(system, 7).increments(0, N)
    return system, ref, noise


_policy = open_loop


def _oracles(system, policy, noise):
    def gradient(weights):
        return weighted_gradient(system, policy, noise, weights)

    def costs():
        with torch.no_grad():
            return simulate(system, policy, noise)

    return gradient, costs


def _top_mean(costs: torch.Tensor, alpha: float) -> float:
    """CVaR_α of N equally likely costs when αN is an integer k: the mean of the k largest."""
    k = round(alpha * costs.numel())
    return float(torch.sort(costs, descending=True).values[:k].mean())


def _ru(policy, policy_lr: float, t0: float, t_lr: float):
    """RU with SGD: a group for (v, λ) (its Riesz gradients are in the hundreds, hence a small
    step) and one for t, whose step the tests decay by hand."""
    threshold = torch.tensor(t0, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.SGD([{"params": [policy.feedforward, policy.gain], "lr": policy_lr},
                                 {"params": [threshold], "lr": t_lr}])
    return RockafellarUryasev(policy, optimizer, ALPHA, threshold, N), optimizer


def test_ru_gradients_are_those_of_the_rockafellar_uryasev_objective(problem):
    """With the step sizes at 0, RU leaves in .grad the Riesz gradient of F(u, t) = t + E[(J − t)+]/α
    in u and ∂F/∂t = 1 − P(J > t)/α in t, as autograd gives them from F's formula."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    policy.gain.data.fill_(0.05)  # a nonzero gain: the λ-gradient is checked too
    gradient, costs = _oracles(system, policy, noise)
    t0 = value_at_risk(costs().costs, 0.5)  # half the paths above t: many weights are nonzero
    runner, _ = _ru(policy, 0.0, t0, 0.0)
    runner.step(gradient, costs)
    got = (policy.feedforward.grad.clone(), policy.gain.grad.clone(), runner.threshold.grad.clone())

    reference_policy = _policy(system, ref)
    reference_policy.gain.data.fill_(0.05)
    t = torch.tensor(t0, dtype=torch.float64, requires_grad=True)
    J = simulate(system, reference_policy, noise).costs
    F = t + torch.relu(J - t).mean() / ALPHA
    g_v, g_l, g_t = torch.autograd.grad(F, (reference_policy.feedforward, reference_policy.gain, t))
    want = reference_policy.riesz([g_v, g_l])
    torch.testing.assert_close(got[0], want[0], rtol=1e-9, atol=1e-12)  # float64: same sums, reordered
    torch.testing.assert_close(got[1], want[1], rtol=1e-9, atol=1e-12)
    assert float(got[2]) == pytest.approx(float(g_t), abs=1e-12)


def test_ru_threshold_converges_to_the_var_and_the_objective_to_the_cvar(problem):
    """With the policy frozen, t descends F(t) = t + E[(J − t)+]/α from above every cost and stops
    where exactly αN costs exceed it (P(J > t) = α: t is a VaR); there F(t) = CVaR_α(J), the mean of
    the αN largest costs (Rockafellar & Uryasev 2000, Thm 1)."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    gradient, costs = _oracles(system, policy, noise)
    J = costs().costs
    spread = float(J.max() - J.min())
    runner, optimizer = _ru(policy, 0.0, float(J.max()) + 0.1 * spread, spread / 10)
    for _ in range(120):  # a decaying step (x0.95 per step) travels 2 spreads in all, then stops
        step = runner.step(gradient, costs)
        optimizer.param_groups[1]["lr"] *= 0.95
    above = float((J > runner.threshold.detach()).double().mean())
    assert above == pytest.approx(ALPHA, abs=1.0 / N)  # at most one path off the flat piece of F
    cvar = _top_mean(J, ALPHA)
    objective = runner.objective(J)
    assert objective >= cvar - 1e-9 * abs(cvar)  # CVaR is F's minimum
    assert objective == pytest.approx(cvar, rel=1e-3)
    assert isinstance(step, BaselineStep) and "threshold" in step.scalars()


def test_ru_joint_descent_lowers_the_risk_and_ends_at_the_var_of_its_final_costs(problem):
    """Training (u, t) jointly lowers CVaR_α of the training costs, and at the end t satisfies the
    optimality condition P(J(u_final) > t) ≈ α, with F(u_final, t) ≈ CVaR_α(J(u_final))."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    gradient, costs = _oracles(system, policy, noise)
    J0 = costs().costs
    runner, optimizer = _ru(policy, 1e-4, value_at_risk(J0, ALPHA), 0.1 * float(J0.std()))
    for i in range(100):
        runner.step(gradient, costs)
        if i >= 60:  # t tracks the moving VaR first, then settles as its step decays
            optimizer.param_groups[1]["lr"] *= 0.95
    J = costs().costs
    assert _top_mean(J, ALPHA) < 0.95 * _top_mean(J0, ALPHA)  # a clear decrease, not rounding
    above = float((J > runner.threshold.detach()).double().mean())
    assert above == pytest.approx(ALPHA, abs=4.0 / N)  # t lags the last policy steps by a few paths
    assert runner.objective(J) == pytest.approx(_top_mean(J, ALPHA), rel=2e-2)


def test_exact_max_uses_the_maximiser_and_lowers_the_risk(problem):
    """Each step's ζ is feasible (0 ≤ ζ ≤ 1/α, E[ζ] = 1) and attains E[ζ J] = CVaR_α(J), the mean of
    the αN largest costs, at u_n; the steps lower the training CVaR."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    gradient, costs = _oracles(system, policy, noise)
    J0 = costs().costs
    runner = ExactMax(policy, torch.optim.SGD(policy.parameters(), lr=1e-4), CVaR(ALPHA), N)  # 3e-4 diverges
    for _ in range(60):
        step = runner.step(gradient, costs)
        zeta = step.zeta
        assert float(zeta.min()) >= 0.0 and float(zeta.max()) <= 1.0 / ALPHA + 1e-12
        assert float(zeta.mean()) == pytest.approx(1.0, abs=1e-12)
        assert step.objective == pytest.approx(_top_mean(step.costs, ALPHA), rel=1e-12)
        assert step.risk == pytest.approx(step.objective, rel=1e-12)
        assert step.zeta_at_upper == round(ALPHA * N)  # αN integer: exactly αN paths at 1/α
    assert _top_mean(costs().costs, ALPHA) < 0.95 * _top_mean(J0, ALPHA)


def test_value_at_risk_is_the_ceil_alpha_n_largest():
    """VaR_α of 1..10 at α = 0.25 is the ⌈2.5⌉ = 3rd largest, 8."""
    assert value_at_risk(torch.arange(1.0, 11.0), 0.25) == 8.0


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, math.nan])
def test_ru_refuses_alpha_outside_the_open_unit_interval(problem, alpha):
    """α must lie in (0, 1): at α = 1, ∂F/∂t = 1 − P(J > t) ≥ 0 sends t to −∞."""
    system, ref, _ = problem
    policy = _policy(system, ref)
    t = torch.zeros((), dtype=torch.float64, requires_grad=True)
    with pytest.raises(ValueError, match="alpha"):
        RockafellarUryasev(policy, torch.optim.SGD([t, *policy.parameters()], lr=0.1), alpha, t, N)


def test_ru_refuses_a_threshold_the_optimizer_does_not_hold(problem):
    """A threshold outside the optimizer would never move; that is refused up front."""
    system, ref, _ = problem
    policy = _policy(system, ref)
    t = torch.zeros((), dtype=torch.float64, requires_grad=True)
    with pytest.raises(ValueError, match="does not hold threshold"):
        RockafellarUryasev(policy, torch.optim.SGD(policy.parameters(), lr=0.1), ALPHA, t, N)


@pytest.mark.parametrize("name", ["gda", "ru", "exact"])
def test_every_method_builds_from_the_one_signature_steps_and_restores(problem, name):
    """METHODS maps each name to a TrainingMethod built from the trainer's one call; a step moves the
    iteration and ζ, and load_state_dict(state_dict()) restores ζ, the iteration and (RU) the threshold."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    gradient, costs = _oracles(system, policy, noise)
    method = make_method(name, policy, lambda groups: torch.optim.SGD(groups, lr=1e-6), policy.parameter_groups(),
                         CVaR(ALPHA), N, beta=0.5, cost_oracle=costs)
    assert isinstance(method, METHODS[name]) and isinstance(method, TrainingMethod) and method.name == name
    assert method.step_groups == 2 and method.n_total == N and method.zeta.shape == (N,)
    saved = method.state_dict()
    step = method.step(gradient, costs)
    assert method.iteration == 1 and step.zeta.shape == (N,) and not torch.equal(method.zeta, saved["zeta"])
    method.load_state_dict(saved)
    assert method.iteration == 0 and torch.equal(method.zeta, saved["zeta"])
    if name == "ru":
        assert torch.equal(method.threshold.detach(), saved["threshold"])
    method.load_state_dict(saved, iteration=5)
    assert method.iteration == 5


def test_the_baselines_refuse_a_sharded_run(problem):
    """Only GDA runs under torchrun: building a baseline with a 2-process communicator raises."""
    system, ref, _ = problem
    policy = _policy(system, ref)
    for name in ("ru", "exact"):
        with pytest.raises(ValueError, match=f"method={name} runs in one process"):
            make_method(name, policy, torch.optim.SGD, policy.parameter_groups(), CVaR(ALPHA), N, beta=0.5,
                        communicator=Communicator(0, 2), cost_oracle=lambda: None)
    with pytest.raises(ValueError, match="method='sgd'; expected one of gda, ru, exact"):
        make_method("sgd", policy, torch.optim.SGD, policy.parameter_groups(), CVaR(ALPHA), N, beta=0.5)


@pytest.mark.parametrize("name", ["ru", "exact"])
def test_a_baseline_step_weighs_the_gradient_by_its_own_simulation(problem, name):
    """One iteration simulates the N paths once: the gradient oracle gets a function of the costs,
    not a tensor, and calls it with J(u_n) of its own rollout; the step's ζ is the tail of exactly
    those costs (exact: CVaR's maximiser, RU: 1{J > t}/α), and no cost oracle is needed."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    gradient, costs = _oracles(system, policy, noise)
    method = make_method(name, policy, lambda groups: torch.optim.SGD(groups, lr=1e-6), policy.parameter_groups(),
                         CVaR(ALPHA), N, beta=0.5, cost_oracle=costs)
    handed = []

    def recording(weights):
        handed.append(weights)
        return gradient(weights)

    t = float(method.threshold.detach()) if name == "ru" else None
    step = method.step(recording, cost_oracle=None)
    assert len(handed) == 1 and callable(handed[0])
    J = simulate(system, _policy(system, ref), noise).costs.detach()
    torch.testing.assert_close(step.costs, J, rtol=1e-10, atol=0)
    want = CVaR(ALPHA).argmax(step.costs) if name == "exact" else (step.costs > t).double() / ALPHA
    assert torch.equal(step.zeta, want)


@pytest.mark.parametrize("name", ["ru", "exact"])
def test_a_baseline_refuses_non_finite_costs_before_it_steps(problem, name):
    """Costs that are not finite stop the step in one line before the optimizer moves the policy."""
    system, ref, noise = problem
    policy = _policy(system, ref)
    gradient, costs = _oracles(system, policy, noise)
    method = make_method(name, policy, lambda groups: torch.optim.SGD(groups, lr=1e-3), policy.parameter_groups(),
                         CVaR(ALPHA), N, beta=0.5, cost_oracle=costs)

    def poisoned(weights):
        rollout = gradient(weights)
        rollout.costs[3] = math.nan
        return rollout

    before = [p.detach().clone() for p in policy.params()]
    with pytest.raises(ValueError, match="1 of 100 path costs are not finite"):
        method.step(poisoned)
    assert all(torch.equal(p.detach(), b) for p, b in zip(policy.params(), before))
