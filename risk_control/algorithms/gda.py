"""The paper's gradient descent–ascent update rules over (v, λ) and a per-path ζ (docs/method.md §3).

    u_{n+1} = u_n − η E[ζ_n (1 − γ ζ_n) ∇J(u_n)]          (descent: any torch.optim optimizer)
    ζ_{n+1} = P_{∂ρ(0)}(ζ_n + β (1 − 2γ ζ_n) J_n)         (projected ascent)

Both players read (u_n, ζ_n): a simultaneous step. γ = 0 is the plain rule.
The gradient is taken in the U inner product, so SGD(lr=η) is the paper's
constant step whatever the number of grid steps.

Sharded over K processes (``communicator`` with world_size K > 1, see
:mod:`risk_control.risk.communicator`), each rank holds its n_r of the N paths and their ζ;
the gradient is all-reduced, the projection and every reported statistic are global,
so every rank takes the same step as one process over all N paths would.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from ..checks import is_int, is_real
from ..policy import Policy
from ..risk import Communicator, DistributedRisk, RiskMeasure
from ..engines.weights import WeightsOf
from ..simulation import Rollout
from .protocol import CostOracle, GradientOracle, TrainingMethod

# How β is read: an absolute step (the paper's), or a step in units of the costs' standard deviation.
BETA_SCALES = ("absolute", "spread")


def descend(policy: Policy, optimizer: torch.optim.Optimizer, weights: Tensor | WeightsOf,
            gradient_oracle: GradientOracle, *,
            reduce: Callable[[tuple[Tensor, ...]], None] | None = None,
            before_step: Callable[[], None] | None = None) -> tuple[Rollout, Tensor, Tensor]:
    """One descent step of (v, λ) on E[weights · J] in U, the paper's rule: the gradient's Riesz
    representative (the U-metric of v, Euclidean for λ), then the optimizer's step.

    ``reduce`` sums the raw gradients across processes first (sharded training); ``before_step``
    sets the gradients of any other parameters the optimizer holds (Rockafellar–Uryasev's t).
    ``weights`` goes to the oracle as it is: (N,), or a function of the oracle's costs (the baselines').
    Returns the oracle's rollout and the gradient's and the step's norms in U (0-dim tensors).
    """
    optimizer.zero_grad(set_to_none=False)
    rollout = gradient_oracle(weights)
    params = policy.params()
    if reduce is not None:
        reduce(params)
    riesz = policy.riesz([p.grad for p in params])
    for p, g in zip(params, riesz):
        p.grad.copy_(g)
    if before_step is not None:
        before_step()
    before = policy.flat_parameters()
    optimizer.step()
    step_norm = policy.norm([p.detach() - b for p, b in zip(params, before)])
    return rollout, policy.norm(riesz), step_norm


@dataclass
class GDAStep:
    """Everything docs/method.md §3 asks to report about iteration n (all at (u_n, ζ_n))."""

    iteration: int
    grad_norm: float          # ‖E[ζ_n (1 − γ ζ_n) ∇J(u_n)]‖_U
    step_norm: float          # ‖u_{n+1} − u_n‖_U
    risk: float               # ρ(J_n), exact
    objective: float          # E[ζ_n (1 − γ ζ_n) J_n]
    mean_cost: float
    collision_rate: float
    zeta_max: float
    zeta_at_upper: int        # how many ζ_n sit at the dual set's upper bound
    costs: Tensor             # J_n (N,), detached; sharded: this rank's (n_r,)
    zeta: Tensor              # ζ_n (N,); sharded: this rank's (n_r,)
    constraint: dict[str, float] = field(default_factory=dict)  # μ̂_n, CVaR_ε(G_n), ...: with a constraint

    def scalars(self) -> dict[str, float]:
        keys = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
                "zeta_max", "zeta_at_upper")
        return {**{k: float(getattr(self, k)) for k in keys}, **self.constraint}


def mean_and_spread(values: Tensor, communicator: Communicator | None = None,
                    count: int | None = None) -> tuple[float, float]:
    """The mean and the (population) standard deviation of ``values`` (this rank's shard) over every
    process, in float64, by one all-reduce; ``count`` is the number of values over every process
    (counted in the same all-reduce when not given)."""
    v = values.double()
    local = torch.stack([v.sum(), v.square().sum(), *([] if count is not None else [v.new_tensor(float(v.numel()))])])
    if communicator is not None:
        communicator.all_reduce_sum_(local)
    total, squares, *counted = local.tolist()
    n = count if count is not None else counted[0]
    mean = total / n
    return mean, math.sqrt(max(squares / n - mean * mean, 0.0))


def _check_rate(name: str, value: float) -> float:
    if not is_real(value) or value < 0:
        raise ValueError(f"{name}={value!r} must be a finite number >= 0")
    return float(value)


class GDA(TrainingMethod):
    """Holds the descent player (policy + optimizer) and the ascent player (ζ).

    With a ``communicator`` of world_size > 1, ``n_paths`` and ``zeta`` are this rank's
    shard (n_r,), the oracle's gradient is a mean over the rank's paths, and ``risk``
    is bound to the communicator (:class:`~risk_control.risk.measures.DistributedRisk`, unless it already is).
    """

    name = "gda"

    def __init__(self, policy: Policy, optimizer: torch.optim.Optimizer, risk: RiskMeasure, n_paths: int,
                 beta: float, gamma: float = 0.0, zeta: Tensor | None = None,
                 communicator: Communicator | None = None, beta_scale: str = "absolute"):
        if not is_int(n_paths) or n_paths <= 0:
            raise ValueError(f"n_paths={n_paths!r} must be a positive integer")
        self.communicator = communicator if communicator is not None and communicator.distributed else None
        if self.communicator is not None and not isinstance(risk, DistributedRisk):
            risk = DistributedRisk(risk, self.communicator)
        self.policy, self.optimizer, self.risk = policy, optimizer, risk
        self.beta = _check_rate("beta", beta)
        self.gamma = _check_rate("gamma", gamma)
        if beta_scale not in BETA_SCALES:
            raise ValueError(f"beta_scale={beta_scale!r}; expected one of {', '.join(BETA_SCALES)}")
        self.beta_scale = beta_scale
        ref = policy.feedforward
        # ζ ≡ 1 lies in every dual set (each has E[ζ] = 1 and lo ≤ 1 ≤ hi).
        self.zeta = torch.ones(n_paths, dtype=ref.dtype, device=ref.device) if zeta is None else zeta.detach().clone()
        if self.zeta.shape != (n_paths,):
            raise ValueError(f"zeta must have shape ({n_paths},), got {tuple(self.zeta.shape)}")
        self.iteration, self.step_groups = 0, len(optimizer.param_groups)
        self.n_total = n_paths if self.communicator is None else \
            int(self.communicator.all_reduce_sum_(torch.tensor([n_paths], device=ref.device)))

    @classmethod
    def build(cls, policy: Policy, optimizer_factory: Callable, groups: list[dict], risk: RiskMeasure,
              n_paths: int, *, beta: float, gamma: float = 0.0, beta_scale: str = "absolute",
              communicator: Communicator | None = None, cost_oracle: CostOracle | None = None,
              threshold_lr: float = 0.02) -> "GDA":
        """GDA on ``optimizer_factory(groups)``; the cost oracle and threshold step are not used."""
        method = cls(policy, optimizer_factory(groups), risk, n_paths, beta=beta, gamma=gamma,
                     communicator=communicator, beta_scale=beta_scale)
        method.step_groups = len(groups)
        return method

    def step(self, gradient_oracle: GradientOracle, cost_oracle: CostOracle | None = None) -> GDAStep:
        """One simultaneous descent–ascent step; returns the quantities at (u_n, ζ_n). GDA needs no
        ``cost_oracle``: its ζ_n comes from J_{n−1}."""
        policy, zeta, gamma = self.policy, self.zeta, self.gamma
        weights = zeta * (1.0 - gamma * zeta)
        reduce = self._reduce_gradients if self.communicator is not None else None
        rollout, grad_norm, step_norm = descend(policy, self.optimizer, weights, gradient_oracle, reduce=reduce)
        costs = rollout.costs.detach()
        self.zeta = self.risk.project(zeta + self.ascent_step(costs) * (1.0 - 2.0 * gamma * zeta) * costs)
        constraint = {}
        if self.constraint is not None:  # the oracle read G_n (ChanceConstraint.assess): ξ and μ ascend
            constraint = self.constraint.scalars()
            self.constraint.ascend(rollout.margins)
        if self.communicator is not None:
            record = self._global_record(grad_norm, step_norm, weights, costs, rollout.collided, zeta)
            record.constraint = constraint
            return record
        record = GDAStep(
            iteration=self.iteration,
            grad_norm=float(grad_norm),
            step_norm=float(step_norm),
            risk=float(self.risk.value(costs)),
            objective=float((weights * costs).mean()),
            mean_cost=float(costs.mean()),
            collision_rate=float(rollout.collided.double().mean()),
            zeta_max=float(zeta.max()),
            zeta_at_upper=int(self.risk.count_at_upper(zeta)),
            costs=costs,
            zeta=zeta,
            constraint=constraint,
        )
        self.iteration += 1
        return record

    def ascent_step(self, costs: Tensor) -> float:
        """The ζ step of this iteration: β, or with ``beta_scale="spread"`` β / sd(J_n), so that β is
        the step in units of the costs' spread (over all N paths) whatever their scale."""
        if self.beta_scale == "absolute":
            return self.beta
        mean, spread = mean_and_spread(costs, self.communicator, self.n_total)
        return self.beta / spread if spread > 1e-12 * max(abs(mean), 1e-300) else self.beta

    def _reduce_gradients(self, params: tuple[Tensor, ...]) -> None:
        """Σ_r (n_r/N) · (rank r's mean gradient) = the gradient of the mean over all N paths:
        one all-reduce of O(parameters)."""
        flat = torch.cat([p.grad.reshape(-1) for p in params]) * (self.zeta.numel() / self.n_total)
        self.communicator.all_reduce_sum_(flat)
        for p, g in zip(params, flat.split([p.numel() for p in params])):
            p.grad.copy_(g.view_as(p))

    def _global_record(self, grad_norm: Tensor, step_norm: Tensor, weights: Tensor, costs: Tensor,
                       collided: Tensor, zeta: Tensor) -> GDAStep:
        """The GDAStep of the sharded iteration: every figure over all N paths."""
        comm = self.communicator
        local = ((weights * costs).sum(), costs.sum(), collided.sum(), self.risk.count_at_upper(zeta))
        sums = comm.all_reduce_sum_(torch.stack([x.double() for x in local]))
        objective, total_cost, hits, n_upper = sums.tolist()
        record = GDAStep(
            iteration=self.iteration,
            grad_norm=float(grad_norm),
            step_norm=float(step_norm),
            risk=float(self.risk.value(costs)),
            objective=objective / self.n_total,
            mean_cost=total_cost / self.n_total,
            collision_rate=hits / self.n_total,
            zeta_max=float(comm.all_reduce_max(zeta.max())),
            zeta_at_upper=int(n_upper),
            costs=costs,
            zeta=zeta,
        )
        self.iteration += 1
        return record
