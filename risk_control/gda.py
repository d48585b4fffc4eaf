"""The paper's gradient descent–ascent update rules over (v, λ) and a per-path ζ (SPEC §3).

    u_{n+1} = u_n − η E[ζ_n (1 − γ ζ_n) ∇J(u_n)]          (descent: any torch.optim optimizer)
    ζ_{n+1} = P_{∂ρ(0)}(ζ_n + β (1 − 2γ ζ_n) J_n)         (projected ascent)

Both players read (u_n, ζ_n): a simultaneous step. γ = 0 is the plain rule.
The gradient is taken in the U inner product, so SGD(lr=η) is the paper's
constant step whatever the number of grid steps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from .policy import Policy
from .risk import RiskMeasure
from .sde import Rollout

# weights (N,) -> Rollout; fills policy .grad with ∂/∂(v, λ) of mean(weights * J) (Euclidean).
GradientOracle = Callable[[Tensor], Rollout]


@dataclass
class GDAStep:
    """Everything SPEC §3 asks to report about iteration n (all at (u_n, ζ_n))."""

    iteration: int
    grad_norm: float          # ‖E[ζ_n (1 − γ ζ_n) ∇J(u_n)]‖_U
    step_norm: float          # ‖u_{n+1} − u_n‖_U
    risk: float               # ρ(J_n), exact
    objective: float          # E[ζ_n (1 − γ ζ_n) J_n]
    mean_cost: float
    collision_rate: float
    zeta_max: float
    zeta_at_upper: int        # how many ζ_n sit at the dual set's upper bound
    costs: Tensor             # J_n (N,), detached
    zeta: Tensor              # ζ_n (N,)

    def scalars(self) -> dict[str, float]:
        keys = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
                "zeta_max", "zeta_at_upper")
        return {k: float(getattr(self, k)) for k in keys}


def _check_rate(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}={value!r} must be a finite number >= 0")
    return float(value)


class GDA:
    """Holds the descent player (policy + optimizer) and the ascent player (ζ)."""

    def __init__(self, policy: Policy, optimizer: torch.optim.Optimizer, risk: RiskMeasure, n_paths: int,
                 beta: float, gamma: float = 0.0, zeta: Tensor | None = None):
        if isinstance(n_paths, bool) or not isinstance(n_paths, int) or n_paths <= 0:
            raise ValueError(f"n_paths={n_paths!r} must be a positive integer")
        self.policy, self.optimizer, self.risk = policy, optimizer, risk
        self.beta = _check_rate("beta", beta)
        self.gamma = _check_rate("gamma", gamma)
        ref = policy.feedforward
        # ζ ≡ 1 lies in every dual set (each has E[ζ] = 1 and lo ≤ 1 ≤ hi).
        self.zeta = torch.ones(n_paths, dtype=ref.dtype, device=ref.device) if zeta is None else zeta.detach().clone()
        if self.zeta.shape != (n_paths,):
            raise ValueError(f"zeta must have shape ({n_paths},), got {tuple(self.zeta.shape)}")
        self.iteration = 0

    def step(self, gradient_oracle: GradientOracle) -> GDAStep:
        """One simultaneous descent–ascent step; returns the quantities at (u_n, ζ_n)."""
        policy, zeta, gamma = self.policy, self.zeta, self.gamma
        weights = zeta * (1.0 - gamma * zeta)
        self.optimizer.zero_grad(set_to_none=False)
        rollout = gradient_oracle(weights)
        costs = rollout.costs.detach()
        params = (policy.feedforward, policy.gain)
        riesz = policy.riesz([p.grad for p in params])
        for p, g in zip(params, riesz):
            p.grad.copy_(g)
        before = policy.flat_parameters()
        self.optimizer.step()
        step_norm = policy.norm([p.detach() - b for p, b in zip(params, before)])
        self.zeta = self.risk.project(zeta + self.beta * (1.0 - 2.0 * gamma * zeta) * costs)
        upper = self.risk.upper_bound
        record = GDAStep(
            iteration=self.iteration,
            grad_norm=float(policy.norm(riesz)),
            step_norm=float(step_norm),
            risk=float(self.risk.value(costs)),
            objective=float((weights * costs).mean()),
            mean_cost=float(costs.mean()),
            collision_rate=float(rollout.collided.double().mean()),
            zeta_max=float(zeta.max()),
            zeta_at_upper=int((zeta >= upper * (1 - 1e-9)).sum()) if math.isfinite(upper) else 0,
            costs=costs,
            zeta=zeta,
        )
        self.iteration += 1
        return record

    def state_dict(self) -> dict:
        return {"zeta": self.zeta, "iteration": self.iteration, "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.zeta = state["zeta"].to(self.zeta).clone()
        self.iteration = int(state["iteration"])
        self.optimizer.load_state_dict(state["optimizer"])
