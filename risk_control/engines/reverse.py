"""The reverse engine: autograd through the Euler–Maruyama / Milstein rollout.

The reference the other engines are checked against: it differentiates exactly what
:func:`~risk_control.simulation.sde.simulate` computes, at the cost of an autograd tape of
every step (memory O(S N n), several times slower than the adjoint). May import the
simulation and the foundations.
"""
from __future__ import annotations

from torch import Tensor

from ..feedback import grads_or_zeros
from ..policy import Policy
from ..simulation import Rollout, simulate
from ..systems.base import System

__all__ = ["reverse_gradient"]


def reverse_gradient(system: System, policy: Policy, noise: Tensor, weights: Tensor,
                     scheme: str = "euler") -> tuple[Rollout, tuple[Tensor, ...]]:
    """The rollout of ``noise`` (S, N, d) and ∂/∂(v, λ) of Σ_i weights_i J_i, by autograd
    (shaped like ``policy.params()``; a parameter the costs do not reach gets zeros)."""
    rollout = simulate(system, policy, noise, scheme=scheme)
    return rollout, tuple(grads_or_zeros((weights * rollout.costs).sum(), policy.params(), None))
