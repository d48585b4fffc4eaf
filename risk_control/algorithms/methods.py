"""The three training methods behind one interface, so that one trainer runs them all.

``gda`` is the paper's descent–ascent (:class:`~risk_control.algorithms.gda.GDA`); ``ru`` the
Rockafellar–Uryasev joint descent on (u, t) and ``exact`` the exact inner maximisation
(:mod:`risk_control.algorithms.baselines`). A :class:`Method` wraps one of them with:

* ``step(gradient_oracle, cost_oracle)`` -- one iteration, returning a GDAStep (or its
  BaselineStep subclass);
* ``zeta`` -- the per-path weights it last used (GDA: its ζ);
* ``state_dict`` / ``load_state_dict`` -- everything a checkpoint or a recovery needs,
  Rockafellar–Uryasev's threshold t included;
* ``step_groups`` -- how many of the optimizer's groups follow the step-size schedule
  (t's own group is set relative to |t| each step instead).
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from ..policy import Policy
from ..risk import CVaR, RiskMeasure
from ..risk.distributed import Communicator
from .baselines import CostOracle, ExactMax, RockafellarUryasev, value_at_risk
from .gda import GDA, GDAStep, GradientOracle

METHODS = ("gda", "ru", "exact")


class Method:
    """One training method over a policy, its optimizer and the N training paths."""

    def __init__(self, name: str, policy: Policy, optimizer_factory: Callable, groups: list[dict], risk: RiskMeasure,
                 n_paths: int, *, beta: float, gamma: float = 0.0, beta_scale: str = "absolute",
                 communicator: Communicator | None = None, cost_oracle: CostOracle | None = None,
                 threshold_lr: float = 0.02):
        if name not in METHODS:
            raise ValueError(f"method={name!r}; expected one of {', '.join(METHODS)}")
        distributed = communicator is not None and communicator.distributed
        if name != "gda" and distributed:
            raise ValueError(f"method={name} runs in one process; launch it without torchrun")
        self.name, self.policy, self.threshold_lr = name, policy, float(threshold_lr)
        self.threshold: Tensor | None = None
        if name == "gda":
            self.runner = GDA(policy, optimizer_factory(groups), risk, n_paths, beta=beta, gamma=gamma,
                              communicator=communicator, beta_scale=beta_scale)
        elif name == "ru":
            if not isinstance(risk, CVaR) or risk.alpha >= 1:
                raise ValueError(f"method=ru minimises CVaR_α with α < 1; the risk measure is {risk!r}")
            if cost_oracle is None:
                raise ValueError("method=ru needs a cost oracle to place its threshold")
            t0 = value_at_risk(cost_oracle().costs, risk.alpha)  # t starts at VaR_α(J(u_0))
            ref = policy.feedforward
            self.threshold = torch.tensor(t0, dtype=ref.dtype, device=ref.device, requires_grad=True)
            self.runner = RockafellarUryasev(policy, optimizer_factory(groups + [{"params": [self.threshold]}]),
                                             risk.alpha, self.threshold, n_paths)
        else:
            self.runner = ExactMax(policy, optimizer_factory(groups), risk, n_paths)
        self.step_groups = len(groups)
        ref = policy.feedforward
        self.zeta = self.runner.zeta if name == "gda" else torch.ones(n_paths, dtype=ref.dtype, device=ref.device)

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        return self.runner.optimizer

    @property
    def iteration(self) -> int:
        return self.runner.iteration

    @property
    def risk(self) -> RiskMeasure:
        return self.runner.risk

    @property
    def n_total(self) -> int:
        return self.runner.n_total if self.name == "gda" else self.runner.n_paths

    def step(self, gradient_oracle: GradientOracle, cost_oracle: CostOracle | None) -> GDAStep:
        if self.name == "gda":
            record = self.runner.step(gradient_oracle)
            self.zeta = self.runner.zeta
            return record
        if self.name == "ru":
            # t's step is relative (a fraction of |t|): the costs fall by orders of magnitude while
            # training (Astrobee: ~5000 → ~40), so no absolute step both tracks and settles
            self.optimizer.param_groups[-1]["lr"] = self.threshold_lr * max(abs(float(self.threshold.detach())), 1e-12)
        record = self.runner.step(gradient_oracle, cost_oracle)
        self.zeta = record.zeta
        return record

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict:
        state = {"zeta": self.zeta.detach().clone(), "iteration": self.iteration,
                 "optimizer": self.optimizer.state_dict()}
        if self.threshold is not None:
            state["threshold"] = self.threshold.detach().clone()
        return state

    def load_state_dict(self, state: dict, *, iteration: int | None = None) -> None:
        """``iteration`` overrides the saved count (a warm start begins at 0)."""
        zeta = state["zeta"].to(self.zeta)
        if self.name == "gda":
            self.runner.load_state_dict({"zeta": zeta, "iteration": state["iteration"],
                                         "optimizer": state["optimizer"]})
            self.zeta = self.runner.zeta
        else:
            self.optimizer.load_state_dict(state["optimizer"])
            self.runner.iteration = int(state["iteration"])
            self.zeta = zeta.clone()
            if self.threshold is not None and "threshold" in state:
                with torch.no_grad():
                    self.threshold.copy_(state["threshold"])
        if iteration is not None:
            self.runner.iteration = int(iteration)
