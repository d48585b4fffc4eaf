"""The state of a training run: everything an iteration changes, in one typed record.

:class:`TrainingState` holds the policy u = (v, λ), the method (its optimizer and this rank's
ζ; the iteration count is the method's), the safeguard (the best iterate, the step scale, the
recoveries and the stopping rule's trace), the history and the run's outcome so far.
:mod:`risk_control.training.loop` is the only code that changes it; the other modules of the
package read it (the writer) or compute from it (the problem's oracles).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

from torch import Tensor

from ..algorithms.methods import TrainingMethod
from ..algorithms.schedule import Verdict
from ..io.record import Checkpoint
from ..policy import Policy
from .safeguard import Safeguard

__all__ = ["SCALARS", "History", "TrainingState"]

SCALARS = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
           "zeta_max", "zeta_at_upper")


@dataclass
class History:
    """Per accepted iteration: the :data:`SCALARS` of its step and the wall seconds since the start
    of the iterations (a resumed run goes on counting from its checkpoint's)."""

    scalars: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in SCALARS})
    times: list[float] = field(default_factory=list)

    @classmethod
    def from_checkpoint(cls, checkpoint: Checkpoint) -> "History":
        saved = checkpoint.history or {}
        return cls({k: list(saved.get(k, [])) for k in SCALARS}, list(checkpoint.times or []))

    def append(self, scalars: dict[str, float], elapsed_s: float) -> None:
        for key in SCALARS:
            self.scalars[key].append(scalars[key])
        self.times.append(elapsed_s)

    def __len__(self) -> int:
        return len(self.scalars["risk"])


@dataclass
class TrainingState:
    """One run's changing state (module docstring)."""

    policy: Policy
    method: TrainingMethod         # the optimizer and this rank's ζ
    safeguard: Safeguard           # the best iterate and the step scale
    history: History
    metrics: dict[str, float] = field(default_factory=dict)  # the last step's scalars, then the final figures
    mid_step: bool = False         # True while a step changes the policy, its optimizer and ζ
    stopped_early: bool = False    # the stopping rule ended the run
    stalled: str | None = None     # why the safeguard gave up on a finite best iterate, if it did
    verdict: Verdict | None = None
    returned_iteration: int = -1
    last_policy: dict | None = None  # the last iterate, when the returned policy is an earlier one
    final_costs: Tensor | None = None  # the returned policy's costs on this rank's training paths

    @property
    def iteration(self) -> int:
        return self.method.iteration

    def snapshot(self) -> dict:
        """A copy of everything a step changes: policy, optimizer state, ζ (this rank's)."""
        return {"policy": {k: v.detach().clone() for k, v in self.policy.state_dict().items()},
                "method": copy.deepcopy(self.method.state_dict())}

    def restore(self, snapshot: dict, iteration: int | None = None) -> None:
        """Put a :meth:`snapshot` back; ``iteration`` (default: the saved one) is the count to go on from."""
        self.policy.load_state_dict(snapshot["policy"])  # copies into the same parameters
        self.method.load_state_dict(snapshot["method"], iteration=iteration)
        self.mid_step = False
