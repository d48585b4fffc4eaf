"""The chance constraint's players in the descent–ascent: CVaR_ε(G) ≤ 0 (docs/method.md §7).

The constrained problem min_u ρ(J(u)) s.t. CVaR_ε(G(u)) ≤ 0 is solved at a saddle point of
E[ζ J] + μ E[ξ G] over ζ ∈ ∂ρ(0), ξ ∈ ∂CVaR_ε(0) and μ ≥ 0. At iterate n, with C_n = E[ξ_n G_n]:

    μ̂_n     = max(0, μ_n + c C_n)                       (the multiplier the descent sees)
    u_{n+1} = u_n − η (E[ζ_n ∇J_n] + μ̂_n E[ξ_n ∇G_n])     (one descent step on both)
    μ_{n+1} = max(0, μ_n + κ c C_n)                      (μ's own ascent step, κ = ``integral``)

μ̂ is the augmented Lagrangian's multiplier, (max(0, μ + cC)² − μ²)/(2c) differentiated in u;
κ = 1 is the method of multipliers (μ_{n+1} = μ̂_n). With one descent step per multiplier step
its μ swung between 0 and twice its mean, and the iterates with it; κ = 0.1 (a proportional
term c C_n on top of a slower integral, as in a PI controller) settles: measured in
docs/method.md §7. c = ``penalty`` · |ρ(J(u_0))|, fixed at the first iterate: G is in units of
the margin and the objective in its own, so the penalty is relative to the objective's size.

ξ_n is by default the exact maximiser, the tail weights of G_n (``beta`` None: the limit of the
projected ascent's step β → ∞), so that C_n = CVaR_ε(G_n) and the descent sees the constraint's
own gradient. With a finite ``beta`` it is the projected ascent ζ has under beta_scale spread,
ξ_{n+1} = P_{∂CVaR_ε(0)}(ξ_n + β G_n / sd(G_n)), which lags the tail: for ε ≪ 1 its C_n stays
below CVaR_ε(G_n) for hundreds of iterations, and μ at 0 with it.

The safeguard and the stopping rule read the merit ρ(J) + c · max(0, CVaR_ε(G)) (exact, not
through ξ): a fixed function of u, equal to ρ where the constraint holds.

Sharded (``communicator`` with world_size K > 1), ξ is this rank's shard and every mean,
spread and projection is global, as for ζ.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..risk import CVaR, Communicator, DistributedRisk
from .gda import mean_and_spread

__all__ = ["ChanceConstraint"]


class ChanceConstraint:
    """ξ (per path), μ ≥ 0 and the penalty scale c of CVaR_ε(G) ≤ 0 (module docstring)."""

    def __init__(self, probability: float, n_paths: int, *, beta: float | None, penalty: float, like: Tensor,
                 communicator: Communicator | None = None, integral: float = 0.1):
        if not (isinstance(probability, (int, float)) and 0.0 < probability < 1.0):
            raise ValueError(f"constraint.probability={probability!r} must lie in (0, 1)")
        if not (isinstance(penalty, (int, float)) and math.isfinite(penalty) and penalty > 0):
            raise ValueError(f"constraint.penalty={penalty!r} must be a finite number > 0")
        if beta is not None and not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0):
            raise ValueError(f"constraint.beta={beta!r} must be a finite number >= 0, or null (the exact maximiser)")
        if not (isinstance(integral, (int, float)) and 0.0 < integral <= 1.0):
            raise ValueError(f"constraint.integral={integral!r} must lie in (0, 1]")
        self.probability, self.penalty, self.integral = float(probability), float(penalty), float(integral)
        self.beta = None if beta is None else float(beta)
        self.communicator = communicator if communicator is not None and communicator.distributed else None
        measure = CVaR(self.probability)
        self.measure = measure if self.communicator is None else DistributedRisk(measure, self.communicator)
        self.xi = torch.ones(n_paths, dtype=like.dtype, device=like.device)
        self.mu = 0.0
        self.scale: float | None = None     # c, set at the first iterate
        self.pending: dict[str, float] = {}  # this iterate's μ̂, C and merit term, until the step

    # ---------------------------------------------------------------- the iterate
    def figures(self, margins: Tensor) -> dict[str, float]:
        """Of margins G (this rank's, (n_r,)), over all paths: CVaR_ε(G), P(G > 0) and E[ξ G]."""
        local = torch.stack([(margins > 0).to(margins.dtype).sum().double(), (self.xi * margins).sum().double(),
                             margins.new_tensor(float(margins.numel()), dtype=torch.float64)])
        if self.communicator is not None:
            self.communicator.all_reduce_sum_(local)
        positive, weighted, count = local.tolist()
        return {"cvar": float(self.measure.value(margins)), "margin_rate": positive / count,
                "estimate": weighted / count}

    def merit(self, cvar: float) -> float:
        """The merit's constraint term c · max(0, CVaR_ε(G))."""
        return self.scale * max(0.0, cvar)

    def assess(self, margins: Tensor, risk: float | None = None) -> float:
        """Read iterate n's margins G_n; returns the merit's constraint term. ``risk`` is ρ(J_n),
        which fixes c at the first iterate (needed only while c is unset: :attr:`scale` None)."""
        if self.scale is None:
            if risk is None:
                raise ValueError("the first iterate's assess needs its risk ρ(J_0), which fixes the penalty scale c")
            self.scale = self.penalty * max(abs(risk), 1e-12)
        if self.beta is None:  # the exact inner maximisation: ξ_n = the tail weights of G_n
            self.xi = self.measure.argmax(margins)
        figures = self.figures(margins)
        self.pending = {**figures, "mu": max(0.0, self.mu + self.scale * figures["estimate"]),
                        "integrated": max(0.0, self.mu + self.integral * self.scale * figures["estimate"])}
        return self.merit(figures["cvar"])

    def descent_weights(self) -> Tensor:
        """μ̂_n ξ_n (n_r,): the weights of ∇G_i in the descent direction."""
        return self.pending["mu"] * self.xi

    def ascend(self, margins: Tensor) -> None:
        """ξ_{n+1} and μ_{n+1} from iterate n (after :meth:`assess`)."""
        if self.beta is not None:
            self.xi = self.measure.project(self.xi + (self.beta / self._spread(margins)) * margins)
        self.mu = self.pending["integrated"]

    def scalars(self) -> dict[str, float]:
        """What TensorBoard shows of iterate n: μ̂_n, CVaR_ε(G_n), P(G_n > 0), E[ξ_n G_n]."""
        p = self.pending
        return {"constraint_mu": p["mu"], "constraint_cvar": p["cvar"], "constraint_margin_rate": p["margin_rate"],
                "constraint_estimate": p["estimate"]}

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {"xi": self.xi.detach().clone(), "mu": self.mu, "scale": self.scale}

    def load_state_dict(self, state: dict) -> None:
        self.xi = state["xi"].to(self.xi).clone()
        self.mu = float(state["mu"])
        self.scale = None if state["scale"] is None else float(state["scale"])

    def _spread(self, margins: Tensor) -> float:
        spread = mean_and_spread(margins, self.communicator)[1]
        return spread if spread > 1e-12 else 1.0
