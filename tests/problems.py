"""The tests' shared problems: small systems the library was never tuned on, and the small
policies on the presets that several test files train, simulate or differentiate.

:func:`preset_problem` is a preset on a short grid under a stabilising gain, grazing a disc;
:class:`Pendulum` and its two variants are user systems with state-dependent noise.
:func:`grazing_unicycle` is the unicycle with one disc grazing a straight nominal path, under a
policy with a nonzero gain, so that a fraction of the noisy paths collide and every engine's
feedback term is exercised; :func:`open_loop` is the policy u = v_ref of a solved reference.

Both are planar vehicles that cross a corridor ``|p_y| <= y_max`` past discs to a goal at rest,
with random forces on their velocities. Their constants are chosen (see ``tests/test_new_systems.py``)
so that the deterministic reference is collision-free and reaches the goal, while the open-loop
reference control collides on a noticeable fraction of noisy paths: feedback has work to do.

Tests import this module as ``problems`` (pytest puts ``tests/`` on ``sys.path``, as it has no
``__init__.py``), and a config names a system as ``_target_: problems.DoubleIntegrator``.
Only drift and diffusion are implemented: the adjoint engine differentiates them with autograd.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from risk_control.policy import Policy
from risk_control.simulation import simulate
from risk_control.simulation.reference import Reference
from risk_control.systems import Astrobee, ControlAffineSystem, Obstacles, System, Unicycle

F64 = torch.float64


def straight_reference(system: System, dtype: torch.dtype = F64) -> Tensor:
    """x_ref(t_k) = (t_k, 0, 0), k = 0..S: the unicycle at 1 m/s along y = 0, heading 0."""
    t = torch.linspace(0, system.horizon, system.steps + 1, dtype=dtype)
    return torch.stack([t, torch.zeros_like(t), torch.zeros_like(t)], -1)


def grazing_unicycle(*, steps: int | None = None, noise_scale: Sequence[float] | None = (0.02, 0.02, 0.05),
                     gain: Sequence[float] = (0.0, -0.3, -0.5), dtype: torch.dtype = F64) -> tuple[Unicycle, Policy]:
    """The unicycle with one disc (5, 0.5, r = 0.5) tangent to the straight path y = 0, and the
    policy v_k = 0.05 sin(t_k) about :func:`straight_reference` with feedback ``gain`` (1 × 3),
    steering back towards y = 0 and θ = 0. ``steps`` and ``noise_scale`` None keep the preset's."""
    options = {"steps": steps, "noise_scale": noise_scale}
    system = Unicycle(discs=((5.0, 0.5, 0.5),), **{k: v for k, v in options.items() if v is not None}).to(dtype)
    reference = straight_reference(system, dtype)
    feedforward = 0.05 * torch.sin(reference[:-1, 0])[:, None]
    return system, Policy(feedforward, reference, system.horizon, torch.tensor([list(gain)], dtype=dtype))


def open_loop(system: System, reference: Reference) -> Policy:
    """u = v_ref along x_ref, no feedback: the policy a solved reference gives before training."""
    return Policy(reference.feedforward, reference.states, system.horizon)


class DoubleIntegrator(System):
    """Planar point mass x = (p_x, p_y, v_x, v_y), u = (a_x, a_y); b = (v_x, v_y, a_x, a_y).

    Additive noise on the velocities: σ is (4, 2) with ``noise`` on (v_x, v_y).
    """

    name = "double_integrator"
    state_dim, control_dim, noise_dim = 4, 2, 2
    noise_type = "additive"

    def __init__(
        self,
        *,
        noise: float = 0.1,
        horizon: float = 5.0,
        steps: int = 50,
        x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
        goal: Sequence[float] = (4.0, 0.0, 0.0, 0.0),
        discs: Sequence[Sequence[float]] = ((1.4, 0.15, 0.35), (2.7, -0.15, 0.35)),
        y_max: float = 1.0,
        obstacle_weight: float = 50.0,
        goal_weight: float = 50.0,
        goal_metric: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
        tracking_weight: Sequence[float] = (1.0, 1.0, 0.1, 0.1),
        feedforward_weight: float = 1.0,
        gain_weight: float = 1e-2,
    ):
        super().__init__(horizon=horizon, steps=steps, x0=x0, goal=goal, obstacles=Obstacles(discs, y_max),
                         obstacle_weight=obstacle_weight, goal_weight=goal_weight, goal_metric=goal_metric,
                         tracking_weight=tracking_weight, feedforward_weight=feedforward_weight,
                         gain_weight=gain_weight)
        if not noise >= 0:
            raise ValueError(f"noise={noise} must be >= 0")
        sigma = torch.zeros(4, 2, dtype=torch.float64)
        sigma[2, 0] = sigma[3, 1] = noise
        self.register_buffer("sigma", sigma)

    def drift(self, t: float, x: Tensor, u: Tensor) -> Tensor:
        return torch.cat([x[..., 2:4], u], dim=-1)

    def diffusion(self, t: float, x: Tensor) -> Tensor:
        return self.sigma


class PlanarQuadrotor(ControlAffineSystem):
    """x = (p_x, p_z, θ, v_x, v_z, ω), u = (δF, τ): thrust beyond hover and torque, under gravity.

    The thrust is ``m g + δF`` along the body axis (−sin θ, cos θ), so u = 0 hovers at θ = 0::

        b0 = (v_x, v_z, ω, −g sin θ, g (cos θ − 1), 0)
        b1 = (0, 0, 0, −sin θ / m, cos θ / m, 0),   b2 = (0, 0, 0, 0, 0, 1 / I)

    Additive noise on (v_x, v_z) (``velocity_noise``) and on ω (``rate_noise``): σ is (6, 3).
    The corridor lies in the (p_x, p_z) plane: ``position_indices = (0, 1)``.
    """

    name = "planar_quadrotor"
    state_dim, control_dim, noise_dim = 6, 2, 3
    noise_type = "additive"
    position_indices = (0, 1)

    def __init__(
        self,
        *,
        mass: float = 1.0,
        inertia: float = 0.1,
        gravity: float = 9.81,
        velocity_noise: float = 0.05,
        rate_noise: float = 0.05,
        horizon: float = 5.0,
        steps: int = 50,
        x0: Sequence[float] = (0.0,) * 6,
        goal: Sequence[float] = (4.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        discs: Sequence[Sequence[float]] = ((1.4, 0.15, 0.35), (2.7, -0.15, 0.35)),
        y_max: float = 1.0,
        obstacle_weight: float = 50.0,
        goal_weight: float = 50.0,
        goal_metric: Sequence[float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
        tracking_weight: Sequence[float] = (1.0, 1.0, 0.1, 0.1, 0.1, 0.01),
        feedforward_weight: float = 1.0,
        gain_weight: float = 1e-2,
    ):
        super().__init__(horizon=horizon, steps=steps, x0=x0, goal=goal, obstacles=Obstacles(discs, y_max),
                         obstacle_weight=obstacle_weight, goal_weight=goal_weight, goal_metric=goal_metric,
                         tracking_weight=tracking_weight, feedforward_weight=feedforward_weight,
                         gain_weight=gain_weight)
        if not (mass > 0 and inertia > 0 and gravity >= 0):
            raise ValueError(f"mass={mass}, inertia={inertia} must be > 0 and gravity={gravity} >= 0")
        if not (velocity_noise >= 0 and rate_noise >= 0):
            raise ValueError(f"velocity_noise={velocity_noise} and rate_noise={rate_noise} must be >= 0")
        self.register_buffer("constants", torch.tensor([1.0 / mass, 1.0 / inertia, gravity], dtype=torch.float64))
        sigma = torch.zeros(6, 3, dtype=torch.float64)
        sigma[3, 0] = sigma[4, 1] = velocity_noise
        sigma[5, 2] = rate_noise
        self.register_buffer("sigma", sigma)

    def b0(self, t: float, x: Tensor) -> Tensor:
        g = self.constants[2]
        theta = x[..., 2]
        return torch.stack([x[..., 3], x[..., 4], x[..., 5], -g * torch.sin(theta),
                            g * (torch.cos(theta) - 1.0), torch.zeros_like(theta)], dim=-1)

    def control_fields(self, t: float, x: Tensor) -> Tensor:
        inv_mass, inv_inertia = self.constants[0], self.constants[1]
        theta = x[..., 2]
        fields = x.new_zeros(x.shape[:-1] + (6, 2))
        fields[..., 3, 0] = -torch.sin(theta) * inv_mass
        fields[..., 4, 0] = torch.cos(theta) * inv_mass
        fields[..., 5, 1] = inv_inertia
        return fields

    def diffusion(self, t: float, x: Tensor) -> Tensor:
        return self.sigma


# ----- presets on a short grid, and user systems with drift and diffusion only -----
def preset_problem(name: str, dtype, seed: int = 0, steps: int = 40) -> tuple[System, Policy]:
    """A preset on a short grid, and a policy whose reference (its noise-free path) grazes the
    first disc, so that some noisy paths collide and some do not; the gain is a perturbed
    stabilising one (nonzero in every entry). ``steps`` sets the grid (the horizon stays)."""
    gen = torch.Generator().manual_seed(seed)
    if name == "unicycle":
        # 4 s at 1 m/s: up to the first disc (2.5, −0.15, r 0.5) only, 0.1 m above it
        system = Unicycle(steps=steps, horizon=4.0, x0=(0.0, 0.45, 0.0), noise_scale=(0.05, 0.1, 0.1))
        gain = torch.tensor([[0.0, -0.5, -1.0]], dtype=F64)  # steer back to y_ref, θ_ref
        feedforward = 0.05 * torch.randn(steps, 1, generator=gen, dtype=F64)  # rad/s
    else:
        # 0.05 m/s for 60 s: past the first disc (1.5, 0.25, r 0.45), grazing its top
        system = Astrobee(steps=steps, x0=(0.0, 0.735, 0.0, 0.05, 0.0, 0.0), velocity_noise=5e-4)
        gain = torch.zeros(3, 6, dtype=F64)
        gain[0, 0] = gain[1, 1] = -0.1  # N/m and N s/m: a damped 0.1 rad/s loop on 9.58 kg
        gain[0, 3] = gain[1, 4] = -2.0
        gain[2, 2], gain[2, 5] = -1.6e-3, -3.2e-2  # the same loop on 0.162 kg m²
        feedforward = torch.randn(steps, 3, generator=gen, dtype=F64) * torch.tensor([2e-3, 2e-3, 1e-5],
                                                                                     dtype=F64)  # N, N m
    system = system.to(dtype)
    gain = (gain + 0.01 * torch.randn(gain.shape, generator=gen, dtype=F64)).to(dtype)
    feedforward = feedforward.to(dtype)
    free = Policy(feedforward, torch.zeros(steps + 1, system.state_dim, dtype=dtype), system.horizon)
    with torch.no_grad():
        states = simulate(system, free, torch.zeros(steps, 1, system.noise_dim, dtype=dtype), keep_states=True).states
    return system, Policy(feedforward, states[:, 0], system.horizon, gain=gain)


class Pendulum(System):
    """A user system with drift and diffusion only: a damped pendulum with a saturating torque,
    a u-dependent running cost and a goal cost, so that every derivative comes from the fallback."""

    state_dim, control_dim, noise_dim, noise_type = 2, 1, 2, "additive"

    def __init__(self, steps: int = 40):
        obstacles = Obstacles([(0.3, -0.5, 0.4)], y_max=3.0, margin=1.5)  # a disc on the swing of (θ, ω)
        super().__init__(horizon=2.0, steps=steps, x0=(1.0, 0.0), goal=(0.0, 0.0), obstacles=obstacles,
                         obstacle_weight=5.0, goal_weight=3.0, feedforward_weight=0.5, gain_weight=0.2)
        self.register_buffer("sigma", 0.2 * torch.eye(2, dtype=torch.float64))

    def drift(self, t, x, u):
        return torch.stack([x[..., 1], -torch.sin(x[..., 0]) - 0.3 * x[..., 1] + torch.tanh(u[..., 0])], dim=-1)

    def diffusion(self, t, x):
        return self.sigma

    def running_cost(self, t, x, u, x_ref):
        return super().running_cost(t, x, u, x_ref) + 0.5 * (u * u).sum(-1)

    def terminal_cost(self, x, x_ref):
        return self.reference_terminal_cost(x)


class DiagonalPendulum(Pendulum):
    """σ(x) = 0.3 x elementwise: state-dependent diagonal noise; f and g stay the base ones."""

    noise_type = "diagonal"
    running_cost = System.running_cost
    terminal_cost = System.terminal_cost

    def diffusion(self, t, x):
        return 0.3 * x


class GeneralPendulum(Pendulum):
    """σ(x) of shape (N, 2, 3), mixing both coordinates: general noise, d ≠ n."""

    noise_dim, noise_type = 3, "general"

    def diffusion(self, t, x):
        a, b = x[..., 0], x[..., 1]
        one = torch.ones_like(a)
        return 0.1 * torch.stack([torch.stack([one, a, b * a], -1), torch.stack([b, one, torch.cos(a)], -1)], -2)
