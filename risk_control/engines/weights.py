"""The per-path weights w of the engines' objective Σ_i w_i J_i: a tensor, or a function of the costs.

A weights function (:data:`WeightsOf`) takes the N costs J(u) of the iterate, detached, and
returns w (N,). An engine that supports it (the adjoint) calls it once, between its forward
sweep and its reverse pass, so that weights depending on J(u) itself, the baselines' tail of
J(u_n), cost one simulation rather than two; :func:`risk_control.engines.weighted_gradient`
gives any other engine the costs from a forward pass first.
"""
from __future__ import annotations

from typing import Callable

from torch import Tensor

__all__ = ["WeightsOf", "checked_weights"]

# costs J (N,), detached -> weights w (N,)
WeightsOf = Callable[[Tensor], Tensor]


def checked_weights(weights: object, n_paths: int, like: Tensor, where: str = "weights") -> Tensor:
    """``weights`` as a detached (N,) tensor of ``like``'s dtype and device; one-line ValueError otherwise."""
    if not isinstance(weights, Tensor):
        raise ValueError(f"{where} must give a tensor of shape ({n_paths},), got {type(weights).__name__}")
    if weights.shape != (n_paths,):
        raise ValueError(f"{where} must have shape ({n_paths},), got {tuple(weights.shape)}")
    return weights.detach().to(like)
