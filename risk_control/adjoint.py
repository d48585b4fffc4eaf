"""Fast engines: a hand-derived discrete adjoint for training and a forward-only rollout for evaluation.

Both compute exactly what :func:`risk_control.sde.simulate` computes (docs/method.md §3, §4)::

    u_k     = v_k + Λ (x_k − x_ref_k)
    x_{k+1} = x_k + b(t_k, x_k, u_k) Δt + σ(t_k, x_k) ΔW_k                     k = 0..S−1
    J       = Σ_{k<S} f(t_k, x_k, u_k) Δt + g(x_S) + c_v Δt Σ_k |v_k|² + c_λ |Λ|²

:func:`adjoint_gradient` runs the forward sweep without autograd, storing only
x_k (S+1, n, N), u_k (S, m, N) and, where the system computes it with f, ∂_x f_k
(S, n, N), then the reverse-mode recursion of L = Σ_i w_i J_i by hand
(p_k = ∂L/∂x_k per path, a row vector)::

    p_S = w ∂_x g(x_S)
    q_k = [p_{k+1} ∂_u b_k + w ∂_u f_k] Δt                          (N, m): ∂L/∂u_k
    p_k = p_{k+1} + [p_{k+1} ∂_x b_k + w ∂_x f_k] Δt + p_{k+1} ∂_x(σ_k ΔW_k) + q_k Λ
    ∂L/∂v_k = Σ_paths q_k + 2 c_v Δt v_k Σw
    ∂L/∂Λ   = Σ_k Σ_paths q_k ⊗ (x_k − x_ref_k) + 2 c_λ Λ Σw

This is what autograd does through the Euler scheme, without its tape. Speed
comes from the system's optional fast methods (``drift_columns``, ``drift_vjp``,
``running_cost_terms``, ``running_cost_grad``, ``terminal_cost_grad`` and the
obstacles' ``potential_terms``, ``potential_grad``: see
systems/base.py), used only where :func:`fast_method` finds them valid.
Whatever a system lacks is recomputed per step and differentiated with
autograd, so any user system works, the diffusion term of state-dependent
noise included (Milstein too).

States are kept component-major, (n, N): each component is one contiguous
vector, and the system methods see (N, n) views of it, as documented. Paths go
through in cache-sized blocks (``chunk_size``), which also bounds the memory.
The forward sweep repeats simulate's float operations on the states, so in
float32 the costs and collision flags agree with it to rounding, not only to
the conditioning of the costs.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from .checks import is_int
from .policy import Policy
from .sde import Rollout, check_inputs, diffusion_term
from .systems.base import System

# Paths per block × state dimension: one (n, block) float32 tensor of 768 KiB, so that the
# few of them alive at a step stay in a 2 MiB L2 (65536-path blocks measured 30 % slower).
_BLOCK_ELEMENTS = 6 * 32768

# fast method -> the methods whose values or derivatives it reproduces
_SYSTEM_PRIMALS = {
    "drift_columns": ("drift", "b0", "control_fields"),
    "drift_vjp": ("drift", "b0", "control_fields"),
    "running_cost_terms": ("running_cost", "obstacle_cost", "position", "collides"),
    "running_cost_grad": ("running_cost", "obstacle_cost", "position"),
    "terminal_cost_grad": ("terminal_cost",),
}
_OBSTACLE_PRIMALS = {
    "potential_terms": ("potential", "collides", "_normalised_sq_distance", "effective_radii"),
    "potential_grad": ("potential", "_normalised_sq_distance", "effective_radii"),
}
_NEEDS_OBSTACLES = {"running_cost_terms": "potential_terms", "running_cost_grad": "potential_grad"}


def _owner_index(mro: tuple[type, ...], name: str) -> int | None:
    for index, klass in enumerate(mro):
        if name in vars(klass):
            return index
    return None


def _valid(module: object, name: str, primals: tuple[str, ...]) -> bool:
    """True if ``name`` is defined at or below every class that defines one of ``primals``."""
    mro = type(module).__mro__
    own = _owner_index(mro, name)
    if own is None:
        return False
    return all(i is None or own <= i for i in (_owner_index(mro, p) for p in primals))


def fast_method(system: System, name: str) -> Callable | None:
    """The system's bound fast method ``name``, or None where it is missing or stale.

    Stale: a subclass below the class that defines ``name`` overrides a method that
    ``name`` reproduces (say ``running_cost``), so its values would no longer agree.
    """
    if name not in _SYSTEM_PRIMALS:
        raise ValueError(f"fast method {name!r}; expected one of {tuple(_SYSTEM_PRIMALS)}")
    if not _valid(system, name, _SYSTEM_PRIMALS[name]):
        return None
    needed = _NEEDS_OBSTACLES.get(name)
    if needed is not None and system.obstacles is not None \
            and not _valid(system.obstacles, needed, _OBSTACLE_PRIMALS[needed]):
        return None
    return getattr(system, name)


@dataclass
class _Methods:
    """What one run calls: each fast method, or None where autograd stands in."""

    drift_columns: Callable | None
    cost_terms: Callable | None
    drift_vjp: Callable | None
    cost_grad: Callable | None
    terminal_grad: Callable | None

    @classmethod
    def of(cls, system: System) -> "_Methods":
        return cls(fast_method(system, "drift_columns"),
                   fast_method(system, "running_cost_terms"),
                   fast_method(system, "drift_vjp"), fast_method(system, "running_cost_grad"),
                   fast_method(system, "terminal_cost_grad"))


@dataclass
class _Sweep:
    """What the forward sweep leaves: states (S+1, n, N), or only x_S as (1, n, N);
    controls (S, m, N) and ∂_x f (S of (n, N)) when kept; Σ_k f_k (N,); collisions at t_0..t_{S−1} (N,)."""

    states: Tensor
    controls: Tensor | None
    cost_grads: list[Tensor] | None
    running: Tensor
    collided: Tensor


def _forward(system: System, policy: Policy, noise: Tensor, scheme: str, methods: _Methods,
             keep: bool) -> _Sweep:
    """The Euler/Milstein sweep under no_grad; ``keep`` stores what the adjoint sweep needs."""
    steps, n_paths, _ = noise.shape
    n, dt = system.state_dim, system.dt
    feedforward, gain, reference = policy.feedforward.detach(), policy.gain.detach(), policy.reference
    # ping-pong buffers when nothing is kept: memory O(N)
    states = noise.new_empty(steps + 1 if keep else 2, n, n_paths)
    controls = noise.new_empty(steps if keep else 1, system.control_dim, n_paths)
    # ∂_x f comes almost free with f (shared distances), so the adjoint sweep reads it back
    cost_grads = [] if keep and methods.cost_terms is not None else None
    states[0] = system.x0[:, None]
    additive = system.noise_type == "additive"
    if additive:
        x_any = system.x0.expand(n_paths, n)
        sigmas = [system.diffusion(k * dt, x_any) for k in range(steps)]
    running, scratch = noise.new_zeros(n_paths), noise.new_empty(n_paths)
    deviation = noise.new_empty(n, n_paths)  # reused: a fresh (n, N) tensor per step costs its page faults
    collided = torch.zeros(n_paths, dtype=torch.bool, device=noise.device)
    for k in range(steps):
        t = k * dt
        x = states[k if keep else k % 2]
        u = controls[k if keep else 0]
        torch.sub(x, reference[k, :, None], out=deviation)
        torch.addmm(feedforward[k, :, None], gain, deviation, out=u)
        if methods.cost_terms is not None:
            cost, hit, grad_x, _ = methods.cost_terms(t, x.T, u.T, reference[k], cost_grads is not None,
                                                      deviation=deviation.T)
            if cost_grads is not None:
                cost_grads.append(grad_x.T)  # a list, not a buffer: no copy
        else:
            cost, hit = system.running_cost(t, x.T, u.T, reference[k]), system.collides(x.T)
        running += cost
        collided |= hit
        nxt = states[k + 1 if keep else (k + 1) % 2]
        # b Δt, then + x: the rounding of simulate's x + b Δt (a fused alpha-add rounds once, not twice)
        if methods.drift_columns is not None:  # per component: no (n, N) temporaries
            for i, column in enumerate(methods.drift_columns(t, x.T, u.T)):
                torch.add(x[i], torch.mul(column, dt, out=scratch), out=nxt[i])
        else:
            torch.add(x, system.drift(t, x.T, u.T).T * dt, out=nxt)
        if additive:
            nxt.addmm_(sigmas[k], noise[k].T)
        else:
            nxt += diffusion_term(system, t, x.T, noise[k], scheme, dt).T
    return _Sweep(states if keep else states[steps % 2][None], controls if keep else None,
                  cost_grads, running, collided)


def _finish(system: System, policy: Policy, sweep: _Sweep) -> Rollout:
    """Collision at x_S, the terminal cost and the penalty: the Rollout that simulate returns."""
    x_final = sweep.states[-1].T
    collided = sweep.collided | system.collides(x_final)
    running = sweep.running * system.dt
    terminal = system.terminal_cost(x_final, policy.reference[-1])
    penalty = policy.regularization(system.feedforward_weight, system.gain_weight).detach()
    return Rollout(costs=running + terminal + penalty, running=running, terminal=terminal, collided=collided)


def _blocks(system: System, n_paths: int, chunk_size: int | None) -> list[slice]:
    """Path blocks of ``chunk_size`` paths; by default ~_BLOCK_ELEMENTS state entries each."""
    if chunk_size is None:
        chunk_size = max(1024, _BLOCK_ELEMENTS // system.state_dim)
    if not is_int(chunk_size) or chunk_size <= 0:
        raise ValueError(f"chunk_size={chunk_size!r} must be a positive integer or None")
    return [slice(start, min(start + chunk_size, n_paths)) for start in range(0, max(n_paths, 1), chunk_size)]


def _cat(parts: list[Rollout]) -> Rollout:
    if len(parts) == 1:
        return parts[0]
    return Rollout(*(torch.cat([getattr(r, name) for r in parts])
                     for name in ("costs", "running", "terminal", "collided")))


def fast_rollout(system: System, policy: Policy, noise: Tensor, scheme: str = "euler", *,
                 chunk_size: int | None = None) -> Rollout:
    """Forward-only simulation of the paths whose increments are ``noise`` (S, N, d).

    The same costs (N,) and collision flags (N,) as :func:`simulate` (up to float
    rounding), without autograd and in O(chunk) memory; states are not kept.
    ``chunk_size`` paths go through at once (default: a cache-sized block).
    """
    check_inputs(system, policy, noise, scheme)
    methods = _Methods.of(system)
    with torch.no_grad():
        return _cat([_finish(system, policy, _forward(system, policy, noise[:, block], scheme, methods, keep=False))
                     for block in _blocks(system, noise.shape[1], chunk_size)])


def _autograd_vjp(parts: dict[str, tuple[Callable, Tensor]], x: Tensor,
                  u: Tensor) -> tuple[Tensor | None, Tensor | None]:
    """Σ over parts of cotangent · ∂(part(x, u))/∂(x, u), by one autograd call; None where zero.

    parts: name -> (function of (x (N, n), u (N, m)), cotangent shaped like its output).
    """
    with torch.enable_grad():
        x_leaf = x.detach().requires_grad_(True)
        u_leaf = u.detach().requires_grad_(True)
        outputs, cotangents = [], []
        for function, cotangent in parts.values():
            out = function(x_leaf, u_leaf)
            if out.requires_grad:
                outputs.append(out)
                cotangents.append(cotangent)
        if not outputs:
            return None, None
        return torch.autograd.grad(outputs, (x_leaf, u_leaf), cotangents, allow_unused=True)


def _terminal_adjoint(system: System, policy: Policy, methods: _Methods, x_final: Tensor,
                      weights: Tensor) -> Tensor:
    """p_S = w ∂_x g(x_S) as a fresh contiguous (n, N) tensor, for x_final (n, N)."""
    x_ref = policy.reference[-1]
    if methods.terminal_grad is not None:
        return (methods.terminal_grad(x_final.T, x_ref).T * weights).contiguous()
    terminal = lambda x, u: system.terminal_cost(x, x_ref)  # noqa: E731
    no_control = x_final.new_empty(x_final.shape[1], 0)
    grad, _ = _autograd_vjp({"g": (terminal, weights)}, x_final.T, no_control)
    return x_final.new_zeros(x_final.shape) if grad is None else grad.T.contiguous()


def adjoint_gradient(system: System, policy: Policy, noise: Tensor, weights: Tensor,
                     scheme: str = "euler", *, chunk_size: int | None = None
                     ) -> tuple[Rollout, tuple[Tensor, Tensor]]:
    """∂/∂(v, Λ) of ``sum(weights * J)`` by the discrete adjoint (module docstring).

    noise: (S, N, d) Brownian increments; weights: (N,). Returns the detached rollout
    (costs, running, terminal, collided; no states) and the Euclidean derivatives
    shaped like (feedforward (S, m), gain (m, n)). Policy ``.grad`` is not touched.
    ``chunk_size`` paths go through at once (default: a cache-sized block), which
    also bounds the memory: O(S · chunk · (2n + m)).
    """
    check_inputs(system, policy, noise, scheme)
    n_paths = noise.shape[1]
    if weights.shape != (n_paths,):
        raise ValueError(f"weights must have shape ({n_paths},), got {tuple(weights.shape)}")
    weights = weights.detach().to(noise)
    methods = _Methods.of(system)
    grad_v = noise.new_zeros(policy.feedforward.shape)
    grad_gain = noise.new_zeros(policy.gain.shape)
    parts = []
    with torch.no_grad():
        for block in _blocks(system, n_paths, chunk_size):
            rollout, (block_v, block_gain) = _adjoint_block(system, policy, noise[:, block], weights[block],
                                                            scheme, methods)
            grad_v += block_v
            grad_gain += block_gain
            parts.append(rollout)
        # the penalty c_v Δt Σ|v_k|² + c_λ |Λ|² sits in every path's J
        total = weights.sum()
        grad_v += (2.0 * system.feedforward_weight * system.dt * total) * policy.feedforward.detach()
        grad_gain += (2.0 * system.gain_weight * total) * policy.gain.detach()
    return _cat(parts), (grad_v, grad_gain)


def _adjoint_block(system: System, policy: Policy, noise: Tensor, weights: Tensor, scheme: str,
                   methods: _Methods) -> tuple[Rollout, tuple[Tensor, Tensor]]:
    """One block of paths: its rollout and Σ_paths of the path terms of ∂(Σ w J)/∂(v, Λ), penalty excluded."""
    steps, n_paths, _ = noise.shape
    dt = system.dt
    sweep = _forward(system, policy, noise, scheme, methods, keep=True)
    rollout = _finish(system, policy, sweep)
    states, controls, cost_grads = sweep.states, sweep.controls, sweep.cost_grads
    gain, reference = policy.gain.detach(), policy.reference
    additive = system.noise_type == "additive"
    weights_dt = weights * dt
    adjoint = _terminal_adjoint(system, policy, methods, states[-1], weights)  # p_S (n, N)
    # reused buffers (a fresh (n, N) tensor per step costs its page faults): p_k alternates
    # between two, so that p_{k+1}, which a system's vjp may return views of, stays intact
    spare, deviation = torch.empty_like(adjoint), noise.new_empty(system.state_dim, n_paths)
    grad_v = noise.new_empty(steps, system.control_dim)
    grad_gain = torch.zeros_like(gain)
    for k in reversed(range(steps)):
        t = k * dt
        x, u, x_ref = states[k].T, controls[k].T, reference[k]
        # a_x = [p ∂_x b + w ∂_x f] Δt (+ p ∂_x(σ ΔW)); q = [p ∂_u b + w ∂_u f] Δt: this step's
        # contributions, analytic where the system has them, else by one autograd call
        a_x, q, pending = [], [], {}
        if methods.drift_vjp is not None:
            b_x, b_u = methods.drift_vjp(t, x, u, adjoint.T)
            a_x.append((b_x.T, dt))
            q.append((b_u.T, dt))
        else:
            pending["b"] = (lambda x_, u_, t=t: system.drift(t, x_, u_), adjoint.T * dt)
        if cost_grads is not None:
            a_x.append((cost_grads[k], weights_dt))
        elif methods.cost_grad is not None:
            f_x, f_u = methods.cost_grad(t, x, u, x_ref)
            a_x.append((f_x.T, weights_dt))
            if f_u is not None:
                q.append((f_u.T, weights_dt))
        else:
            pending["f"] = (lambda x_, u_, t=t, r=x_ref: system.running_cost(t, x_, u_, r), weights_dt)
        if not additive:
            pending["sigma"] = (lambda x_, u_, t=t, dw=noise[k]:
                                diffusion_term(system, t, x_, dw, scheme, dt), adjoint.T)
        if pending:
            g_x, g_u = _autograd_vjp(pending, x, u)
            if g_x is not None:
                a_x.append((g_x.T, 1.0))
            if g_u is not None:
                q.append((g_u.T, 1.0))
        q_k = _combine(q, (system.control_dim, n_paths), noise)
        grad_v[k] = q_k.sum(1)
        grad_gain.addmm_(q_k, torch.sub(states[k], x_ref[:, None], out=deviation).T)
        # p_k = p_{k+1} + a_x + Λᵀ q: u_k depends on x_k through the gain
        adjoint, spare = _combine([(adjoint, 1.0)] + a_x, adjoint.shape, adjoint, out=spare).addmm_(gain.T, q_k), \
            adjoint
    return rollout, (grad_v, grad_gain)


def _accumulate(out: Tensor, term: Tensor, scale: float | Tensor) -> Tensor:
    """out += scale · term in place; scale a number or a per-path vector (N,)."""
    if isinstance(scale, Tensor):
        return out.addcmul_(term, scale)
    return out.add_(term, alpha=scale)


def _combine(terms: list[tuple[Tensor, float | Tensor]], shape: tuple[int, ...], like: Tensor,
             out: Tensor | None = None) -> Tensor:
    """Σ scale · term over ``terms`` into ``out`` (aliasing no term) or a fresh tensor of ``shape``."""
    if not terms:
        return like.new_zeros(shape) if out is None else out.zero_()
    (first, scale), rest = terms[0], terms[1:]
    if rest and not isinstance(scale, Tensor) and scale == 1.0:
        # first + scale·second in one op (p_{k+1} comes with scale 1)
        (second, scale), rest = rest[0], rest[1:]
        total = torch.addcmul(first, second, scale, out=out) if isinstance(scale, Tensor) \
            else torch.add(first, second, alpha=scale, out=out)
    else:
        total = torch.mul(first, scale, out=out)
    for term, scale in rest:
        _accumulate(total, term, scale)
    return total
