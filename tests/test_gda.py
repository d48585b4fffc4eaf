"""Tests of risk_control.algorithms.gda: one step of the paper's (γ-modified) GDA against an independent
autograd computation of E[w ∇J] and of the projected ascent (docs/method.md §3), its reports, Adam as
the descent player, checkpoint round trips and input checks."""
import io

import pytest
import torch

from problems import grazing_unicycle
from risk_control.algorithms.gda import GDA
from risk_control.engines import weighted_gradient
from risk_control.policy import Policy
from risk_control.risk import CVaR, Expectation
from risk_control.simulation import NoiseSource, simulate

F64 = torch.float64
N_PATHS, ALPHA = 64, 0.25
ETA = 1e-3   # a small SGD step: the iterate moves, the comparison stays exact
BETA = 0.05  # costs spread over ~0.4..30, so ζ + βJ moves ζ by O(1): the projection is active


def _setup(seed=0):
    """A 40-step unicycle with one disc grazing the straight path (so ~70% of paths collide,
    not all), stronger noise, a nonzero gain; and 64 fixed scenarios."""
    system, policy = grazing_unicycle(steps=40)
    noise = NoiseSource.for_system(system, seed).increments(0, N_PATHS)
    return system, policy, noise


def _cvar_zeta():
    """A feasible, non-uniform ζ for CVaR_0.25: 8 entries at the bound 1/α = 4, the other 56
    equal to 32/56 so that the mean is 1."""
    zeta = torch.full((N_PATHS,), 32.0 / 56.0, dtype=F64)
    zeta[::8] = 1 / ALPHA
    assert float(zeta.mean()) == pytest.approx(1.0, rel=1e-14)
    return zeta


def _independent(system, policy, noise, weights):
    """(J (N,), collided (N,), ∂v, ∂Λ) of mean(weights · J) by autograd through simulate,
    on a copy of the policy: no code of gda.py or gradients.py is involved."""
    copy = Policy(policy.feedforward.detach(), policy.reference, policy.horizon, policy.gain.detach())
    rollout = simulate(system, copy, noise)
    gv, gl = torch.autograd.grad((weights * rollout.costs).mean(), (copy.feedforward, copy.gain))
    return rollout.costs.detach(), rollout.collided, gv, gl


def _oracle(system, policy, noise):
    return lambda weights: weighted_gradient(system, policy, noise, weights)


@pytest.mark.parametrize("gamma", [0.0, 0.1])
def test_one_step_follows_the_paper_rule(gamma):
    """With SGD(η), (v, Λ) moves by exactly −η Riesz(E[ζ(1−γζ) ∇J]), and
    ζ_{n+1} = P(ζ_n + β (1 − 2γζ_n) J_n) with J_n the costs at u_n (simultaneous step).
    γ = 0 is the plain rule; γ = 0.1 with ζ up to 4 makes the weights 2.4 and 0.2 for the top paths."""
    system, policy, noise = _setup()
    zeta0, risk = _cvar_zeta(), CVaR(ALPHA)
    weights = zeta0 * (1 - gamma * zeta0)
    costs0, _, gv, gl = _independent(system, policy, noise, weights)
    v0, l0 = policy.flat_parameters()
    gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=ETA), risk, N_PATHS, BETA, gamma, zeta0)
    record = gda.step(_oracle(system, policy, noise))

    torch.testing.assert_close(policy.feedforward.detach() - v0, -ETA * gv / system.dt, rtol=1e-10, atol=1e-16)
    torch.testing.assert_close(policy.gain.detach() - l0, -ETA * gl, rtol=1e-10, atol=1e-16)
    torch.testing.assert_close(record.costs, costs0, rtol=1e-13, atol=0)
    expected_zeta = risk.project(zeta0 + BETA * (1 - 2 * gamma * zeta0) * costs0)
    torch.testing.assert_close(gda.zeta, expected_zeta, rtol=1e-12, atol=1e-14)
    # the ascent really saw J(u_n): J(u_{n+1}) would give a visibly different ζ
    costs1 = _independent(system, policy, noise, weights)[0]
    late = risk.project(zeta0 + BETA * (1 - 2 * gamma * zeta0) * costs1)
    assert float((late - expected_zeta).abs().max()) > 1e-6
    assert ((gda.zeta >= 0) & (gda.zeta <= 1 / ALPHA + 1e-12)).all()
    assert float(gda.zeta.mean()) == pytest.approx(1.0, rel=1e-12)


def test_gamma_changes_both_players():
    """γ > 0 weights the descent by ζ(1−γζ) and the ascent by (1−2γζ): the γ = 0.1 step
    differs from the plain one on both players (guards against γ being ignored)."""
    results = []
    for gamma in (0.0, 0.1):
        system, policy, noise = _setup()
        gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=ETA), CVaR(ALPHA), N_PATHS, BETA, gamma,
                  _cvar_zeta())
        gda.step(_oracle(system, policy, noise))
        results.append((policy.feedforward.detach().clone(), gda.zeta))
    assert float((results[0][0] - results[1][0]).abs().max()) > 1e-6
    assert float((results[0][1] - results[1][1]).abs().max()) > 1e-3


def test_step_reports():
    """GDAStep: grad_norm = ‖Riesz grad‖_U by hand, step_norm = η·grad_norm (SGD), risk is
    risk.value(J_n) exactly, objective = E[ζ(1−γζ)J], mean cost, collision rate, ζ max and the
    8 entries of ζ_n at 1/α; iteration counts from 0."""
    gamma = 0.1
    system, policy, noise = _setup()
    zeta0, risk = _cvar_zeta(), CVaR(ALPHA)
    weights = zeta0 * (1 - gamma * zeta0)
    costs0, collided0, gv, gl = _independent(system, policy, noise, weights)
    gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=ETA), risk, N_PATHS, BETA, gamma, zeta0)
    record = gda.step(_oracle(system, policy, noise))

    grad_norm = float((system.dt * (gv / system.dt).square().sum() + gl.square().sum()).sqrt())
    assert record.grad_norm == pytest.approx(grad_norm, rel=1e-10)
    assert record.step_norm == pytest.approx(ETA * grad_norm, rel=1e-8)
    assert record.risk == float(risk.value(record.costs))
    assert record.risk == pytest.approx(float(risk.value(costs0)), rel=1e-13)
    assert record.objective == pytest.approx(float((weights * costs0).mean()), rel=1e-12)
    assert record.mean_cost == pytest.approx(float(costs0.mean()), rel=1e-13)
    assert record.collision_rate == float(collided0.double().mean())
    assert 0 < record.collision_rate < 1  # the scenario set has both outcomes
    assert record.zeta_max == 1 / ALPHA and record.zeta_at_upper == 8
    assert torch.equal(record.zeta, zeta0) and record.iteration == 0
    assert set(record.scalars()) == {"grad_norm", "step_norm", "risk", "objective", "mean_cost",
                                     "collision_rate", "zeta_max", "zeta_at_upper"}
    assert gda.step(_oracle(system, policy, noise)).iteration == 1


def test_expectation_keeps_zeta_at_one_and_reports_no_upper():
    """Under the expectation ∂ρ(0) = {1}: ζ stays ≡ 1 and objective = risk = mean cost."""
    system, policy, noise = _setup()
    gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=ETA), Expectation(), N_PATHS, beta=1.0)
    for _ in range(2):
        record = gda.step(_oracle(system, policy, noise))
        assert torch.equal(gda.zeta, torch.ones(N_PATHS, dtype=F64))
        assert record.objective == pytest.approx(record.risk, rel=1e-13)
        assert record.risk == pytest.approx(record.mean_cost, rel=1e-13)


def test_adam_as_descent_player():
    """Adam's first step is −lr·g/(|g| + ε) on the Riesz gradient g, i.e. −lr·sign(g) per
    entry; after 6 steps the CVaR of the training costs has at least halved (seen 12.3 → 1.08)."""
    system, policy, noise = _setup()
    lr = 0.02
    v0, _ = policy.flat_parameters()
    _, _, gv, _ = _independent(system, policy, noise, torch.ones(N_PATHS, dtype=F64))
    gda = GDA(policy, torch.optim.Adam(policy.parameters(), lr=lr), CVaR(ALPHA), N_PATHS, BETA)
    records = [gda.step(_oracle(system, policy, noise))]
    riesz = gv / system.dt
    big = riesz.abs() > 1e-4  # Adam's ε = 1e-8 is negligible beside these entries (seen: all 40, ≥ 0.8)
    assert big.sum() > 30
    torch.testing.assert_close((policy.feedforward.detach() - v0)[big], -lr * riesz.sign()[big], rtol=1e-3, atol=0)
    records += [gda.step(_oracle(system, policy, noise)) for _ in range(5)]
    assert records[-1].risk < 0.5 * records[0].risk, [r.risk for r in records]


def _adam_gda(system, policy):
    return GDA(policy, torch.optim.Adam(policy.parameters(), lr=0.02), CVaR(ALPHA), N_PATHS, BETA, 0.1)


def test_checkpoint_round_trip_is_bitwise():
    """state_dict → torch.save → load_state_dict restores ζ, the iteration and Adam's moments:
    the next step is bitwise identical to the uninterrupted run; restoring ζ and (v, Λ) alone
    is not enough (so the test can tell)."""
    system, policy, noise = _setup()
    gda = _adam_gda(system, policy)
    for _ in range(2):
        gda.step(_oracle(system, policy, noise))
    buffer = io.BytesIO()
    torch.save({"gda": gda.state_dict(), "policy": policy.state_dict()}, buffer)
    straight = gda.step(_oracle(system, policy, noise))
    params = policy.flat_parameters()

    def resumed(load_optimizer: bool):
        buffer.seek(0)
        state = torch.load(buffer, weights_only=True)
        _, fresh, _ = _setup()
        fresh.load_state_dict(state["policy"])
        other = _adam_gda(system, fresh)
        if load_optimizer:
            other.load_state_dict(state["gda"])
        else:
            other.zeta, other.iteration = state["gda"]["zeta"], state["gda"]["iteration"]
        return other.step(_oracle(system, fresh, noise)), fresh.flat_parameters(), other

    record, fresh_params, other = resumed(True)
    assert other.iteration == gda.iteration == 3 and record.iteration == straight.iteration == 2
    assert torch.equal(other.zeta, gda.zeta)
    assert all(torch.equal(a, b) for a, b in zip(fresh_params, params))
    assert record.scalars() == straight.scalars()
    _, cold_params, _ = resumed(False)
    assert not torch.equal(cold_params[0], params[0])


def test_bad_input_raises_value_error():
    """Negative or non-finite beta/gamma, a wrongly shaped ζ and n_paths ≤ 0 raise ValueError
    naming the value."""
    _, policy, _ = _setup()
    opt = torch.optim.SGD(policy.parameters(), lr=ETA)
    risk = CVaR(ALPHA)
    with pytest.raises(ValueError, match="beta=-0.5"):
        GDA(policy, opt, risk, N_PATHS, beta=-0.5)
    with pytest.raises(ValueError, match="beta=nan"):
        GDA(policy, opt, risk, N_PATHS, beta=float("nan"))
    with pytest.raises(ValueError, match="gamma=-0.1"):
        GDA(policy, opt, risk, N_PATHS, beta=1.0, gamma=-0.1)
    with pytest.raises(ValueError, match=r"\(64,\).*\(10,\)"):
        GDA(policy, opt, risk, N_PATHS, beta=1.0, zeta=torch.ones(10, dtype=F64))
    for bad in (0, -3):
        with pytest.raises(ValueError, match=f"n_paths={bad}"):
            GDA(policy, opt, risk, bad, beta=1.0)
