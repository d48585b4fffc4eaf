"""Stagewise Newton for a deterministic optimal control problem in discrete time, B problems at once.

    min_v F(v) = Σ_{k<S} ℓ_x(x_k) + ρ |v_k|² + φ(x_S),   x_{k+1} = x_k + Δt b(t_k, x_k, v_k),   x_0 fixed

Each iteration takes the Newton step of F shifted by σ ≥ 0, d = −(∇²F + σI)⁻¹ ∇F (Pantoja's
stagewise Newton, the exact-Hessian form of DDP, with a Levenberg–Marquardt shift), in O(S) by
a Riccati recursion instead of a dense (S·m)² Hessian:

1. autograd on replicated copies of each step's inputs gives the Jacobians ∂b/∂(x, u), the
   Hessians of ℓ_x and φ, and ∂²(p·b)/∂(x, u)², from the system's own torch functions;
2. the costates p_S = ∇φ(x_S), p_k = ∇ℓ_x + A_kᵀ p_{k+1} give ∇_{v_k} F = 2ρ v_k + B_kᵀ p_{k+1} and
   the Lagrangian's Hessian W_k = ∇²ℓ_k + Δt ∇²(p_{k+1} · b) (A_k = I + Δt ∂_x b, B_k = Δt ∂_u b);
3. in homogeneous coordinates z̃_k = (u_k, x_k, 1), x̃ = (x, 1), with W̃_k = [[W_k + σ_u, ∇ℓ_k],
   [∇ℓ_kᵀ, 0]] (σ on the controls' block), G̃_k = [[B_k, A_k, 0], [0, 0, 1]] and
   Ṽ_S = [[∇²φ, ∇φ], [∇φᵀ, 0]], the recursion

       Q̃_k = W̃_k + G̃_kᵀ Ṽ_{k+1} G̃_k,   K̃_k = −(Q̃_k^uu)⁻¹ Q̃_k^{u·},   Ṽ_k = Q̃_k^{··} + Q̃_k^{·u} K̃_k

   (· = (x, 1)) gives the feedback and the step, K̃_k = [K_k, d_k], and Ṽ_0's corner is the slope
   ∇Fᵀd = −∇Fᵀ(∇²F + σI)⁻¹∇F. The Q_uu are the pivots of a block LDLᵀ of ∇²F + σI, so by
   Sylvester's law of inertia their eigenvalues ≤ 0 count those of ∇²F + σI: the model is
   taken where there are none. σ = μ · 2ρ; μ rises while the model is indefinite, and past
   ``MU_SWITCH`` (or with more than ``MANY_NEGATIVE`` such eigenvalues, far from a minimum) the
   model is the Gauss–Newton one (∇²ℓ projected onto the PSD cone, no ∇²b term), with its own μ;
4. a line search over α, all values in one batched sweep, rolls out u_k = v_k + α d_k +
   K_k (x̂_k − x_k) and keeps the largest α whose decrease is ≥ ``ACCEPT`` × the model's,
   α (1 − α/2) ∇Fᵀd; μ falls after a success and rises after a failure, so near a strict local
   minimum the steps are unshifted Newton steps and converge quadratically. The accepted
   rollout gives the next iteration's states and F.

A system with ``control_limits`` is solved in its box (control-limited DDP, :mod:`.box`): the
starts are clipped into it, each stage's step minimises the model over the box with the feedback
on the free controls only, the line search clips its controls, and the first-order test reads the
projected gradient (zero where a control at a bound is pushed outward).

A problem stops when ‖∇F‖ ≤ ``rtol`` × its value at the start of the solve (the first-order
test); one that ends its iteration budget first is reported as not converged. The recursion
and the line search's choice run in NumPy float64 on small matrices (no thread pool), so the
result does not depend on torch's thread count, nor on which other problems are still running.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..systems.base import System
from .box import box_riccati, negative_pivots, projected_gradient, riccati_start, solve_each, step_bounds
from .derivatives import derivative_rows, drift_fn, drift_jacobian, dynamics_hessian, psd_part, second_derivatives

__all__ = ["NewtonResult", "newton_solve"]

# ℓ_x and φ see R copies of each input (derivatives are taken on copies); ``rows`` (b,) are the
# indices of the problems the b leading entries belong to:
StateCost = Callable[[Tensor, Tensor], Tensor]    # (x (b, S, R, n), rows) -> ℓ_x (b, S, R)
TerminalCost = Callable[[Tensor], Tensor]         # x_S (b, R, n) -> φ (b, R)

ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003)   # line-search step fractions, tried in one sweep
ACCEPT = 0.1          # a step is kept if its decrease is ≥ ACCEPT × the quadratic model's
MU_UP = 2.0           # the i-th failure in one iteration multiplies μ by MU_UP^i
MU_DOWN = 3.0         # a success divides μ by this
MU_START = 1e-4       # the first shift after a failure, in units of 2ρ (the controls' own curvature)
MU_SWITCH = 1e2       # beyond this shift of the exact Hessian, the Gauss–Newton model
MANY_NEGATIVE = 10    # an exact model with more eigenvalues ≤ 0 than this: Gauss–Newton at once
MU_MIN = 1e-9         # below this μ is set to 0: a plain Newton step
MU_MAX = 1e12         # a problem whose μ exceeds this has no descent left: it stops, not converged
PRUNE_AFTER = 3       # iterations before ``margin`` stops the problems far behind


@dataclass
class NewtonResult:
    """The solve of B problems: controls v (B, S, m), states x (B, S+1, n), cost F (B,),
    ‖∇F‖ at the end and at the start (B,), Newton iterations taken (B,), converged (B,) bool."""

    controls: Tensor
    states: Tensor
    cost: np.ndarray
    gradient_norm: np.ndarray
    initial_gradient_norm: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


class _Costs(NamedTuple):
    state: StateCost
    terminal: TerminalCost
    weight: float         # ρ


def _total_cost(states: Tensor, v: Tensor, costs: _Costs, rows: Tensor) -> Tensor:
    """F (b,) of states (b, S+1, n) and controls (b, S, m)."""
    running = costs.state(states[:, :-1, None], rows)[..., 0].sum(-1) + costs.weight * v.square().sum((1, 2))
    return running + costs.terminal(states[:, -1, None])[:, 0]


def _derivatives(system: System, v: Tensor, states: Tensor, costs: _Costs, rows: Tensor):
    """At v (b, S, m) with its states (b, S+1, n), as float64 NumPy arrays: ∂b/∂z (b, S, n, q)
    with q = n + m, ∇ℓ (b, S, q), ∇²ℓ (b, S, q, q), ∇φ (b, n), ∇²φ (b, n, n)."""
    n, m = system.state_dim, system.control_dim
    jac = drift_jacobian(system, states[:, :-1], v)
    with torch.enable_grad():
        xs, zt = derivative_rows(states[:, :-1], n), derivative_rows(states[:, -1], n)   # (b, S, n, n), (b, n, n)
        (x_grad,), (x_hess,) = second_derivatives(costs.state(xs, rows).sum(), [xs])
        (t_grad,), (t_hess,) = second_derivatives(costs.terminal(zt).sum(), [zt])
    as_np = lambda t: t.detach().cpu().numpy()  # noqa: E731
    l_grad = np.concatenate([as_np(x_grad[..., 0, :]), 2.0 * costs.weight * as_np(v)], axis=-1)
    l_hess = np.zeros(l_grad.shape + (n + m,))
    l_hess[..., :n, :n] = as_np(x_hess)
    l_hess[..., range(n, n + m), range(n, n + m)] = 2.0 * costs.weight
    return as_np(jac), l_grad, l_hess, as_np(t_grad[:, 0]), as_np(t_hess)


@torch.inference_mode()
def _rollout(system: System, v: Tensor) -> Tensor:
    """States (B, S+1, n) of x_{k+1} = x_k + Δt b(t_k, x_k, v_k) from x_0 for controls v (B, S, m)."""
    dt, x, drift = system.dt, system.x0.expand(v.shape[0], -1), drift_fn(system)
    states = [x]
    for k in range(system.steps):
        x = x + dt * drift(k * dt, x, v[:, k])
        states.append(x)
    return torch.stack(states, dim=1)


def _costates(dt: float, n: int, jac, l_grad, t_grad):
    """p (B, S+1, n) with p_S = ∇φ, p_k = ∇_x ℓ_k + A_kᵀ p_{k+1}; and ∇_v F (B, S, m)."""
    batch, steps = jac.shape[:2]
    p, step = np.empty((batch, steps + 1, n)), np.empty((batch, steps, jac.shape[-1]))
    p[:, -1] = t_grad
    for k in range(steps - 1, -1, -1):
        step[:, k] = (p[:, k + 1, None, :] @ jac[:, k])[:, 0]                # (∂b/∂z)ᵀ p_{k+1}
        p[:, k] = l_grad[:, k, :n] + p[:, k + 1] + dt * step[:, k, :n]
    return p, l_grad[..., n:] + dt * step[..., n:]


def _lq_model(dt: float, n: int, jac, hess, l_grad):
    """G̃ (b, S, n+1, q+1), its transpose and W̃ (b, S, q+1, q+1) without shift (module docstring)."""
    batch, steps, _, q = jac.shape
    G = np.zeros((batch, steps, n + 1, q + 1))
    G[:, :, :n, :q - n], G[:, :, :n, q - n:q], G[:, :, n, q] = dt * jac[..., n:], dt * jac[..., :n] + np.eye(n), 1.0
    order = np.r_[n:q, 0:n]                                                 # (x, u) -> (u, x)
    W = np.zeros((batch, steps, q + 1, q + 1))
    W[:, :, :q, :q] = hess[:, :, order][:, :, :, order]
    W[:, :, :q, q] = W[:, :, q, :q] = l_grad[:, :, order]
    return G, np.ascontiguousarray(np.swapaxes(G, -1, -2)), W


def _riccati(model: tuple, t_grad, t_hess, shift, box=None):
    """The step of the LQ model ``model`` = (G̃, G̃ᵀ, W̃) with the shift σ (b,) on the controls, for
    b problems: K̃ = [K, d] (b, S, m, n+1), the slope ∇Fᵀd (b,) and the number of eigenvalues
    ≤ 0 of ∇²F + σI (b,), S·m where the recursion broke down. The recursion goes on through an
    indefinite Q_uu (the step is then discarded); the pivots' eigenvalues are taken at the end.
    ``box`` (d's bounds (b, S, m) each, under control limits): :func:`~.box.box_riccati`'s instead."""
    if box is not None:
        return box_riccati(model, t_grad, t_hess, shift, box)
    G, Gt, _ = model
    (batch, steps, n, m), W, V = riccati_start(model, t_grad, t_hess, shift)
    gains, Q = np.empty((batch, steps, m, n + 1)), np.empty((batch, steps, n + m + 1, n + m + 1))
    with np.errstate(all="ignore"):
        for k in range(steps - 1, -1, -1):
            Qk = Q[:, k]
            np.matmul(Gt[:, k], V @ G[:, k], out=Qk)
            Qk += W[:, k]
            gains[:, k] = solve_each(Qk[:, :m, :m], Qk[:, :m, m:])
            V = Qk[:, m:, m:] - Qk[:, m:, :m] @ gains[:, k]
        negative = negative_pivots(Q[:, :, :m, :m], gains, np.isfinite(V[:, n, n]))
    return -gains, V[:, n, n], negative


@torch.inference_mode()
def _line_search(system: System, v: Tensor, x: Tensor, K: np.ndarray, costs: _Costs, rows: Tensor):
    """F (b, A), controls (b, A, S, m) and states (b, A, S+1, n) of the feedback rollouts
    u = v + α d + K (x̂ − x) for every α of :data:`ALPHAS`, all in one batched sweep."""
    batch, steps, m = v.shape
    n, dt, count = system.state_dim, system.dt, len(ALPHAS)
    gains = torch.as_tensor(K, dtype=v.dtype, device=v.device)
    alphas = torch.tensor(ALPHAS, dtype=v.dtype, device=v.device)
    feedback = gains[..., :n]                                                   # (b, S, m, n)
    offset = v - (feedback @ x[:, :-1, :, None])[..., 0]                         # u = offset + α d + K x̂
    offset = (offset[:, None] + alphas[:, None, None] * gains[:, None, :, :, n]).reshape(-1, steps, m, 1)
    xh, drift = system.x0.expand(batch * count, -1), drift_fn(system)
    states, controls = [xh], []
    for k, (c, gain) in enumerate(zip(offset.unbind(1), feedback.repeat_interleave(count, dim=0).unbind(1))):
        # the actuator's box (control_limits): the step's controls are clipped into it
        controls.append(system.saturate(torch.baddbmm(c, gain, xh[..., None])[..., 0]))
        xh = xh + dt * drift(k * dt, xh, controls[-1])
        states.append(xh)
    states_t = torch.stack(states, dim=1).reshape(batch, count, steps + 1, n)
    controls_t = torch.stack(controls, dim=1).reshape(batch, count, steps, m)
    cost = (costs.state(states_t[:, :, :-1].transpose(1, 2), rows).sum(1)
            + costs.weight * controls_t.square().sum((2, 3)) + costs.terminal(states_t[:, :, -1]))
    return cost.cpu().numpy(), controls_t, states_t


def _step(system, v, states, cost, K, slope, costs, rows):
    """Line search of the steps K̃ for b problems: whether an α passed (b,) bool, and the
    controls (b, S, m), states (b, S+1, n) and F (b,) of the largest that did."""
    values, controls, paths = _line_search(system, v, states, K, costs, rows)
    alphas = np.asarray(ALPHAS)
    if slope.ndim == 1:
        expected = slope[:, None] * alphas[None] * (1.0 - 0.5 * alphas[None])    # < 0: a decrease
    else:   # under control limits: α Σ dᵀq_u + α²/2 Σ dᵀQ_uu d
        expected = slope[:, :1] * alphas[None] + 0.5 * slope[:, 1:] * alphas[None] ** 2
    good = (expected < 0) & np.isfinite(values) & ((values - cost[:, None]) <= ACCEPT * expected)
    first = good.argmax(axis=1)
    pick, first_t = torch.arange(len(first)), torch.as_tensor(first)
    return good.any(axis=1), controls[pick, first_t], paths[pick, first_t], values[np.arange(len(first)), first]


def _iterate(system: System, v: Tensor, states: Tensor, cost: np.ndarray, costs: _Costs, rows: np.ndarray,
             model: tuple, mu: np.ndarray, mu_gn: np.ndarray, active: np.ndarray) -> None:
    """One Newton iteration of the problems ``rows``, in place on v, states, cost, μ and ``active``:
    each raises its shift until its model is positive definite (module docstring), then all
    share one line search; those it fails for raise their shift and search again. ``model`` is
    (∂b/∂z, W, ∇²ℓ, ∇ℓ, ∇φ, ∇²φ) of ``rows``."""
    jac, hess, l_hess, l_grad, t_grad, t_hess = model
    dt, n, count = system.dt, system.state_dim, len(rows)
    G, Gt, W = _lq_model(dt, n, jac, hess, l_grad)
    gauss_newton, searching, failures = np.zeros(count, bool), np.ones(count, bool), np.zeros(count, int)
    box = step_bounds(system.control_limits, v[torch.as_tensor(rows)])   # d's bounds under limits, else None
    gains = np.empty(jac.shape[:2] + (jac.shape[-1] - n, n + 1))
    slopes = np.empty(count) if box is None else np.empty((count, 2))

    def fail(local, negative):
        factor = MU_UP ** (1 + failures[local])
        failures[local] += 1
        exact, gn = ~gauss_newton[local], gauss_newton[local]
        mu[rows[local[exact]]] = np.maximum(mu[rows[local[exact]]] * factor[exact], MU_START)
        mu_gn[rows[local[gn]]] = np.maximum(mu_gn[rows[local[gn]]] * factor[gn], MU_START)
        switch = local[exact & ((mu[rows[local]] > MU_SWITCH) | (negative > MANY_NEGATIVE))]
        mu[rows[switch]], gauss_newton[switch] = MU_SWITCH, True
        if len(switch):
            W[switch] = _lq_model(dt, n, jac[switch], psd_part(l_hess[switch]), l_grad[switch])[2]
        stuck = local[gn & (mu_gn[rows[local]] > MU_MAX)]
        active[rows[stuck]] = searching[stuck] = False

    while searching.any():
        probe = searching.copy()
        while probe.any():
            at = np.flatnonzero(probe)
            shift = np.where(gauss_newton[at], mu_gn[rows[at]], mu[rows[at]]) * 2.0 * costs.weight
            part = (G, Gt, W, t_grad, t_hess) if len(at) == count else (G[at], Gt[at], W[at], t_grad[at], t_hess[at])
            K, slope, negative = _riccati(part[:3], *part[3:], shift, None if box is None else (box[0][at], box[1][at]))
            ok = negative == 0
            gains[at[ok]], slopes[at[ok]], probe[at[ok]] = K[ok], slope[ok], False
            fail(at[~ok], negative[~ok])
            probe &= searching
        at = np.flatnonzero(searching)
        if not len(at):
            break
        idx = torch.as_tensor(rows[at])
        found, new_v, new_x, new_cost = _step(system, v[idx], states[idx], cost[rows[at]], gains[at], slopes[at],
                                              costs, idx)
        won = at[found]
        v[idx[found]], states[idx[found]], cost[rows[won]] = new_v[found], new_x[found], new_cost[found]
        for level, which in ((mu, won[~gauss_newton[won]]), (mu_gn, won[gauss_newton[won]])):
            level[rows[which]] = np.where(level[rows[which]] / MU_DOWN < MU_MIN, 0.0, level[rows[which]] / MU_DOWN)
        searching[won] = False
        fail(at[~found], np.zeros(int((~found).sum()), dtype=int))


def newton_solve(system: System, v0: Tensor, stage: StateCost, terminal: TerminalCost, control_weight: float, *,
                 rtol: float = 1e-8, max_iterations: int = 100, beaten_stop: bool = False,
                 margin: float | None = None, admissible: Callable[[Tensor], Tensor] | None = None) -> NewtonResult:
    """Minimise F, with ℓ_x = ``stage``, φ = ``terminal`` and ρ = ``control_weight`` > 0, from each
    of the B initial controls v0 (B, S, m) in the system's dtype (float64 recommended); see the
    module docstring. ``stage`` and ``terminal`` must accept extra leading dimensions (they are
    evaluated on replicated inputs to get their derivatives).

    ``beaten_stop``: once a problem has converged, stop every problem whose F is already above
    the lowest converged F (it is left not converged): for starts of one problem, where only the
    lowest stationary point is wanted. ``margin``: from the ``PRUNE_AFTER``-th iteration on, also
    stop every problem whose F is above (1 + margin) × the lowest F among the running or
    converged problems that ``admissible(states (B, S+1, n)) -> (B,) bool`` accepts (all,
    without it): a start that far behind after a few Newton steps is taken to lead to a worse
    minimum."""
    if v0.dim() != 3 or v0.shape[1:] != (system.steps, system.control_dim):
        raise ValueError(f"v0 has shape {tuple(v0.shape)}; expected (B, {system.steps}, {system.control_dim})")
    if not control_weight > 0:
        raise ValueError(f"control_weight={control_weight} must be > 0")
    costs = _Costs(stage, terminal, float(control_weight))
    batch, n, dt = v0.shape[0], system.state_dim, system.dt
    v = v0.detach().clone().to(system.x0)
    limits = system.control_limits
    if limits is not None:   # the starts inside the actuator's box; every step stays in it
        v = system.saturate(v)
        bounds = limits.detach().double().cpu().numpy()
    states = _rollout(system, v).clone()   # a normal tensor: updated in place
    with torch.no_grad():
        cost = _total_cost(states, v, costs, torch.arange(batch)).cpu().numpy()
    mu, mu_gn, gnorm = np.zeros(batch), np.zeros(batch), np.full(batch, np.nan)
    iterations, active, converged = np.zeros(batch, int), np.ones(batch, bool), np.zeros(batch, bool)
    g0 = None
    while True:
        rows = np.flatnonzero(active)
        idx = torch.as_tensor(rows)
        jac, l_grad, l_hess, t_grad, t_hess = _derivatives(system, v[idx], states[idx], costs, idx)
        p, grad = _costates(dt, n, jac, l_grad, t_grad)
        if limits is not None:   # the first-order test of the box-constrained problem
            grad = projected_gradient(grad, v[idx].double().cpu().numpy(), bounds[:, 0], bounds[:, 1])
        gnorm[rows] = np.sqrt((grad ** 2).sum(axis=(1, 2)))
        g0 = gnorm.copy() if g0 is None else g0
        newly = active & (gnorm <= rtol * g0)
        converged |= newly
        active &= ~newly & (iterations < max_iterations) & np.isfinite(gnorm)
        if beaten_stop and converged.any():  # a descent only lowers F: these can still win, the rest stop
            active &= cost < cost[converged].min()
        if margin is not None and iterations.max() >= PRUNE_AFTER:
            fine = (active | converged) & (True if admissible is None else admissible(states).cpu().numpy())
            if fine.any():
                active &= cost <= (1.0 + margin) * cost[fine].min()
        if not active.any():
            return NewtonResult(v, states, cost, gnorm, g0, iterations, converged)
        keep = active[rows]
        rows, idx = rows[keep], idx[torch.as_tensor(keep)]
        iterations[rows] += 1
        p_next = torch.as_tensor(p[keep, 1:], dtype=v.dtype, device=v.device)
        hess = l_hess[keep] + dt * dynamics_hessian(system, states[idx, :-1], v[idx], p_next).cpu().numpy()
        model = (jac[keep], hess, l_hess[keep], l_grad[keep], t_grad[keep], t_hess[keep])
        _iterate(system, v, states, cost, costs, rows, model, mu, mu_gn, active)
