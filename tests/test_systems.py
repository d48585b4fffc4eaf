"""Tests of risk_control.systems: the two presets' dynamics against docs/method.md §5 by hand, the
obstacle penalty and collision test, a user-defined system end to end, and the reference solve."""
import math

import pytest
import torch

from problems import open_loop
from risk_control.algorithms.gda import GDA
from risk_control.engines import weighted_gradient
from risk_control.risk import CVaR
from risk_control.simulation import NoiseSource, simulate
from risk_control.simulation.reference import solve_reference
from risk_control.systems import SYSTEMS, Astrobee, ControlAffineSystem, Obstacles, System, Unicycle

F64 = torch.float64


# ------------------------------------------------------------------ a user-defined system
class PointMass(System):
    """A 2-D double integrator x = (p_x, p_y, v_x, v_y), u = acceleration, past one disc."""

    name = "point_mass"
    state_dim, control_dim, noise_dim = 4, 2, 2
    noise_type = "additive"  # σ depends on t only: diffusion returns (n, d)

    def __init__(self, *, steps: int = 50, noise: float = 0.05):
        super().__init__(horizon=5.0, steps=steps, x0=(0.0, 0.0, 0.0, 0.0), goal=(4.0, 0.0),
                         obstacles=Obstacles([(2.0, 0.1, 0.5)], y_max=1.5),
                         obstacle_weight=20.0, goal_weight=50.0)  # goal pads to rest at (4, 0)
        sigma = torch.zeros(4, 2, dtype=torch.float64)
        sigma[2, 0] = sigma[3, 1] = noise  # random forces act on the velocities
        self.register_buffer("sigma", sigma)  # a buffer, so system.to(dtype) moves it

    def drift(self, t, x, u):
        return torch.cat([x[..., 2:], u], dim=-1)

    def diffusion(self, t, x):
        return self.sigma


def test_user_defined_system_runs_end_to_end():
    """PointMass, defined above with no edit elsewhere, simulates, solves its reference
    (goal reached, collision-free) and trains: 8 CVaR GDA steps cut the risk and collisions."""
    system = PointMass()
    ref = solve_reference(system)
    assert ref.collision_free and ref.miss_distance < 0.3 and ref.min_clearance > 1.0
    n_paths = 256
    noise = NoiseSource.for_system(system, 0).increments(0, n_paths)
    policy = open_loop(system, ref)
    with torch.no_grad():
        start = simulate(system, policy, noise)
    assert torch.isfinite(start.costs).all() and start.collided.any()  # noise matters here
    gda = GDA(policy, torch.optim.Adam(policy.parameters(), lr=0.03), CVaR(0.2), n_paths, beta=1.0)
    records = [gda.step(lambda w: weighted_gradient(system, policy, noise, w)) for _ in range(8)]
    # seen: risk 5.98 -> 2.50 and collisions 39% -> 0.4%; the feedback gain does most of it
    assert records[-1].risk < 0.7 * records[0].risk
    assert records[-1].collision_rate < 0.5 * records[0].collision_rate
    assert float(policy.gain.detach().abs().max()) > 0


def test_missing_abstract_method_raises_type_error():
    """A System subclass without drift (or a control-affine one without b0) cannot be instantiated."""
    class NoDrift(System):
        state_dim = control_dim = noise_dim = 2

        def diffusion(self, t, x):
            return torch.eye(2, dtype=F64)

    class NoB0(ControlAffineSystem):
        state_dim = control_dim = noise_dim = 2

        def control_fields(self, t, x):
            return x.new_zeros(x.shape[:-1] + (2, 2))

        def diffusion(self, t, x):
            return torch.eye(2, dtype=F64)

    kwargs = dict(horizon=1.0, steps=4, x0=(0.0, 0.0), goal=(1.0, 0.0),
                  obstacles=Obstacles([(5.0, 0.0, 0.5)], 1.0), obstacle_weight=1.0, goal_weight=1.0)
    for cls in (NoDrift, NoB0):
        with pytest.raises(TypeError, match="abstract"):
            cls(**kwargs)


# ------------------------------------------------------------------ presets
def _random_states(n, dim, seed):
    return torch.randn(n, dim, generator=torch.Generator().manual_seed(seed), dtype=F64)


def test_astrobee_drift_matches_spec_by_hand():
    """Astrobee drift = b0 + Σ u_i b_i with b0 = (v, ω, 0), b1 = (0, cos θ/M, sin θ/M, 0),
    b2 = (0, −sin θ/M, cos θ/M, 0), b3 = (0, 0, 0, 1/I); M = 9.58 kg, I = 0.162 kg·m² by default."""
    system = Astrobee()
    assert system.mass == 9.58 and system.inertia == 0.162  # NASA's measured values (docs/method.md §5)
    for mass, inertia in ((9.58, 0.162), (2.0, 0.5)):
        system = Astrobee(mass=mass, inertia=inertia)
        x, u = _random_states(6, 6, 0), _random_states(6, 3, 1)
        drift = system.drift(0.0, x, u)
        for i in range(6):
            px, py, th, vx, vy, om = x[i].tolist()
            fx, fy, tau = u[i].tolist()
            c, s = math.cos(th), math.sin(th)
            manual = [vx, vy, om, (c * fx - s * fy) / mass, (s * fx + c * fy) / mass, tau / inertia]
            assert drift[i].tolist() == pytest.approx(manual, rel=1e-13, abs=1e-15)
        fields = system.control_fields(0.0, x)
        th = x[:, 2]
        zero = torch.zeros_like(th)
        b1 = torch.stack([zero, zero, zero, th.cos() / mass, th.sin() / mass, zero], -1)
        b2 = torch.stack([zero, zero, zero, -th.sin() / mass, th.cos() / mass, zero], -1)
        torch.testing.assert_close(fields[..., 0], b1, rtol=1e-14, atol=0)
        torch.testing.assert_close(fields[..., 1], b2, rtol=1e-14, atol=0)
        assert torch.equal(fields[..., 2], torch.stack([zero] * 5 + [zero + 1 / inertia], -1))


def test_unicycle_drift_matches_spec_by_hand():
    """Unicycle drift = (V cos θ, V sin θ, ω_max tanh(u/ω_max)), V = 1, ω_max = 1.5 by default."""
    system = Unicycle()
    assert system.speed == 1.0 and system.max_turn_rate == 1.5
    x, u = _random_states(8, 3, 2), 3.0 * _random_states(8, 1, 3)
    drift = system.drift(0.0, x, u)
    for i in range(8):
        th, w = float(x[i, 2]), float(u[i, 0])
        assert drift[i].tolist() == pytest.approx([math.cos(th), math.sin(th), 1.5 * math.tanh(w / 1.5)],
                                                  rel=1e-13, abs=1e-15)
    fast = Unicycle(speed=2.0, max_turn_rate=0.5).drift(0.0, x, u)
    torch.testing.assert_close(fast[:, :2], 2.0 * drift[:, :2], rtol=1e-14, atol=0)


def test_unicycle_turn_rate_saturates():
    """The turn rate ω_max tanh(u/ω_max) is below ω_max in magnitude, tends to ±ω_max for large
    |u|, and has slope 1 at u = 0 (an unsaturated small command passes through)."""
    system = Unicycle()
    x = torch.zeros(5, 3, dtype=F64)
    u = torch.tensor([[-1e3], [-1.0], [0.0], [1.0], [1e3]], dtype=F64, requires_grad=True)
    turn = system.drift(0.0, x, u)[:, 2]
    assert (turn.abs() <= 1.5).all()
    assert (float(turn[0].detach()) == pytest.approx(-1.5, abs=1e-12)
            and float(turn[4].detach()) == pytest.approx(1.5, abs=1e-12))
    slope, = torch.autograd.grad(turn.sum(), u)
    assert float(slope[2, 0]) == pytest.approx(1.0, rel=1e-12)
    assert float(slope[3, 0]) == pytest.approx(1.0 / math.cosh(1.0 / 1.5) ** 2, rel=1e-12)


def test_presets_carry_spec_values():
    """The presets' horizons, grids, noise, corridors and discs are docs/method.md §5's starting values."""
    assert set(SYSTEMS) == {"unicycle", "astrobee"} and SYSTEMS["unicycle"] is Unicycle
    uni, bee = Unicycle(), Astrobee()
    assert (uni.horizon, uni.steps, uni.obstacles.y_max, uni.obstacles.margin) == (10.0, 200, 1.5, 1.2)
    assert torch.equal(uni.sigma, torch.diag(torch.tensor([0.01, 0.01, 0.02], dtype=F64)))
    assert uni.obstacles.centers.tolist() == [[2.5, -0.15], [5.5, 0.3], [8.0, -0.25]]
    assert uni.obstacles.radii.tolist() == [0.5, 0.5, 0.45]
    assert uni.goal.tolist() == [10.0, 0.0, 0.0] and uni.goal_metric.tolist() == [1.0, 1.0, 0.0]
    assert (bee.horizon, bee.steps, bee.obstacles.y_max, bee.obstacles.margin) == (60.0, 200, 0.85, 1.5)
    assert bee.obstacles.centers.tolist() == [[1.5, 0.25], [3.0, -0.3], [4.5, 0.25]]
    assert bee.sigma.shape == (6, 3) and bee.sigma[3, 0] == bee.sigma[4, 1] == bee.sigma[5, 2] == 1e-3
    assert bee.sigma.abs().sum() == pytest.approx(3e-3)  # nothing else is noisy
    assert (bee.feedforward_weight, bee.gain_weight) == (30.0, 10.0)  # c_λ tuned from the paper's 1e-3


# ------------------------------------------------------------------ obstacles
R, MARGIN = 0.5, 1.2
ONE_DISC = Obstacles([(0.0, 0.0, R)], y_max=10.0, margin=MARGIN)  # the walls are far away


def _ring(distance, n=12):
    """n points at ``distance`` from the origin in evenly spread directions, (n, 2)."""
    a = torch.arange(n, dtype=F64) * 2 * math.pi / n + 0.1
    return distance * torch.stack([a.cos(), a.sin()], -1)


def test_potential_vanishes_beyond_margin_and_matches_formula_inside():
    """P = 0 where |p − c|²/r² ≥ m_o, and P = (m_o − |p − c|²/r²)² > 0 inside."""
    edge = R * math.sqrt(MARGIN)
    assert torch.equal(ONE_DISC.potential(_ring(edge * 1.001)), torch.zeros(12, dtype=F64))
    for d in (0.3 * R, R, 0.999 * edge):
        p = ONE_DISC.potential(_ring(d))
        assert (p > 0).all()
        torch.testing.assert_close(p, torch.full((12,), (MARGIN - d * d / R**2) ** 2, dtype=F64))


def _grad(obstacles, points):
    points = points.clone().requires_grad_(True)
    g, = torch.autograd.grad(obstacles.potential(points).sum(), points)
    return g


def test_potential_gradient_is_continuous_across_the_margin():
    """P is C¹: ∇P = −4 (m_o − q)+ (p − c)/r² with q = |p − c|²/r² (checked against autograd),
    and ∇P → 0 from both sides of the margin circle q = m_o, so it has no jump there."""
    points = _ring(0.9 * R)
    q = (points * points).sum(-1, keepdim=True) / R**2
    torch.testing.assert_close(_grad(ONE_DISC, points), -4 * (MARGIN - q) * points / R**2)
    edge = R * math.sqrt(MARGIN)
    for eps in (1e-3, 1e-6):
        inside, outside = _grad(ONE_DISC, _ring(edge * (1 - eps))), _grad(ONE_DISC, _ring(edge * (1 + eps)))
        assert torch.equal(outside, torch.zeros_like(outside))
        # |∇P| just inside is 4 (2ε m_o) √m_o / r = O(ε): it vanishes as ε → 0
        bound = 4 * 2.1 * eps * MARGIN * math.sqrt(MARGIN) / R
        assert float(inside.norm(dim=-1).max()) < bound


def test_wall_penalty_by_hand():
    """The wall term w_wall relu(|p_y| − (y_max − δ))² is 0 inside the offset band and w_wall δ²
    at the corridor wall."""
    walls = Obstacles([(50.0, 0.0, 0.5)], y_max=1.5, margin=1.2, wall_weight=100.0, wall_offset=0.1)
    p = torch.tensor([[0.0, 1.39], [0.0, 1.5], [0.0, -1.5], [0.0, -1.45]], dtype=F64)
    expected = torch.tensor([0.0, 100 * 0.1**2, 100 * 0.1**2, 100 * 0.05**2], dtype=F64)
    torch.testing.assert_close(walls.potential(p), expected)


def test_collision_and_clearance():
    """Collides at distance < r and outside the corridor |p_y| > y_max, not at distance > r
    inside it; clearance is the smallest distance / radius."""
    obstacles = Obstacles([(0.0, 0.0, 0.5), (3.0, 0.0, 0.25)], y_max=1.5)
    assert obstacles.collides(_ring(0.499)).all()
    assert not obstacles.collides(_ring(0.501)).any()
    p = torch.tensor([[1.5, 1.501], [1.5, -1.501], [1.5, 1.499], [3.0, 0.2], [3.0, -0.26]], dtype=F64)
    assert obstacles.collides(p).tolist() == [True, True, False, True, False]
    far = torch.tensor([[0.0, 1.0], [3.0, 0.5], [1.5, 0.0]], dtype=F64)
    # 1.0/0.5 from disc 0; 0.5/0.25 from disc 1; min(1.5/0.5, 1.5/0.25)
    torch.testing.assert_close(obstacles.clearance(far), torch.tensor([2.0, 2.0, 3.0], dtype=F64))
    torch.testing.assert_close(obstacles.wall_gap(far), torch.tensor([0.5, 1.0, 1.5], dtype=F64))


def test_inflation_scales_radii():
    """inflation = 0.1 scales every radius by 1.1 for collisions and penalty; inflated() is
    relative to the base radii; with_obstacles leaves the original system untouched."""
    base = Obstacles([(0.0, 0.0, 0.5), (3.0, 0.0, 0.4)], y_max=1.5)
    big = Obstacles([(0.0, 0.0, 0.5), (3.0, 0.0, 0.4)], y_max=1.5, inflation=0.1)
    torch.testing.assert_close(big.effective_radii, torch.tensor([0.55, 0.44], dtype=F64))
    torch.testing.assert_close(base.inflated(0.2).inflated(0.1).effective_radii, big.effective_radii)
    p = _ring(0.5 * 1.05)  # between r and 1.1 r
    assert not base.collides(p).any() and big.collides(p).all()
    same = Obstacles([(0.0, 0.0, 0.55), (3.0, 0.0, 0.44)], y_max=1.5)
    torch.testing.assert_close(big.potential(_ring(0.6)), same.potential(_ring(0.6)))
    system = Unicycle()
    bigger = system.inflated(0.1)
    assert bigger.obstacles.inflation == 0.1 and system.obstacles.inflation == 0.0
    torch.testing.assert_close(bigger.obstacles.effective_radii, 1.1 * system.obstacles.radii)
    assert bigger.obstacles.y_max == system.obstacles.y_max and bigger.x0 is system.x0


def test_the_per_step_disc_list_follows_every_change_of_the_buffers():
    """discs() is read once and kept, but reflects an in-place change of a buffer, a new dtype
    (float64 → float32 → float64 rounds the centres) and a changed inflation, as a fresh read would."""
    def fresh(o):
        return list(zip(o.centers[:, 0].tolist(), o.centers[:, 1].tolist(), (o.effective_radii ** 2).tolist()))
    obstacles = Obstacles([(0.1, 0.2, 0.5), (3.0, -0.3, 0.4)], y_max=1.5)
    assert obstacles.discs() == fresh(obstacles) and obstacles.discs() is obstacles.discs()
    with torch.no_grad():
        obstacles.centers.add_(0.25)
        obstacles.radii.mul_(2.0)
    assert obstacles.discs() == fresh(obstacles) and obstacles.discs()[0][:2] == pytest.approx((0.35, 0.45))
    obstacles.to(torch.float32).to(torch.float64)
    assert obstacles.discs() == fresh(obstacles) and obstacles.discs()[0][0] != 0.35
    obstacles.inflation = 0.1
    assert obstacles.discs() == fresh(obstacles) and obstacles.discs()[0][2] == pytest.approx((1.1 * 1.0) ** 2)


def test_bad_obstacles_raise():
    """Non-positive radius, margin ≤ 1 and inflation ≤ −1 raise ValueError naming the value."""
    with pytest.raises(ValueError, match="-0.1"):
        Obstacles([(0.0, 0.0, -0.1)], 1.0)
    with pytest.raises(ValueError, match="margin=1.0"):
        Obstacles([(0.0, 0.0, 0.5)], 1.0, margin=1.0)
    with pytest.raises(ValueError, match="inflation=-1"):
        Obstacles([(0.0, 0.0, 0.5)], 1.0, inflation=-1.0)


# ------------------------------------------------------------------ reference
def test_unicycle_reference_reaches_the_goal():
    """On a 50-step unicycle (the full 200 steps take ~15 s: see the slow test) the reference is
    collision-free and ends within 0.3 m of the goal (seen 0.17 m)."""
    ref = solve_reference(Unicycle(steps=50))
    assert ref.collision_free and ref.miss_distance < 0.3 and ref.min_clearance > 1.0 and ref.min_wall_gap > 0
    assert ref.feedforward.shape == (50, 1) and ref.states.shape == (51, 3)


@pytest.mark.slow
@pytest.mark.parametrize("make", [Unicycle, Astrobee], ids=["unicycle", "astrobee"])
def test_full_preset_reference_reaches_the_goal(make):
    """On the full presets the reference is collision-free and ends within 0.3 m of the goal."""
    ref = solve_reference(make())
    assert ref.collision_free and ref.miss_distance < 0.3, ref.summary()
