"""What makes a training run converge without hand-tuning: the step-size schedule, the
safeguard against a too-large step, the choice of the returned iterate, and the stopping rule.

Everything here reads only scalars the trainer already has at iteration n: the exact
training risk ρ(J(u_n)) of the current policy (:class:`~risk_control.algorithms.gda.GDAStep`'s
``risk``) and the iteration count. Nothing is random and every state is a few numbers and
one copy of the (small) policy and optimizer state, so a run resumes bitwise.

* :func:`lr_factor` -- the schedule, a pure function of (iteration, iterations): ``constant``,
  ``cosine`` (half a cosine from 1 to 0) or ``tail`` (constant, then linear to 0 over the
  last ``fraction``). The trainer sets every group's lr to ``base × factor × shrink`` before
  each step, so an lr changed on resume takes effect.
* :func:`problem_scales` / :func:`scale_steps` -- with ``algorithm.step_scale=problem`` the
  steps of v and Λ are relative to the control's and the state deviation's own scales, so that
  one η suits systems whose controls are newtons or radians per second alike.
* :class:`Tracker` -- keeps the best iterate (lowest training ρ; u_0 is a candidate, so the
  returned policy is never worse on its own training objective than the starting policy),
  rejects a step whose ρ grew by more than ``tolerance`` (relative) over the best, or whose
  costs are not finite, by restoring the best state and halving the steps (``shrink``; they
  grow back after ``regrow`` accepted iterations), and declares convergence when ρ has varied
  by less than ``rtol`` (relative) over the last ``window`` iterations and settled at the best.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import Tensor

SCHEDULES = ("constant", "cosine", "tail")
SELECTIONS = ("best", "last")


def lr_factor(name: str, iteration: int, iterations: int, fraction: float = 0.2) -> float:
    """The multiplier of every base step size at ``iteration`` (0-based) of ``iterations``."""
    if name == "constant" or iterations <= 0:
        return 1.0
    if name == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * min(iteration, iterations) / iterations))
    if name == "tail":
        keep = iterations - max(int(round(fraction * iterations)), 0)
        if iteration < keep:
            return 1.0
        return max(iterations - iteration, 0) / max(iterations - keep, 1)
    raise ValueError(f"schedule={name!r}; expected one of {', '.join(SCHEDULES)}")


@dataclass
class Verdict:
    """How a run ended: ``converged`` and the criterion that says so (one phrase)."""

    converged: bool
    criterion: str

    def to_dict(self) -> dict:
        return {"converged": self.converged, "criterion": self.criterion}


@dataclass
class Tracker:
    """Best iterate, step safeguard and stopping rule (module docstring).

    ``snapshot()`` must return a deep copy of the state to restore (policy, optimizer, ζ),
    ``restore(state)`` put it back. ``window`` 0 disables the stopping rule, ``tolerance``
    inf the safeguard.
    """

    selection: str = "best"
    window: int = 100
    rtol: float = 1e-3
    tolerance: float = 0.5
    shrink: float = 0.5
    max_recoveries: int = 10
    # accepted steps after which a shrunk step grows back × 1/shrink; 0: never
    regrow: int = 50
    best_risk: float = math.inf
    best_iteration: int = -1
    best_state: Any = None
    start: dict = field(default_factory=dict)    # ρ, mean cost and collision rate of the first iterate
    lr_scale: float = 1.0                        # the product of the shrinks so far
    recoveries: int = 0                          # gradient evaluations whose step was undone
    failures: int = 0                            # recoveries since the best iterate last improved
    rejected_at: list = field(default_factory=list)  # the iteration count at each of them
    trace: list = field(default_factory=list)   # the training ρ of each iterate stepped from
    streak: int = 0                              # iterates accepted since the last recovery or regrowth

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection={self.selection!r}; expected one of {', '.join(SELECTIONS)}")

    # ---------------------------------------------------------------- the step safeguard
    def acceptable(self, risk: float) -> bool:
        """Whether the iterate with training risk ``risk`` may be stepped from (finite, and not
        more than ``tolerance`` above the best so far)."""
        if not math.isfinite(risk):
            return False
        if not math.isfinite(self.best_risk):
            return True
        return risk - self.best_risk <= self.tolerance * abs(self.best_risk)

    def recover(self, restore: Callable[[Any], None]) -> None:
        """Go back to the best state and shrink the steps; raises RuntimeError when the run has
        recovered ``max_recoveries`` times in a row without a better iterate in between (or has
        no state to go back to). Recoveries with progress between them (a step that grew back,
        ``regrow``, and was too large again) do not add up to a divergence."""
        if self.best_state is None or self.failures >= self.max_recoveries:
            raise RuntimeError(f"{self.failures} recoveries in a row from too-large steps did not help")
        restore(copy.deepcopy(self.best_state))
        self.rejected_at.append(len(self.trace))
        self.recoveries += 1
        self.failures += 1
        self.lr_scale *= self.shrink
        self.streak = 0

    # ---------------------------------------------------------------- bookkeeping
    def observe(self, iteration: int, risk: float, snapshot: Callable[[], Any], record: dict | None = None) -> None:
        """Iteration ``iteration`` is about to step from an iterate of training risk ``risk``."""
        if not self.start and record is not None:
            self.start = dict(record)
        if risk < self.best_risk:
            self.best_risk, self.best_iteration, self.best_state = risk, iteration, snapshot()
            self.failures = 0
        self.trace.append(risk)
        self.streak += 1
        if self.regrow > 0 and self.lr_scale < 1.0 and self.streak >= self.regrow:
            self.lr_scale, self.streak = min(1.0, self.lr_scale / self.shrink), 0

    def converged(self) -> bool:
        """The stopping rule, either of:

        - settled: over the last ``window`` iterations the training ρ varied by less than
          rtol·|ρ| (max − min), and it settled at the best ρ seen (its minimum there is within
          rtol of the best), so a transient plateau above the best is not taken for convergence;
        - circling its best (``selection`` best, which returns the best iterate): the best ρ fell
          by less than rtol·|ρ| over the last ``window`` iterations and the run came back to it
          there (the window's minimum is within rtol of it), however the iterates between moved:
          steps that grow back and are undone keep a run from settling, not from ending."""
        return self._settled() or self._no_progress()

    def _settled(self) -> bool:
        w = self.window
        if w <= 0 or len(self.trace) <= w:
            return False
        recent = self.trace[-w - 1:]
        low, high = min(recent), max(recent)
        if not (math.isfinite(low) and math.isfinite(high)):
            return False
        scale = max(abs(low), 1e-300)
        return high - low <= self.rtol * scale and low - self.best_risk <= self.rtol * scale

    def _no_progress(self) -> bool:
        w = self.window
        if self.selection != "best" or w <= 0 or len(self.trace) <= w or not math.isfinite(self.best_risk):
            return False
        before, low = min(self.trace[:-w]), min(self.trace[-w:])
        scale = self.rtol * max(abs(self.best_risk), 1e-300)
        return math.isfinite(before) and before - self.best_risk <= scale and low - self.best_risk <= scale

    def verdict(self, stopped_early: bool, stalled: str | None = None) -> Verdict:
        w = self.window
        if stalled:
            return Verdict(False, f"the safeguard gave up: {stalled}")
        if stopped_early and self._settled():
            return Verdict(True, f"the training ρ varied by less than {self.rtol:g} (relative) over the last "
                                 f"{w} iterations, at its best")
        if stopped_early:
            return Verdict(True, f"the best training ρ fell by less than {self.rtol:g} (relative) over the last "
                                 f"{w} iterations, which came back to it")
        if w <= 0:
            return Verdict(False, "no stopping rule (algorithm.stopping.window=0)")
        if len(self.trace) <= w:
            return Verdict(False, f"the iteration budget ended before the stopping rule could apply "
                                  f"({len(self.trace)} iterations, window {w})")
        recent = self.trace[-w - 1:]
        change = (max(recent) - min(recent)) / max(abs(min(recent)), 1e-300)
        return Verdict(False, f"the iteration budget ended with the training ρ still moving "
                              f"({100 * change:.2g} % over the last {w} iterations, rule: < {100 * self.rtol:g} %)")

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {"best_risk": self.best_risk, "best_iteration": self.best_iteration, "best_state": self.best_state,
                "start": dict(self.start), "lr_scale": self.lr_scale, "recoveries": self.recoveries,
                "rejected_at": list(self.rejected_at), "trace": list(self.trace), "streak": self.streak,
                "failures": self.failures}

    def load_state_dict(self, state: dict) -> None:
        for key in ("best_risk", "best_iteration", "best_state", "lr_scale", "recoveries"):
            setattr(self, key, state[key])
        self.start, self.trace = dict(state["start"]), list(state["trace"])
        self.rejected_at = list(state.get("rejected_at", []))
        self.streak = int(state.get("streak", 0))
        self.failures = int(state.get("failures", self.recoveries))


# ------------------------------------------------------------------ problem-scaled steps
STEP_SCALES = ("absolute", "problem", "control")


def problem_scales(feedforward: Tensor, deviations: Tensor, per_state: bool = True) -> tuple[Tensor, Tensor]:
    """Per-entry step multipliers of (v, Λ) from the problem's own scales.

    ``feedforward`` v_ref (S, m) gives each control's scale u_i = rms_k v_ref[k, i] (floored at
    1e-3 of the largest, and 1 when v_ref is zero); ``deviations`` (S+1, N, n), the open loop's
    x − x_ref on some training paths, gives each state's scale d_j = rms over time and paths.
    v[:, i] steps by η·u_i and Λ[i, j] by η·u_i / (n·d_j): a step of η moves the control by about
    η of its own size through v, and by at most about η through the feedback's n terms together
    (Adam moves every entry by about its step, so the n terms of Λ δ can add up), whatever the
    units of u and x.
    """
    u = feedforward.detach().double().square().mean(0).sqrt()
    top = float(u.max()) if u.numel() else 0.0
    u = torch.ones_like(u) if top == 0.0 else u.clamp_min(1e-3 * top)
    d = deviations.detach().double().square().mean((0, 1)).sqrt()
    if not per_state:  # one deviation scale for every state: rms over all of them
        d = d.square().mean().sqrt().expand_as(d)
    d_top = float(d.max()) if d.numel() else 0.0
    d = torch.ones_like(d) if d_top == 0.0 else d.clamp_min(1e-3 * d_top)
    like = feedforward
    return (u.expand(feedforward.shape[0], -1).to(like).clone(), (u[:, None] / (d.numel() * d[None, :])).to(like))


def scale_steps(optimizer: torch.optim.Optimizer, params: list[Tensor], scales: list[Tensor]) -> None:
    """Make every step of ``optimizer`` move ``params[i]`` by its update times ``scales[i]`` (entry
    by entry): for Adam, whose update does not depend on the gradient's scale, this is exactly a
    per-entry learning rate; for SGD a diagonal preconditioner."""
    before: list[Tensor] = []

    def pre(opt, args, kwargs):
        before[:] = [p.detach().clone() for p in params]

    def post(opt, args, kwargs):
        with torch.no_grad():
            for p, b, s in zip(params, before, scales):
                p.copy_(b + (p - b) * s)

    optimizer.register_step_pre_hook(pre)
    optimizer.register_step_post_hook(post)
