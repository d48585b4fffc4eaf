"""GDA learns: risk-averse training lowers the tail, and reaches a known optimum on a tiny problem."""
from __future__ import annotations

import math

import pytest
import torch
from scipy import optimize, stats

from risk_control.algorithms.gda import GDA
from risk_control.engines import weighted_gradient
from risk_control.policy import Policy
from risk_control.risk import CVaR, Expectation
from risk_control.simulation import NoiseSource, simulate
from risk_control.simulation.reference import solve_reference
from risk_control.systems import System, Unicycle


class ScalarFeedback(System):
    """dX = u dt + σ dW, X0 = 0, J = c_λ λ² + c_v∫v² + X_T².

    With u = v + λX and v = 0, X_T is Gaussian with variance
    V(λ) = σ² Δt Σ_j (1 + λΔt)^{2j}, so ρ(X_T²) = V(λ) ρ(χ²₁) for any coherent ρ
    (positive homogeneity): every ρ trades the same variance against c_λ λ², with
    its own weight k_ρ = ρ(χ²₁). CVaR_0.05 weighs the variance ~6× more than the
    mean does, so its optimal gain is stronger. That is the known answer.
    """

    state_dim = control_dim = noise_dim = 1
    noise_type = "additive"

    def __init__(self, steps: int = 10, sigma: float = 1.0):
        super().__init__(horizon=1.0, steps=steps, x0=[0.0], feedforward_weight=1.0, gain_weight=0.05)
        self.register_buffer("sigma", torch.full((1, 1), sigma, dtype=torch.float64))

    def drift(self, t, x, u):
        return u

    def diffusion(self, t, x):
        return self.sigma

    def running_cost(self, t, x, u, x_ref):
        return x.new_zeros(x.shape[0])

    def terminal_cost(self, x, x_ref):
        return x[:, 0].square()


def _variance(gain: float, system: ScalarFeedback) -> float:
    dt = system.dt
    return float(system.sigma) ** 2 * dt * sum((1 + gain * dt) ** (2 * j) for j in range(system.steps))


def _train(system, risk, noise, iterations, lr, beta):
    policy = Policy.zeros(system.steps, 1, 1, system.horizon)
    gda = GDA(policy, torch.optim.Adam(policy.parameters(), lr=lr), risk, noise.shape[1], beta=beta)
    for _ in range(iterations):
        gda.step(lambda w: weighted_gradient(system, policy, noise, w))
    return policy


def test_gda_reaches_known_optimal_gain_and_cvar_tightens_the_tail():
    """On the scalar problem, GDA's gain matches (a) the exact minimiser of the
    sample-average ρ (found by a scalar solver on the same scenarios) and (b) the
    population optimum from the closed-form variance; CVaR_0.05 gives a stronger
    gain than the mean and a lower out-of-sample tail probability P(|X_T| > 1.5),
    with non-overlapping 95% intervals."""
    torch.manual_seed(0)
    system = ScalarFeedback()
    n_train = 4096
    noise = NoiseSource.for_system(system, seed=3).increments(0, n_train)
    fresh = NoiseSource.for_system(system, seed=4).increments(0, 200_000)
    q95 = stats.chi2.ppf(0.95, 1)
    # CVaR_0.05(χ²₁) = E[χ² | χ² > q95] = (1 − F_{χ²₃}(q95)) / 0.05, as E[χ²₁ 1{χ²₁>q}] = P(χ²₃ > q).
    weights = {"mean": 1.0, "cvar": stats.chi2.sf(q95, 3) / 0.05}
    risks = {"mean": Expectation(), "cvar": CVaR(0.05)}
    gains, tails = {}, {}
    for key, risk in risks.items():
        policy = _train(system, risk, noise, iterations=300, lr=0.05, beta=5.0)
        gain = float(policy.gain.detach())

        def saa_objective(g, risk=risk):
            p = Policy.zeros(system.steps, 1, 1, system.horizon)
            p.gain.data.fill_(g)
            p.feedforward.data.copy_(policy.feedforward.data)
            with torch.no_grad():
                return float(risk.value(simulate(system, p, noise).costs))

        saa = optimize.minimize_scalar(saa_objective, bounds=(-10, 0), method="bounded",
                                       options={"xatol": 1e-6}).x
        population = optimize.minimize_scalar(
            lambda g: system.gain_weight * g * g + weights[key] * _variance(g, system),
            bounds=(-10, 0), method="bounded").x
        # 0.03: GDA's stationary point vs the scalar solver's (seen: 3e-8 for the mean, 0.01 for
        # CVaR, where the sample ρ has kinks and ζ still moves between tail samples).
        assert gain == pytest.approx(saa, abs=0.03), (key, gain, saa)
        # 8%: 4096 scenarios estimate CVaR_0.05 from ~200 tail samples (a few % relative s.e.;
        # seen: 1% for the mean, 3% for CVaR).
        assert gain == pytest.approx(population, rel=0.08), (key, gain, population)
        gains[key] = gain
        with torch.no_grad():
            p = Policy.zeros(system.steps, 1, 1, system.horizon)
            p.gain.data.fill_(gain)
            xt = simulate(system, p, fresh).terminal.sqrt()
        hits = int((xt > 1.5).sum())
        tails[key] = stats.binomtest(hits, xt.numel()).proportion_ci(method="wilson")
    assert gains["cvar"] < gains["mean"] < 0
    assert tails["cvar"].high < tails["mean"].low


@pytest.mark.slow
def test_cvar_policy_collides_less_than_risk_neutral_on_unicycle():
    """Unicycle preset at the tuned settings (conf/reproduce.yaml): trained on 2000 scenarios,
    the CVaR_0.05 policy collides less than the α = 1 policy on 2·10^5 fresh paths, with
    non-overlapping 95% Wilson intervals."""
    torch.set_num_threads(1)  # one thread is faster than two on a shared 2-core machine
    reference = solve_reference(Unicycle())
    system = Unicycle().to(torch.float32)
    n_train, n_eval = 2000, 200_000
    noise = NoiseSource.for_system(system, seed=1).increments(0, n_train, dtype=torch.float32)
    rates = {}
    for alpha in (1.0, 0.05):
        policy = Policy(reference.feedforward.float(), reference.states.float(), system.horizon)
        optimizer = torch.optim.Adam(policy.parameters(), lr=0.02, betas=(0.9, 0.99))
        # β = 0.1: with β = 1 the first CVaR steps chase the tail too hard (collisions jump to ~90%).
        gda = GDA(policy, optimizer, CVaR(alpha), n_train, beta=0.1)
        for _ in range(300):
            gda.step(lambda w: weighted_gradient(system, policy, noise, w, engine="adjoint"))
        hits = 0
        with torch.no_grad():
            for _, _, dw in NoiseSource.for_system(system, seed=12).chunks(n_eval, 50_000, dtype=torch.float32):
                hits += int(simulate(system, policy, dw).collided.sum())
        rates[alpha] = stats.binomtest(hits, n_eval).proportion_ci(method="wilson")
    assert rates[0.05].high < rates[1.0].low, rates
    assert math.isfinite(rates[1.0].high)
