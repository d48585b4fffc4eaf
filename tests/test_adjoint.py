"""Tests of risk_control.engines.adjoint: the hand-derived discrete adjoint and the forward-only
fast path give the numbers of the straightforward implementation (``simulate`` +
autograd) on both presets, on user systems without analytic derivatives (the
autograd fallback, state-dependent noise and Milstein included), and the presets'
analytic derivatives equal autograd's at random points. Known answers besides:
a closed-form Milstein recursion and central finite differences.
"""
import pytest
import torch

from risk_control.engines import weighted_gradient
from risk_control.engines import adjoint
from risk_control.engines.adjoint import adjoint_gradient
from risk_control.policy import Policy
from risk_control.simulation import NoiseSource, simulate
from risk_control.simulation.sweep import Methods, fast_method, fast_rollout
from risk_control.systems import Astrobee, Obstacles, System, Unicycle

from problems import DiagonalPendulum, GeneralPendulum, Pendulum, preset_problem

F64 = torch.float64
STEPS = 40  # short grid: the recursion is per step, so 40 steps exercise the code that 200 do
N_PATHS = 128
# the required agreement with simulate + autograd; observed: ~3e-7 in float32 (the forward repeats
# simulate's float operations, the backward sums in another order) and ~1e-15 in float64
RTOL = {torch.float32: 1e-5, torch.float64: 1e-10}
# fast_rollout against simulate: the same operations fused differently by the CPU's kernels, so
# in float32 a cost of 10⁴–10⁵ (deep in an obstacle's penalty) carries the rounding of S = 200
# steps, S·ε ≈ 1.2e-5 and a few times that at worst: 3.6e-5 was seen on one path of 512 on an
# AMD EPYC machine, while an earlier one agreed to 1e-5
FAST_RTOL = {torch.float32: 1e-4, torch.float64: 1e-10}


# ----- problems ----------------------------------------------------------------
def _weights(n_paths: int, dtype) -> torch.Tensor:
    """Non-uniform weights in [0, 2): as ζ of a risk measure."""
    return 2.0 * torch.rand(n_paths, generator=torch.Generator().manual_seed(7), dtype=torch.float64).to(dtype)


def _reference(system, policy, noise, weights, scheme="euler"):
    """simulate + autograd: the straightforward implementation."""
    rollout = simulate(system, policy, noise, scheme=scheme)
    grads = torch.autograd.grad((weights * rollout.costs).sum(), (policy.feedforward, policy.gain))
    return rollout.detach(), grads


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def _assert_same(system, policy, noise, weights, scheme="euler"):
    """The adjoint engine's rollout and gradients against simulate + autograd; returns the latter's rollout."""
    dtype = noise.dtype
    expected, (grad_v, grad_gain) = _reference(system, policy, noise, weights, scheme)
    rollout, (adj_v, adj_gain) = adjoint_gradient(system, policy, noise, weights, scheme=scheme)
    torch.testing.assert_close(rollout.costs, expected.costs, rtol=RTOL[dtype], atol=0)
    torch.testing.assert_close(rollout.running, expected.running, rtol=RTOL[dtype], atol=0)
    torch.testing.assert_close(rollout.terminal, expected.terminal, rtol=RTOL[dtype], atol=RTOL[dtype])
    assert torch.equal(rollout.collided, expected.collided)
    assert _relative(adj_v, grad_v) < RTOL[dtype]
    assert _relative(adj_gain, grad_gain) < RTOL[dtype]
    return expected


# ----- the presets: adjoint and fast path against simulate + autograd ------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["unicycle", "astrobee"])
def test_adjoint_equals_autograd_on_presets(name, dtype):
    """Costs, collision flags and ∂/∂(v, Λ) of Σ w J equal simulate + autograd (1e-5 f32, 1e-10 f64)."""
    system, policy = preset_problem(name, dtype)
    assert policy.gain.abs().min() > 0
    methods = Methods.of(system)
    assert None not in (methods.cost_terms, methods.drift_vjp, methods.cost_grad, methods.terminal_grad)
    noise = NoiseSource.for_system(system, 1).increments(0, N_PATHS, dtype=dtype)
    expected = _assert_same(system, policy, noise, _weights(N_PATHS, dtype))
    assert 0 < expected.collided.float().mean() < 1  # both branches of the collision test are exercised


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["unicycle", "astrobee"])
def test_fast_rollout_equals_simulate(name, dtype):
    """The forward-only path gives simulate's costs (1e-4 f32, 1e-10 f64) and the very same collision flags."""
    system, policy = preset_problem(name, dtype, seed=3)
    noise = NoiseSource.for_system(system, 2).increments(0, 4 * N_PATHS, dtype=dtype)
    with torch.no_grad():
        expected = simulate(system, policy, noise)
    rollout = fast_rollout(system, policy, noise)
    torch.testing.assert_close(rollout.costs, expected.costs, rtol=FAST_RTOL[dtype], atol=0)
    assert torch.equal(rollout.collided, expected.collided)
    assert 0 < expected.collided.float().mean() < 1
    assert rollout.states is None and not rollout.costs.requires_grad


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", ["unicycle", "astrobee"])
def test_cuda_engine_equals_the_cpu(name):
    """On a GPU in float64, the adjoint engine and the fast rollout give the CPU's costs, flags and
    gradients on the same increments (1e-10), with every tensor left on the GPU."""
    system, policy = preset_problem(name, F64)
    noise = NoiseSource.for_system(system, 1).increments(0, N_PATHS, dtype=F64)
    weights = _weights(N_PATHS, F64)
    cpu, (cpu_v, cpu_gain) = adjoint_gradient(system, policy, noise, weights)
    gpu_system, gpu_policy = system.to("cuda"), policy.to("cuda")
    gpu, (gpu_v, gpu_gain) = adjoint_gradient(gpu_system, gpu_policy, noise.cuda(), weights.cuda())
    assert gpu.costs.is_cuda and gpu_v.is_cuda
    torch.testing.assert_close(gpu.costs.cpu(), cpu.costs, rtol=1e-10, atol=0)
    assert torch.equal(gpu.collided.cpu(), cpu.collided)
    assert _relative(gpu_v.cpu(), cpu_v) < 1e-10 and _relative(gpu_gain.cpu(), cpu_gain) < 1e-10
    fast = fast_rollout(gpu_system, gpu_policy, noise.cuda())
    torch.testing.assert_close(fast.costs.cpu(), cpu.costs, rtol=1e-10, atol=0)


def test_blocks_of_paths_add_up():
    """Blocks of 50 paths (the last one short) give the whole batch's costs and gradients (1e-12, float64)."""
    system, policy = preset_problem("astrobee", F64, seed=6)
    noise = NoiseSource.for_system(system, 3).increments(0, N_PATHS, dtype=F64)
    weights = _weights(N_PATHS, F64)
    whole, (whole_v, whole_gain) = adjoint_gradient(system, policy, noise, weights)
    blocks, (block_v, block_gain) = adjoint_gradient(system, policy, noise, weights, chunk_size=50)
    torch.testing.assert_close(blocks.costs, whole.costs, rtol=1e-12, atol=0)  # per-path work: rounding only
    assert torch.equal(blocks.collided, whole.collided)
    assert _relative(block_v, whole_v) < 1e-12 and _relative(block_gain, whole_gain) < 1e-12
    torch.testing.assert_close(fast_rollout(system, policy, noise, chunk_size=50).costs, whole.costs,
                               rtol=1e-12, atol=0)


def _tail_of(costs: torch.Tensor) -> torch.Tensor:
    """A weights function that depends on J itself, as a baseline's: 2 on the costs above their median."""
    return 2.0 * (costs > costs.median()).to(costs.dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_weights_of_the_costs_take_one_sweep_and_give_the_gradient_of_those_weights(dtype, monkeypatch):
    """A weights function is called once, with the costs of the very rollout the adjoint returns
    (every path's, over several path blocks), after one forward sweep per block, and the gradient
    is bit for bit that of its weights passed as a tensor: the same sweep and the same reverse pass."""
    system, policy = preset_problem("astrobee", dtype, seed=6)
    noise = NoiseSource.for_system(system, 3).increments(0, N_PATHS, dtype=dtype)
    calls, sweeps = [], []
    sweep = adjoint.forward_sweep
    monkeypatch.setattr(adjoint, "forward_sweep", lambda *args, **kw: sweeps.append(1) or sweep(*args, **kw))

    def weigh(costs):
        calls.append(costs.clone())
        return _tail_of(costs)

    rollout, grads = adjoint_gradient(system, policy, noise, weigh, chunk_size=50)
    assert len(sweeps) == 3    # 128 paths in blocks of 50: one sweep each, none repeated
    assert len(calls) == 1 and torch.equal(calls[0], rollout.costs)   # all N costs, from its own sweep
    again, want = adjoint_gradient(system, policy, noise, _tail_of(rollout.costs), chunk_size=50)
    assert torch.equal(again.costs, rollout.costs)
    assert all(torch.equal(g, w) for g, w in zip(grads, want))


@pytest.mark.parametrize("engine, chunk_size", [("adjoint", None), ("adjoint", 50), ("reverse", None)])
def test_weighted_gradient_weighs_by_the_costs_of_the_iterate_on_every_engine(engine, chunk_size):
    """Through weighted_gradient a weights function gives the gradient of mean(w(J) · J) at the
    iterate's own J: the adjoint over all paths reads J from its sweep, a chunked or another engine
    from a forward pass first; all agree with the tensor weights to rounding (float64)."""
    system, policy = preset_problem("unicycle", F64, seed=2)
    noise = NoiseSource.for_system(system, 5).increments(0, N_PATHS, dtype=F64)
    costs = fast_rollout(system, policy, noise).costs
    want = [g / N_PATHS for g in adjoint_gradient(system, policy, noise, _tail_of(costs))[1]]
    for p in policy.params():
        p.grad = None
    weighted_gradient(system, policy, noise, _tail_of, engine=engine, chunk_size=chunk_size)
    for p, w in zip(policy.params(), want):
        assert _relative(p.grad, w) < 1e-10


def test_a_weights_function_must_return_n_weights():
    """A weights function that returns the wrong shape or no tensor is refused in one line."""
    system = Unicycle(steps=STEPS)
    policy = Policy.zeros(STEPS, 1, 3, system.horizon)
    noise = NoiseSource.for_system(system, 0).increments(0, 4)
    with pytest.raises(ValueError, match=r"the weights function must have shape \(4,\), got \(3,\)"):
        adjoint_gradient(system, policy, noise, lambda costs: costs[:3])
    with pytest.raises(ValueError, match=r"the weights function must give a tensor of shape \(4,\), got float"):
        weighted_gradient(system, policy, noise, lambda costs: 1.0)


def test_inflated_obstacles_are_seen():
    """A system facing inflated obstacles (with_obstacles) collides where simulate says, through the fast path."""
    system, policy = preset_problem("astrobee", F64, seed=4)
    bigger = system.with_obstacles(system.obstacles.inflated(0.2))  # +20 %: a figure docs/method.md §6 asks for
    noise = NoiseSource.for_system(system, 5).increments(0, N_PATHS, dtype=F64)
    with torch.no_grad():
        expected = simulate(bigger, policy, noise)
    assert torch.equal(fast_rollout(bigger, policy, noise).collided, expected.collided)
    assert expected.collided.sum() > fast_rollout(system, policy, noise).collided.sum()


# ----- user systems: the autograd fallback ----------------------------------------
def _user_problem(system, seed=0, n_paths=32):
    gen = torch.Generator().manual_seed(seed)
    steps = system.steps
    policy = Policy(0.5 * torch.randn(steps, 1, generator=gen, dtype=F64),
                    0.1 * torch.randn(steps + 1, 2, generator=gen, dtype=F64), system.horizon,
                    gain=torch.tensor([[-0.8, -0.4]], dtype=F64))
    noise = NoiseSource.for_system(system, seed).increments(0, n_paths, dtype=F64)
    return policy, noise, _weights(n_paths, F64)


@pytest.mark.parametrize("system_class", [Pendulum, DiagonalPendulum, GeneralPendulum])
def test_adjoint_equals_autograd_without_analytic_derivatives(system_class):
    """A user system with no fast methods (or stale ones) still gets simulate + autograd's numbers (1e-10)."""
    system = system_class()
    methods = Methods.of(system)
    assert methods.drift_vjp is None and methods.drift_columns is None
    if system_class is Pendulum:  # its own f and g make the base fast cost methods stale
        assert (methods.cost_terms, methods.cost_grad, methods.terminal_grad) == (None, None, None)
    _assert_same(system, *_user_problem(system))


def test_milstein_on_diagonal_noise():
    """Milstein (diagonal, state-dependent noise) through the fallback equals simulate + autograd (1e-10)."""
    system = DiagonalPendulum()
    _assert_same(system, *_user_problem(system, seed=1), scheme="milstein")


class ControlledGBM(System):
    """dX = (μX + u) dt + sX dW, f = X², g = X_T: its Milstein recursion has a closed form."""

    state_dim = control_dim = noise_dim = 1
    noise_type = "diagonal"
    mu, s = 0.3, 0.5  # any values; s = 0.5 makes the Milstein correction visible

    def __init__(self, steps: int):
        super().__init__(horizon=1.0, steps=steps, x0=(1.0,), feedforward_weight=0.1, gain_weight=0.1)

    def drift(self, t, x, u):
        return self.mu * x + u

    def diffusion(self, t, x):
        return self.s * x

    def running_cost(self, t, x, u, x_ref):
        return (x * x).sum(-1)

    def terminal_cost(self, x, x_ref):
        return x[..., 0]


def test_milstein_known_answer_and_finite_differences():
    """fast_rollout's Milstein X_T equals X + (μX+u)Δt + sXΔW + ½s²X(ΔW²−Δt) stepped by hand (1e-13),
    and the adjoint ∂/∂v_3, ∂/∂Λ equal central differences with the same noise (1e-7 relative)."""
    steps, n_paths = 20, 8
    system = ControlledGBM(steps)
    gen = torch.Generator().manual_seed(0)
    policy = Policy(0.1 * torch.randn(steps, 1, generator=gen, dtype=F64), torch.zeros(steps + 1, 1, dtype=F64),
                    1.0, gain=torch.tensor([[-0.2]], dtype=F64))
    noise = NoiseSource.for_system(system, 0).increments(0, n_paths)
    weights = _weights(n_paths, F64)
    x, dt, s = torch.ones(n_paths, dtype=F64), system.dt, system.s
    v, gain = policy.feedforward.detach()[:, 0], policy.gain.detach()[0, 0]
    for k in range(steps):
        dw = noise[k, :, 0]
        x = x + (system.mu * x + v[k] + gain * x) * dt + s * x * dw + 0.5 * s * s * x * (dw * dw - dt)
    torch.testing.assert_close(fast_rollout(system, policy, noise, scheme="milstein").terminal, x,
                               rtol=1e-13, atol=0)  # the same operations up to ordering: rounding only

    _, (grad_v, grad_gain) = adjoint_gradient(system, policy, noise, weights, scheme="milstein")

    def objective(dv: float, dgain: float) -> float:
        shifted_v = policy.feedforward.detach().clone()
        shifted_v[3, 0] += dv
        shifted = Policy(shifted_v, policy.reference, 1.0, gain=policy.gain.detach() + dgain)
        return float((weights * fast_rollout(system, shifted, noise, scheme="milstein").costs).sum())

    h = 1e-6  # central differences in float64: O(h²) truncation ~1e-12 beside rounding ~1e-10
    fd_v = (objective(h, 0.0) - objective(-h, 0.0)) / (2 * h)
    fd_gain = (objective(0.0, h) - objective(0.0, -h)) / (2 * h)
    assert abs(grad_v[3, 0] - fd_v) < 1e-7 * abs(fd_v)
    assert abs(grad_gain[0, 0] - fd_gain) < 1e-7 * abs(fd_gain)


def test_stale_fast_methods_are_ignored():
    """A preset subclass that changes f or g gets autograd for them, not the preset's now-wrong derivative."""

    class UnicycleWithControlCost(Unicycle):
        def running_cost(self, t, x, u, x_ref):
            return super().running_cost(t, x, u, x_ref) + 0.7 * (u * u).sum(-1)

        def terminal_cost(self, x, x_ref):
            return self.reference_terminal_cost(x)

    _, policy = preset_problem("unicycle", F64)
    system = UnicycleWithControlCost(steps=STEPS, horizon=4.0, x0=(0.0, 0.45, 0.0)).to(F64)
    for name in ("running_cost_terms", "running_cost_grad", "terminal_cost_grad"):
        assert fast_method(system, name) is None
    assert fast_method(system, "drift_vjp") is not None  # the drift is still Unicycle's
    noise = NoiseSource.for_system(system, 1).increments(0, 32, dtype=F64)
    _assert_same(system, policy, noise, _weights(32, F64))


def test_stale_obstacle_methods_are_ignored():
    """Obstacles whose potential is changed by a subclass disable the fast cost methods that rely on it."""

    class SofterObstacles(Obstacles):
        def potential(self, position):
            return 0.5 * super().potential(position)

    system = Unicycle(steps=STEPS)
    system = system.with_obstacles(SofterObstacles([(2.5, -0.15, 0.5)], y_max=1.5))
    assert fast_method(system, "running_cost_terms") is None and fast_method(system, "running_cost_grad") is None


# ----- analytic derivatives against autograd at random points ------------------------
def _random_states(system: System, n_points: int, gen) -> tuple[torch.Tensor, torch.Tensor]:
    """States spread over the corridor (inside discs, near and beyond the walls too) and controls."""
    x = torch.randn(n_points, system.state_dim, generator=gen, dtype=F64)
    x[:, 0] = 10.0 * torch.rand(n_points, generator=gen, dtype=F64)  # along both corridors
    x[:, 1] = 2.0 * torch.rand(n_points, generator=gen, dtype=F64) - 1.0  # |p_y| ≤ 1: beyond Astrobee's 0.85 wall
    u = torch.randn(n_points, system.control_dim, generator=gen, dtype=F64)
    return x, u


@pytest.mark.parametrize("name", ["unicycle", "astrobee"])
def test_analytic_derivatives_equal_autograd(name):
    """drift_columns = drift, and drift_vjp, running_cost_grad, terminal_cost_grad equal autograd (1e-12 relative)."""
    system = (Unicycle() if name == "unicycle" else Astrobee()).to(F64)
    gen = torch.Generator().manual_seed(11)
    x, u = _random_states(system, 500, gen)
    p = torch.randn(x.shape, generator=gen, dtype=F64)
    x_ref = torch.randn(system.state_dim, generator=gen, dtype=F64)
    xg, ug = x.clone().requires_grad_(), u.clone().requires_grad_()
    drift = system.drift(0.0, xg, ug)
    assert torch.equal(torch.stack(system.drift_columns(0.0, x, u), -1), drift.detach())  # the same operations
    want_x, want_u = torch.autograd.grad(drift, (xg, ug), p)
    got_x, got_u = system.drift_vjp(0.0, x, u, p)
    assert _relative(got_x, want_x) < 1e-12 and _relative(got_u, want_u) < 1e-12
    cost = system.running_cost(0.0, xg, ug, x_ref)
    want_fx, = torch.autograd.grad(cost.sum(), xg)
    got_fx, got_fu = system.running_cost_grad(0.0, x, u, x_ref)
    assert got_fu is None and _relative(got_fx, want_fx) < 1e-12
    value, hit, grad_x, _ = system.running_cost_terms(0.0, x, u, x_ref, with_grad=True)
    torch.testing.assert_close(value, cost.detach(), rtol=1e-13, atol=0)
    assert torch.equal(hit, system.collides(x)) and 0 < hit.float().mean() < 1
    assert torch.equal(grad_x, got_fx)
    assert torch.equal(system.terminal_cost_grad(x, x_ref), torch.zeros_like(x))  # g = 0 in the stochastic problem


def test_potential_grad_equals_autograd():
    """Obstacles.potential_grad equals autograd of potential (1e-12), potential_terms equals potential
    and collides exactly on collision flags; points lie inside discs, in the margins and past the walls."""
    obstacles = Unicycle().obstacles.to(F64).inflated(0.1)
    gen = torch.Generator().manual_seed(5)
    points = torch.stack([10.0 * torch.rand(2000, generator=gen, dtype=F64),
                          3.4 * torch.rand(2000, generator=gen, dtype=F64) - 1.7], -1)  # |p_y| up to 1.7 > 1.5
    pg = points.clone().requires_grad_()
    potential = obstacles.potential(pg)
    want, = torch.autograd.grad(potential.sum(), pg)
    assert _relative(obstacles.potential_grad(points), want) < 1e-12
    value, hit, grad = obstacles.potential_terms(points, with_grad=True)
    torch.testing.assert_close(value, potential.detach(), rtol=1e-14, atol=0)
    assert torch.equal(hit, obstacles.collides(points))
    assert torch.equal(grad, obstacles.potential_grad(points))
    active = (want.abs().sum(-1) > 0).float().mean()
    assert 0.05 < active < 0.95  # the penalty is active at some points and flat at others


def test_skipped_discs_and_walls_change_nothing():
    """Bundles that skip discs or the wall (bounding-box culling) get bit for bit the values of the same
    points computed with nothing skipped, in float32, also on the margin circle and the wall threshold."""
    obstacles = Astrobee().obstacles.to(torch.float32)
    (cx, cy), r = obstacles.centers[1].tolist(), obstacles.effective_radii[1].item()
    gen = torch.Generator().manual_seed(9)
    angle = 0.01 * torch.rand(200, generator=gen) - 0.005  # an arc of the margin circle, its box just inside
    ring = (r * obstacles.margin**0.5) * (1 + 1e-6 * torch.randn(200, generator=gen))
    threshold = obstacles.y_max - obstacles.wall_offset
    bundles = [torch.stack([cx + ring * torch.cos(angle), cy + ring * torch.sin(angle)], -1),
               torch.stack([5.5 + 0.01 * torch.randn(200, generator=gen),  # at the wall threshold, between discs
                            threshold * (1 + 1e-6 * torch.randn(200, generator=gen))], -1),
               torch.tensor([[5.8, 0.0], [5.9, 0.1]])]  # near nothing at all
    # anchors widen the bounding box over every disc and past both walls: nothing is skipped
    anchors = torch.tensor([[0.0, -1.0], [6.0, 1.0]])
    for bundle in bundles:
        culled = obstacles.potential_terms(bundle, with_grad=True)
        full = obstacles.potential_terms(torch.cat([bundle, anchors]), with_grad=True)
        for got, want in zip(culled, full):
            assert torch.equal(got, want[:len(bundle)])
    assert (culled[0] == 0).all() and not culled[1].any()  # the last bundle: a case where all is skipped


# ----- contract ---------------------------------------------------------------------
def test_bad_inputs_are_refused():
    """Wrong weights, scheme, chunk size or fast-method name raise a one-line ValueError naming the value."""
    system = Unicycle(steps=STEPS)
    policy = Policy.zeros(STEPS, 1, 3, system.horizon)
    noise = NoiseSource.for_system(system, 0).increments(0, 4)
    with pytest.raises(ValueError, match=r"weights must have shape \(4,\)"):
        adjoint_gradient(system, policy, noise, torch.ones(5, dtype=F64))
    with pytest.raises(ValueError, match="scheme='rk4'"):
        adjoint_gradient(system, policy, noise, torch.ones(4, dtype=F64), scheme="rk4")
    with pytest.raises(ValueError, match="scheme='rk4'"):
        fast_rollout(system, policy, noise, scheme="rk4")
    with pytest.raises(ValueError, match="chunk_size=0"):
        fast_rollout(system, policy, noise, chunk_size=0)
    with pytest.raises(ValueError, match="fast method 'drift_jvp'"):
        fast_method(system, "drift_jvp")
