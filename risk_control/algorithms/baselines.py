"""Two baselines for risk-averse training, on the same gradient oracle as GDA (docs/method.md §3).

Rockafellar–Uryasev joint descent (Rockafellar & Uryasev 2000; Miller & Yang 2017)
minimises, jointly over the policy u and a scalar threshold t,

    F(u, t) = t + E[(J(u) − t)+] / α,      min_t F(u, t) = CVaR_α(J(u)),

by gradient descent: ``∇_u F = E[1{J > t} ∇J] / α`` and ``∂_t F = 1 − P(J > t) / α``.
At a minimiser P(J > t) = α (up to the 1/N granularity): t is the VaR_α of J.

Exact inner maximisation takes ``ζ_n = argmax_{ζ ∈ ∂ρ(0)} E[ζ J(u_n)]`` (for CVaR the
sorted top-αN subgradient) and ``u_{n+1} = u_n − η E[ζ_n ∇J(u_n)]``: a subgradient step
on ρ(J(u)).

Both weigh ∇J(u_n) by a function of J(u_n) itself. Each step hands the gradient oracle that
function (:data:`~risk_control.engines.weights.WeightsOf`) rather than a weights tensor: the
adjoint engine reads J(u_n) from its own forward sweep and weighs the reverse pass by it, so an
iteration costs one simulation, as GDA's does (whose ζ_n comes from J_{n−1}). Another engine,
or a chunked gradient, runs a forward pass without gradient first; ``forward_passes`` in each
step counts the simulations the adjoint makes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from ..checks import is_int, is_real, non_finite
from ..policy import Policy
from ..risk import Communicator, CVaR, RiskMeasure, var_rank
from ..simulation import Rollout
from .gda import GDAStep, descend
from .protocol import CostOracle, GradientOracle, TrainingMethod, single_process

__all__ = ["BaselineStep", "CostOracle", "RockafellarUryasev", "ExactMax", "value_at_risk"]


@dataclass
class BaselineStep(GDAStep):
    """A baseline's iteration n, in GDAStep's terms (``zeta`` = the weights on ∇J), plus
    ``threshold`` t_n (Rockafellar–Uryasev; NaN for exact max) and the passes it cost."""

    threshold: float = math.nan
    forward_passes: int = 1   # simulations of the N paths this iteration by the adjoint engine (its gradient pass)

    def scalars(self) -> dict[str, float]:
        return {**super().scalars(), "threshold": float(self.threshold)}


def value_at_risk(costs: Tensor, alpha: float) -> float:
    """VaR_α of costs (N,): the ⌈αN⌉-th largest, the t at which t + E[(J − t)+]/α is minimal."""
    if not 0 < alpha <= 1:
        raise ValueError(f"value_at_risk: alpha={alpha!r} must be in (0, 1]")
    if costs.ndim != 1 or costs.numel() == 0:
        raise ValueError(f"value_at_risk: costs must be a non-empty (N,) vector, got shape {tuple(costs.shape)}")
    j = var_rank(costs.numel(), alpha)
    return float(torch.topk(costs.detach(), j).values[-1])


def _check_oracle_costs(rollout: Rollout, n_paths: int, where: str) -> Tensor:
    costs = rollout.costs.detach()
    if costs.shape != (n_paths,):
        raise ValueError(f"{where}: the cost oracle returned costs of shape {tuple(costs.shape)}, "
                         f"expected ({n_paths},)")
    bad = non_finite(costs)
    if bad:
        raise ValueError(f"{where}: {bad} of {n_paths} path costs are not finite")
    return costs


class _Tail:
    """The weights function of one baseline step: ``weigh(J(u_n))`` for the gradient oracle, which
    keeps the costs and weights it was called with (the step reports them), and
    :meth:`check`, which refuses non-finite costs before the optimizer steps."""

    def __init__(self, weigh: Callable[[Tensor], Tensor], n_paths: int, where: str):
        self.weigh, self.n_paths, self.where = weigh, n_paths, where
        self.costs: Tensor | None = None
        self.weights: Tensor | None = None

    def __call__(self, costs: Tensor) -> Tensor:
        self.costs = costs.detach()
        self.weights = self.weigh(self.costs)
        return self.weights

    def check(self, rollout: Rollout) -> None:
        """Refuse (one line) an oracle that did not call this function, or non-finite costs J(u_n)."""
        if self.costs is None:
            raise ValueError(f"{self.where}: the gradient oracle did not call the weights function with the costs")
        _check_oracle_costs(rollout, self.n_paths, self.where)


def _descend(policy: Policy, optimizer: torch.optim.Optimizer, tail: _Tail, gradient_oracle: GradientOracle,
             before_step: Callable[[], None] | None = None) -> tuple[Rollout, Tensor, float, float]:
    """GDA's descent step (:func:`risk_control.algorithms.gda.descend`) weighted by ``tail`` of the
    oracle's own costs; returns the rollout, those costs and the gradient and step norms in U.
    ``before_step`` runs after the costs are checked, before the optimizer steps."""
    seen: dict[str, Rollout] = {}

    def gradient(weights) -> Rollout:
        seen["rollout"] = gradient_oracle(weights)
        return seen["rollout"]

    def check_then() -> None:
        tail.check(seen["rollout"])
        if before_step is not None:
            before_step()

    rollout, grad_norm, step_norm = descend(policy, optimizer, tail, gradient, before_step=check_then)
    return rollout, tail.costs, float(grad_norm), float(step_norm)


class RockafellarUryasev(TrainingMethod):
    """Joint gradient descent on (u, t) for F(u, t) = t + E[(J − t)+]/α (module docstring).

    ``threshold`` is a 0-dim floating leaf tensor t that ``optimizer`` holds beside the
    policy's (v, λ), usually in its own parameter group (its own step size): t's scale is
    the cost's, not the policy's. Start it near VaR_α(J(u_0)) (:func:`value_at_risk`).
    ``threshold_lr``: set the step of t's group to threshold_lr · |t| before each step (the
    costs fall by orders of magnitude while training, Astrobee: ~5000 → ~40, so no absolute
    step both tracks and settles); None keeps the optimizer's.
    """

    name = "ru"

    def __init__(self, policy: Policy, optimizer: torch.optim.Optimizer, alpha: float, threshold: Tensor,
                 n_paths: int, threshold_lr: float | None = None):
        if not is_real(alpha) or not 0 < alpha < 1:
            raise ValueError(f"RockafellarUryasev: alpha={alpha!r} must be in (0, 1)")
        if not isinstance(threshold, Tensor) or threshold.ndim != 0 or not threshold.is_floating_point() \
                or not threshold.requires_grad:
            raise ValueError("RockafellarUryasev: threshold must be a 0-dim floating tensor with requires_grad=True")
        held = {id(p) for group in optimizer.param_groups for p in group["params"]}
        if id(threshold) not in held:
            raise ValueError("RockafellarUryasev: the optimizer does not hold threshold; add it as a parameter")
        if not is_int(n_paths) or n_paths <= 0:
            raise ValueError(f"RockafellarUryasev: n_paths={n_paths!r} must be a positive integer")
        if threshold_lr is not None and not (is_real(threshold_lr) and threshold_lr >= 0):
            raise ValueError(f"RockafellarUryasev: threshold_lr={threshold_lr!r} must be a finite number >= 0 or None")
        self.policy, self.optimizer, self.alpha, self.threshold = policy, optimizer, float(alpha), threshold
        self.threshold_lr = None if threshold_lr is None else float(threshold_lr)
        self.n_paths, self.n_total, self.iteration = n_paths, n_paths, 0
        self.risk = CVaR(self.alpha)  # the measure it minimises, for reports: ρ(J) of each iterate
        self._threshold_group = next(g for g in optimizer.param_groups if any(p is threshold for p in g["params"]))
        self.step_groups = sum(g is not self._threshold_group for g in optimizer.param_groups)
        ref = policy.feedforward
        self.zeta = torch.ones(n_paths, dtype=ref.dtype, device=ref.device)

    @classmethod
    def build(cls, policy: Policy, optimizer_factory: Callable, groups: list[dict], risk: RiskMeasure,
              n_paths: int, *, beta: float, gamma: float = 0.0, beta_scale: str = "absolute",
              communicator: Communicator | None = None, cost_oracle: CostOracle | None = None,
              threshold_lr: float = 0.02) -> "RockafellarUryasev":
        """Minimise ``risk`` = CVaR_α (α < 1) with t in a last group of its own, started at VaR_α(J(u_0))."""
        single_process(cls.name, communicator)
        if not isinstance(risk, CVaR) or risk.alpha >= 1:
            raise ValueError(f"method=ru minimises CVaR_α with α < 1; the risk measure is {risk!r}")
        if cost_oracle is None:
            raise ValueError("method=ru needs a cost oracle to place its threshold")
        t0 = value_at_risk(cost_oracle().costs, risk.alpha)  # t starts at VaR_α(J(u_0))
        ref = policy.feedforward
        threshold = torch.tensor(t0, dtype=ref.dtype, device=ref.device, requires_grad=True)
        method = cls(policy, optimizer_factory(groups + [{"params": [threshold]}]), risk.alpha, threshold, n_paths,
                     threshold_lr=threshold_lr)
        method.step_groups = len(groups)
        return method

    def state_dict(self) -> dict:
        return {**super().state_dict(), "threshold": self.threshold.detach().clone()}

    def load_state_dict(self, state: dict, *, iteration: int | None = None) -> None:
        super().load_state_dict(state, iteration=iteration)
        if "threshold" in state:
            with torch.no_grad():
                self.threshold.copy_(state["threshold"])

    def objective(self, costs: Tensor) -> float:
        """F(u, t) = t + E[(J − t)+]/α at the current t, for costs J (N,)."""
        t = float(self.threshold.detach())
        return t + float(torch.relu(costs.detach().double() - t).mean()) / self.alpha

    def step(self, gradient_oracle: GradientOracle, cost_oracle: CostOracle | None = None) -> BaselineStep:
        """One joint descent step from (u_n, t_n); returns the quantities at (u_n, t_n). The weights
        1{J(u_n) > t_n}/α come from the gradient oracle's own costs (``cost_oracle`` is not needed)."""
        if self.threshold_lr is not None:
            self._threshold_group["lr"] = self.threshold_lr * max(abs(float(self.threshold.detach())), 1e-12)
        t = self.threshold.detach().clone()
        tail = _Tail(lambda costs: (costs > t).to(costs.dtype) / self.alpha, self.n_paths, "RockafellarUryasev.step")

        def set_threshold_grad() -> None:   # ∂_t F = 1 − P(J > t)/α
            above = float((tail.weights > 0).double().mean())
            self.threshold.grad = torch.full_like(self.threshold, 1.0 - above / self.alpha)

        roll, costs, grad_norm, step_norm = _descend(self.policy, self.optimizer, tail, gradient_oracle,
                                                     set_threshold_grad)
        weights = tail.weights
        record = BaselineStep(
            iteration=self.iteration, grad_norm=grad_norm, step_norm=step_norm,
            risk=float(self.risk.value(costs)), objective=self.objective(costs), mean_cost=float(costs.mean()),
            collision_rate=float(roll.collided.double().mean()), zeta_max=float(weights.max()),
            zeta_at_upper=int((weights > 0).sum()), costs=costs, zeta=weights, threshold=float(t))
        self.iteration, self.zeta = self.iteration + 1, weights
        return record


class ExactMax(TrainingMethod):
    """Subgradient descent on ρ(J(u)) with the exact inner maximiser ζ_n = ``risk.argmax(J(u_n))``."""

    name = "exact"

    def __init__(self, policy: Policy, optimizer: torch.optim.Optimizer, risk: RiskMeasure, n_paths: int):
        if not isinstance(risk, RiskMeasure):
            raise ValueError(f"ExactMax: risk={risk!r} must be a risk_control RiskMeasure")
        if not is_int(n_paths) or n_paths <= 0:
            raise ValueError(f"ExactMax: n_paths={n_paths!r} must be a positive integer")
        self.policy, self.optimizer, self.risk, self.n_paths, self.iteration = policy, optimizer, risk, n_paths, 0
        self.n_total, self.step_groups = n_paths, len(optimizer.param_groups)
        ref = policy.feedforward
        self.zeta = torch.ones(n_paths, dtype=ref.dtype, device=ref.device)

    @classmethod
    def build(cls, policy: Policy, optimizer_factory: Callable, groups: list[dict], risk: RiskMeasure,
              n_paths: int, *, beta: float, gamma: float = 0.0, beta_scale: str = "absolute",
              communicator: Communicator | None = None, cost_oracle: CostOracle | None = None,
              threshold_lr: float = 0.02) -> "ExactMax":
        """Exact max on ``optimizer_factory(groups)``; β, γ and the threshold step are not used."""
        single_process(cls.name, communicator)
        method = cls(policy, optimizer_factory(groups), risk, n_paths)
        method.step_groups = len(groups)
        return method

    def step(self, gradient_oracle: GradientOracle, cost_oracle: CostOracle | None = None) -> BaselineStep:
        """One step from u_n; returns the quantities at u_n (``objective`` = E[ζ_n J_n] = ρ(J_n)). The
        maximiser ζ_n of J(u_n) comes from the gradient oracle's own costs (``cost_oracle`` is not needed)."""
        tail = _Tail(self.risk.argmax, self.n_paths, "ExactMax.step")
        roll, costs, grad_norm, step_norm = _descend(self.policy, self.optimizer, tail, gradient_oracle)
        zeta = tail.weights
        record = BaselineStep(
            iteration=self.iteration, grad_norm=grad_norm, step_norm=step_norm,
            risk=float(self.risk.value(costs)), objective=float((zeta * costs).mean()),
            mean_cost=float(costs.mean()), collision_rate=float(roll.collided.double().mean()),
            zeta_max=float(zeta.max()),
            zeta_at_upper=int(self.risk.count_at_upper(zeta)),
            costs=costs, zeta=zeta)
        self.iteration, self.zeta = self.iteration + 1, zeta
        return record
