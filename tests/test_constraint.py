"""The chance constraint CVaR_ε(G) ≤ 0 (docs/method.md §7): the margin G against its defining
formula and its bounds (G ≥ the worst margin, so every colliding path has G > 0), every engine's
gradient of E[w G] against float64 finite differences to 1e-8 for a constant gain and a gain
schedule, on both presets and a user's System; the players' update rules (the exact ξ is CVaR's
maximiser, μ's step); and the settings' one-line errors.
"""
import math

import pytest
import torch

from risk_control.algorithms.constraint import ChanceConstraint
from risk_control.engines import EAGER_ENGINES, weighted_gradient
from risk_control.feedback import TimeVaryingFeedback
from risk_control.policy import Policy
from risk_control.risk import CVaR
from risk_control.simulation import NoiseSource, fast_rollout, simulate
from risk_control.systems import Astrobee, Obstacles, Unicycle
from risk_control.systems.margin import FLOOR, check_temperature, margin_system, margins

from problems import DoubleIntegrator

F64 = torch.float64
STEPS, N_PATHS, TAU = 30, 24, 0.05


def _problem(name: str, feedback: str = "linear", seed: int = 0):
    """(system, policy, noise): a stabilising gain (perturbed) around a noise-free reference, and
    discs placed just off the reference, so that the noise decides which paths touch them."""
    if name == "unicycle":
        system = Unicycle(steps=STEPS, noise_scale=(0.02, 0.02, 0.04)).to(F64)
        v_scale, radius, gap = 0.02, 0.4, 0.06
        gain = torch.tensor([[0.0, -0.5, -1.0]], dtype=F64)
    elif name == "user":   # a user's System (tests/problems.py): the margin system subclasses its class
        system = DoubleIntegrator(steps=STEPS, noise=0.05).to(F64)
        v_scale, radius, gap = 0.05, 0.3, 0.04
        gain = -torch.tensor([[1.0, 0, 1.5, 0], [0, 1.0, 0, 1.5]], dtype=F64)
    else:
        system = Astrobee(steps=STEPS).to(F64)
        v_scale, radius, gap = torch.tensor([0.01, 0.01, 1e-4], dtype=F64), 0.15, 0.05
        gain = -torch.tensor([[0.05, 0, 0, 0.5, 0, 0], [0, 0.05, 0, 0, 0.5, 0], [0, 0, 0.01, 0, 0, 0.05]], dtype=F64)
    g = torch.Generator().manual_seed(seed)
    m, n = system.control_dim, system.state_dim
    v = v_scale * torch.randn(STEPS, m, generator=g, dtype=F64)
    if name != "unicycle":   # along the corridor: accelerate, then brake
        push = 0.064 if name == "astrobee" else 0.5
        v[: STEPS // 2, 0] += push
        v[STEPS // 2:, 0] -= push
    free = Policy(v, torch.zeros(STEPS + 1, n, dtype=F64), system.horizon)
    with torch.no_grad():
        reference = simulate(system, free, torch.zeros(STEPS, 1, system.noise_dim, dtype=F64),
                             keep_states=True).states[:, 0]
    centres = system.position(reference[[STEPS // 4, STEPS // 2, 3 * STEPS // 4]])
    discs = [[float(cx), float(cy) + sign * (radius + gap), radius]
             for (cx, cy), sign in zip(centres.tolist(), (1, -1, 1))]
    system = system.with_obstacles(Obstacles(discs, y_max=system.obstacles.y_max).to(F64))
    gain = gain * (1.0 + 0.1 * torch.randn(m, n, generator=g, dtype=F64))
    if feedback == "linear":
        policy = Policy(v, reference, system.horizon, gain=gain)
    else:
        module = TimeVaryingFeedback(n, m, system.horizon, segments=4, interpolation="linear", dtype=F64)
        with torch.no_grad():
            module.gains.copy_(gain * (1.0 + 0.1 * torch.randn(module.gains.shape, generator=g, dtype=F64)))
        policy = Policy(v, reference, system.horizon, feedback=module)
    noise = NoiseSource.for_system(system, seed).increments(0, N_PATHS, dtype=F64)
    return system, policy, noise


def _direct_margins(system, states: torch.Tensor, tau: float) -> torch.Tensor:
    """G from its definition, on states (S+1, N, n): every disc's and the wall's g at every grid time."""
    p = system.position(states)                                              # (S+1, N, 2)
    obstacles = system.obstacles
    d2 = ((p[..., None, :] - obstacles.centers) ** 2).sum(-1) / obstacles.effective_radii ** 2
    g = torch.cat([1.0 - d2, (p[..., 1:] ** 2 / obstacles.y_max ** 2 - 1.0).clamp(max=1.0)], dim=-1)
    terms = torch.cat([(g / tau).movedim(1, 0).reshape(states.shape[1], -1),
                       torch.full((states.shape[1], 1), FLOOR / tau, dtype=states.dtype)], dim=1)
    return tau * torch.logsumexp(terms, dim=1), g.amax(dim=(0, 2))


def _objective(system, policy, noise, weights, v, gain_params) -> float:
    trial = Policy(v, policy.reference, policy.horizon, feedback=_with_params(policy, gain_params))
    with torch.no_grad():
        states = simulate(system, trial, noise, keep_states=True).states
    return float((weights * _direct_margins(system, states, TAU)[0]).mean())


def _with_params(policy, params):
    import copy

    module = copy.deepcopy(policy.feedback)
    with torch.no_grad():
        for p, value in zip(module.parameters(), params):
            p.copy_(value)
    return module


@pytest.mark.parametrize("name", ["unicycle", "astrobee", "user"])
def test_margin_is_its_formula_and_bounds_the_worst_margin(name):
    """The margin system's G equals τ log(Σ_k Σ_j e^{g/τ} + e^{−1/τ}) computed from the states to
    1e-12; max(max g, −1) ≤ G ≤ that + τ log(terms); every path that collides has G > 0; and the
    margin system keeps the dynamics (its paths' states are the system's)."""
    system, policy, noise = _problem(name)
    margin = margin_system(system, TAU)
    with torch.no_grad():
        states = simulate(system, policy, noise, keep_states=True)
        fast = fast_rollout(margin, policy, noise)
        slow = simulate(margin, policy, noise, keep_states=True)
    got = margins(fast.costs, margin)
    want, worst = _direct_margins(system, states.states, TAU)
    assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert torch.allclose(margins(slow.costs, margin), want, rtol=1e-12, atol=1e-12)
    assert torch.equal(slow.states, states.states)
    terms = (STEPS + 1) * (system.obstacles.radii.numel() + 1) + 1
    assert bool((got >= torch.clamp(worst, min=FLOOR) - 1e-12).all())
    assert bool((got <= torch.clamp(worst, min=FLOOR) + TAU * math.log(terms) + 1e-12).all())
    assert 0 < int(states.collided.sum()) < N_PATHS, "a mix of colliding and free paths"
    assert bool((got[states.collided] > 0).all())


@pytest.mark.parametrize("feedback", ["linear", "time_varying"])
@pytest.mark.parametrize("name", ["unicycle", "astrobee", "user"])
def test_every_engine_gives_the_margins_gradient(name, feedback):
    """∂ E[w G] / ∂(v, λ) by the adjoint, reverse and pathwise engines on the margin system with the
    weights w τ / J_G agree to 1e-8 relative with one another and with a fourth-order central
    difference of E[w G] computed from its definition, in float64, along random directions."""
    system, policy, noise = _problem(name, feedback)
    margin = margin_system(system, TAU)
    weights = 0.1 + torch.rand(N_PATHS, generator=torch.Generator().manual_seed(3), dtype=F64)
    with torch.no_grad():
        costs = fast_rollout(margin, policy, noise).costs
    grads = {}
    for engine in EAGER_ENGINES:
        for p in policy.params():
            p.grad = None
        weighted_gradient(margin, policy, noise, weights * TAU / costs, engine=engine)
        grads[engine] = [p.grad.clone() for p in policy.params()]
    params = [p.detach().clone() for p in policy.params()]
    g = torch.Generator().manual_seed(11)
    h = 1e-4
    for _ in range(3):
        direction = [torch.randn(p.shape, generator=g, dtype=F64) * p.abs() for p in params]
        def f(t):
            moved = [p + t * d for p, d in zip(params, direction)]
            return _objective(system, policy, noise, weights, moved[0], moved[1:])
        fd = (-f(2 * h) + 8 * f(h) - 8 * f(-h) + f(-2 * h)) / (12 * h)
        for engine, grad in grads.items():
            exact = sum(float((gr * d).sum()) for gr, d in zip(grad, direction))
            assert exact != 0.0
            assert abs(exact - fd) <= 1e-8 * abs(fd), (engine, exact, fd)


def test_the_exact_xi_is_cvars_maximiser_and_mu_is_the_multiplier_step():
    """With beta None, ξ_n = CVaR_ε's tail weights of G_n: E[ξ G] = CVaR_ε(G); μ̂ = max(0, μ + c C)
    with c = penalty · |ρ(J_0)|; ascend sets μ_{n+1} = max(0, μ + κ c C) (κ = 1: μ̂ itself, the
    method of multipliers); the merit term is c max(0, CVaR)."""
    g = torch.Generator().manual_seed(0)
    G = torch.randn(1000, generator=g, dtype=F64) * 0.2 - 0.3
    slow = ChanceConstraint(0.01, 1000, beta=None, penalty=10.0, like=G, integral=0.1)
    slow.assess(G, risk=-2.0)
    slow.ascend(G)
    assert slow.mu == pytest.approx(max(0.0, 0.1 * 20.0 * float(CVaR(0.01).value(G))), rel=1e-12)
    player = ChanceConstraint(0.01, 1000, beta=None, penalty=10.0, like=G, integral=1.0)
    term = player.assess(G, risk=-2.0)
    cvar = float(CVaR(0.01).value(G))
    assert player.scale == 20.0
    assert float((player.xi * G).mean()) == pytest.approx(cvar, rel=1e-12)
    assert float(player.xi.max()) == pytest.approx(100.0) and float(player.xi.mean()) == pytest.approx(1.0)
    assert player.pending["mu"] == pytest.approx(max(0.0, 20.0 * cvar))
    assert term == pytest.approx(20.0 * max(0.0, cvar))
    assert torch.equal(player.descent_weights(), player.pending["mu"] * player.xi)
    player.ascend(G)
    assert player.mu == pytest.approx(max(0.0, 20.0 * cvar))
    # a constraint that holds with room: the multiplier falls to 0, and the merit is ρ's alone
    assert player.assess(G - 1.0, risk=-2.0) == 0.0 and player.pending["mu"] == 0.0


def test_a_finite_beta_is_the_projected_ascent():
    """With beta finite, ξ_{n+1} = P(ξ_n + β G / sd(G)) onto CVaR_ε's dual set; ξ_n is not changed by assess."""
    g = torch.Generator().manual_seed(1)
    G = torch.randn(500, generator=g, dtype=F64)
    player = ChanceConstraint(0.1, 500, beta=0.5, penalty=1.0, like=G)
    player.assess(G, risk=1.0)
    assert torch.equal(player.xi, torch.ones(500, dtype=F64))
    player.ascend(G)
    want = CVaR(0.1).project(1.0 + 0.5 * G / float(G.std(unbiased=False)))
    assert torch.allclose(player.xi, want, rtol=1e-12)
    state = player.state_dict()
    other = ChanceConstraint(0.1, 500, beta=0.5, penalty=1.0, like=G)
    other.load_state_dict(state)
    assert torch.equal(other.xi, player.xi) and other.mu == player.mu and other.scale == player.scale


@pytest.mark.parametrize("kwargs,message", [
    ({"probability": 0.0}, "constraint.probability=0.0 must lie in (0, 1)"),
    ({"probability": 1.0}, "constraint.probability=1.0 must lie in (0, 1)"),
    ({"penalty": -1.0}, "constraint.penalty=-1.0 must be a finite number > 0"),
    ({"beta": float("nan")}, "constraint.beta=nan must be a finite number >= 0, or null"),
    ({"integral": 0.0}, "constraint.integral=0.0 must lie in (0, 1]"),
])
def test_bad_player_settings_are_one_line(kwargs, message):
    args = {"probability": 0.01, "penalty": 1.0, "beta": None, **kwargs}
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ChanceConstraint(args.pop("probability"), 10, like=torch.zeros(1), **args)


def test_temperature_and_obstacles_are_checked():
    """τ below the overflow bound of the dtype, and a system without obstacles, are one line each."""
    system = Unicycle()
    assert check_temperature(system, 0.02, torch.float32) == 0.02
    with pytest.raises(ValueError, match=r"constraint.temperature=0.01 must be >= 0.01\d+ \(exp\(1/τ\) over 805 "
                                         r"terms overflows float32"):
        check_temperature(system, 0.01, torch.float32)
    assert check_temperature(system, 0.01, torch.float64) == 0.01
    bare = Unicycle()
    bare.obstacles = None
    with pytest.raises(ValueError, match="a collision constraint needs obstacles; system unicycle has none"):
        check_temperature(bare, 0.02, torch.float32)
