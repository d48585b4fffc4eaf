"""The linearised start gain (risk_control/simulation/linearised.py): its expected cost against a
closed form and against the simulator, its minimiser against a scalar optimum, and its use as
the trainer's start."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar

from risk_control.evaluation import evaluate_policy
from risk_control.feedback import LinearFeedback, MLPFeedback, TimeVaryingFeedback
from risk_control.policy import Policy
from risk_control.risk import CVaR
from risk_control.simulation.linearised import _expected_extra_cost, linearised_gain
from risk_control.simulation.derivatives import drift_jacobian
from risk_control.systems import System

from problems import DoubleIntegrator

F64 = torch.float64


class _Integrator(System):
    """dx = u dt + σ dW in 1-D, f = q x², no obstacles: L(K) has a closed form."""

    state_dim = control_dim = noise_dim = 1
    noise_type = "additive"

    def __init__(self, q: float, sigma: float, gain_weight: float, steps: int = 40, horizon: float = 2.0):
        super().__init__(horizon=horizon, steps=steps, x0=(0.0,), tracking_weight=q, gain_weight=gain_weight)
        self.register_buffer("sigma", torch.tensor([[sigma]], dtype=F64))

    def drift(self, t, x, u):
        return u

    def diffusion(self, t, x):
        return self.sigma


def _closed_form(k: float, q: float, sigma: float, c: float, steps: int, dt: float) -> float:
    """q Δt Σ_{j<S} P_j + c K², P_j = Δt σ² (1 − a^{2j}) / (1 − a²), a = 1 + Δt K."""
    a2 = (1.0 + dt * k) ** 2
    p = [dt * sigma ** 2 * (j if a2 == 1.0 else (1.0 - a2 ** j) / (1.0 - a2)) for j in range(steps)]
    return q * dt * sum(p) + c * k * k


def _inputs(system: System, v_ref, x_ref):
    from risk_control.simulation.linearised import _cost_hessians, _noise_covariances
    n = system.state_dim
    jac = drift_jacobian(system, x_ref[None, :-1], v_ref[None])[0].numpy()
    transitions = (np.eye(n) + system.dt * jac[..., :n], system.dt * jac[..., n:])
    return transitions, _noise_covariances(system, x_ref).numpy(), _cost_hessians(system, v_ref, x_ref)


def _cost(gain, system, inputs) -> float:
    gains = np.broadcast_to(np.asarray(gain, dtype=float), (system.steps, *np.shape(gain)[-2:])).copy()
    return _expected_extra_cost(gains, *inputs, system.dt)[0]


def test_the_expected_cost_is_the_closed_form_of_the_scalar_lyapunov_recursion():
    """L(K) from the recursion equals the geometric-series sum at several gains, stable or not."""
    q, sigma, c = 3.0, 0.7, 0.5
    system = _Integrator(q, sigma, c)
    v_ref, x_ref = torch.zeros(system.steps, 1, dtype=F64), torch.zeros(system.steps + 1, 1, dtype=F64)
    inputs = _inputs(system, v_ref, x_ref)
    for k in (-4.0, -1.0, 0.0, 0.3):
        got = _cost([[k]], system, inputs)
        assert got + c * k * k == pytest.approx(_closed_form(k, q, sigma, c, system.steps, system.dt), rel=1e-12)


def test_the_minimiser_is_the_scalar_optimum_and_passes_the_first_order_test():
    """The returned gain equals the closed form's minimiser (scipy, to 1e-6) and is stationary."""
    q, sigma, c = 3.0, 0.7, 0.05
    system = _Integrator(q, sigma, c)
    v_ref, x_ref = torch.zeros(system.steps, 1, dtype=F64), torch.zeros(system.steps + 1, 1, dtype=F64)
    result = linearised_gain(system, v_ref, x_ref, LinearFeedback(1, 1, system.horizon), c)
    best = minimize_scalar(lambda k: _closed_form(k, q, sigma, c, system.steps, system.dt), bounds=(-15, 5),
                           method="bounded", options={"xatol": 1e-12})
    assert result.converged and result.gradient_norm <= 1e-8 * result.initial_gradient_norm
    assert float(result.state["gain"]) == pytest.approx(best.x, abs=1e-6)
    assert result.cost == pytest.approx(best.fun, rel=1e-10)
    assert result.cost < result.cost_zero


def test_the_expected_cost_matches_the_simulator_on_a_linear_quadratic_problem():
    """With linear dynamics and f quadratic (no obstacle cost) the linearisation is exact: the
    simulator's mean cost over fresh paths, minus c_v∫|v|², is L(Λ) within 4 standard errors."""
    system = DoubleIntegrator(noise=0.3, obstacle_weight=0.0, gain_weight=0.01)
    x0 = system.x0
    v_ref = torch.zeros(system.steps, 2, dtype=F64)
    x_ref = x0.expand(system.steps + 1, 4).clone()          # at rest: v = 0 keeps it there
    gain = torch.tensor([[-1.0, 0.2, -1.5, 0.0], [0.1, -0.8, 0.0, -1.2]], dtype=F64)
    expected = _cost(gain.numpy(), system, _inputs(system, v_ref, x_ref)) \
        + system.gain_weight * float(gain.square().sum())
    fresh = evaluate_policy(system, Policy(v_ref, x_ref, system.horizon, gain), n_paths=200_000, seed=5,
                            risk=CVaR(0.05), keep_costs=True)
    costs = fresh.costs
    assert abs(float(costs.mean()) - expected) <= 4 * float(costs.std()) / math.sqrt(costs.numel())


def test_the_adjoint_gradient_matches_central_differences_in_float64():
    """∂L/∂K_k from the adjoint recursion against central differences of L, for time-varying
    gains on a system with obstacles (indefinite cost Hessians, projected) and a nonlinear drift."""
    from problems import PlanarQuadrotor
    from risk_control.simulation.reference import solve_reference
    system = PlanarQuadrotor(steps=12, horizon=1.2)
    ref = solve_reference(system, solver="newton", iterations=30)
    inputs = _inputs(system, ref.feedforward, ref.states)
    rng = np.random.default_rng(0)
    gains = 0.3 * rng.standard_normal((system.steps, 2, 6))
    _, grad = _expected_extra_cost(gains, *inputs, system.dt)
    h = 1e-6
    for k, i, j in [(0, 0, 0), (3, 1, 2), (7, 0, 5), (11, 1, 4), (5, 0, 1)]:
        up, down = gains.copy(), gains.copy()
        up[k, i, j] += h
        down[k, i, j] -= h
        fd = (_cost(up, system, inputs) - _cost(down, system, inputs)) / (2 * h)
        assert grad[k, i, j] == pytest.approx(fd, rel=1e-6, abs=1e-10 * np.abs(grad).max())


@pytest.mark.parametrize("segments", [None, 4])
def test_a_gain_schedule_of_either_kind_is_optimised_and_lowers_the_expected_cost(segments):
    """On a system with obstacles (the cost's Hessian projected onto the PSD cone) the start is
    stationary for a constant and a time-varying gain and far below Λ = 0's expected cost."""
    system = DoubleIntegrator()
    from risk_control.simulation.reference import solve_reference
    ref = solve_reference(system, solver="newton")
    feedback = LinearFeedback(4, 2, system.horizon) if segments is None else \
        TimeVaryingFeedback(4, 2, system.horizon, segments=segments)
    result = linearised_gain(system, ref.feedforward, ref.states, feedback, system.gain_weight)
    assert result.converged and result.cost < 0.5 * result.cost_zero
    assert all(torch.isfinite(t).all() for t in result.state.values())
    assert all(float(t.abs().sum()) == 0.0 for t in feedback.state_dict().values())   # the module is not changed


def test_a_process_minimises_each_linearised_problem_once(monkeypatch):
    """A second call on the same problem returns the first minimiser without a new L-BFGS (in
    the feedback's own dtype); another gain weight, another segment count or another
    interpolation of the same shapes is another problem, solved anew, with another minimiser."""
    import risk_control.simulation.linearised as linearised
    system = DoubleIntegrator()
    from risk_control.simulation.reference import solve_reference
    ref = solve_reference(system, solver="newton")
    calls = []
    real = linearised._minimise
    monkeypatch.setattr(linearised, "_minimise", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(linearised, "_SOLVED", {})

    def solve(feedback, weight=system.gain_weight):
        return linearised_gain(system, ref.feedforward, ref.states, feedback, weight)

    first = solve(LinearFeedback(4, 2, system.horizon))
    again = solve(LinearFeedback(4, 2, system.horizon, dtype=torch.float32))
    assert len(calls) == 1 and again.cost == first.cost
    assert again.state["gain"].dtype == torch.float32 and torch.equal(again.state["gain"], first.state["gain"].float())
    heavier = solve(LinearFeedback(4, 2, system.horizon), 10 * system.gain_weight)
    assert len(calls) == 2 and heavier.cost != first.cost
    step = solve(TimeVaryingFeedback(4, 2, system.horizon, segments=4))
    ramp = solve(TimeVaryingFeedback(4, 2, system.horizon, segments=4, interpolation="linear"))
    assert len(calls) == 4 and ramp.cost != step.cost


def test_a_feedback_without_a_gain_schedule_is_refused_in_one_line():
    system = DoubleIntegrator()
    v_ref = torch.zeros(system.steps, 2, dtype=F64)
    with pytest.raises(ValueError, match="initial_gain=linearised needs a feedback linear in δ.*MLPFeedback"):
        linearised_gain(system, v_ref, system.x0.expand(system.steps + 1, 4), MLPFeedback(4, 2, system.horizon),
                        system.gain_weight)


def test_the_trainer_starts_from_the_linearised_gain_and_logs_it(tmp_path):
    import logging
    """algorithm.initial_gain=linearised: the saved start (0 iterations) is linearised_gain's
    minimiser at the run's own reference, and train.log has the one-line summary."""
    from hydra import compose, initialize_config_dir

    from risk_control.config.builders import build_system
    from risk_control.io.checkpoint import load_checkpoint
    from risk_control.training.loop import train

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("train", overrides=["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=0",
                                          "reference.iterations=30", "scenarios.dtype=float64",
                                          "logging.progress=false", "reference.cache=false",
                                          "algorithm.initial_gain=linearised", f"output_dir={tmp_path}"])
    handler = logging.FileHandler(tmp_path / "train.log")   # Hydra's job log, as the command line has it
    logging.getLogger().addHandler(handler)
    try:
        result = train(cfg)
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()
    record = load_checkpoint(result.checkpoint)
    system = build_system(cfg.system)
    ref = record["reference"]
    want = linearised_gain(system, ref["feedforward"], ref["states"], LinearFeedback(3, 1, system.horizon),
                           system.gain_weight)
    assert want.converged and torch.count_nonzero(want.state["gain"]) > 0
    torch.testing.assert_close(record["policy"]["feedback.gain"], want.state["gain"], rtol=1e-10, atol=0)
    log = (tmp_path / "train.log").read_text()
    assert "linearised start gain: expected extra cost" in log and "(stationary," in log
