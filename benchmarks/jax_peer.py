"""A JAX peer of the project's training gradient: the benchmark's Astrobee problem written again in JAX.

This is a deliberate second implementation, used only as a benchmark peer (what a user might
pick instead of risk_control): ``jax.jit(jax.value_and_grad(loss))`` over ``jax.lax.scan`` of
the Euler–Maruyama scheme. Nothing in the package imports it. It states Astrobee's formulas
itself (risk_control/systems/astrobee.py and base.py), reads their constants off the
``Astrobee`` instance, and is checked against the package's rollout costs and adjoint gradient
on the same increments (tests/test_benchmark.py). With x = (p_x, p_y, θ, v_x, v_y, ω), controls
u = (F_x, F_y, τ), grid t_k = k Δt, Δt = T / S, and the pre-drawn increments ΔW_k (S, N, 3)::

    u_k     = v_k + Λ (x_k − x_ref,k)                                   (v (S, 3), Λ (3, 6))
    b(x, u) = (v_x, v_y, ω, (cos θ F_x − sin θ F_y)/m, (sin θ F_x + cos θ F_y)/m, τ/I)
    x_{k+1} = x_k + b(x_k, u_k) Δt + σ ΔW_k,   x_0 = system.x0           (σ (6, 3), additive)
    f(x)    = Σ_i Q_i (x − x_ref,k)_i² + w_obs P(p_x, p_y)
    P(p)    = Σ_j relu(m_o − |p − c_j|²/r_j²)² + w_wall relu(|p_y| − (y_max − δ))²
    J       = Σ_{k<S} f(x_k) Δt + c_v Δt Σ_k |v_k|² + c_λ |Λ|²           (g = 0: Astrobee's terminal cost)
    L(v, Λ) = (1/N) Σ_i w_i J_i

which is what ``weighted_gradient(system, policy, noise, weights, engine="adjoint")``
differentiates for the constant gain (docs/method.md §1, §3, §5). The state is carried
component-major, (6, N), each component a contiguous vector: on XLA's CPU backend this runs
faster than the (N, 6) layout, and Λ δ as one (3, 6) × (6, N) product faster than its 18 terms
written out.

JAX is optional (the ``bench`` extra): import this module only where its rows run. Call
:func:`configure_threads` before anything imports jax.
"""
from __future__ import annotations

import os
import sys
import time

SINGLE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def configure_threads(threads: int) -> str:
    """For ``threads == 1``, append XLA's single-thread flags to ``XLA_FLAGS`` (jax reads them when
    it starts its CPU client, so this must run first); returns the threading in words."""
    if threads != 1:
        return "XLA's default threading"
    if "jax" in sys.modules:
        raise RuntimeError("configure_threads must run before jax is imported")
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {SINGLE_THREAD_FLAGS}".strip()
    return f"XLA_FLAGS={SINGLE_THREAD_FLAGS}"


def constants(system) -> dict:
    """Astrobee's constants as Python floats, read off the instance (its buffers and attributes)."""
    obstacles = system.obstacles
    return {"dt": system.dt, "mass": system.mass, "inertia": system.inertia,
            "x0": system.x0.tolist(), "sigma": system.sigma.tolist(), "tracking": system.tracking_weight.tolist(),
            "discs": [(cx, cy, r * r) for (cx, cy), r in zip(obstacles.centers.tolist(),
                                                             obstacles.effective_radii.tolist())],
            "margin": obstacles.margin, "y_max": obstacles.y_max, "wall_offset": obstacles.wall_offset,
            "wall_weight": obstacles.wall_weight, "obstacle_weight": system.obstacle_weight,
            "feedforward_weight": system.feedforward_weight, "gain_weight": system.gain_weight}


def make_loss(c: dict):
    """``loss((v, Λ), reference (S+1, 6), noise (S, N, 3), weights (N,)) -> (L, J (N,))``."""
    import jax
    import jax.numpy as jnp

    dt, mass, inertia = c["dt"], c["mass"], c["inertia"]
    sigma = [[(i, s) for i, s in enumerate(row) if s != 0.0] for row in c["sigma"]]  # σ's nonzeros per state
    wall_start = c["y_max"] - c["wall_offset"]

    def potential(px, py):
        total = 0.0
        for cx, cy, r2 in c["discs"]:
            d2 = ((px - cx) ** 2 + (py - cy) ** 2) / r2
            total = total + jax.nn.relu(c["margin"] - d2) ** 2
        return total + c["wall_weight"] * jax.nn.relu(jnp.abs(py) - wall_start) ** 2

    def loss(params, reference, noise, weights):
        feedforward, gain = params
        n_paths = noise.shape[1]
        x0 = jnp.broadcast_to(jnp.asarray(c["x0"], noise.dtype)[:, None], (6, n_paths))

        def step(carry, inputs):
            x, running = carry
            v, ref, dw = inputs  # (3,), (6,), (N, 3)
            dev = x - ref[:, None]  # (6, N)
            u = v[:, None] + gain @ dev  # (3, N)
            f = sum(q * dev[i] ** 2 for i, q in enumerate(c["tracking"])) + c["obstacle_weight"] * potential(x[0], x[1])
            cos, sin = jnp.cos(x[2]) / mass, jnp.sin(x[2]) / mass
            drift = (x[3], x[4], x[5], cos * u[0] - sin * u[1], sin * u[0] + cos * u[1], u[2] * (1.0 / inertia))
            noise_term = [sum(s * dw[:, j] for j, s in row) for row in sigma]
            x = jnp.stack([x[i] + drift[i] * dt + noise_term[i] for i in range(6)])
            return (x, running + f * dt), None

        (_, running), _ = jax.lax.scan(step, (x0, jnp.zeros(n_paths, noise.dtype)),
                                       (feedforward, reference[:-1], noise))
        penalty = c["feedforward_weight"] * dt * jnp.sum(feedforward**2) + c["gain_weight"] * jnp.sum(gain**2)
        costs = running + penalty
        return jnp.sum(weights * costs) / n_paths, costs

    return loss


class Peer:
    """The jitted gradient for one system and one set of arrays: ``compile()`` once (timed), then
    ``__call__()`` per gradient, which blocks until the result is ready."""

    def __init__(self, system, policy, noise, weights):
        import jax
        import jax.numpy as jnp

        as_jax = lambda t: jnp.asarray(t.detach().cpu().numpy())  # noqa: E731
        self.params = (as_jax(policy.feedforward), as_jax(policy.gain))
        self.args = (as_jax(policy.reference), as_jax(noise), as_jax(weights))
        self.function = jax.jit(jax.value_and_grad(make_loss(constants(system)), has_aux=True))
        self.compiled = None
        self.compile_seconds = None

    def compile(self) -> float:
        began = time.perf_counter()
        self.compiled = self.function.lower(self.params, *self.args).compile()
        self.compile_seconds = time.perf_counter() - began
        return self.compile_seconds

    def __call__(self):
        """((L, J (N,)), (∂L/∂v (S, 3), ∂L/∂Λ (3, 6))), computed and ready."""
        import jax

        if self.compiled is None:
            self.compile()
        return jax.block_until_ready(self.compiled(self.params, *self.args))
