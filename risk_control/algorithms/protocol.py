"""The one protocol of a training method, which GDA and both baselines implement, so that one trainer runs them all.

A :class:`TrainingMethod` holds the policy's optimizer and the per-path weights ζ on the N
training paths, and provides

* ``build(policy, optimizer_factory, groups, risk, n_paths, ...)`` -- the method from the trainer's
  parts, one signature for every method (each takes the arguments it needs);
* ``step(gradient_oracle, cost_oracle)`` -- one iteration, returning a GDAStep (a baseline's
  BaselineStep subclass);
* ``zeta`` -- the weights it last used (GDA: its ζ, which the next step reads);
* ``state_dict`` / ``load_state_dict`` -- everything a checkpoint or a recovery needs (ζ, the
  iteration, the optimizer's state, and what a method adds: Rockafellar–Uryasev's threshold t);
* ``step_groups`` -- how many of the optimizer's groups follow the step-size schedule (the first
  ones; t's own group is set relative to |t| each step instead);
* ``risk``, ``iteration``, ``n_total`` (N over every process);
* ``constraint`` -- the chance constraint's players (ξ, μ; :mod:`.constraint`), or None: GDA
  takes one, and its state is part of the method's.
"""
from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Callable, ClassVar

import torch
from torch import Tensor

from ..policy import Policy
from ..risk import Communicator, RiskMeasure
from ..simulation import Rollout

if TYPE_CHECKING:
    from ..engines.weights import WeightsOf
    from .constraint import ChanceConstraint
    from .gda import GDAStep

__all__ = ["TrainingMethod", "GradientOracle", "CostOracle", "single_process"]

# weights (N,), or a function of the iterate's costs J (N,) giving them (WeightsOf, called once
# with the costs of the same simulation) -> Rollout; fills policy .grad with ∂/∂(v, λ) of
# mean(weights * J) (Euclidean). risk_control.engines.weighted_gradient is one.
GradientOracle = Callable[["Tensor | WeightsOf"], Rollout]
# () -> Rollout of the current policy on the training paths, without gradient (costs (N,), collided (N,)).
CostOracle = Callable[[], Rollout]


class TrainingMethod(abc.ABC):
    """One training method over a policy, its optimizer and the N training paths (module docstring)."""

    name: ClassVar[str]
    optimizer: torch.optim.Optimizer
    risk: RiskMeasure
    iteration: int
    zeta: Tensor
    step_groups: int
    n_total: int  # N: the training paths over every process
    constraint: "ChanceConstraint | None" = None

    @classmethod
    @abc.abstractmethod
    def build(cls, policy: Policy, optimizer_factory: Callable, groups: list[dict], risk: RiskMeasure,
              n_paths: int, *, beta: float, gamma: float = 0.0, beta_scale: str = "absolute",
              communicator: Communicator | None = None, cost_oracle: CostOracle | None = None,
              threshold_lr: float = 0.02) -> "TrainingMethod":
        """The method on ``policy``, its optimizer ``optimizer_factory(groups)`` (plus any parameter
        the method adds), the measure ``risk`` and this process's ``n_paths`` paths."""

    @abc.abstractmethod
    def step(self, gradient_oracle: GradientOracle, cost_oracle: CostOracle | None = None) -> "GDAStep":
        """One iteration from the current iterate; returns the quantities at it."""

    def state_dict(self) -> dict:
        state = {"zeta": self.zeta.detach().clone(), "iteration": self.iteration,
                 "optimizer": self.optimizer.state_dict()}
        if self.constraint is not None:
            state["constraint"] = self.constraint.state_dict()
        return state

    def load_state_dict(self, state: dict, *, iteration: int | None = None) -> None:
        """Restore :meth:`state_dict`'s; ``iteration`` overrides the saved count (a warm start begins at 0)."""
        self.zeta = state["zeta"].to(self.zeta).clone()
        self.iteration = int(state["iteration"] if iteration is None else iteration)
        self.optimizer.load_state_dict(state["optimizer"])
        if self.constraint is not None and "constraint" in state:
            self.constraint.load_state_dict(state["constraint"])


def single_process(name: str, communicator: Communicator | None) -> None:
    """Raise unless ``communicator`` is absent or single-process: the baselines run in one process."""
    if communicator is not None and communicator.distributed:
        raise ValueError(f"method={name} runs in one process; launch it without torchrun")
