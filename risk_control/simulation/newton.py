"""Stagewise Newton for a deterministic optimal control problem in discrete time, B problems at once.

    min_v F(v) = Σ_{k<S} ℓ(x_k, v_k) + φ(x_S),   x_{k+1} = x_k + Δt b(t_k, x_k, v_k),   x_0 fixed

Each iteration takes the exact Newton step of F (Pantoja's stagewise Newton, the exact-Hessian
form of DDP), computed in O(S) by a Riccati recursion instead of a dense (S·m)² Hessian:

1. one sweep of the dynamics gives x, the Jacobians ∂b/∂(x, u) and the second derivatives
   ∂²b_i/∂(x, u)² at every grid time, by autograd on replicated copies of each step's inputs
   (the system's own torch functions, no second copy of the dynamics);
2. the costates p_S = ∇φ(x_S), p_k = ∇_x ℓ_k + A_kᵀ p_{k+1} give ∇_{v_k} F = ∇_u ℓ_k + B_kᵀ p_{k+1}
   and the Lagrangian's Hessian W_k = ∇²ℓ_k + Δt Σ_i p_{k+1,i} ∇²b_i (A_k = I + Δt ∂_x b,
   B_k = Δt ∂_u b);
3. the Riccati recursion of the linear–quadratic model (W_k, ∇ℓ_k, A_k, B_k) gives the Newton
   step d_k and the feedback K_k. The model has a unique minimiser exactly when every Q_uu is
   positive definite; where one is not (far from a minimum), Q_uu is shifted by μ times the
   controls' own curvature (Levenberg–Marquardt), and past a shift of ``MU_SWITCH`` the step
   is the Gauss–Newton one (the costs' Hessians projected onto the PSD cone, no ∇²b term);
4. a line search over α, all values in one batched sweep, rolls out u_k = v_k + α d_k +
   K_k (x̂_k − x_k) and keeps the largest α whose decrease is ≥ 1/10 of the model's; μ falls
   after a success and rises after a failure, so near a strict local minimum the steps are
   unregularised Newton steps and converge quadratically.

A problem stops when ‖∇F‖ ≤ ``rtol`` × its value at the start of the solve (the first-order
test), and is reported as not converged when the iteration budget ends first. The Riccati
recursion and the line search's choice run in NumPy float64: small matrices, no thread pool,
so the result does not depend on torch's thread count.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..systems.base import System
from .sweep import fast_method

__all__ = ["NewtonResult", "newton_solve"]

# ℓ and φ see R copies of each input (derivatives are taken on copies):
StageCost = Callable[[Tensor, Tensor], Tensor]      # (x (B, S, R, n), v (B, S, R, m)) -> ℓ (B, S, R)
TerminalCost = Callable[[Tensor], Tensor]           # x_S (B, R, n) -> φ (B, R)

ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003)   # line-search step fractions, tried in one sweep
ACCEPT = 0.1          # a step is kept if its decrease is ≥ ACCEPT × the quadratic model's
MU_FACTOR = 10.0      # μ is multiplied / divided by this after a failure / success
MU_START = 1e-4      # the first shift after a failure (in units of the controls' own curvature)
MU_SWITCH = 1e2     # beyond this shift of the exact Hessian, the Gauss–Newton model
MU_MIN = 1e-9         # below this μ is set to 0: a plain Newton step
MU_MAX = 1e12         # a problem whose μ exceeds this has no descent left: it stops, not converged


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


def _total_cost(states: Tensor, v: Tensor, stage: StageCost, terminal: TerminalCost) -> Tensor:
    """F (B,) of states (B, S+1, n) and controls (B, S, m)."""
    return stage(states[:, :-1, None], v[:, :, None])[..., 0].sum(-1) + terminal(states[:, -1, None])[:, 0]


def _rows(z: Tensor, copies: int) -> Tensor:
    """A leaf (..., copies, len) holding ``copies`` copies of z (..., len): one per derivative row."""
    return z.detach().unsqueeze(-2).expand(*z.shape[:-1], copies, z.shape[-1]).clone().requires_grad_(True)


def _second_derivatives(total: Tensor, leaves: list[Tensor], pick: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """First and second derivatives of a sum over replicated rows: returns the gradients G of
    ``total`` w.r.t. each leaf (..., R, q) and the gradients of Σ_r G[..., r, pick[r]]."""
    grads = torch.autograd.grad(total, leaves, create_graph=True, allow_unused=True)
    grads = [torch.zeros_like(z) if g is None else g for g, z in zip(grads, leaves)]
    picked = sum(g.gather(-1, pick.expand(*g.shape[:-1], 1)).sum() for g in grads)
    if not picked.requires_grad:  # every second derivative is zero (e.g. a linear function)
        return [g.detach() for g in grads], [torch.zeros_like(z) for z in leaves]
    seconds = torch.autograd.grad(picked, leaves, allow_unused=True)
    return [g.detach() for g in grads], [torch.zeros_like(z) if h is None else h for h, z in zip(seconds, leaves)]


def _drift_fn(system: System) -> Callable[[float, Tensor, Tensor], Tensor]:
    """b(t, x, u) (N, n): the system's ``drift_columns`` fast path where it is valid, else drift."""
    columns = fast_method(system, "drift_columns")
    if columns is None:
        return system.drift
    return lambda t, x, u: torch.stack(columns(t, x, u), dim=-1)


def _per_point(system: System, x: Tensor, v: Tensor, copies: int,
               scalar: Callable[[Tensor, int | None], Tensor], second: bool) -> tuple[Tensor, Tensor | None]:
    """Derivatives of ``scalar`` summed over ``copies`` copies of each z_k = (x_k, v_k) (B, S, q),
    at every grid time: the gradient w.r.t. the copies (B, S, copies, q) and, when ``second``,
    the gradient of Σ_r G[..., r, r] (row r: ∂/∂z of ∂/∂z_r). ``scalar(b, k)`` gets the drift
    b (B, S, copies, n) at all times (k None) for an autonomous system (``system.autonomous``:
    b ignores t), else b (B, copies, n) at step k, one call per step at its own t_k."""
    drift = _drift_fn(system)
    n, m = x.shape[-1], v.shape[-1]
    with torch.enable_grad():
        if getattr(system, "autonomous", False):
            z = [_rows(torch.cat([x, v], dim=-1), copies)]                                   # (B, S, R, q)
            b = drift(0.0, z[0][..., :n].reshape(-1, n), z[0][..., n:].reshape(-1, m)).reshape(z[0].shape[:-1] + (n,))
            total = scalar(b, None)
        else:
            z, total = [], 0.0
            for k in range(x.shape[1]):
                zk = _rows(torch.cat([x[:, k], v[:, k]], dim=-1), copies)                    # (B, R, q)
                b = drift(k * system.dt, zk[..., :n].reshape(-1, n), zk[..., n:].reshape(-1, m))
                z.append(zk)
                total = total + scalar(b.reshape(zk.shape[:-1] + (n,)), k)
        if not second:
            grads = torch.autograd.grad(total, z, allow_unused=True)
            grads = [torch.zeros_like(zk) if g is None else g for g, zk in zip(grads, z)]
            return (grads[0] if len(z) == 1 else torch.stack(grads, dim=1)), None
        pick = torch.arange(copies, device=v.device)[:, None]
        grads, seconds = _second_derivatives(total, z, pick)
    if len(z) == 1:
        return grads[0], seconds[0]
    return torch.stack(grads, dim=1), torch.stack(seconds, dim=1)


def _jacobian(system: System, x: Tensor, v: Tensor) -> Tensor:
    """∂b/∂(x, u) (B, S, n, q) at x_k (B, S, n), v_k (B, S, m): copy i picks output b_i."""
    n = x.shape[-1]
    eye = torch.eye(n, dtype=v.dtype, device=v.device)
    jac, _ = _per_point(system, x, v, n, lambda b, k: (b * eye).sum(), second=False)
    return jac


def _dynamics_hessian(system: System, x: Tensor, v: Tensor, p_next: Tensor) -> Tensor:
    """∇²_z (p_{k+1} · b(t_k, z)) (B, S, q, q) at z_k = (x_k, v_k), for costates p_{k+1} (B, S, n)."""
    q = x.shape[-1] + v.shape[-1]

    def scalar(b, k):
        lam = p_next if k is None else p_next[:, k]
        return (b * lam.unsqueeze(-2)).sum()

    _, hess = _per_point(system, x, v, q, scalar, second=True)
    return hess


def _derivatives(system: System, v: Tensor, states: Tensor, stage: StageCost, terminal: TerminalCost):
    """The first-order part of a Newton step at v (B, S, m) with its states (B, S+1, n), as float64
    NumPy arrays: ∂b/∂z (B, S, n, q) with q = n + m, ∇ℓ (B, S, q), ∇²ℓ (B, S, q, q), ∇φ (B, n),
    ∇²φ (B, n, n)."""
    n, q = system.state_dim, system.state_dim + system.control_dim
    jac = _jacobian(system, states[:, :-1], v)
    pick = torch.arange(q, device=v.device)[:, None]
    with torch.enable_grad():
        zs = _rows(torch.cat([states[:, :-1], v], dim=-1), q)                               # (B, S, q, q)
        (l_grad,), (l_hess,) = _second_derivatives(stage(zs[..., :n], zs[..., n:]).sum(), [zs], pick)
        zt = _rows(states[:, -1], n)                                                         # (B, n, n)
        (t_grad,), (t_hess,) = _second_derivatives(terminal(zt).sum(), [zt], pick[:n])
    as_np = lambda t: t.detach().cpu().numpy()  # noqa: E731
    return as_np(jac), as_np(l_grad[..., 0, :]), as_np(l_hess), as_np(t_grad[:, 0]), as_np(t_hess)


def _rollout(system: System, v: Tensor) -> Tensor:
    """States (B, S+1, n) of x_{k+1} = x_k + Δt b(t_k, x_k, v_k) from x_0 for controls v (B, S, m)."""
    dt, x, drift = system.dt, system.x0.expand(v.shape[0], -1), _drift_fn(system)
    states = [x]
    for k in range(system.steps):
        x = x + dt * drift(k * dt, x, v[:, k])
        states.append(x)
    return torch.stack(states, dim=1)


def _psd(blocks: np.ndarray) -> np.ndarray:
    """The nearest positive semidefinite matrices (negative eigenvalues set to 0) of (..., q, q)."""
    values, vectors = np.linalg.eigh(blocks)
    return (vectors * np.maximum(values, 0.0)[..., None, :]) @ np.swapaxes(vectors, -1, -2)


def _costates(dt: float, n: int, jac, l_grad, t_grad):
    """p (B, S+1, n) with p_S = ∇φ, p_k = ∇_x ℓ_k + A_kᵀ p_{k+1}; and ∇_v F (B, S, m)."""
    batch, steps = jac.shape[:2]
    p = np.empty((batch, steps + 1, n))
    p[:, -1] = t_grad
    grad = np.empty((batch, steps, jac.shape[-1] - n))
    for k in range(steps - 1, -1, -1):
        lam = p[:, k + 1]
        step = dt * np.einsum("bi,biq->bq", lam, jac[:, k])                # Δt (∂b/∂z)ᵀ p_{k+1}
        p[:, k] = l_grad[:, k, :n] + lam + step[:, :n]
        grad[:, k] = l_grad[:, k, n:] + step[:, n:]
    return p, grad


def _riccati(dt: float, n: int, jac, lag_hess, l_grad, t_grad, t_hess, mu: np.ndarray, todo: np.ndarray,
             control_scale: np.ndarray):
    """The Newton step of the LQ model for the problems ``todo`` (B,) bool: d (B, S, m),
    K (B, S, m, n), the model's decrease terms (Σ dᵀQ_u, ½ Σ dᵀQ_uu d) (B,) each, and which
    problems had every Q_uu + μ positive definite (False outside ``todo``)."""
    batch, steps, _, q = jac.shape
    m = q - n
    rows = np.flatnonzero(todo)
    jac, lag_hess, l_grad = jac[rows], lag_hess[rows], l_grad[rows]
    shift = mu[rows] * np.maximum(control_scale[rows], 1e-12)
    count = len(rows)
    eye_m = np.eye(m)
    A_all = np.eye(n) + dt * jac[..., :n]                                   # (b, S, n, n)
    B_all = dt * jac[..., n:]                                               # (b, S, n, m)
    AB = np.concatenate([A_all, B_all], axis=-1)                            # (b, S, n, q)
    P, s = t_hess[rows].copy(), t_grad[rows].copy()
    d = np.zeros((batch, steps, m))
    K = np.zeros((batch, steps, m, n))
    dv1, dv2 = np.zeros(batch), np.zeros(batch)
    ok = np.ones(count, dtype=bool)
    for k in range(steps - 1, -1, -1):
        G = AB[:, k]                                                        # (b, n, q)
        Gt = np.swapaxes(G, 1, 2)
        Q = lag_hess[:, k] + Gt @ P @ G                                     # (b, q, q)
        Qz = l_grad[:, k] + (Gt @ s[..., None])[..., 0]                     # (b, q)
        quu = 0.5 * (Q[:, n:, n:] + np.swapaxes(Q[:, n:, n:], 1, 2))
        qux, qu = Q[:, n:, :n], Qz[:, n:]
        shifted = quu + shift[:, None, None] * eye_m
        ok &= np.linalg.eigvalsh(shifted)[:, 0] > 0
        if not ok.any():
            break
        safe = np.where(ok[:, None, None], shifted, eye_m)
        sol = -np.linalg.solve(safe, np.concatenate([qu[..., None], qux], axis=-1))
        dk, Kk = sol[..., 0], sol[..., 1:]
        Kt = np.swapaxes(Kk, 1, 2)
        quu_d = (quu @ dk[..., None])[..., 0]
        s = Qz[:, :n] + (Kt @ (quu_d + qu)[..., None])[..., 0] + (np.swapaxes(qux, 1, 2) @ dk[..., None])[..., 0]
        KtQux = Kt @ qux
        P = Q[:, :n, :n] + Kt @ quu @ Kk + KtQux + np.swapaxes(KtQux, 1, 2)
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        P[~ok], s[~ok] = 0.0, 0.0      # a failed problem's recursion stops here (finite values only)
        dv1[rows] += np.einsum("bi,bi->b", dk, qu)
        dv2[rows] += 0.5 * np.einsum("bi,bi->b", dk, quu_d)
        d[rows, k], K[rows, k] = dk, Kk
    full = np.zeros(batch, dtype=bool)
    full[rows] = ok
    return d, K, dv1, dv2, full


def _line_search(system: System, v: Tensor, x: Tensor, d, K, stage: StageCost, terminal: TerminalCost):
    """Costs (B, A) and controls (B, A, S, m) of the feedback rollouts u = v + α d + K (x̂ − x)
    for every α of :data:`ALPHAS`, all in one batched sweep."""
    batch, steps, m = v.shape
    n, dt = system.state_dim, system.dt
    alphas = torch.tensor(ALPHAS, dtype=v.dtype, device=v.device)
    count = len(ALPHAS)
    d_t = torch.as_tensor(d, dtype=v.dtype, device=v.device)
    K_t = torch.as_tensor(K, dtype=v.dtype, device=v.device)
    rep = lambda t: t.repeat_interleave(count, dim=0)  # noqa: E731 - (B, ...) -> (B·A, ...)
    v_r, x_r, d_r, K_r = rep(v), rep(x), rep(d_t), rep(K_t)
    scale = alphas.repeat(batch)[:, None]
    xh, drift = system.x0.expand(batch * count, -1), _drift_fn(system)
    states, controls = [xh], []
    for k in range(steps):
        u = v_r[:, k] + scale * d_r[:, k] + (K_r[:, k] @ (xh - x_r[:, k])[..., None])[..., 0]
        xh = xh + dt * drift(k * dt, xh, u)
        states.append(xh)
        controls.append(u)
    # (B·A, ...) -> (B, S, A, ...): the α values are the copies that ℓ and φ accept
    states_t = torch.stack(states, dim=1).reshape(batch, count, steps + 1, n).transpose(1, 2)
    controls_t = torch.stack(controls, dim=1).reshape(batch, count, steps, m).transpose(1, 2)
    cost = stage(states_t[:, :-1], controls_t).sum(1) + terminal(states_t[:, -1])
    return cost.cpu().numpy(), controls_t.transpose(1, 2)


def _step(system, v, states, cost, d, K, dv1, dv2, stage, terminal, todo):
    """Line search of the steps (d, K) for the problems ``todo``: returns which found an α (B,)
    bool and their new controls (B, S, m) (v elsewhere)."""
    costs, controls = _line_search(system, v, states, d, K, stage, terminal)
    alphas = np.asarray(ALPHAS)
    expected = alphas[None] * dv1[:, None] + alphas[None] ** 2 * dv2[:, None]      # < 0: a decrease
    good = todo[:, None] & (expected < 0) & np.isfinite(costs) & ((costs - cost[:, None]) <= ACCEPT * expected)
    found = good.any(axis=1)
    first = good.argmax(axis=1)
    new = v.clone()
    for b in np.flatnonzero(found):
        new[b] = controls[b, first[b]]
    return found, new


def newton_solve(system: System, v0: Tensor, stage: StageCost, terminal: TerminalCost, *,
                 rtol: float = 1e-8, max_iterations: int = 100, beaten_stop: bool = False) -> NewtonResult:
    """Minimise F for each of the B initial controls v0 (B, S, m) in the system's dtype (float64
    recommended); see the module docstring. ``stage`` and ``terminal`` must accept extra leading
    dimensions (they are evaluated on replicated inputs to get their derivatives).

    ``beaten_stop``: once a problem has converged, stop every problem whose F is already above
    the lowest converged F (it is left not converged): for starts of one problem, where only the
    lowest stationary point is wanted.

    Each iteration tries the exact Newton step first. Where its model has no minimiser (an
    indefinite Hessian, far from a minimum) or its line search fails, it takes the step of the
    model whose stage Hessians are projected onto the positive semidefinite cone (a Gauss–Newton
    like step, always a descent direction), shifted by μ while even that fails."""
    if v0.dim() != 3 or v0.shape[1:] != (system.steps, system.control_dim):
        raise ValueError(f"v0 has shape {tuple(v0.shape)}; expected (B, {system.steps}, {system.control_dim})")
    batch, n, dt = v0.shape[0], system.state_dim, system.dt
    v = v0.detach().clone().to(system.x0)
    mu = np.zeros(batch)
    iterations = np.zeros(batch, dtype=int)
    active = np.ones(batch, dtype=bool)
    converged = np.zeros(batch, dtype=bool)
    mu_gn = np.zeros(batch)
    q = n + system.control_dim
    g0 = None
    while True:
        with torch.no_grad():
            states = _rollout(system, v)
            cost = _total_cost(states, v, stage, terminal).cpu().numpy()
        jac, l_grad, l_hess, t_grad, t_hess = _derivatives(system, v, states, stage, terminal)
        p, grad = _costates(dt, n, jac, l_grad, t_grad)
        gnorm = np.sqrt((grad ** 2).sum(axis=(1, 2)))
        if g0 is None:
            g0 = gnorm.copy()
        newly = active & (gnorm <= rtol * g0)
        converged |= newly
        active &= ~newly & (iterations < max_iterations) & np.isfinite(gnorm)
        if beaten_stop and converged.any():  # a descent only lowers F: these can still win, the rest stop
            active &= cost < cost[converged].min()
        if not active.any():
            break
        iterations[active] += 1
        p_next = torch.as_tensor(p[:, 1:], dtype=v.dtype, device=v.device)
        lag_hess = l_hess + dt * _dynamics_hessian(system, states[:, :-1], v, p_next).cpu().numpy()
        control_scale = np.abs(np.trace(l_hess[:, :, n:, n:], axis1=2, axis2=3)).mean(axis=1) / (q - n)
        # Exact Hessian shifted by μ (0 near a strict minimum: Newton's step); where even a shift
        # of MU_SWITCH × the controls' own curvature fails, the Gauss–Newton model instead.
        found = np.zeros(batch, dtype=bool)
        v_new = v.clone()
        rest = active.copy()
        while rest.any():
            d, K, dv1, dv2, ok = _riccati(dt, n, jac, lag_hess, l_grad, t_grad, t_hess, mu, rest, control_scale)
            hit, v_try = _step(system, v, states, cost, d, K, dv1, dv2, stage, terminal, ok)
            v_new[hit] = v_try[hit]
            mu[hit] = np.where(mu[hit] / MU_FACTOR < MU_MIN, 0.0, mu[hit] / MU_FACTOR)
            found |= hit
            rest &= ~hit
            mu[rest] = np.maximum(mu[rest] * MU_FACTOR, MU_START)
            rest &= mu <= MU_SWITCH
        rest = active & ~found
        if rest.any():   # Gauss–Newton: the costs' Hessians (projected onto the PSD cone), shifted by μ_gn
            mu[rest] = MU_SWITCH
            gn_hess = np.zeros_like(l_hess)
            gn_hess[rest] = _psd(l_hess[rest])
            while rest.any():
                d, K, dv1, dv2, ok = _riccati(dt, n, jac, gn_hess, l_grad, t_grad, t_hess, mu_gn, rest, control_scale)
                hit, v_try = _step(system, v, states, cost, d, K, dv1, dv2, stage, terminal, ok)
                v_new[hit] = v_try[hit]
                mu_gn[hit] = np.where(mu_gn[hit] / MU_FACTOR < MU_MIN, 0.0, mu_gn[hit] / MU_FACTOR)
                found |= hit
                rest &= ~hit
                mu_gn[rest] = np.maximum(mu_gn[rest] * MU_FACTOR, MU_START)
                stuck = rest & (mu_gn > MU_MAX)
                active &= ~stuck
                rest &= ~stuck
        v = v_new
    return NewtonResult(v, states, cost, gnorm, g0, iterations, converged)
