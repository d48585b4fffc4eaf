"""The stochastic problem linearised along the reference, and the feedback gain that minimises
its expected cost there: the trainer's start for a gain (``algorithm.initial_gain=linearised``).

Along the reference (v_ref, x_ref), the policy u = v_ref + K_k δ with δ = x − x_ref(t_k) and
K_k = Λ(t_k) (a feedback linear in δ: its ``gain_schedule``) gives, to first order in δ,

    δ_{k+1} = (A_k + B_k K_k) δ_k + σ_k ΔW_k,   A_k = I + Δt ∂_x b,  B_k = Δt ∂_u b  at (t_k, x_ref_k, v_ref_k),

with δ_0 = 0. So δ_k stays centred, with covariance P_{k+1} = C_k P_k C_kᵀ + Δt σ_k σ_kᵀ,
C_k = A_k + B_k K_k, and to second order in δ the expected cost is that of the reference plus

    L(λ) = Σ_{k<S} Δt tr(M_k(K_k) P_k) + tr(M_S P_S) + c_λ · penalty_scale · |λ|²,
    M_k(K) = ½ [I; K]ᵀ ∇²_{(x,u)} f(t_k, x_ref_k, v_ref_k) [I; K],   M_S = ½ ∇²g(x_ref_S),

each Hessian projected onto the PSD cone (so L ≥ 0 and L is coercive in λ: a minimiser exists).
:func:`linearised_gain` minimises L over the feedback's own parameters by L-BFGS in float64 and
tests stationarity: ‖∇L‖ ≤ ``rtol`` × ‖∇L‖ at λ = 0. It is the risk-neutral optimum of the
linearised problem (for CVaR, α = 1); the descent–ascent then moves it towards the tail. The
derivatives come from the system's own torch functions (no second copy of the dynamics).

A process minimises each linearised problem once: :func:`linearised_gain` keeps the last 16
minimisers by a digest of the problem's arrays, the penalty, the solver's settings and the
feedback's structure, so the runs of a sweep or a study on one system share the solve.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ..systems.base import System
from .derivatives import derivative_rows, drift_jacobian, psd_part, second_derivatives

__all__ = ["INITIAL_GAINS", "LinearisedGain", "linearised_gain"]

INITIAL_GAINS = ("zero", "linearised")   # the trainer's start for the gain: Λ = 0, or the minimiser of L
_SOLVED: dict[str, "LinearisedGain"] = {}   # this process's minimisers, by _problem_key (most recent last)
_KEEP = 16


@dataclass(frozen=True)
class LinearisedGain:
    """The minimiser's parameters (the feedback's state dict), L at λ = 0 and at the minimiser,
    ‖∇L‖ at both, the L-BFGS iterations and whether the stationarity test passed."""

    state: dict[str, Tensor]
    cost_zero: float
    cost: float
    initial_gradient_norm: float
    gradient_norm: float
    iterations: int
    converged: bool

    def summary(self) -> str:
        verdict = "stationary" if self.converged else "NOT stationary"
        return (f"linearised start gain: expected extra cost {self.cost:.4g} (Λ = 0: {self.cost_zero:.4g}), "
                f"|grad| {self.gradient_norm:.2e} ({verdict}, {self.iterations} L-BFGS iterations)")


def _noise_covariances(system: System, x_ref: Tensor) -> Tensor:
    """Δt σ_k σ_kᵀ (S, n, n) at the reference states."""
    rows = []
    for k in range(system.steps):
        sigma = system.diffusion(k * system.dt, x_ref[k:k + 1])
        if system.noise_type == "diagonal":
            sigma = torch.diag_embed(sigma[0])
        elif system.noise_type == "general":
            sigma = sigma[0]
        rows.append(sigma @ sigma.T)
    return system.dt * torch.stack(rows)


def _cost_hessians(system: System, v_ref: Tensor, x_ref: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """½ ∇²_{(x,u)} f at each reference point (S, q, q) and ½ ∇²g at x_ref_S (n, n), PSD-projected.

    All of them from two backward passes: each point's q copies, one per Hessian row
    (:func:`~.derivatives.second_derivatives`), not one autograd Hessian per step."""
    n = system.state_dim
    with torch.enable_grad():
        points = [derivative_rows(torch.cat([x_ref[k], v_ref[k]]), n + system.control_dim)
                  for k in range(system.steps)]
        running = sum(system.running_cost(k * system.dt, z[:, :n], z[:, n:], x_ref[k]).sum()
                      for k, z in enumerate(points))
        _, blocks = second_derivatives(running, points)
        end = derivative_rows(x_ref[-1], n)
        _, (terminal,) = second_derivatives(system.terminal_cost(end, x_ref[-1]).sum(), [end])
    halves = (0.5 * torch.stack(blocks), 0.5 * terminal)
    return tuple(psd_part(0.5 * (h + h.transpose(-1, -2)).numpy()) for h in halves)


def _expected_extra_cost(gains: np.ndarray, transitions: tuple[np.ndarray, np.ndarray], noise: np.ndarray,
                         weights: tuple[np.ndarray, np.ndarray], dt: float) -> tuple[float, np.ndarray]:
    """Σ_k Δt tr(M_k P_k) + tr(M_S P_S) for gains K_k (S, m, n), and its gradient in the K_k.

    The adjoint of the Lyapunov recursion: Y_S = M_S, Y_k = Δt M_k + C_kᵀ Y_{k+1} C_k (Y_k = ∂L/∂P_k),
    so ∂L/∂K_k = 2 B_kᵀ Y_{k+1} C_k P_k + 2 Δt (H_ux + H_uu K_k) P_k (H = ½ ∇²f here). NumPy
    float64 on (n, n) matrices: no per-operation overhead of autograd."""
    a, b = transitions
    running, terminal = weights
    steps, n = a.shape[0], a.shape[-1]
    closed = a + b @ gains                                                                  # C_k (S, n, n)
    lifted = np.concatenate([np.broadcast_to(np.eye(n), (steps, n, n)), gains], axis=1)    # [I; K_k] (S, q, n)
    m_k = lifted.transpose(0, 2, 1) @ running @ lifted                                      # M_k (S, n, n)
    p = np.zeros((steps + 1, n, n))
    for k in range(steps):
        p[k + 1] = closed[k] @ p[k] @ closed[k].T + noise[k]
    total = dt * float(np.einsum("kij,kij->", m_k, p[:-1])) + float(np.sum(terminal * p[-1]))
    grad = np.empty_like(gains)
    y = terminal
    for k in range(steps - 1, -1, -1):
        grad[k] = 2.0 * (b[k].T @ y @ closed[k] + dt * (running[k, n:, :] @ lifted[k])) @ p[k]
        y = dt * m_k[k] + closed[k].T @ y @ closed[k]
    return total, grad


def linearised_gain(system: System, v_ref: Tensor, x_ref: Tensor, feedback: nn.Module, gain_weight: float, *,
                    rtol: float = 1e-8, max_iterations: int = 500) -> LinearisedGain:
    """Minimise L(λ) (module docstring) over a copy of ``feedback`` (any module with
    ``gain_schedule``), from λ = 0, for the system at the reference (v_ref (S, m), x_ref (S+1, n))."""
    if not callable(getattr(feedback, "gain_schedule", None)):
        raise ValueError(f"initial_gain=linearised needs a feedback linear in δ (with gain_schedule); "
                         f"{type(feedback).__name__} has none: use initial_gain=zero")
    model = copy.deepcopy(system).to(device="cpu", dtype=torch.float64)
    v_ref = v_ref.detach().to(device="cpu", dtype=torch.float64)
    x_ref = x_ref.detach().to(device="cpu", dtype=torch.float64)
    n = system.state_dim
    jac = drift_jacobian(model, x_ref[None, :-1], v_ref[None])[0].numpy()                  # (S, n, n + m)
    transitions = (np.eye(n) + model.dt * jac[..., :n], model.dt * jac[..., n:])
    noise = _noise_covariances(model, x_ref).numpy()
    weights = _cost_hessians(model, v_ref, x_ref)
    key = _problem_key(feedback, (*transitions, noise, *weights), model.dt, gain_weight, rtol, max_iterations)
    if key not in _SOLVED:
        _SOLVED[key] = _minimise(model, feedback, transitions, noise, weights, gain_weight, rtol, max_iterations)
        while len(_SOLVED) > _KEEP:
            del _SOLVED[next(iter(_SOLVED))]
    solved = _SOLVED[key]   # float64 on the CPU: copied into the feedback's own dtypes and devices (never aliased)
    state = {k: t.to(dtype=p.dtype, device=p.device, copy=True) for (k, t), p in zip(solved.state.items(),
                                                                         feedback.state_dict().values())}
    return dataclasses.replace(solved, state=state)


def _problem_key(feedback: nn.Module, arrays: tuple[np.ndarray, ...], *numbers: float) -> str:
    """A digest of everything L and its minimisation depend on: the linearised problem's arrays,
    the step, the penalty and the solver's settings, and the feedback's class, plain attributes
    (segments, interpolation, scales, ...), parameter shapes and buffers."""
    digest = hashlib.sha256(repr(numbers).encode())
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    plain = sorted((k, v) for k, v in vars(feedback).items() if isinstance(v, (bool, int, float, str, tuple)))
    digest.update(repr((type(feedback).__module__, type(feedback).__qualname__, plain,
                        [(k, tuple(p.shape)) for k, p in feedback.named_parameters()])).encode())
    for name, buffer in feedback.named_buffers():
        digest.update(name.encode() + buffer.detach().cpu().double().numpy().tobytes())
    return digest.hexdigest()


def _minimise(model: System, feedback: nn.Module, transitions: tuple[np.ndarray, np.ndarray], noise: np.ndarray,
              weights: tuple[np.ndarray, np.ndarray], gain_weight: float, rtol: float,
              max_iterations: int) -> LinearisedGain:
    """L-BFGS on L over a float64 copy of ``feedback``'s parameters, from λ = 0."""
    module = copy.deepcopy(feedback).to(device="cpu", dtype=torch.float64)
    params = [p for p in module.parameters()]
    with torch.no_grad():
        for p in params:
            p.zero_()
    times = [k * model.dt for k in range(model.steps)]
    scale = float(getattr(module, "penalty_scale", 1.0))

    def closure() -> Tensor:
        """L at the module's parameters, with its gradient in their .grad."""
        for p in params:
            p.grad = None
        with torch.enable_grad():
            gains = module.gain_schedule(times)
            full = gains.detach().expand(model.steps, *gains.shape[-2:]).numpy()
            value, grad = _expected_extra_cost(full, transitions, noise, weights, model.dt)
            grad_t = torch.from_numpy(grad)
            penalty = gain_weight * scale * sum(p.square().sum() for p in params)
            (gains * (grad_t if gains.dim() == 3 else grad_t.sum(0))).sum().add(penalty).backward()
        return torch.tensor(value + penalty.item(), dtype=torch.float64)

    def gradient_norm() -> float:
        return float(torch.sqrt(sum(p.grad.square().sum() for p in params)))

    cost_zero = float(closure())
    g0 = gradient_norm()
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iterations, tolerance_grad=0.1 * rtol * g0,
                                  tolerance_change=1e-300, history_size=20, line_search_fn="strong_wolfe")
    optimizer.step(closure)
    cost = float(closure())
    g = gradient_norm()
    iterations = int(optimizer.state[optimizer._params[0]].get("n_iter", 0))
    state = {k: t.detach().clone() for k, t in module.state_dict().items()}
    return LinearisedGain(state, cost_zero, cost, g0, g, iterations, g <= rtol * g0)
