"""The training methods by name: the registry the trainer and the config schema read.

``gda`` is the paper's descent–ascent (:class:`~risk_control.algorithms.gda.GDA`); ``ru`` the
Rockafellar–Uryasev joint descent on (u, t) and ``exact`` the exact inner maximisation
(:mod:`risk_control.algorithms.baselines`). Each implements
:class:`~risk_control.algorithms.protocol.TrainingMethod` (step, zeta, state_dict /
load_state_dict, step_groups, ...) and builds itself from the same arguments, so nothing here
or in the trainer depends on which method it runs.
"""
from __future__ import annotations

from typing import Callable

from ..policy import Policy
from ..risk import Communicator, RiskMeasure
from .baselines import ExactMax, RockafellarUryasev
from .gda import GDA
from .protocol import CostOracle, TrainingMethod

__all__ = ["METHODS", "make_method", "TrainingMethod"]

METHODS: dict[str, type[TrainingMethod]] = {cls.name: cls for cls in (GDA, RockafellarUryasev, ExactMax)}


def make_method(name: str, policy: Policy, optimizer_factory: Callable, groups: list[dict], risk: RiskMeasure,
                n_paths: int, *, beta: float, gamma: float = 0.0, beta_scale: str = "absolute",
                communicator: Communicator | None = None, cost_oracle: CostOracle | None = None,
                threshold_lr: float = 0.02) -> TrainingMethod:
    """The method registered as ``name`` (one of :data:`METHODS`), built by its ``build``."""
    if name not in METHODS:
        raise ValueError(f"method={name!r}; expected one of {', '.join(METHODS)}")
    return METHODS[name].build(policy, optimizer_factory, groups, risk, n_paths, beta=beta, gamma=gamma,
                               beta_scale=beta_scale, communicator=communicator, cost_oracle=cost_oracle,
                               threshold_lr=threshold_lr)

