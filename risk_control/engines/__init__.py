"""Gradient engines: E[w ∇J] over a fixed scenario set, chunk by chunk, by a registered method.

Four engines compute the same gradient of the descent step, and agree to rounding:

* ``adjoint`` (:mod:`.adjoint`): the hand-derived discrete adjoint, the fast default (no
  autograd tape; the forward sweep keeps the states, O(S N n) memory);
* ``reverse`` (:mod:`.reverse`): autograd through the Euler–Maruyama scheme;
* ``pathwise`` (:mod:`.pathwise`): the paper's fundamental-matrix formula;
* ``compiled`` (:mod:`.compiled`): the Euler scheme compiled in blocks of steps by
  ``torch.compile``, differentiated by autograd: the fastest at small N, once compiled.

:data:`ENGINE_REGISTRY` maps the config's ``algorithm.engine`` to one of them;
:func:`weighted_gradient` runs it chunk by chunk (the objective is a mean over paths, so chunk
gradients add, and chunking bounds memory). The layer sits above the simulation and may import
only it and the foundations.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from ..policy import Policy
from ..simulation import Rollout, chunk_bounds, fast_rollout
from ..systems.base import System
from .adjoint import adjoint_gradient
from .compiled import compiled_gradient
from .pathwise import pathwise_gradient
from .reverse import reverse_gradient
from .weights import WeightsOf, checked_weights

__all__ = ["Engine", "ENGINE_REGISTRY", "ENGINES", "EAGER_ENGINES", "WeightsOf", "weighted_gradient"]

# f(system, policy, noise chunk (S, n, d), weights (n,) already divided by N, scheme)
#   -> (rollout, (∂/∂v, ∂/∂λ...)), shaped like policy.params()
Engine = Callable[[System, Policy, Tensor, Tensor, str], "tuple[Rollout, tuple[Tensor, ...]]"]

# The engine registry: the config's algorithm.engine names one of these.
ENGINE_REGISTRY: dict[str, Engine] = {"adjoint": adjoint_gradient, "reverse": reverse_gradient,
                                      "pathwise": pathwise_gradient, "compiled": compiled_gradient}
ENGINES = tuple(ENGINE_REGISTRY)
# the engines that run op by op, with no compile: the references the compiled one is tested against
EAGER_ENGINES = ("adjoint", "reverse", "pathwise")


def weighted_gradient(system: System, policy: Policy, noise: Tensor, weights: Tensor | WeightsOf, *,
                      scheme: str = "euler", chunk_size: int | None = None,
                      engine: str = "adjoint") -> Rollout:
    """Accumulate ∂/∂(v, λ) of ``mean(weights * J)`` into the ``.grad`` of ``policy.params()``.

    noise: (S, N, d); weights: (N,), or a function of the N costs J(u) that returns them
    (:data:`~risk_control.engines.weights.WeightsOf`, called once). The adjoint engine over all N
    paths at once (no ``chunk_size`` below N) reads J(u) from its own forward sweep; any other
    engine, or a chunked gradient, takes the costs from a forward pass first. Returns the detached
    rollout of all N paths (costs and collision flags; states are not kept). ``engine`` defaults
    to the adjoint, the fastest at large N (the trainer's default too); the four agree to rounding.
    """
    if engine not in ENGINE_REGISTRY:
        raise ValueError(f"engine={engine!r}; expected one of {', '.join(ENGINE_REGISTRY)}")
    run_engine = ENGINE_REGISTRY[engine]
    n_paths = noise.shape[1]
    chunk = n_paths if chunk_size is None else int(chunk_size)
    if chunk <= 0:
        raise ValueError(f"chunk_size={chunk_size} must be > 0")
    params = policy.params()
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if callable(weights):
        weigh = weights
        if engine == "adjoint" and chunk >= n_paths:   # one simulation: the weights between its two sweeps
            rollout, grads = adjoint_gradient(
                system, policy, noise, lambda costs: checked_weights(weigh(costs), n_paths, noise,
                                                                     "the weights function") / n_paths, scheme)
            for p, g in zip(params, grads):
                p.grad.add_(g)
            return rollout.detach()
        weights = checked_weights(weigh(fast_rollout(system, policy, noise, scheme).costs), n_paths, noise,
                                  "the weights function")
    if weights.shape != (n_paths,):
        raise ValueError(f"weights must have shape ({n_paths},), got {tuple(weights.shape)}")
    parts = []
    for lo, hi in chunk_bounds(n_paths, chunk):
        sl = slice(lo, hi)
        rollout, grads = run_engine(system, policy, noise[:, sl], weights[sl] / n_paths, scheme)
        for p, g in zip(params, grads):
            p.grad.add_(g)
        parts.append(rollout.detach())
    return Rollout.concatenate(parts)
