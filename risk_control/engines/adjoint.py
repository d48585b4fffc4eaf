"""The adjoint engine: a hand-derived discrete adjoint of the Euler scheme, for training.

It differentiates exactly what :func:`risk_control.simulation.sde.simulate` computes
(docs/method.md §3, §4)::

    u_k     = v_k + K_λ(t_k, x_k − x_ref_k)
    x_{k+1} = x_k + b(t_k, x_k, u_k) Δt + σ(t_k, x_k) ΔW_k                     k = 0..S−1
    J       = Σ_{k<S} f(t_k, x_k, u_k) Δt + g(x_S) + c_v Δt Σ_k |v_k|² + c_λ |λ|²

:func:`adjoint_gradient` runs the buffered forward sweep of
:mod:`risk_control.simulation.sweep` without autograd, storing only x_k (S+1, n, N), u_k
(S, m, N) and, where the system computes it with f, ∂_x f_k (S, n, N), then the reverse-mode
recursion of L = Σ_i w_i J_i by hand (p_k = ∂L/∂x_k per path, a row vector)::

    p_S = w ∂_x g(x_S)
    q_k = [p_{k+1} ∂_u b_k + w ∂_u f_k] Δt                          (N, m): ∂L/∂u_k
    p_k = p_{k+1} + [p_{k+1} ∂_x b_k + w ∂_x f_k] Δt + p_{k+1} ∂_x(σ_k ΔW_k) + q_k ∂_δ K_k
    ∂L/∂v_k = Σ_paths q_k + 2 c_v Δt v_k Σw
    ∂L/∂λ   = Σ_k Σ_paths q_k ∂_λ K_k + 2 c_λ λ Σw

For a feedback linear in δ with a gain schedule (:mod:`risk_control.feedback`), ∂_δ K_k = Λ_k
and ∂L/∂Λ_k = Σ_paths q_k ⊗ (x_k − x_ref_k), mapped to λ by one autograd call at the end (for
the constant Λ, the identity); any other feedback gets both terms from one autograd call per
step. A system with ``control_limits`` applies sat(u_k), the
clip into its box (:mod:`risk_control.systems.limits`): b and f are then differentiated at
sat(u_k), and q_k is multiplied by the clip's derivative (1 inside, 0 outside) before it reaches
v_k and λ. This is what autograd does through the Euler scheme, without its tape. Speed comes from the
system's optional fast methods (``drift_vjp``, ``running_cost_grad``, ``terminal_cost_grad``
and the obstacles' ``potential_grad``: see systems/base.py), used only where
:func:`~risk_control.simulation.sweep.fast_method` finds them valid. Whatever a system lacks is
differentiated with autograd per step, so any user system works, the diffusion term of
state-dependent noise included (Milstein too). The adjoint runs in the sweep's component-major
(n, N) layout and its path blocks. May import the simulation and the foundations.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from ..feedback import grads_or_zeros, penalty_scale
from ..policy import Policy
from ..simulation import Rollout, check_inputs
from ..simulation.scheme import diffusion_term
from ..simulation.sweep import Methods, Sweep, finish, forward_sweep, path_blocks
from ..systems.base import System
from .weights import WeightsOf, checked_weights

__all__ = ["adjoint_gradient"]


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


def _terminal_adjoint(system: System, policy: Policy, methods: Methods, x_final: Tensor,
                      weights: Tensor) -> Tensor:
    """p_S = w ∂_x g(x_S) as a fresh contiguous (n, N) tensor, for x_final (n, N)."""
    x_ref = policy.reference[-1]
    if methods.terminal_grad is not None:
        return (methods.terminal_grad(x_final.T, x_ref).T * weights).contiguous()
    terminal = lambda x, u: system.terminal_cost(x, x_ref)  # noqa: E731
    no_control = x_final.new_empty(x_final.shape[1], 0)
    grad, _ = _autograd_vjp({"g": (terminal, weights)}, x_final.T, no_control)
    return x_final.new_zeros(x_final.shape) if grad is None else grad.T.contiguous()


def adjoint_gradient(system: System, policy: Policy, noise: Tensor, weights: Tensor | WeightsOf,
                     scheme: str = "euler", *, chunk_size: int | None = None
                     ) -> tuple[Rollout, tuple[Tensor, ...]]:
    """∂/∂(v, λ) of ``sum(weights * J)`` by the discrete adjoint (module docstring).

    noise: (S, N, d) Brownian increments; weights: (N,), or a function of the N costs J (detached)
    that returns them (:data:`WeightsOf`): it is called once, between the forward sweep of every
    path and the first reverse step, so weights that depend on J(u) (the baselines' tail of J)
    cost no second simulation. Returns the detached rollout
    (costs, running, terminal, collided; no states) and the Euclidean derivatives
    shaped like ``policy.params()`` (feedforward (S, m), then the feedback's parameters: the
    gain (m, n) by default). Policy ``.grad`` is not touched. ``chunk_size`` paths go through
    at once (default: a cache-sized block), which also bounds the memory: O(S · chunk · (2n + m)),
    or O(S · N · (2n + m)) with a weights function (every block's sweep waits for the weights).
    """
    check_inputs(system, policy, noise, scheme)
    n_paths = noise.shape[1]
    weigh = weights if callable(weights) else None
    if weigh is None:
        weights = checked_weights(weights, n_paths, noise)
    methods = Methods.of(system)
    feedback_params = policy.feedback_params()
    with torch.enable_grad():  # Λ(t_k) as a function of λ, for the one autograd call at the end
        schedule = policy.gain_schedule()
    gains = None if schedule is None else schedule.detach()
    grad_v = noise.new_zeros(policy.feedforward.shape)
    grad_k = _feedback_accumulators(policy, gains)
    blocks = path_blocks(system, n_paths, chunk_size)

    def sweep_of(block: slice):
        return forward_sweep(system, policy, noise[:, block], scheme, methods, keep=True, gains=gains)

    with torch.no_grad():
        sweeps, parts = [None] * len(blocks), []
        if weigh is not None:  # J(u) of every path first, then the weights that depend on it
            sweeps = [sweep_of(block) for block in blocks]
            parts = [finish(system, policy, sweep) for sweep in sweeps]
            weights = checked_weights(weigh(Rollout.concatenate(parts).costs), n_paths, noise, "the weights function")
        for i, block in enumerate(blocks):
            sweep, sweeps[i] = sweeps[i], None   # a kept sweep is freed once its block is done
            if sweep is None:
                sweep = sweep_of(block)
                parts.append(finish(system, policy, sweep))
            block_v, *block_k = _reverse_block(system, policy, sweep, noise[:, block], weights[block], scheme,
                                                     methods, gains)
            grad_v += block_v
            for total, part in zip(grad_k, block_k):
                total += part
    # ∂L/∂Λ(t_k) to ∂L/∂λ (for the constant gain, the identity)
    grad_feedback = grad_k if schedule is None else grads_or_zeros(schedule, feedback_params, grad_k[0])
    with torch.no_grad():
        # the penalty c_v Δt Σ|v_k|² + c_λ |λ|² sits in every path's J
        total = weights.sum()
        grad_v += (2.0 * system.feedforward_weight * system.dt * total) * policy.feedforward.detach()
        gain_factor = 2.0 * system.gain_weight * penalty_scale(policy.feedback)
        for grad, param in zip(grad_feedback, feedback_params):
            grad += (gain_factor * total) * param.detach()
    return Rollout.concatenate(parts), (grad_v, *grad_feedback)


def _feedback_accumulators(policy: Policy, gains: Tensor | None) -> list[Tensor]:
    """Zeros for Σ ∂L/∂Λ(t_k), shaped like ``gains``, or without a schedule for ∂L/∂λ per feedback parameter."""
    return [torch.zeros_like(gains)] if gains is not None else [torch.zeros_like(p) for p in policy.feedback_params()]


def _feedback_vjp(policy: Policy, t: float, deviation: Tensor, cotangent: Tensor) -> list[Tensor]:
    """[cotangent · ∂_δ K (N, n), cotangent · ∂_λ K per parameter] at time t, by one autograd call."""
    with torch.enable_grad():
        leaf = deviation.detach().requires_grad_(True)
        return grads_or_zeros(policy.feedback(t, leaf), (leaf, *policy.feedback_params()), cotangent)


def _reverse_block(system: System, policy: Policy, sweep: Sweep, noise: Tensor, weights: Tensor, scheme: str,
                   methods: Methods, gains: Tensor | None) -> tuple[Tensor, ...]:
    """The reverse recursion over one block of paths, from its kept forward ``sweep``: Σ_paths of
    ∂(Σ w J)/∂v (penalty excluded), and the same of ∂/∂Λ(t_k) (shaped like ``gains``) or, without
    a schedule, of ∂/∂λ per feedback parameter."""
    steps, n_paths, _ = noise.shape
    dt = system.dt
    states, controls, cost_grads = sweep.states, sweep.controls, sweep.cost_grads
    reference = policy.reference
    additive = system.noise_type == "additive"
    weights_dt = weights * dt
    adjoint = _terminal_adjoint(system, policy, methods, states[-1], weights)  # p_S (n, N)
    # reused buffers (a fresh (n, N) tensor per step costs its page faults): p_k alternates
    # between two, so that p_{k+1}, which a system's vjp may return views of, stays intact
    spare, deviation = torch.empty_like(adjoint), noise.new_empty(system.state_dim, n_paths)
    grad_v = noise.new_empty(steps, system.control_dim)
    grad_feedback = _feedback_accumulators(policy, gains)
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
        q_k = _combine(q, (system.control_dim, n_paths), noise)  # a fresh tensor
        if sweep.masks is not None:  # ∂L/∂u_k of the policy's output: through the saturation
            q_k.mul_(sweep.masks[k])
        grad_v[k] = q_k.sum(1)
        torch.sub(states[k], x_ref[:, None], out=deviation)
        if gains is not None:
            # p_k = p_{k+1} + a_x + Λ_kᵀ q: u_k depends on x_k through the gain
            gain = gains if gains.dim() == 2 else gains[k]
            (grad_feedback[0] if gains.dim() == 2 else grad_feedback[0][k]).addmm_(q_k, deviation.T)
            adjoint, spare = _combine([(adjoint, 1.0)] + a_x, adjoint.shape, adjoint, out=spare).addmm_(
                gain.T, q_k), adjoint
        else:
            through_state, *through_params = _feedback_vjp(policy, t, deviation.T, q_k.T)
            for total, part in zip(grad_feedback, through_params):
                total += part
            adjoint, spare = _combine([(adjoint, 1.0)] + a_x + [(through_state.T, 1.0)], adjoint.shape, adjoint,
                                      out=spare), adjoint
    return (grad_v, *grad_feedback)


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
