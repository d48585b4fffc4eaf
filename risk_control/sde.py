"""Batched Euler–Maruyama / Milstein simulation of a controlled SDE over many sample paths (docs/method.md §4).

Noise comes from a :class:`NoiseSource` keyed by (seed, path index): path i sees
the same Brownian increments whatever the batch, chunk, process or device order.
Paths are grouped in fixed blocks of ``BLOCK`` indices; block b is drawn from its
own generator seeded by (seed, b), then sliced, so any chunking gives the same noise.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterator

import torch
from torch import Tensor

from .checks import is_int
from .policy import Policy
from .systems.base import System

SCHEMES = ("euler", "milstein")
BLOCK = 1024
_MASK64 = (1 << 64) - 1


def _splitmix64(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def block_seed(seed: int, block: int) -> int:
    """A well-mixed 63-bit seed for block ``block`` of stream ``seed``."""
    return _splitmix64(_splitmix64(seed & _MASK64) ^ block) >> 1


class NoiseSource:
    """Brownian increments ``ΔW`` of shape (S, N, d) for path indices [start, stop)."""

    def __init__(self, seed: int, steps: int, noise_dim: int, dt: float):
        if not is_int(seed) or seed < 0:
            raise ValueError(f"seed={seed!r} must be a non-negative integer")
        if steps <= 0 or noise_dim <= 0 or not dt > 0:
            raise ValueError(f"NoiseSource: steps={steps}, noise_dim={noise_dim} and dt={dt} must be > 0")
        self.seed, self.steps, self.noise_dim, self.dt = seed, steps, noise_dim, float(dt)

    @classmethod
    def for_system(cls, system: System, seed: int) -> "NoiseSource":
        return cls(seed, system.steps, system.noise_dim, system.dt)

    def increments(self, start: int, stop: int, *, dtype: torch.dtype = torch.float64,
                   device: torch.device | str = "cpu") -> Tensor:
        if not 0 <= start <= stop:
            raise ValueError(f"path range [{start}, {stop}) must satisfy 0 <= start <= stop")
        # one pass: each block is drawn into a reused buffer and scaled straight into its
        # slice of the output (no list of pieces, no concatenation, no second sweep)
        out = torch.empty(self.steps, stop - start, self.noise_dim, dtype=dtype, device=device)
        block = torch.empty(self.steps, BLOCK, self.noise_dim, dtype=dtype, device=device)
        scale = math.sqrt(self.dt)
        for b in range(start // BLOCK, -(-stop // BLOCK)):
            gen = torch.Generator(device=device).manual_seed(block_seed(self.seed, b))
            torch.randn(block.shape, generator=gen, dtype=dtype, device=device, out=block)
            lo, hi = max(start - b * BLOCK, 0), min(stop - b * BLOCK, BLOCK)
            offset = b * BLOCK + lo - start
            torch.mul(block[:, lo:hi], scale, out=out[:, offset:offset + hi - lo])
        return out

    def chunks(self, n_paths: int, chunk_size: int, *, offset: int = 0, prefetch: bool = False,
               **kw) -> Iterator[tuple[int, int, Tensor]]:
        """Yield (lo, hi, ΔW of paths offset+lo .. offset+hi) over [0, n_paths) in chunks.

        Memory is bounded by chunk_size (two chunks with ``prefetch``). ``prefetch`` draws
        the next chunk on a worker thread while the caller works on the current one: torch
        releases the GIL inside its kernels, so on a multi-core CPU the noise comes almost
        free. The increments are the same either way (each block has its own generator).
        """
        if chunk_size <= 0:
            raise ValueError(f"chunk_size={chunk_size} must be > 0")
        bounds = [(lo, min(lo + chunk_size, n_paths)) for lo in range(0, n_paths, chunk_size)]
        draw = lambda lo, hi: self.increments(offset + lo, offset + hi, **kw)  # noqa: E731
        if not prefetch:
            for lo, hi in bounds:
                yield lo, hi, draw(lo, hi)
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="noise") as pool:
            pending = pool.submit(draw, *bounds[0]) if bounds else None
            try:
                for i, (lo, hi) in enumerate(bounds):
                    dw = pending.result()
                    pending = pool.submit(draw, *bounds[i + 1]) if i + 1 < len(bounds) else None
                    yield lo, hi, dw
            finally:  # an early exit (break, an error, Ctrl-C) leaves no draw behind
                if pending is not None:
                    pending.cancel()


@dataclass
class Rollout:
    """Result of simulating N paths.

    costs: (N,) J per path, including the policy penalty c_v∫|v|² + c_λ|λ|².
    running: (N,) ∫ f dt; terminal: (N,) g(X_T); collided: (N,) bool, any grid time.
    states: (S+1, N, n) and controls: (S, N, m) when ``keep_states``.
    """

    costs: Tensor
    running: Tensor
    terminal: Tensor
    collided: Tensor
    states: Tensor | None = None
    controls: Tensor | None = None

    def detach(self) -> "Rollout":
        d = lambda t: None if t is None else t.detach()  # noqa: E731
        return Rollout(d(self.costs), d(self.running), d(self.terminal), self.collided,
                       d(self.states), d(self.controls))


def _diagonal_derivative(system: System, t: float, x: Tensor) -> Tensor:
    """∂σ_i/∂x_i (N, n) for diagonal noise (σ_i depends on x_i only): one forward-mode pass."""
    _, tangent = torch.func.jvp(lambda y: system.diffusion(t, y), (x,), (torch.ones_like(x),))
    return tangent


def check_inputs(system: System, policy: Policy, noise: Tensor, scheme: str) -> None:
    """The one contract check at the simulator's entry point."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme={scheme!r}; expected one of {SCHEMES}")
    if scheme == "milstein" and system.noise_type == "general":
        raise ValueError("scheme='milstein' needs diagonal or additive noise; "
                         f"{type(system).__name__}.noise_type is 'general'")
    expected = (system.steps, system.noise_dim)
    if noise.dim() != 3 or (noise.shape[0], noise.shape[2]) != expected:
        raise ValueError(f"noise must be (S, N, d) = ({expected[0]}, N, {expected[1]}), got {tuple(noise.shape)}")
    if policy.steps != system.steps or policy.reference.shape[1] != system.state_dim \
            or policy.feedforward.shape[1] != system.control_dim:
        raise ValueError(f"policy (S={policy.steps}, m={policy.feedforward.shape[1]}, n={policy.reference.shape[1]})"
                         f" does not match system (S={system.steps}, m={system.control_dim}, n={system.state_dim})")
    if abs(policy.horizon - system.horizon) > 1e-12 * system.horizon:
        raise ValueError(f"policy horizon {policy.horizon} != system horizon {system.horizon}")
    if noise.dtype != system.dtype or policy.feedforward.dtype != system.dtype:
        raise ValueError(f"dtype mismatch: system {system.dtype}, policy {policy.feedforward.dtype}, noise {noise.dtype}")


def simulate(system: System, policy: Policy, noise: Tensor, *, scheme: str = "euler",
             keep_states: bool = False) -> Rollout:
    """Simulate the paths whose Brownian increments are ``noise`` (S, N, d).

    Differentiable in the policy parameters; call under ``torch.no_grad()`` for
    evaluation. Memory without ``keep_states`` is the noise itself plus, for
    additive noise, σΔW of the same size (S, N, n); chunk the paths to bound it.
    """
    check_inputs(system, policy, noise, scheme)
    steps, n_paths, _ = noise.shape
    dt = system.dt
    # A real copy: a zero-stride expand breaks forward-mode AD in the Milstein term.
    x = system.x0.expand(n_paths, system.state_dim).clone()
    additive = system.noise_type == "additive"
    if additive:
        # σ(t) ΔW for every step in one batched matmul: no per-step diffusion work.
        sigmas = torch.stack([system.diffusion(k * dt, x) for k in range(steps)])  # (S, n, d)
        shocks = noise @ sigmas.transpose(-1, -2)  # (S, N, n)
    running = x.new_zeros(n_paths)
    collided = system.collides(x)
    states = [x] if keep_states else None
    controls = [] if keep_states else None
    for k in range(steps):
        t = k * dt
        u = policy(k, x)
        running = running + system.running_cost(t, x, u, policy.reference[k])
        drift = system.drift(t, x, u)
        if additive:
            x = x + drift * dt + shocks[k]
        else:
            x = x + drift * dt + diffusion_term(system, t, x, noise[k], scheme, dt)
        collided = collided | system.collides(x)
        if keep_states:
            states.append(x)
            controls.append(u)
    running = running * dt
    terminal = system.terminal_cost(x, policy.reference[-1])
    penalty = policy.regularization(system.feedforward_weight, system.gain_weight)
    return Rollout(
        costs=running + terminal + penalty, running=running, terminal=terminal, collided=collided,
        states=torch.stack(states) if keep_states else None,
        controls=torch.stack(controls) if keep_states else None,
    )


def diffusion_term(system: System, t: float, x: Tensor, dw: Tensor, scheme: str, dt: float) -> Tensor:
    """σ(t, x) ΔW, plus the Milstein correction ½ σ_i ∂_iσ_i (ΔW_i² − Δt) for diagonal noise."""
    sigma = system.diffusion(t, x)
    if system.noise_type == "diagonal":
        term = sigma * dw
        if scheme == "milstein":
            term = term + 0.5 * sigma * _diagonal_derivative(system, t, x) * (dw * dw - dt)
        return term
    return (sigma @ dw.unsqueeze(-1)).squeeze(-1)
