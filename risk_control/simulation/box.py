"""Control limits in the stagewise Newton solve: the box-constrained step of one stage (control-limited DDP).

With box limits lo ≤ u ≤ hi, stage k's step d minimises the model ½ dᵀ Q_uu d + q_uᵀ d over
lo − v_k ≤ d ≤ hi − v_k (:func:`box_qp`, a projected Newton method on the few controls); the
feedback acts on the free controls only, K = −(Q_uu)_FF⁻¹ Q_{F·} with zero rows where a control
is clamped, and the value function takes the general form
Ṽ = Q̃^{··} + Q̃^{·u} K̃ + K̃ᵀ Q̃^{u·} + K̃ᵀ Q̃^{uu} K̃ for K̃ = [K, d] (:func:`box_stage`). Without
clamped controls this is the unconstrained stage of :mod:`risk_control.simulation.newton`.

:func:`projected_gradient` is the first-order test's gradient: zero where a control sits at a
bound and the gradient pushes it outward (there the KKT multiplier is the gradient itself).
:func:`box_riccati` runs the whole backward recursion with it. NumPy float64, vectorised over the problems.
"""
from __future__ import annotations

import numpy as np

__all__ = ["box_qp", "box_stage", "box_riccati", "negative_pivots", "projected_gradient", "riccati_start",
           "solve_each", "step_bounds"]

QP_ITERATIONS = 30   # projected Newton iterations of one stage's QP (m <= a few: it ends in 2-4)
TOUCH = 1e-12        # a control within this (relative to its bound's scale) of a bound is at it


def solve_each(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ b for (b, m, m) and (b, m, r), problem by problem where one is singular (NaN for it)."""
    if a.shape[-1] == 1:
        return b / a
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        if len(a) == 1:
            return np.full(b.shape, np.nan)
        return np.concatenate([solve_each(a[i:i + 1], b[i:i + 1]) for i in range(len(a))])


def negative_pivots(pivots: np.ndarray, gains: np.ndarray, tail_finite: np.ndarray) -> np.ndarray:
    """The number of eigenvalues <= 0 of each problem's pivots (b, S, m, m) (b,): by Sylvester's law
    those of the shifted Hessian; S·m where a pivot, a gain (b, S, m, ·) or the recursion's end
    (``tail_finite`` (b,)) is not finite (the recursion broke down)."""
    steps, m = pivots.shape[1], pivots.shape[-1]
    finite = np.isfinite(pivots).all(axis=(2, 3)) & np.isfinite(gains).all(axis=(2, 3))
    negative = (np.linalg.eigvalsh(np.where(finite[..., None, None], pivots, np.eye(m))) <= 0).sum(axis=(1, 2))
    negative[~(finite.all(axis=1) & tail_finite)] = steps * m
    return negative


def _at_bounds(d: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scale = TOUCH * (1.0 + np.abs(np.where(np.isfinite(a), a, 0.0)) + np.abs(np.where(np.isfinite(b), b, 0.0)))
    return d <= a + scale, d >= b - scale


def _reduced(H: np.ndarray, free: np.ndarray) -> np.ndarray:
    """H with every row and column of a clamped control replaced by the identity's."""
    both = free[..., :, None] & free[..., None, :]
    return np.where(both, H, np.eye(H.shape[-1]))


def box_qp(H: np.ndarray, g: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """argmin ½ dᵀ H d + gᵀ d over a ≤ d ≤ b for H (B, m, m) positive definite, g, a, b (B, m)
    (a ≤ 0 ≤ b, ±inf allowed), and the clamped set (B, m) bool at the solution: at a bound with
    the gradient H d + g pointing out of the box. Projected Newton with an Armijo search along
    the projection arc, from the projection of the unconstrained minimiser."""
    def value(d):
        return 0.5 * np.einsum("bi,bij,bj->b", d, H, d) + np.einsum("bi,bi->b", g, d)

    d = np.clip(-solve_each(H, g[..., None])[..., 0], a, b)   # NaN for a singular model: the inertia test rejects it
    clamped = np.zeros(d.shape, bool)
    for _ in range(QP_ITERATIONS):
        grad = np.einsum("bij,bj->bi", H, d) + g
        low, high = _at_bounds(d, a, b)
        clamped = (low & (grad > 0)) | (high & (grad < 0))
        free = ~clamped
        step = np.where(free, -solve_each(_reduced(H, free), np.where(free, grad, 0.0)[..., None])[..., 0], 0.0)
        if np.all(np.abs(step) <= TOUCH * (1.0 + np.abs(d))):
            break
        now, t = value(d), np.ones(len(d))
        trial = np.clip(d + t[:, None] * step, a, b)
        for _ in range(30):   # halve t where the projected step does not decrease the model
            worse = value(trial) > now + 1e-12 * np.abs(now)
            if not worse.any():
                break
            t = np.where(worse, 0.5 * t, t)
            trial = np.where(worse[:, None], np.clip(d + t[:, None] * step, a, b), trial)
        d = trial
    return d, clamped


def box_stage(Q: np.ndarray, m: int, a: np.ndarray, b: np.ndarray):
    """One stage of the box-constrained recursion for Q̃ (B, q+1, q+1) in (u, x, 1) order: K̃ = [K, d]
    (B, m, n+1), Ṽ (B, n+1, n+1), the reduced Q_uu whose inertia counts the free controls' (B, m, m),
    and the stage's model terms dᵀ q_u and dᵀ Q_uu d (B,)."""
    quu, qux, qu = Q[:, :m, :m], Q[:, :m, m:-1], Q[:, :m, -1]
    gains = -solve_each(quu, Q[:, :m, m:])   # the unconstrained step: where it stays in the box, the answer
    reduced = quu
    outside = ~((gains[..., -1] >= a) & (gains[..., -1] <= b)).all(axis=1)
    if outside.any():
        d, clamped = box_qp(quu[outside], qu[outside], a[outside], b[outside])
        free = ~clamped
        reduced = quu.copy()
        reduced[outside] = _reduced(quu[outside], free)
        K = -solve_each(reduced[outside], np.where(free[..., None], qux[outside], 0.0))
        gains[outside] = np.concatenate([K, d[..., None]], axis=-1)
    d = gains[..., -1]
    cross = Q[:, m:, :m] @ gains
    V = Q[:, m:, m:] + cross + np.swapaxes(cross, -1, -2) + np.swapaxes(gains, -1, -2) @ quu @ gains
    return gains, V, reduced, np.einsum("bi,bi->b", d, qu), np.einsum("bi,bij,bj->b", d, quu, d)


def projected_gradient(grad: np.ndarray, v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """∇F (B, S, m) with the entries zeroed where v (B, S, m) sits at a bound lo / hi (m,) and the
    gradient pushes it out of the box: the gradient the first-order test measures under limits."""
    low, high = _at_bounds(v, lo, hi)
    return np.where((low & (grad > 0)) | (high & (grad < 0)), 0.0, grad)


def riccati_start(model: tuple, t_grad, t_hess, shift):
    """The backward recursion's start for the LQ model (G̃, G̃ᵀ, W̃): its sizes (b, S, n, m), W̃ with
    the shift σ (b,) on the controls' diagonal, and Ṽ_S = [[∇²φ, ∇φ], [∇φᵀ, 0]] (b, n+1, n+1)."""
    G, _, W = model
    batch, steps, n, q = G.shape[0], G.shape[1], G.shape[2] - 1, G.shape[3] - 1
    m = q - n
    W = W.copy()
    W[:, :, range(m), range(m)] += shift[:, None, None]
    V = np.zeros((batch, n + 1, n + 1))
    V[:, :n, :n], V[:, :n, n], V[:, n, :n] = t_hess, t_grad, t_grad
    return (batch, steps, n, m), W, V


def box_riccati(model: tuple, t_grad, t_hess, shift, box):
    """:func:`~risk_control.simulation.newton._riccati` under control limits (:func:`box_stage` per
    stage): the step K̃, the model's linear and quadratic terms (Σ dᵀq_u, Σ dᵀQ_uu d) (b, 2) and the
    number of eigenvalues ≤ 0 of the free controls' pivots (b,)."""
    G, Gt, _ = model
    (batch, steps, n, m), W, V = riccati_start(model, t_grad, t_hess, shift)
    gains, pivots, terms = np.empty((batch, steps, m, n + 1)), np.empty((batch, steps, m, m)), np.zeros((batch, 2))
    with np.errstate(all="ignore"):
        for k in range(steps - 1, -1, -1):
            Qk = Gt[:, k] @ V @ G[:, k] + W[:, k]
            gains[:, k], V, pivots[:, k], linear, quadratic = box_stage(Qk, m, box[0][:, k], box[1][:, k])
            terms += np.stack([linear, quadratic], axis=1)
        negative = negative_pivots(pivots, gains, np.isfinite(terms).all(axis=1))
    return gains, terms, negative


def step_bounds(limits, v) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounds lo − v and hi − v (b, S, m) of the step d from controls v (a tensor) inside
    ``limits`` (the system's (m, 2) tensor), or None without limits."""
    if limits is None:
        return None
    box = limits.detach().double().cpu().numpy()
    values = v.detach().double().cpu().numpy()
    return box[:, 0] - values, box[:, 1] - values
