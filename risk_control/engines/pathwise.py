"""The paper's pathwise gradient (its Proposition on the computation of gradients, docs/method.md §3) on the grid.

Discrete formula. Euler–Maruyama with ``u_k = v_k + K_λ(t_k, x_k − x_ref_k)`` reads::

    x_{k+1} = x_k + b(t_k, x_k, u_k) Δt + σ(t_k, x_k) ΔW_k,      k = 0..S−1
    J       = Σ_{k<S} f(t_k, x_k, u_k) Δt + g(x_S) + c_v Δt Σ_k |v_k|² + c_λ |λ|²

Its one-step Jacobian along the closed loop (K'_k = ∂_δ K(t_k, ·), Λ for a constant gain) and
fundamental matrix are::

    A_k = I + (∂_x b_k + ∂_u b_k K'_k) Δt + ∂_x(σ_k ΔW_k),   φ_0 = I,  φ_{k+1} = A_k φ_k

and, with the row vector (a reverse cumulative sum)::

    I_s = ∂_x g(x_S) φ_S + Σ_{j=s}^{S−1} (∂_x f_j + ∂_u f_j K'_j) φ_j Δt,

the derivatives are::

    g_k      = I_{k+1} φ_{k+1}^{-1} ∂_u b_k Δt + ∂_u f_k Δt           (m,), per path
    ∂J/∂v_k  = g_k + 2 c_v Δt v_k
    ∂J/∂λ    = Σ_k g_k ∂_λ K(t_k, x_k − x_ref_k) + 2 c_λ λ
             = Σ_k g_k ⊗ (x_k − x_ref_k) + 2 c_λ Λ          (a constant gain)

Why this is reverse mode on the Euler scheme: v_k moves x_{k+1} by ∂_u b_k Δt,
and x_j (j > k) then by A_{j−1}⋯A_{k+1} = φ_j φ_{k+1}^{-1}. The chain rule summed
over every later cost term is I_{k+1} φ_{k+1}^{-1} ∂_u b_k Δt; u_k also enters
f_k directly, hence ∂_u f_k Δt (the paper's printed ∇_v J leaves that term out).
So ``I_{k+1} φ_{k+1}^{-1}`` is the adjoint row vector p_{k+1} that backpropagation
carries, and both engines give the same number up to rounding. λ enters step k only
through u_k, hence the Σ above: for a gain schedule Λ(t_k) it is Σ_paths g_k ⊗ δ_k per step,
mapped to λ by one autograd call; for any other feedback, K'_k comes from ``jacrev`` per path
and ∂_λ from one autograd call over all steps.
The paper's Riesz gradient in U is ``∂J/∂v_k / Δt``; this module returns the
Euclidean derivatives, like autograd, and :meth:`Policy.riesz` converts.

With the system's ``control_limits`` the control is sat(u_k) (:mod:`risk_control.systems.limits`):
∂_u b_k and ∂_u f_k are taken at sat(u_k) and multiplied by the clip's derivative D_k (1 inside
the box, 0 outside), which is the same formula with u_k's own columns zeroed where clipped.

The Jacobians ∂_x b, ∂_u b, ∂_x f, ∂_u f, ∂_x g, ∂_x σ come from ``torch.func``
(``vmap`` over paths of ``jacrev``) applied to the system's own functions: a new
system needs no hand-derived derivative. Reverse mode, because no Jacobian has
more rows than columns, and forward AD makes torch 2.13 load TorchScript
decompositions, which warns. Each path is passed to the system as a batch of
one, so it sees its documented (N, n) shapes.

Cost: memory O(S N n²) for φ and the A_k, against O(S N n) for reverse mode.
It is a verification and alternative engine, not the default; chunk the paths
(``weighted_gradient(chunk_size=...)``) to bound memory.
"""
from __future__ import annotations

import torch
from torch import Tensor
from torch.func import jacrev, vmap

from ..feedback import grads_or_zeros, penalty_scale
from ..policy import Policy
from ..simulation import Rollout, check_inputs, diffusion_term, simulate
from ..systems.base import System


def _step_jacobians(system: System, policy: Policy, k: int, x: Tensor, u: Tensor,
                    dw: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
    """Per-path derivatives at grid step k for x (N, n), u (N, m), ΔW_k (N, d).

    Returns ∂_x b (N, n, n), ∂_u b (N, n, m), ∂_x f (N, n), ∂_u f (N, m) and
    ∂_x(σ ΔW_k) (N, n, n), the latter None for additive noise (σ does not depend on x).
    """
    t = k * system.dt
    x_ref = policy.reference[k]
    drift = lambda xi, ui: system.drift(t, xi[None], ui[None])[0]  # noqa: E731
    cost = lambda xi, ui: system.running_cost(t, xi[None], ui[None], x_ref)[0]  # noqa: E731
    b_x, b_u = vmap(jacrev(drift, argnums=(0, 1)))(x, u)
    f_x, f_u = vmap(jacrev(cost, argnums=(0, 1)))(x, u)
    if system.noise_type == "additive":
        return b_x, b_u, f_x, f_u, None
    shock = lambda xi, dwi: diffusion_term(system, t, xi[None], dwi[None], "euler", system.dt)[0]  # noqa: E731
    sigma_x = vmap(jacrev(shock, argnums=0))(x, dw)
    return b_x, b_u, f_x, f_u, sigma_x


def pathwise_gradient(system: System, policy: Policy, noise: Tensor, weights: Tensor,
                      scheme: str = "euler") -> tuple[Rollout, tuple[Tensor, ...]]:
    """∂/∂(v, λ) of ``sum(weights * J)`` by the fundamental-matrix formula (module docstring).

    noise: (S, N, d) Brownian increments; weights: (N,). Returns the detached rollout
    of these paths (with states (S+1, N, n) and controls (S, N, m)) and the Euclidean
    derivatives shaped like ``policy.params()``. Policy ``.grad`` is not touched. Milstein is
    accepted only for additive noise, where it is Euler.
    """
    if scheme == "milstein" and system.noise_type != "additive":
        raise ValueError(f"pathwise_gradient: scheme='milstein' differs from Euler for "
                         f"{type(system).__name__}.noise_type={system.noise_type!r}; the pathwise "
                         "formula is the Euler one: use scheme='euler' or engine='reverse'")
    check_inputs(system, policy, noise, scheme)
    steps, n_paths, _ = noise.shape
    if weights.shape != (n_paths,):
        raise ValueError(f"weights must have shape ({n_paths},), got {tuple(weights.shape)}")
    weights = weights.detach().to(noise)
    dt = system.dt
    with torch.no_grad():
        rollout = simulate(system, policy, noise, scheme=scheme, keep_states=True).detach()
    states, controls = rollout.states, rollout.controls
    deviation = states[:-1] - policy.reference[:-1, None, :]  # (S, N, n)
    with torch.enable_grad():
        schedule = policy.gain_schedule()
    n = system.state_dim
    eye = torch.eye(n, dtype=states.dtype, device=states.device)

    # Forward sweep: φ_{k+1} = A_k φ_k and the integrand rows (∂_x f + ∂_u f K') φ_k Δt.
    phi = [eye.expand(n_paths, n, n)]
    b_u_all, f_u_all, integrand = [], [], []
    for k in range(steps):
        b_x, b_u, f_x, f_u, sigma_x = _step_jacobians(system, policy, k, states[k], controls[k], noise[k])
        if system.control_limits is not None:  # u_k = sat(policy output): ∂_u through the saturation's mask
            with torch.no_grad():
                mask = system.saturation_mask(policy(k, states[k]))  # (N, m)
            b_u, f_u = b_u * mask[:, None, :], f_u * mask
        closed = _state_jacobian(policy, schedule, k, deviation[k])  # K'_k: (m, n), or (N, m, n) per path
        a_k = eye + (b_x + b_u @ closed) * dt
        if sigma_x is not None:
            a_k = a_k + sigma_x
        through = f_u @ closed if closed.dim() == 2 else (f_u.unsqueeze(-2) @ closed).squeeze(-2)
        integrand.append(((f_x + through).unsqueeze(-2) @ phi[k]).squeeze(-2) * dt)
        phi.append(a_k @ phi[k])
        b_u_all.append(b_u)
        f_u_all.append(f_u)
    phi_t = torch.stack(phi)  # (S+1, N, n, n)
    b_u_t, f_u_t = torch.stack(b_u_all), torch.stack(f_u_all)  # (S, N, n, m), (S, N, m)

    terminal = lambda xi: system.terminal_cost(xi[None], policy.reference[-1])[0]  # noqa: E731
    g_x = vmap(jacrev(terminal))(states[-1])  # (N, n)
    # I_s for s = 1..S: ∂_x g φ_S plus the reverse cumulative sum of integrand[j], j >= s.
    tail = torch.stack(integrand[1:] + [torch.zeros_like(integrand[0])])  # integrand[s], s = 1..S (0 at S)
    rows = (g_x.unsqueeze(-2) @ phi_t[-1]).squeeze(-2) + tail.flip(0).cumsum(0).flip(0)  # (S, N, n)
    # p_{k+1} = I_{k+1} φ_{k+1}^{-1}: solve p φ = I rather than form an inverse.
    adjoint = torch.linalg.solve(phi_t[1:], rows.unsqueeze(-2), left=False)  # (S, N, 1, n)
    g = ((adjoint @ b_u_t).squeeze(-2) + f_u_t) * dt  # (S, N, m)

    total = weights.sum()
    grad_v = torch.einsum("i,kim->km", weights, g) \
        + total * 2.0 * system.feedforward_weight * dt * policy.feedforward.detach()
    feedback_params = policy.feedback_params()
    if schedule is not None:  # ∂/∂Λ (constant) or ∂/∂Λ(t_k), then to λ (for the constant gain, the identity)
        shape = "mn" if schedule.dim() == 2 else "kmn"
        # two operands, in this order: a three-operand einsum's contraction order (so its rounding)
        # depends on whether the optional opt_einsum package is installed
        weighted = weights[None, :, None] * g
        grads = grads_or_zeros(schedule, feedback_params, torch.einsum(f"kim,kin->{shape}", weighted, deviation))
    else:
        grads = _feedback_parameter_grads(policy, deviation, weights[None, :, None] * g)
    factor = total * 2.0 * system.gain_weight * penalty_scale(policy.feedback)
    return rollout, (grad_v, *(d + factor * p.detach() for p, d in zip(feedback_params, grads)))


def _state_jacobian(policy: Policy, schedule: Tensor | None, k: int, deviation: Tensor) -> Tensor:
    """∂_δ K(t_k, δ) at this step's deviations (N, n): Λ_k (m, n) from a gain schedule, else per path by jacrev."""
    if schedule is not None:
        return (schedule if schedule.dim() == 2 else schedule[k]).detach()
    t = k * policy.dt
    with torch.no_grad():
        return vmap(jacrev(lambda d: policy.feedback(t, d[None])[0]))(deviation)


def _feedback_parameter_grads(policy: Policy, deviation: Tensor, cotangent: Tensor) -> list[Tensor]:
    """Σ_k cotangent_k · ∂_λ K(t_k, δ_k) for deviations (S, N, n) and cotangents (S, N, m), by one autograd call."""
    with torch.enable_grad():
        outputs = [policy.feedback(k * policy.dt, deviation[k]) for k in range(deviation.shape[0])]
        return grads_or_zeros(outputs, policy.feedback_params(), list(cotangent))
