"""The safeguard's checks of one training iteration: pure functions that raise :class:`Rejected`.

Before a step uses them, the costs of the iterate and the gradient must be finite and its
training risk not far above the best (:class:`~risk_control.algorithms.schedule.Tracker` decides how far);
after the step, ζ, the policy and the reported scalars must be finite. A rejected iterate is
undone by the training loop (risk_control.training.run), which goes back to the best iterate
with smaller steps.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..checks import non_finite
from ..policy import Policy
from ..risk.distributed import Communicator

__all__ = ["Rejected", "check_costs", "check_gradient", "check_state"]



class Rejected(Exception):
    """The iterate about to be stepped from is unusable (non-finite, or far worse than the best):
    the loop recovers (:class:`~risk_control.algorithms.schedule.Tracker`). Without recoveries left, a
    non-finite iterate is a divergence, and so is a finite one before any iterate improved on the
    start; a ``finite`` one (only too far above the best) after progress ends the run at its best
    iterate, not converged: the steps keep overshooting a policy worth keeping."""

    def __init__(self, message: str, finite: bool = False):
        super().__init__(message)
        self.finite = finite


def _named_parameters(policy: Policy) -> tuple[tuple[str, Tensor], ...]:
    return (("feedforward v", policy.feedforward),
            *(("gain Λ" if name == "gain" else f"feedback {name}", param)
              for name, param in policy.feedback.named_parameters()))


def check_costs(costs: Tensor, comm: Communicator, n_total: int) -> None:
    """Every rank's path costs are finite (one all-reduce: every rank rejects together)."""
    bad = comm.all_reduce_sum_(costs.new_tensor([non_finite(costs)], dtype=torch.float64))
    if int(bad[0]):
        raise Rejected(f"{int(bad[0])} of {n_total} path costs are not finite")


def check_gradient(policy: Policy) -> None:
    """The policy's ``.grad`` (already reduced across ranks) is finite."""
    for name, param in _named_parameters(policy):
        bad = non_finite(param.grad) if param.grad is not None else 0
        if bad:
            raise Rejected(f"the gradient of the {name} has {bad} of {param.numel()} entries not finite")


def check_state(zeta: Tensor, policy: Policy, scalars: dict[str, float], names: tuple[str, ...]) -> None:
    """After a step: ζ_{n+1}, u_{n+1} and the reported scalars under ``names`` are finite."""
    bad = non_finite(zeta)
    if bad:
        raise Rejected(f"ζ (the ascent weights) has {bad} of {zeta.numel()} entries not finite")
    for name, param in _named_parameters(policy):
        bad = non_finite(param)
        if bad:
            raise Rejected(f"the step made {bad} of {param.numel()} entries of the {name} not finite")
    for key, value in scalars.items():
        if key in names and not math.isfinite(value):
            raise Rejected(f"the reported {key} is {value}")
