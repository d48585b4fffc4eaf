"""What a training run returns: :class:`TrainResult`, with its one-paragraph summary and warnings."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from torch import Tensor

from ..algorithms.schedule import Verdict
from .state import TrainingState

__all__ = ["TrainResult", "train_result"]


# how the summary names each algorithm.method
METHOD_NAMES = {"gda": "GDA", "ru": "Rockafellar–Uryasev", "exact": "exact-max"}


@dataclass
class TrainResult:
    """What a run produced. ``final`` holds the final policy's figures on the training paths."""

    run_dir: Path
    checkpoint: Path | None          # final.pt, or last.pt when interrupted (None if nothing to save)
    iterations: int                  # GDA iterations done
    final: dict[str, float]          # risk, mean_cost, collision_rate of u_final on the N training paths
    history: dict[str, list[float]]  # GDAStep.scalars() per iteration
    reference: dict                  # miss_distance, min_clearance, ... of the reference solve
    interrupted: bool = False
    wall_time_s: float = 0.0
    stop_signal: int | None = None   # the SIGINT / SIGTERM that stopped the run, if one did
    labels: dict = field(default_factory=dict)  # system, risk, n_paths, dtype, device, rank, world_size
    convergence: Verdict | None = None  # whether the run converged, and by which criterion (None: interrupted)
    start: dict = field(default_factory=dict)   # risk, mean_cost, collision_rate of the first iterate
    best_iteration: int = -1         # the iterate the run returned (selection best), or the last
    recoveries: int = 0              # too-large steps caught and undone
    gradient_evaluations: int = 0    # iterations plus the rejected ones
    times: list = field(default_factory=list)   # wall seconds at the end of each iteration
    rejected_at: list = field(default_factory=list)  # the history length at each rejected step
    # the command that evaluates this run (default: risk-control evaluate checkpoint=<run>)
    evaluate_command: str = ""

    def warnings(self) -> list[str]:
        """One line each: a run that did not converge, whose policy misses its collision constraint on
        the training paths, or collides more than it started."""
        out = []
        if self.convergence is not None and not self.convergence.converged:
            out.append(f"warning: not converged: {self.convergence.criterion}; raise algorithm.iterations "
                       "or resume= the run")
        if self.final.get("constraint_cvar", 0.0) > 0:
            out.append(f"warning: the policy does not meet its collision constraint on the training paths "
                       f"(CVaR_ε(G) = {self.final['constraint_cvar']:.3g} > 0); raise algorithm.iterations or "
                       "constraint.penalty")
        before, after = self.start.get("collision_rate"), self.final.get("collision_rate")
        if before is not None and after is not None and after > before:
            out.append(f"warning: the trained policy collides on {100 * after:.3g} % of the training paths, "
                       f"more than the policy it started from ({100 * before:.3g} %)")
        return out

    def _constraint_text(self) -> str:
        probability = self.labels.get("constraint")
        return "" if probability is None else f" s.t. P(collision) <= {probability:g} (CVaR constraint)"

    def constraint_summary(self) -> str:
        """Where a chance constraint trained the policy: its CVaR_ε(G) on the training paths, met
        or not, P(G > 0) and the last multiplier μ, active (μ > 0) or not; '' without one."""
        f = self.final
        if "constraint_cvar" not in f:
            return ""
        met = "met" if f["constraint_cvar"] <= 0 else "NOT met"
        active = "active" if f["constraint_mu"] > 0 else "inactive"
        return (f" Constraint CVaR_ε(G) = {f['constraint_cvar']:.3g} on the training paths ({met}), P(G > 0) = "
                f"{100 * f['constraint_margin_rate']:.3g} %, multiplier μ = {f['constraint_mu']:.3g} ({active}).")

    def summary(self) -> str:
        """One paragraph: what ran, the final figures and where the outputs went."""
        if self.labels.get("rank", 0) != 0:
            state = "interrupted" if self.interrupted else "done"
            return f"rank {self.labels['rank']} of {self.labels['world_size']} {state}; rank 0 reports the run."
        if not self.final:
            return (f"Interrupted before the first iteration; outputs in {self.run_dir}, "
                    f"checkpoint {self.checkpoint or 'none'}.")
        f, r, lab, s0 = self.final, self.reference, self.labels, self.start
        head = "Interrupted" if self.interrupted else "Trained"
        first = (f" (the first iterate: ρ(J) = {s0['risk']:.4g}, collision rate {100 * s0['collision_rate']:.3g} %)"
                 if {"risk", "collision_rate"} <= s0.keys() else "")
        verdict = "" if self.convergence is None else (
            f" {'Converged' if self.convergence.converged else 'Not converged'}: {self.convergence.criterion}; "
            f"returned iterate {self.best_iteration}"
            + (f", after {self.recoveries} {'recovery' if self.recoveries == 1 else 'recoveries'} from "
               "too-large steps" if self.recoveries else "") + ".")
        return (f"{head} {lab.get('system')} under {lab.get('risk')}{self._constraint_text()} for {self.iterations} "
                f"{METHOD_NAMES.get(lab.get('method', 'gda'), lab.get('method'))} iterations "
                f"(N={lab.get('n_paths')} paths, {lab.get('dtype')}, {lab.get('device')}"
                f"{' x %d processes' % lab['world_size'] if lab.get('world_size', 1) > 1 else ''}) in "
                f"{self.wall_time_s:.1f} s. Final policy on the training paths: ρ(J) = {f['risk']:.4g}, "
                f"mean cost {f['mean_cost']:.4g}, collision rate {100 * f['collision_rate']:.3g} %{first}."
                f"{self.constraint_summary()}{verdict} "
                f"Reference: terminal miss {r['miss_distance']:.3g} m, min clearance {r['min_clearance']:.3f} r"
                f"{'' if r['collision_free'] else ' (COLLIDES)'}. Outputs in {self.run_dir}: TensorBoard logs "
                f"in tb/ (tensorboard --logdir {self.run_dir / 'tb'}), checkpoint "
                f"{self.checkpoint if self.checkpoint else 'none'}. Evaluate on fresh paths with: "
                f"{self.evaluate_command or f'risk-control evaluate checkpoint={self.run_dir}'}")


def train_result(state: TrainingState | None, run_dir: Path, checkpoint: Path | None, final: dict[str, float],
            interrupted: bool, reference: dict | None, wall_time_s: float, labels: dict,
            stop_signal: int | None) -> TrainResult:
    """The :class:`TrainResult` of a run (``state`` None: stopped before its state was built)."""
    tracker = state.safeguard.tracker if state is not None else None
    return TrainResult(run_dir=run_dir, checkpoint=checkpoint, iterations=state.iteration if state else 0,
                       final=final, history=state.history.scalars if state else {}, interrupted=interrupted,
                       reference={k: v for k, v in (reference or {}).items() if not isinstance(v, Tensor)},
                       wall_time_s=wall_time_s, labels=labels, stop_signal=stop_signal,
                       convergence=state.verdict if state is not None else None,
                       start=dict(tracker.start) if tracker else {},
                       best_iteration=state.returned_iteration if state else -1,
                       recoveries=tracker.recoveries if tracker else 0,
                       gradient_evaluations=(len(state.history) + tracker.recoveries) if state else 0,
                       times=list(state.history.times) if state else [],
                       rejected_at=list(tracker.rejected_at) if tracker else [])
