"""The stepping scheme, written once: Euler–Maruyama, or Milstein for diagonal noise (docs/method.md §4).

One step of the controlled SDE dX = b(t, X, u) dt + σ(t, X) dW on the grid t_k = k Δt::

    x_{k+1} = (x_k + b(t_k, x_k, u_k) Δt) + σ(t_k, x_k) ΔW_k   [+ ½ σ_i ∂_iσ_i (ΔW_i² − Δt), Milstein]

rounded in that order. The differentiable rollout (:func:`.sde.simulate`) and the buffered
forward sweep of the fast engines (:mod:`.sweep`) both step through :func:`euler_step` and
:func:`diffusion_term`, so they make the same float operations on the states; the pathwise
and adjoint engines differentiate :func:`diffusion_term` for state-dependent noise.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..systems.base import System

__all__ = ["SCHEMES", "check_scheme", "diffusion_term", "additive_diffusions", "euler_step"]

SCHEMES = ("euler", "milstein")


def check_scheme(system: System, scheme: str) -> None:
    """A one-line error unless ``scheme`` is known and fits the system's noise."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme={scheme!r}; expected one of {SCHEMES}")
    if scheme == "milstein" and system.noise_type == "general":
        raise ValueError("scheme='milstein' needs diagonal or additive noise; "
                         f"{type(system).__name__}.noise_type is 'general'")


def diagonal_derivative(system: System, t: float, x: Tensor) -> Tensor:
    """∂σ_i/∂x_i (N, n) for diagonal noise (σ_i depends on x_i only): one forward-mode pass."""
    _, tangent = torch.func.jvp(lambda y: system.diffusion(t, y), (x,), (torch.ones_like(x),))
    return tangent


def diffusion_term(system: System, t: float, x: Tensor, dw: Tensor, scheme: str, dt: float) -> Tensor:
    """σ(t, x) ΔW, plus the Milstein correction ½ σ_i ∂_iσ_i (ΔW_i² − Δt) for diagonal noise."""
    sigma = system.diffusion(t, x)
    if system.noise_type == "diagonal":
        term = sigma * dw
        if scheme == "milstein":
            term = term + 0.5 * sigma * diagonal_derivative(system, t, x) * (dw * dw - dt)
        return term
    return (sigma @ dw.unsqueeze(-1)).squeeze(-1)


def additive_diffusions(system: System, x: Tensor) -> Tensor:
    """σ(t_k) for k = 0..S−1 as (S, n, d), for additive noise (σ depends on t only): the
    diffusion is evaluated once per step, never per path; ``x`` (N, n) is any state."""
    return torch.stack([system.diffusion(k * system.dt, x) for k in range(system.steps)])


def euler_step(x: Tensor, drift: Tensor, dt: float | Tensor, increment: Tensor | None = None, *,
               out: Tensor | None = None, scratch: Tensor | None = None) -> Tensor:
    """x + b Δt (+ ``increment``, the noise term), rounded as (x + b Δt) + increment.

    ``dt`` may be a 0-dim tensor of x's dtype: the same product, without a scalar-to-tensor copy.

    Without ``out`` it returns a new tensor (autograd follows it). With ``out`` it writes x + b Δt
    there, ``scratch`` holding b Δt, so that a sweep over reused buffers allocates nothing; the
    sweep then adds its noise term in place, fused where it can be.
    """
    if out is None:
        stepped = x + drift * dt
        return stepped if increment is None else stepped + increment
    if increment is not None:
        raise ValueError("euler_step: with out=, add the increment to out afterwards")
    return torch.add(x, drift * dt if scratch is None else torch.mul(drift, dt, out=scratch), out=out)
