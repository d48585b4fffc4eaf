"""Tests of the gradient engines: the pathwise fundamental-matrix formula
(risk_control.engines.pathwise) against reverse mode through the Euler scheme, both
against central finite differences with the same noise on both sides (float64),
on both presets, on state-dependent noise and on a u-dependent running cost.
"""
import math

import pytest
import torch
from torch import Tensor

from risk_control.engines import weighted_gradient
from risk_control.engines.pathwise import pathwise_gradient
from risk_control.policy import Policy
from risk_control.simulation import NoiseSource, simulate
from risk_control.systems import Astrobee, ControlAffineSystem, Obstacles, Unicycle

F64 = torch.float64
STEPS = 30  # short grid: the checks are per step, so 30 steps exercise the same code as 200
N_PATHS = 16  # enough paths for non-uniform weights to matter; 5 below does not divide it
ENGINE_RTOL = 1e-8  # docs/method.md §3: the two engines agree to 1e-8 relative in float64
FD_H = 1e-6  # relative central-difference step in float64: rounding ~1e-16/h and truncation ~h² balance near 1e-6


# ----- test systems ----------------------------------------------------------
class _ControlCost:
    """Mixin: f + r|u|² (so ∂_u f ≠ 0) and g = w_goal|x(T) − goal|²_G (so ∂_x g ≠ 0)."""

    control_cost = 0.7  # any positive weight; 0.7 keeps it comparable to the tracking term

    def running_cost(self, t, x, u, x_ref):
        return super().running_cost(t, x, u, x_ref) + self.control_cost * (u * u).sum(-1)

    def terminal_cost(self, x, x_ref):
        return self.reference_terminal_cost(x)


class UnicycleWithControlCost(_ControlCost, Unicycle):
    pass


class AstrobeeWithControlCost(_ControlCost, Astrobee):
    control_cost = 1e3  # forces are ~0.06 N, so r|u|² ≈ 4: comparable to the tracking term


class _Pendulum(ControlAffineSystem):
    """2-D control-affine test system: b0 = (x2, −sin x1), b1 = (0, 1 + 0.1 x1²),
    with state-dependent noise, a disc obstacle on the path and a goal cost."""

    state_dim, control_dim = 2, 1
    position_indices = (0, 1)
    scale = 0.3  # σ ∝ x with this slope: large enough that ∂_xσ ΔW changes the gradient

    def __init__(self, steps: int = STEPS):
        obstacles = Obstacles([(0.5, 0.5, 0.3)], y_max=5.0, margin=1.5)  # disc on the swing of (x1, x2)
        # 3 s is about half a swing from x0 = (1, 0); small weights keep every term O(1).
        super().__init__(horizon=3.0, steps=steps, x0=(1.0, 0.0), goal=(0.0, 0.0), obstacles=obstacles,
                         obstacle_weight=10.0, goal_weight=5.0, feedforward_weight=0.5, gain_weight=0.2)

    def b0(self, t, x):
        return torch.stack([x[..., 1], -torch.sin(x[..., 0])], dim=-1)

    def control_fields(self, t, x):
        return torch.stack([torch.zeros_like(x[..., 0]), 1.0 + 0.1 * x[..., 0] ** 2], dim=-1)[..., None]

    def terminal_cost(self, x, x_ref):
        return self.reference_terminal_cost(x)


class DiagonalPendulum(_Pendulum):
    """σ(x) = s·x elementwise (diagonal noise, d = n)."""

    noise_dim, noise_type = 2, "diagonal"

    def diffusion(self, t, x):
        return self.scale * x


class GeneralPendulum(_Pendulum):
    """σ(x) of shape (N, 2, 3): d ≠ n and entries mixing both coordinates."""

    noise_dim, noise_type = 3, "general"

    def diffusion(self, t, x):
        x1, x2 = x[..., 0], x[..., 1]
        rows = [torch.stack([self.scale * x1, 0.1 + 0 * x1, self.scale * torch.sin(x2)], -1),
                torch.stack([self.scale * x1 * x2, self.scale * x2, 0.05 * torch.cos(x1)], -1)]
        return torch.stack(rows, dim=-2)


# ----- fixtures --------------------------------------------------------------
def _problem(system, seed: int, v_scale, gain_scale, push=None):
    """(system, policy, noise, weights) with a random v ≠ 0, Λ ≠ 0 and non-uniform positive weights.

    v = push + v_scale·N(0, 1); x_ref is the noise-free rollout of v alone, as in training
    (x_ref follows v_ref), so x − x_ref comes from the noise and Λ acts on it.
    v_scale: number or (m,); gain_scale: number or (m, 1); push: None or (m,) → bang-bang v
    (+push, then −push), which carries Astrobee to rest near its goal.
    """
    system = system.to(F64)
    g = torch.Generator().manual_seed(seed)
    steps, m, n = system.steps, system.control_dim, system.state_dim
    v = torch.as_tensor(v_scale, dtype=F64) * torch.randn(steps, m, generator=g, dtype=F64)
    if push is not None:
        sign = torch.where(torch.arange(steps) < steps // 2, 1.0, -1.0).to(F64)[:, None]
        v = v + sign * torch.as_tensor(push, dtype=F64)
    nominal = Policy(v, torch.zeros(steps + 1, n, dtype=F64), system.horizon)
    with torch.no_grad():
        zero_noise = torch.zeros(steps, 1, system.noise_dim, dtype=F64)
        reference = simulate(system, nominal, zero_noise, keep_states=True).states[:, 0]
    gain = torch.as_tensor(gain_scale, dtype=F64) * torch.randn(m, n, generator=g, dtype=F64)
    policy = Policy(v, reference, system.horizon, gain=gain)
    noise = NoiseSource.for_system(system, seed).increments(0, N_PATHS, dtype=F64)
    weights = 0.1 + torch.rand(N_PATHS, generator=g, dtype=F64)  # bounded away from 0, not uniform
    return system, policy, noise, weights


# The presets run at their default horizons on 30 steps. Unicycle: v = 0.1 rad/s noise
# about straight ahead, through all three discs, so the obstacle penalty is active.
# Astrobee: a 0.064 N push then brake covers 6 m in 60 s (4·6 m/60² s² × 9.58 kg) along
# y ≈ 0, through its discs; forces vary by 0.01 N, torques by 1e-4 N·m (I = 0.162 kg·m²).
# Noise is raised 5x (Unicycle) and 3x (Astrobee) so the 16 paths differ visibly.
BEE = dict(v_scale=(0.01, 0.01, 1e-4), gain_scale=((0.01,), (0.01,), (1e-4,)), push=(0.064, 0.0, 0.0))
UNI_NOISE = (0.05, 0.05, 0.1)
BEE_NOISE = dict(velocity_noise=3e-3, rate_noise=3e-3)
PRESETS = {
    "unicycle": lambda: _problem(Unicycle(steps=STEPS, noise_scale=UNI_NOISE), 1, 0.1, 0.2),
    "astrobee": lambda: _problem(Astrobee(steps=STEPS, **BEE_NOISE), 2, **BEE),
}
CONTROL_COST = {
    "unicycle": lambda: _problem(UnicycleWithControlCost(steps=STEPS, noise_scale=UNI_NOISE), 3, 0.1, 0.2),
    "astrobee": lambda: _problem(AstrobeeWithControlCost(steps=STEPS, **BEE_NOISE), 4, **BEE),
}
STATE_NOISE = {"diagonal": lambda: _problem(DiagonalPendulum(), 5, 0.5, 0.3),
               "general": lambda: _problem(GeneralPendulum(), 6, 0.5, 0.3)}


def _objective(system, policy, noise, weights, v: Tensor, gain: Tensor) -> float:
    """sum(weights * J) at parameters (v, Λ) with the same noise: the finite-difference target."""
    probe = Policy(v, policy.reference, policy.horizon, gain=gain)
    with torch.no_grad():
        return float((weights * simulate(system, probe, noise).costs).sum())


def _reverse(system, policy, noise, weights) -> tuple[Tensor, Tensor]:
    loss = (weights * simulate(system, policy, noise).costs).sum()
    return torch.autograd.grad(loss, (policy.feedforward, policy.gain))


def _relative(a: tuple[Tensor, Tensor], b: tuple[Tensor, Tensor]) -> float:
    diff = math.sqrt(sum(float((x - y).square().sum()) for x, y in zip(a, b)))
    return diff / math.sqrt(sum(float(y.square().sum()) for y in b))


def _assert_engines_agree(problem):
    system, policy, noise, weights = problem
    rollout, pathwise = pathwise_gradient(system, policy, noise, weights)
    reverse = _reverse(system, policy, noise, weights)
    assert all(float(g.abs().max()) > 0 for g in reverse)  # a zero gradient would make the check vacuous
    assert _relative(pathwise, reverse) < ENGINE_RTOL
    with torch.no_grad():
        costs = simulate(system, policy, noise).costs
    assert torch.equal(rollout.costs, costs)  # the same rollout as the simulator, bit for bit
    return pathwise, reverse


# ----- engines agree ---------------------------------------------------------
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_pathwise_equals_reverse_on_presets(name):
    """On both presets the fundamental-matrix gradient equals reverse mode to 1e-8 relative."""
    _assert_engines_agree(PRESETS[name]())


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_last_feedforward_step_sees_only_the_penalty(name):
    """Known answer: with g = 0 and f free of u, v_{S−1} only moves x_S, which no cost sees,
    so ∂/∂v_{S−1} Σ w J = Σw · 2 c_v Δt v_{S−1} exactly."""
    system, policy, noise, weights = PRESETS[name]()
    _, (grad_v, _) = pathwise_gradient(system, policy, noise, weights)
    expected = weights.sum() * 2 * system.feedforward_weight * system.dt * policy.feedforward[-1].detach()
    torch.testing.assert_close(grad_v[-1], expected, rtol=1e-12, atol=0.0)  # a few roundings only


@pytest.mark.parametrize("name", sorted(CONTROL_COST))
def test_pathwise_includes_direct_control_cost_term(name):
    """With f depending on u (and g ≠ 0) the engines still agree: the ∂_u f Δt term is included.

    Dropping it (the paper's printed ∇_v J) would be off by Σ_i w_i 2r u_k Δt, far above 1e-8.
    """
    system, policy, noise, weights = CONTROL_COST[name]()
    pathwise, _ = _assert_engines_agree((system, policy, noise, weights))
    with torch.no_grad():
        controls = simulate(system, policy, noise, keep_states=True).controls  # (S, N, m)
    direct = torch.einsum("i,kim->km", weights, 2 * system.control_cost * controls * system.dt)
    assert float(direct.norm()) > 1e3 * ENGINE_RTOL * float(pathwise[0].norm())


@pytest.mark.parametrize("name", sorted(STATE_NOISE))
def test_pathwise_equals_reverse_with_state_dependent_noise(name):
    """With σ depending on x (diagonal and general noise), ∂_xσ ΔW enters A_k: engines agree (Euler)."""
    _assert_engines_agree(STATE_NOISE[name]())


def test_weighted_gradient_pathwise_engine_with_chunks():
    """weighted_gradient(engine='pathwise', chunk_size=5) accumulates the reverse-mode gradient of
    mean(w J): chunks add, and the 1/N normalisation is the same in both engines."""
    system, policy, noise, weights = CONTROL_COST["unicycle"]()
    grads = {}
    for engine, chunk in (("reverse", None), ("pathwise", 5)):  # 5 does not divide 16: a ragged last chunk
        policy.zero_grad(set_to_none=True)
        rollout = weighted_gradient(system, policy, noise, weights, engine=engine, chunk_size=chunk)
        grads[engine] = (policy.feedforward.grad.clone(), policy.gain.grad.clone())
        assert rollout.costs.shape == (N_PATHS,)
    assert _relative(grads["pathwise"], grads["reverse"]) < ENGINE_RTOL


# ----- finite differences ----------------------------------------------------
def _fd_tolerance(value: float, exact: float) -> float:
    """Bound on |central difference − derivative| for F = Σ w J of size |value|.

    Rounding: each simulate sums O(S·N) terms; measured ≈ 3 ulp of |F|, bounded here by
    1e-14 |F| (≈ 45 ulp), divided by 2h. Truncation: h² F''' / 6 along relative directions,
    measured ≤ 6e-8 relative; the C¹ obstacle penalty adds O(h) where a path sits on a kink.
    1e-6 relative covers both with margin."""
    return 1e-14 * abs(value) / (2 * FD_H) + 1e-6 * abs(exact)


def _central_difference(problem, direction: tuple[Tensor, Tensor]) -> tuple[float, float]:
    """((F(θ + h d) − F(θ − h d)) / 2h, F(θ)) with the same noise on both sides."""
    system, policy, noise, weights = problem
    v, gain = policy.flat_parameters()
    plus = _objective(system, policy, noise, weights, v + FD_H * direction[0], gain + FD_H * direction[1])
    minus = _objective(system, policy, noise, weights, v - FD_H * direction[0], gain - FD_H * direction[1])
    return (plus - minus) / (2 * FD_H), _objective(system, policy, noise, weights, v, gain)


def _directions(policy: Policy) -> list[tuple[Tensor, Tensor]]:
    """3 random directions and 4 coordinates (first and middle v, first and last Λ entry).

    Each entry is scaled by |θ_i| (a relative perturbation θ_i(1 + h ξ_i)): Astrobee's
    parameters span 1e-4 (torque gain) to 6e-2 N, and an absolute step of 1e-6 on the
    torque gain is already far outside its quadratic regime (truncation 1e-5 measured).
    """
    v, gain = (p.abs() for p in policy.flat_parameters())
    g = torch.Generator().manual_seed(7)
    out = []
    for _ in range(3):
        xi_v = torch.randn(v.shape, generator=g, dtype=F64)
        xi_l = torch.randn(gain.shape, generator=g, dtype=F64)
        scale = math.sqrt(float(xi_v.square().sum() + xi_l.square().sum()))
        out.append((xi_v * v / scale, xi_l * gain / scale))
    for kind, index in (("v", (0, 0)), ("v", (STEPS // 2, -1)), ("gain", (0, 0)), ("gain", (-1, -1))):
        dv, dl = torch.zeros_like(v), torch.zeros_like(gain)
        target, source = (dv, v) if kind == "v" else (dl, gain)
        target[index] = source[index]
        out.append((dv, dl))
    return out


ALL = {**{f"preset-{k}": f for k, f in PRESETS.items()}, **{f"ucost-{k}": f for k, f in CONTROL_COST.items()},
       **{f"noise-{k}": f for k, f in STATE_NOISE.items()}}


@pytest.mark.parametrize("name", sorted(ALL))
def test_both_engines_match_central_differences(name):
    """Directional derivatives of Σ w J, from both engines, along 3 random directions in (v, Λ)
    and along 4 single coordinates, match same-noise central differences."""
    problem = ALL[name]()
    system, policy, noise, weights = problem
    _, pathwise = pathwise_gradient(system, policy, noise, weights)
    reverse = _reverse(system, policy, noise, weights)
    for dv, dl in _directions(policy):
        fd, value = _central_difference(problem, (dv, dl))
        for grads in (pathwise, reverse):
            exact = float((grads[0] * dv).sum() + (grads[1] * dl).sum())
            assert exact != 0.0  # every direction moves F: the comparison is not vacuous
            assert abs(fd - exact) <= _fd_tolerance(value, exact), (fd, exact)


# ----- bad input -------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(STATE_NOISE))
def test_milstein_on_state_dependent_noise_is_refused(name):
    """Milstein differs from Euler when σ depends on x; the pathwise formula is Euler's, so it refuses."""
    system, policy, noise, weights = STATE_NOISE[name]()
    with pytest.raises(ValueError, match="milstein"):
        pathwise_gradient(system, policy, noise, weights, scheme="milstein")
    with pytest.raises(ValueError, match="milstein"):
        weighted_gradient(system, policy, noise, weights, scheme="milstein", engine="pathwise")


def test_milstein_on_additive_noise_is_euler():
    """With additive noise Milstein is Euler, so the pathwise engine accepts it and returns the same gradient."""
    system, policy, noise, weights = PRESETS["unicycle"]()
    _, euler = pathwise_gradient(system, policy, noise, weights, scheme="euler")
    _, milstein = pathwise_gradient(system, policy, noise, weights, scheme="milstein")
    assert all(torch.equal(a, b) for a, b in zip(euler, milstein))


def test_wrong_weight_shape_is_refused():
    """weights must be one number per path."""
    system, policy, noise, weights = PRESETS["unicycle"]()
    with pytest.raises(ValueError, match=r"weights must have shape \(16,\)"):
        pathwise_gradient(system, policy, noise, weights[:-1])
