"""Tests of the feedback modules K_λ (risk_control.feedback) and of every engine on them.

The property: for every built-in feedback (the constant gain, the piecewise-constant and the
interpolated time-varying gain, the MLP) and a user's own module with no gain schedule, on both
presets, the adjoint, reverse and pathwise engines' derivatives of Σ w J in float64 agree with
same-noise central differences to 1e-8 relative. The differences use a fourth-order stencil
(truncation O(h⁴)), so 1e-8 is a bound on the engines, not on the stencil.
"""
import copy
import math

import pytest
import torch
from torch import nn

from risk_control.engines import ENGINE_REGISTRY
from risk_control.feedback import LinearFeedback, MLPFeedback, TimeVaryingFeedback
from risk_control.policy import Policy
from risk_control.simulation import fast_rollout, simulate

from test_gradients import PRESETS  # the presets' 30-step problems with v ≠ 0 and non-uniform weights

F64 = torch.float64
FD_RTOL = 1e-8
FD_H = 1e-4  # relative step of the 4th-order stencil: truncation ~h⁴, rounding ~1e-14 |F| / h


class QuadraticFeedback(nn.Module):
    """A user's own feedback with no gain schedule: K = A δ + B (δ ⊙ δ), through autograd only."""

    def __init__(self, state_dim: int, control_dim: int):
        super().__init__()
        self.linear = nn.Parameter(torch.zeros(control_dim, state_dim, dtype=F64))
        self.quadratic = nn.Parameter(torch.zeros(control_dim, state_dim, dtype=F64))

    def forward(self, t, deviation):
        return deviation @ self.linear.T + (deviation * deviation) @ self.quadratic.T * (1.0 + t)


def _feedback(kind: str, system, scale: torch.Tensor) -> nn.Module:
    n, m, horizon = system.state_dim, system.control_dim, system.horizon
    return {"linear": lambda: LinearFeedback(n, m, horizon),
            "segments": lambda: TimeVaryingFeedback(n, m, horizon, segments=4),
            "knots": lambda: TimeVaryingFeedback(n, m, horizon, segments=3, interpolation="linear"),
            "mlp": lambda: MLPFeedback(n, m, horizon, hidden=6, depth=2, scale=scale.tolist()),
            "user": lambda: QuadraticFeedback(n, m)}[kind]()


def _problem(preset: str, kind: str):
    """The preset's problem with its linear gain replaced by a random feedback of ``kind``, whose
    entries have the gain's size (so K moves u by as much as the preset's Λ does)."""
    system, linear, noise, weights = PRESETS[preset]()
    size = linear.gain.detach().abs().mean(1)  # (m,): each control's gain size
    u_scale = linear.feedforward.detach().abs().mean(0) + size  # (m,): each control's size
    feedback = _feedback(kind, system, 2 * u_scale)
    with torch.no_grad():  # each state's deviation size, for the MLP's first layer: O(1) pre-activations
        states = simulate(system, linear, noise, keep_states=True).states
        spread = (states - linear.reference[:, None]).square().mean((0, 1)).sqrt().clamp_min(1e-6)
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for name, param in feedback.named_parameters():
            draw = torch.randn(param.shape, generator=g, dtype=F64)
            if name == "net.0.weight":  # inputs (t/T, δ)
                param.copy_(draw / torch.cat([spread.new_ones(1), spread]))
            elif kind == "mlp" and name.startswith(f"net.{len(feedback.net) - 1}."):  # scale · G about Λ's size
                param.copy_(draw * float(size.mean() / feedback.scale.mean()) / 6**0.5)
            elif name == "quadratic":  # B δ⊙δ about a tenth of Λ δ
                param.copy_(0.1 * draw * size[:, None] / spread[None, :])
            elif param.dim() >= 2 and param.shape[-2:] == (system.control_dim, system.state_dim):
                param.copy_(draw * size[:, None])
            else:
                param.copy_(draw)
    policy = Policy(linear.feedforward.detach(), linear.reference, system.horizon, feedback=feedback)
    return system, policy, noise, weights


def _objective(system, policy, noise, weights, params) -> float:
    probe = copy.deepcopy(policy)
    with torch.no_grad():
        for target, value in zip(probe.params(), params):
            target.copy_(value)
        return float((weights * simulate(system, probe, noise).costs).sum())


def _directional_fd(problem, direction) -> tuple[float, float]:
    """The 4th-order central difference of F = Σ w J along ``direction``, and F."""
    system, policy, noise, weights = problem
    base = policy.flat_parameters()
    at = lambda s: _objective(system, policy, noise, weights,  # noqa: E731
                              [b + s * FD_H * d for b, d in zip(base, direction)])
    fd = (8 * (at(1) - at(-1)) - (at(2) - at(-2))) / (12 * FD_H)
    return fd, _objective(system, policy, noise, weights, base)


def _directions(policy: Policy) -> list[list[torch.Tensor]]:
    """Two random directions, each entry scaled by |θ_i| (a relative step), one along the
    feedback alone."""
    g = torch.Generator().manual_seed(5)
    params = [p.detach().abs() + 1e-12 for p in policy.params()]
    full = [torch.randn(p.shape, generator=g, dtype=F64) * p for p in params]
    feedback_only = [torch.zeros_like(params[0])] + [torch.randn(p.shape, generator=g, dtype=F64) * p
                                                     for p in params[1:]]
    return [full, feedback_only]


KINDS = ("linear", "segments", "knots", "mlp", "user")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_engine_matches_central_differences(preset, kind):
    """adjoint, reverse and pathwise: ⟨∇F, d⟩ equals the same-noise central difference to 1e-8."""
    problem = _problem(preset, kind)
    system, policy, noise, weights = problem
    grads = {name: engine(system, policy, noise, weights, "euler")[1] for name, engine in ENGINE_REGISTRY.items()}
    for grad in grads.values():
        assert len(grad) == len(policy.params())
        assert all(g.shape == p.shape for g, p in zip(grad, policy.params()))
    for direction in _directions(policy):
        fd, value = _directional_fd(problem, direction)
        for name, grad in grads.items():
            exact = sum(float((g * d).sum()) for g, d in zip(grad, direction))
            assert exact != 0.0, name  # every direction moves F: the comparison is not vacuous
            tolerance = FD_RTOL * abs(exact) + 1e-14 * abs(value) / FD_H
            assert abs(fd - exact) <= tolerance, (name, fd, exact, abs(fd - exact) / abs(exact))


@pytest.mark.parametrize("kind", KINDS)
def test_fast_rollout_equals_simulate(kind):
    """The buffered sweep (a gain schedule's fused product, or the module per step) gives simulate's costs."""
    system, policy, noise, _ = _problem("unicycle", kind)
    with torch.no_grad():
        want = simulate(system, policy, noise)
    got = fast_rollout(system, policy, noise)
    assert torch.allclose(got.costs, want.costs, rtol=1e-12, atol=0)
    assert torch.equal(got.collided, want.collided)


def test_linear_feedback_is_the_gain():
    """policy.gain is the LinearFeedback's parameter; u = v + Λ (x − x_ref), written out."""
    system, policy, noise, _ = PRESETS["unicycle"]()
    x = torch.randn(4, system.state_dim, dtype=F64)
    want = policy.feedforward[3] + (x - policy.reference[3]) @ policy.gain.T
    assert torch.equal(policy(3, x), want)
    assert policy.gain is policy.feedback.gain and policy.gain_schedule() is policy.gain


def test_time_varying_gain_is_piecewise_constant_on_equal_segments():
    """Segment j of M covers [jT/M, (j+1)T/M): on a 200-step grid with M = 8, 25 steps each;
    with knots, Λ(t) interpolates linearly and hits each knot at its time."""
    feedback = TimeVaryingFeedback(3, 1, 10.0, segments=8)
    with torch.no_grad():
        feedback.gains.copy_(torch.arange(8, dtype=F64)[:, None, None].expand(8, 1, 3))
    schedule = feedback.gain_schedule([k * 10.0 / 200 for k in range(200)])
    assert torch.equal(schedule[:, 0, 0], torch.arange(8, dtype=F64).repeat_interleave(25))
    knots = TimeVaryingFeedback(3, 1, 10.0, segments=2, interpolation="linear")
    with torch.no_grad():
        knots.gains.copy_(torch.tensor([0.0, 2.0, 6.0], dtype=F64)[:, None, None].expand(3, 1, 3))
    values = [float(knots.matrix(t).detach()[0, 0]) for t in (0.0, 2.5, 5.0, 7.5, 10.0)]
    assert values == pytest.approx([0.0, 1.0, 2.0, 4.0, 6.0], abs=1e-12)


def test_mlp_is_zero_at_the_start_and_bounded():
    """The output layer starts at zero (K ≡ 0, as a zero gain); any weights keep |K_i| < scale_i."""
    feedback = MLPFeedback(3, 2, 10.0, hidden=8, scale=[0.5, 2.0])
    deviation = torch.randn(50, 3, dtype=F64)
    assert torch.equal(feedback(1.0, deviation), torch.zeros(50, 2, dtype=F64))
    with torch.no_grad():
        for param in feedback.parameters():
            param.normal_(0.0, 100.0)
    out = feedback(1.0, 100 * deviation)
    assert bool((out.abs() <= torch.tensor([0.5, 2.0], dtype=F64)).all())


def test_penalty_applies_to_every_feedback_parameter():
    """c_λ |λ|²: the sum of squares of all feedback parameters × penalty_scale (1/M for M matrices)."""
    feedback = TimeVaryingFeedback(3, 1, 10.0, segments=4)
    with torch.no_grad():
        feedback.gains.fill_(2.0)  # 4 segments × 3 entries of 4
    policy = Policy(torch.zeros(200, 1, dtype=F64), torch.zeros(201, 3, dtype=F64), 10.0, feedback=feedback)
    assert float(policy.regularization(0.0, 1.5).detach()) == pytest.approx(1.5 * 48 / 4)
    linear = Policy(torch.zeros(200, 1, dtype=F64), torch.zeros(201, 3, dtype=F64), 10.0,
                    gain=torch.full((1, 3), 2.0, dtype=F64))
    assert float(linear.regularization(0.0, 1.5).detach()) == pytest.approx(1.5 * 12)  # the same constant profile


@pytest.mark.parametrize("make, match", [
    (lambda: TimeVaryingFeedback(3, 1, 10.0, segments=0), r"segments=0; expected an integer >= 1"),
    (lambda: TimeVaryingFeedback(3, 1, 10.0, interpolation="cubic"), r"interpolation='cubic'; expected one of"),
    (lambda: MLPFeedback(3, 2, 10.0, scale=[1.0]), r"scale=\[1.0\]; expected a number > 0 or 2 of them"),
    (lambda: MLPFeedback(3, 2, -1.0), r"horizon=-1.0; expected a finite number > 0"),
    (lambda: Policy(torch.zeros(5, 1, dtype=F64), torch.zeros(6, 3, dtype=F64), 1.0,
                    feedback=LinearFeedback(3, 2)), r"maps \(t, deviation \(2, 3\)\) to \(2, 2\); expected \(2, 1\)"),
    (lambda: Policy(torch.zeros(5, 1, dtype=F64), torch.zeros(6, 3, dtype=F64), 1.0, feedback=lambda t, d: d),
     r"expected an nn.Module"),
])
def test_bad_feedback_is_refused_in_one_line(make, match):
    with pytest.raises(ValueError, match=match) as error:
        make()
    assert "\n" not in str(error.value)


def test_format2_state_loads_as_linear():
    """A state with a top-level ``gain`` (checkpoint format 2) loads into the linear feedback."""
    state = {"feedforward": torch.ones(5, 1, dtype=F64), "reference": torch.zeros(6, 3, dtype=F64),
             "gain": torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)}
    policy = Policy.from_state(state, 1.0)
    assert isinstance(policy.feedback, LinearFeedback) and torch.equal(policy.gain, state["gain"])
    assert math.isclose(float(policy(0, torch.ones(1, 3, dtype=F64)).detach()[0, 0]), 7.0)


@pytest.mark.parametrize("choice, target, keys", [
    ("time_varying", "risk_control.feedback.TimeVaryingFeedback", {"feedback.gains"}),
    ("mlp", "risk_control.feedback.MLPFeedback", {"feedback.net.0.weight", "feedback.net.2.bias", "feedback.scale"}),
])
def test_the_cli_trains_saves_reloads_and_exports_each_feedback(tmp_path, choice, target, keys):
    """``policy=<choice>`` trains end to end; the checkpoint carries the module's config node and
    state; checkpoint_parts rebuilds a policy with the same controls; the exported program agrees."""
    from risk_control.config.builders import checkpoint_parts
    from risk_control.io.checkpoint import load_checkpoint
    from risk_control.config.compose import compose_train
    from risk_control.io.export import export_policy
    from risk_control.training.loop import train

    cfg = compose_train([f"policy={choice}", "policy.hidden=4" if choice == "mlp" else "policy.segments=3",
                         "system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=3", "logging.progress=false",
                         "logging.figure_every=null", "reference.iterations=20", "reference.cache=false",
                         f"output_dir={tmp_path / 'run'}"])
    result = train(cfg)
    record = load_checkpoint(result.checkpoint)
    assert keys <= set(record["policy"]) and "gain" not in record["policy"]
    parts = checkpoint_parts(record)
    assert type(parts.policy.feedback).__module__ + "." + type(parts.policy.feedback).__name__ == target
    for name, value in record["policy"].items():
        assert torch.equal(parts.policy.state_dict()[name], value), name
    moved = [name for name in keys if name != "feedback.scale"
             and float(record["policy"][name].abs().max()) > 0]
    assert moved, "training moved none of the feedback's parameters"
    x = parts.policy.reference[5] + 0.05 * torch.randn(7, parts.system.state_dim, dtype=parts.policy.reference.dtype)
    (program,) = export_policy(parts.policy, tmp_path / "export", ("pt2",))
    exported = torch.export.load(program).module()
    times = torch.full((7,), 5 * parts.policy.dt, dtype=x.dtype)
    with torch.no_grad():
        assert torch.allclose(exported(times, x), parts.policy(5, x), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("overrides, message", [
    (["policy=time_varying", "policy.segments=0"], "policy.segments=0 must be a positive integer"),
    (["policy=time_varying", "policy.interpolation=cubic"], "policy.interpolation='cubic'"),
    (["policy=mlp", "policy.scale=[1,2]"], "policy: scale=[1, 2]; expected a number > 0 or 1 of them"),
    (["policy=mlp", "+policy.state_dim=4"], "policy.state_dim"),
])
def test_a_bad_policy_config_is_one_line_before_any_simulation(tmp_path, overrides, message):
    from risk_control.config.builders import build_feedback, build_system
    from risk_control.config.compose import compose_train, validate
    from risk_control.errors import ConfigError

    with pytest.raises(ConfigError) as error:
        cfg = compose_train([*overrides, f"output_dir={tmp_path}"])
        validate(cfg)
        build_feedback(cfg.policy, build_system(cfg.system))
    assert message in str(error.value) and "\n" not in str(error.value)
