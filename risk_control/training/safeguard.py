"""The safeguard of a training run: the checks of each iteration and the best-iterate tracker.

Before a step uses them, the costs of the iterate and the gradient must be finite and its
training risk not far above the best (:class:`~risk_control.algorithms.schedule.Tracker` decides how far);
after the step, ζ, the policy and the reported scalars must be finite. The checks are pure
functions that raise :class:`Rejected`; :class:`Safeguard` owns them and the tracker (the best
iterate, the step scale, the recoveries, the stopping rule). A rejected iterate is undone by the
training loop (:mod:`risk_control.training.loop`), which goes back to the best iterate with
smaller steps; a run that cannot recover ends with :class:`TrainingDiverged`.
"""
from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from torch import Tensor

from ..algorithms.schedule import Tracker
from ..checks import non_finite
from ..policy import Policy
from ..risk import Communicator, RiskMeasure
from ..simulation import Rollout

__all__ = ["Rejected", "TrainingDiverged", "Safeguard", "check_costs", "check_gradient", "check_state",
           "shard_method_state", "stopping_status"]


class TrainingDiverged(RuntimeError):
    """A cost, gradient, ζ or policy entry became non-finite (a too-large step); the message is
    one line naming the iteration and the quantity."""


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


def check_costs(costs: Tensor, comm: Communicator, n_total: int, what: str = "path costs") -> None:
    """Every rank's path costs (or another per-path ``what``) are finite (one all-reduce: every
    rank rejects together)."""
    bad = comm.all_reduce_sum_(costs.new_tensor([non_finite(costs)], dtype=torch.float64))
    if int(bad[0]):
        raise Rejected(f"{int(bad[0])} of {n_total} {what} are not finite")


def check_gradient(policy: Policy) -> None:
    """The policy's ``.grad`` (already reduced across ranks) is finite."""
    for name, param in _named_parameters(policy):
        bad = non_finite(param.grad) if param.grad is not None else 0
        if bad:
            raise Rejected(f"the gradient of the {name} has {bad} of {param.numel()} entries not finite")


def check_state(zeta: Tensor, policy: Policy, scalars: dict[str, float], names: tuple[str, ...],
                constraint=None) -> None:
    """After a step: ζ_{n+1}, u_{n+1}, the reported scalars under ``names`` and (with a chance
    ``constraint``) ξ_{n+1} and μ_{n+1} are finite."""
    bad = non_finite(zeta)
    if bad:
        raise Rejected(f"ζ (the ascent weights) has {bad} of {zeta.numel()} entries not finite")
    if constraint is not None and (non_finite(constraint.xi) or not math.isfinite(constraint.mu)):
        raise Rejected(f"the constraint's ξ has {non_finite(constraint.xi)} of {constraint.xi.numel()} entries "
                       f"not finite, or its μ = {constraint.mu} is")
    for name, param in _named_parameters(policy):
        bad = non_finite(param)
        if bad:
            raise Rejected(f"the step made {bad} of {param.numel()} entries of the {name} not finite")
    for key, value in scalars.items():
        if key in names and not math.isfinite(value):
            raise Rejected(f"the reported {key} is {value}")


class Safeguard:
    """The checks of each iteration with the best-iterate tracker they feed (module docstring).

    ``comm`` and ``shard`` (this rank's paths) let a checkpoint hold the best iterate's ζ for all
    N paths, so that a run resumes with any number of processes.
    """

    def __init__(self, algorithm: DictConfig, comm: Communicator, shard: tuple[int, int]):
        a = algorithm
        self.tracker = Tracker(selection=str(a.selection), window=int(a.stopping.window), rtol=float(a.stopping.rtol),
                               tolerance=float(a.safeguard.tolerance), shrink=float(a.safeguard.shrink),
                               max_recoveries=int(a.safeguard.max_recoveries), regrow=int(a.safeguard.regrow))
        self.comm, self.shard = comm, shard

    def check_iterate(self, rollout: Rollout, policy: Policy, risk: RiskMeasure, n_total: int,
                      constraint_term: float | None = None) -> float:
        """The training risk ρ(J) of the iterate about to be stepped from, once its costs and
        gradient are finite and ρ is not far above the best; else :class:`Rejected`. With a chance
        constraint (``constraint_term`` c · max(0, CVaR_ε(G)) given) the tracker's best is the merit
        ρ + that term; the step test stays on ρ against it (the merit is >= ρ), so that a violation
        alone does not undo a step."""
        check_costs(rollout.costs, self.comm, n_total)
        check_gradient(policy)
        value = float(risk.value(rollout.costs))
        if not self.tracker.acceptable(value):
            best = " merit" if constraint_term is not None else ""
            raise Rejected(f"the training risk ρ(J) = {value:.4g} is more than {self.tracker.tolerance:g} "
                           f"(relative) above the best{best}, {self.tracker.best_risk:.4g}", finite=True)
        return value

    def start_figures(self, rollout: Rollout, risk: float, n_total: int) -> dict | None:
        """ρ, mean cost and collision rate of the run's first iterate (None once it is known:
        after the first iteration, or when resumed)."""
        if self.tracker.start:
            return None
        sums = self.comm.all_reduce_sum_(torch.stack([rollout.collided.double().sum(), rollout.costs.double().sum()]))
        return {"risk": risk, "mean_cost": float(sums[1]) / n_total, "collision_rate": float(sums[0]) / n_total}

    def divergence(self, what: str, iteration: int, eta: float, saved_iteration: int | None) -> TrainingDiverged:
        """The error for a non-finite ``what`` in ``iteration``, naming what is kept on disk."""
        kept = ("no checkpoint was written" if saved_iteration is None else
                f"checkpoints/last.pt (iteration {saved_iteration}) is kept as the last finite state")
        recovered = f" after {self.tracker.recoveries} recoveries" if self.tracker.recoveries else ""
        return TrainingDiverged(f"iteration {iteration}: {what}; the run diverged{recovered}, try a smaller "
                                f"algorithm.eta (now {eta}); {kept}")

    def state_dict(self) -> dict:
        """The tracker's state with the best iterate's ζ (and ξ) gathered (N,): resumable with any K."""
        state = self.tracker.state_dict()
        best = state["best_state"]
        if best is not None and self.comm.distributed:
            state["best_state"] = {**best, "method": shard_method_state(best["method"], self.comm.all_gather)}
        return state

    def load_state_dict(self, state: dict, like: Tensor) -> None:
        """A saved tracker state, its best iterate's ζ cut to this rank's shard, in ``like``'s dtype and device."""
        best = state.get("best_state")
        if best is not None:
            start, stop = self.shard
            move = {"dtype": like.dtype, "device": like.device}
            best = {"policy": {k: v.to(**move) for k, v in best["policy"].items()},
                    "method": shard_method_state(best["method"], lambda t: t[start:stop].to(**move))}
            state = {**state, "best_state": best}
        self.tracker.load_state_dict(state)


def shard_method_state(method: dict, per_path) -> dict:
    """A method state with ``per_path`` applied to its per-path vectors: ζ, and a constraint's ξ
    (gathered to all N paths, or cut to a rank's shard)."""
    out = {**method, "zeta": per_path(method["zeta"])}
    if method.get("constraint") is not None:
        out["constraint"] = {**method["constraint"], "xi": per_path(method["constraint"]["xi"])}
    return out


def stopping_status(tracker) -> str:
    """Where the stopping rule stands, for the progress bar: filling its window, or how much the
    training ρ moved over the window and (selection best) how much its best fell there, against
    the bound that stops the run (:meth:`~risk_control.algorithms.schedule.Tracker.converged`)."""
    window, seen = int(tracker.window), len(tracker.trace)
    if window <= 0:
        return "stop: budget only (window 0)"
    if seen <= window:
        return f"stop: window {seen}/{window} it"
    recent = tracker.trace[-window - 1:]
    if not all(math.isfinite(r) for r in recent):
        return "stop: ρ not finite in the window"
    low, high = min(recent), max(recent)
    change = (high - low) / max(abs(low), 1e-300)
    fall = ""
    if tracker.selection == "best":
        best = min(tracker.trace)
        fall = f", best −{100 * (min(tracker.trace[:-window]) - best) / max(abs(best), 1e-300):.3g}%"
    return f"stop: Δρ {100 * change:.3g}%{fall} over {window} it (stops < {100 * tracker.rtol:g}%)"
