"""The training loop: config → parts → GDA iterations → TensorBoard logs and checkpoints.

:func:`train` is a plain function of a composed config (conf/train.yaml);
``scripts/train.py`` only wraps it with ``@hydra.main``. It is the only place
that writes files during training, all under ``cfg.output_dir``::

    <run>/tb/                     TensorBoard: train/* scalars every iteration,
                                  cost and ζ histograms, figures, config, hparams
    <run>/checkpoints/last.pt     every logging.checkpoint_every iterations, and on a stop
    <run>/checkpoints/final.pt    at the end (format: risk_control.checkpoint)

Reliability (tests/test_reliability.py): ``resume=`` restores policy, optimizer state, ζ,
iteration and history, and nothing else is random, so a stopped-and-resumed run equals a
straight one bitwise; TensorBoard steps >= the checkpoint's are purged on resume. Events are
flushed before each crash-safe checkpoint, so after a SIGKILL the newest one loads and the
run resumes from it. SIGINT / SIGTERM during the iterations finish the current one, write
``last.pt`` and return with ``stop_signal`` (before them, or a second signal: at once).
A non-finite cost or gradient (checked before the step changes anything) or ζ, policy or
reported scalar (after it) raises :class:`TrainingDiverged` naming the iteration and the
quantity; nothing more is saved, so ``last.pt`` stays the last finite state.

Data flow: the reference (v_ref, x_ref) is solved once in float64 on the CPU;
the policy starts at (v_ref, Λ = 0); the N training scenarios (S, N, d) are
drawn once in the run's dtype and device, keyed by (seed, path); each iteration
is one ``GDA.step`` whose oracle is :func:`weighted_gradient` on those scenarios.

Under ``torchrun --nproc_per_node=K`` each rank draws and simulates only its
contiguous shard of the N paths (:mod:`risk_control.distributed`); GDA all-reduces
the gradient and makes ζ's projection and every statistic global. Rank 0 alone
writes TensorBoard and checkpoints; a checkpoint holds the gathered ζ (N,), so a
run resumes with any K. A collective that waits ``distributed.timeout_s`` (default
30 s; ``+distributed.timeout_s=...``) raises, so a stuck rank ends the job. A SIGINT /
SIGTERM under torchrun is agreed on by all ranks (one all-reduce of a flag per
iteration), so they stop after the same iteration and save ``last.pt`` together; a
KeyboardInterrupt raised elsewhere stops ranks at different points, so nothing is
gathered and the last periodic ``last.pt`` stands.
"""
from __future__ import annotations

import copy
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams
from tqdm.auto import tqdm

from .checkpoint import (capture_rng_state, load_checkpoint, non_finite_entries, remove_stale_temporaries,
                         restore_rng_state, save_checkpoint)
from .adjoint import fast_rollout
from .cli import GracefulStop
from .config import ConfigError, Parts, build_parts, check_resume_config, validate
from .distributed import DEFAULT_TIMEOUT_S, Communicator, DistributedRisk
from .gda import GDAStep
from .gradients import weighted_gradient
from .methods import Method
from .policy import Policy
from .reference import solve_reference
from .risk import CVaR
from .schedule import Tracker, Verdict, lr_factor, problem_scales, scale_steps
from .sde import NoiseSource, simulate

SCALARS = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
           "zeta_max", "zeta_at_upper")
CVAR_05 = CVaR(0.05)  # reported beside the training risk, whatever the risk measure


class TrainingDiverged(RuntimeError):
    """A cost, gradient, ζ or policy entry became non-finite (a too-large step); the message is
    one line naming the iteration and the quantity."""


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

    def warnings(self) -> list[str]:
        """One line each: a run that did not converge, or whose policy collides more than it started."""
        out = []
        if self.convergence is not None and not self.convergence.converged:
            out.append(f"warning: not converged: {self.convergence.criterion}; raise algorithm.iterations "
                       "or resume= the run")
        before, after = self.start.get("collision_rate"), self.final.get("collision_rate")
        if before is not None and after is not None and after > before:
            out.append(f"warning: the trained policy collides on {100 * after:.3g} % of the training paths, "
                       f"more than the policy it started from ({100 * before:.3g} %)")
        return out

    def summary(self) -> str:
        """One paragraph: what ran, the final figures and where the outputs went."""
        if self.labels.get("rank", 0) != 0:
            state = "interrupted" if self.interrupted else "done"
            return f"rank {self.labels['rank']} of {self.labels['world_size']} {state}; rank 0 reports the run."
        if not self.final:
            return (f"Interrupted before the first iteration; outputs in {self.run_dir}, "
                    f"checkpoint {self.checkpoint or 'none'}.")
        f, r, lab = self.final, self.reference, self.labels
        head = "Interrupted" if self.interrupted else "Trained"
        verdict = "" if self.convergence is None else (
            f" {'Converged' if self.convergence.converged else 'Not converged'}: {self.convergence.criterion}; "
            f"returned iterate {self.best_iteration}"
            + (f", after {self.recoveries} recoveries from too-large steps" if self.recoveries else "") + ".")
        return (f"{head} {lab.get('system')} under {lab.get('risk')} for {self.iterations} GDA iterations "
                f"(N={lab.get('n_paths')} paths, {lab.get('dtype')}, {lab.get('device')}"
                f"{' x %d processes' % lab['world_size'] if lab.get('world_size', 1) > 1 else ''}) in "
                f"{self.wall_time_s:.1f} s. Final policy on the training paths: ρ(J) = {f['risk']:.4g}, "
                f"mean cost {f['mean_cost']:.4g}, collision rate {100 * f['collision_rate']:.3g} %.{verdict} "
                f"Reference: terminal miss {r['miss_distance']:.3g} m, min clearance {r['min_clearance']:.3f} r"
                f"{'' if r['collision_free'] else ' (COLLIDES)'}. Outputs in {self.run_dir}: TensorBoard logs "
                f"in tb/ (tensorboard --logdir {self.run_dir / 'tb'}), checkpoint "
                f"{self.checkpoint if self.checkpoint else 'none'}. Evaluate on fresh paths with: "
                f"python scripts/evaluate.py checkpoint={self.run_dir}")


def reference_record(ref) -> dict:
    """The reference solve as a checkpoint stores it: v_ref, x_ref (float64, CPU) and its figures."""
    return {"feedforward": ref.feedforward.detach().cpu().double(), "states": ref.states.detach().cpu().double(),
            "cost": float(ref.cost), "miss_distance": float(ref.miss_distance),
            "min_clearance": float(ref.min_clearance), "min_wall_gap": float(ref.min_wall_gap),
            "collision_free": bool(ref.collision_free)}


def _hparam_dict(cfg: DictConfig, parts: Parts) -> dict:
    """The swept-over settings as flat primitives: the HParams tab's columns."""
    flat = {"system": parts.system.name, "risk": repr(parts.risk), "optimizer": cfg.optimizer._target_}
    for group in ("risk", "algorithm", "scenarios"):
        for key, value in OmegaConf.to_container(cfg[group], resolve=True).items():
            if not key.startswith("_"):
                flat[f"{group}.{key}"] = value if isinstance(value, (int, float, str, bool)) else str(value)
    flat["system.steps"] = int(cfg.system.steps)
    return flat


class _Rejected(Exception):
    """The iterate about to be stepped from is unusable (non-finite, or far worse than the best):
    the loop recovers (:class:`~risk_control.schedule.Tracker`) or, without recoveries left, diverges."""


class _Run:
    """The live state of one training run and the writes it makes."""

    def __init__(self, cfg: DictConfig, parts: Parts, run_dir: Path, writer: SummaryWriter | None,
                 reference: dict, resume: dict | None, comm: Communicator, warm: dict | None = None):
        """``writer`` is None on every rank but 0: those ranks compute and never write. ``warm``: a
        checkpoint record to start from (policy, ζ, optimizer state) at iteration 0."""
        self.cfg, self.parts, self.run_dir, self.writer, self.reference = cfg, parts, run_dir, writer, reference
        self.comm = comm
        self.config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
        a = cfg.algorithm
        system, dtype, device = parts.train_system, parts.dtype, parts.device
        start, stop = comm.shard(int(cfg.scenarios.n_paths))  # this rank's paths; all N in one process
        self.policy = Policy(reference["feedforward"].to(dtype=dtype, device=device),
                             reference["states"].to(dtype=dtype, device=device), system.horizon)
        origin = resume if resume is not None else warm
        if origin is not None:  # a resume goes on from the last iterate; a warm start from the returned policy
            state = origin.get("last_policy", origin["policy"]) if resume is not None else origin["policy"]
            self.policy.load_state_dict({k: v.to(dtype=dtype, device=device) for k, v in state.items()})
        self.noise = NoiseSource.for_system(system, int(cfg.scenarios.seed)).increments(
            start, stop, dtype=dtype, device=device)
        groups = self.policy.parameter_groups(a.get("eta_feedforward"), a.get("eta_gain"))
        self.method = Method(str(a.method), self.policy, parts.optimizer, groups, parts.risk, stop - start,
                             beta=float(a.beta), gamma=float(a.gamma), beta_scale=str(a.beta_scale),
                             communicator=comm, cost_oracle=self.cost_oracle, threshold_lr=float(a.ru_threshold_lr))
        if str(a.step_scale) == "problem":  # steps relative to the control's and the deviations' scales
            self.step_scales = self._problem_scales(reference, min(int(cfg.scenarios.n_paths), 256))
            scale_steps(self.method.optimizer, [self.policy.feedforward, self.policy.gain], list(self.step_scales))
        # the configured steps, before any loaded optimizer state replaces the groups' lr
        self.base_lrs = [float(g["lr"]) for g in self.method.optimizer.param_groups[:self.method.step_groups]]
        self.tracker = Tracker(selection=str(a.selection), window=int(a.stopping.window), rtol=float(a.stopping.rtol),
                               tolerance=float(a.safeguard.tolerance), shrink=float(a.safeguard.shrink),
                               max_recoveries=int(a.safeguard.max_recoveries))
        self.history: dict[str, list[float]] = {k: [] for k in SCALARS}
        self.times: list[float] = []     # wall seconds since the start of the iterations, per iteration
        self.metrics: dict[str, float] = {}
        # last.pt's iteration (None: none written by this run or the one it resumes), for messages
        self.saved_iteration: int | None = resume["iteration"] if resume is not None else None
        self.mid_step = False  # True while a step changes the policy, its optimizer and ζ
        self.stopped_early = False
        self.verdict: Verdict | None = None
        self.shard = (start, stop)
        self.last_policy: dict | None = None  # the last iterate, when the policy is a selected earlier one
        self.returned_iteration = -1
        if resume is not None:
            self.method.load_state_dict({**resume, "zeta": resume["zeta"][start:stop]})
            self.history = {k: list(resume.get("history", {}).get(k, [])) for k in SCALARS}
            self.times = list(resume.get("times", []))
            if "trainer" in resume:
                self.tracker.load_state_dict(self._local(resume["trainer"]))
            if "rng" in resume:
                restore_rng_state(resume["rng"])
        elif warm is not None:
            self.method.load_state_dict({**warm, "zeta": warm["zeta"][start:stop]}, iteration=0)
        with torch.no_grad():  # every rank starts from rank 0's u_0, whatever rounding its own solve had
            for tensor in (self.policy.feedforward, self.policy.gain, self.policy.reference):
                comm.broadcast_(tensor)

    @property
    def iteration(self) -> int:
        return self.method.iteration

    def _problem_scales(self, reference: dict, n: int) -> tuple[Tensor, Tensor]:
        """:func:`~risk_control.schedule.problem_scales` of the open loop (v_ref, Λ = 0) on training
        paths 0..n-1: the same on every rank and on resume, whatever the policy is now."""
        system, dtype, device = self.parts.train_system, self.parts.dtype, self.parts.device
        v_ref = reference["feedforward"].to(dtype=dtype, device=device)
        x_ref = reference["states"].to(dtype=dtype, device=device)
        noise = NoiseSource.for_system(system, int(self.cfg.scenarios.seed)).increments(0, n, dtype=dtype,
                                                                                          device=device)
        with torch.no_grad():
            states = simulate(system, Policy(v_ref, x_ref, system.horizon), noise, scheme=self.cfg.scenarios.scheme,
                              keep_states=True).states
        deviations = torch.nan_to_num(states - x_ref[:, None, :], nan=0.0, posinf=0.0, neginf=0.0)
        return problem_scales(v_ref, deviations)

    def tracker_state(self) -> dict:
        """The tracker's state with the best iterate's ζ gathered (N,): resumable with any K."""
        state = self.tracker.state_dict()
        best = state["best_state"]
        if best is not None and self.comm.distributed:
            best = {**best, "method": {**best["method"], "zeta": self.comm.all_gather(best["method"]["zeta"])}}
            state["best_state"] = best
        return state

    def _local(self, state: dict) -> dict:
        """A saved tracker state with the best iterate's ζ cut to this rank's shard."""
        best = state.get("best_state")
        if best is None:
            return state
        start, stop = self.shard
        device, dtype = self.policy.feedforward.device, self.policy.feedforward.dtype
        best = {"policy": {k: v.to(dtype=dtype, device=device) for k, v in best["policy"].items()},
                "method": {**best["method"], "zeta": best["method"]["zeta"][start:stop].to(dtype=dtype, device=device)}}
        return {**state, "best_state": best}

    def diverged(self, what: str, iteration: int | None = None) -> TrainingDiverged:
        """The error for a non-finite ``what`` in ``iteration`` (default: the one about to run)."""
        iteration = self.iteration if iteration is None else iteration
        kept = ("no checkpoint was written" if self.saved_iteration is None else
                f"checkpoints/last.pt (iteration {self.saved_iteration}) is kept as the last finite state")
        recovered = (f" after {self.tracker.recoveries} recoveries" if self.tracker.recoveries else "")
        return TrainingDiverged(f"iteration {iteration}: {what}; the run diverged{recovered}, try a smaller "
                                f"algorithm.eta (now {self.cfg.algorithm.eta}); {kept}")

    # -------------------------------------------------------------- step sizes, safeguard
    def set_step_sizes(self) -> None:
        """Every scheduled group's lr = its configured step × the schedule's factor × the safeguard's shrink."""
        s = self.cfg.algorithm.schedule
        factor = lr_factor(str(s.name), self.iteration, int(self.cfg.algorithm.iterations), float(s.fraction))
        for group, base in zip(self.method.optimizer.param_groups, self.base_lrs):
            group["lr"] = base * factor * self.tracker.lr_scale

    def snapshot(self) -> dict:
        """A copy of everything a step changes: policy, optimizer state, ζ (this rank's)."""
        return {"policy": {k: v.detach().clone() for k, v in self.policy.state_dict().items()},
                "method": copy.deepcopy(self.method.state_dict())}

    def restore(self, state: dict, iteration: int | None = None) -> None:
        """Put a :meth:`snapshot` back; ``iteration`` (default: the saved one) is the count to go on from."""
        with torch.no_grad():
            for key, value in state["policy"].items():
                getattr(self.policy, key).copy_(value)
        self.method.load_state_dict(state["method"], iteration=iteration)
        self.mid_step = False

    def recover(self, reason: str, iteration: int) -> None:
        """Back to the best iterate with smaller steps, going on at ``iteration`` (the iterations
        already logged stay: the count is of steps taken); TrainingDiverged when no recovery is left."""
        try:
            self.tracker.recover(lambda state: self.restore(state, iteration))
        except RuntimeError:
            raise self.diverged(reason, iteration) from None
        if self.writer is not None:
            self.writer.add_scalar("train/recoveries", self.tracker.recoveries, self.iteration)
        tqdm.write(f"iteration {self.iteration}: {reason}; back to iteration {self.tracker.best_iteration} with "
                   f"the steps × {self.tracker.lr_scale:g} (recovery {self.tracker.recoveries} of "
                   f"{self.tracker.max_recoveries})", file=sys.stderr)

    # -------------------------------------------------------------- oracles
    def cost_oracle(self):
        """The costs of the current policy on this rank's training paths, without a gradient."""
        with torch.no_grad():
            return fast_rollout(self.parts.train_system, self.policy, self.noise, self.cfg.scenarios.scheme)

    def oracle(self, weights: Tensor):
        """weighted_gradient, with its costs and gradient checked before the step uses them: a
        non-finite value, or a training risk far above the best, is rejected (:class:`_Rejected`)."""
        a, s = self.cfg.algorithm, self.cfg.scenarios
        rollout = weighted_gradient(self.parts.train_system, self.policy, self.noise, weights, scheme=s.scheme,
                                    chunk_size=a.chunk_size, engine=a.engine)
        finite = torch.isfinite(rollout.costs)
        bad = self.comm.all_reduce_sum_(torch.stack([(~finite).sum().double()]))
        if int(bad[0]):
            raise _Rejected(f"{int(bad[0])} of {self.method.n_total} path costs are not finite")
        for name, param in (("feedforward v", self.policy.feedforward), ("gain Λ", self.policy.gain)):
            bad = int((~torch.isfinite(param.grad)).sum()) if param.grad is not None else 0
            if bad:
                raise _Rejected(f"the gradient of the {name} has {bad} of {param.numel()} entries not finite")
        risk = float(self.method.risk.value(rollout.costs))
        if not self.tracker.acceptable(risk):
            raise _Rejected(f"the training risk ρ(J) = {risk:.4g} is more than {self.tracker.tolerance:g} "
                            f"(relative) above the best, {self.tracker.best_risk:.4g}")
        start = None
        if not self.tracker.start:  # the first iterate: the open-loop reference, unless resumed or warm
            hits = self.comm.all_reduce_sum_(torch.stack([rollout.collided.double().sum(),
                                                          rollout.costs.double().sum()]))
            start = {"risk": risk, "mean_cost": float(hits[1]) / self.method.n_total,
                     "collision_rate": float(hits[0]) / self.method.n_total}
        self.tracker.observe(self.iteration, risk, self.snapshot, start)
        self.mid_step = True
        return rollout

    def check_step(self, step: GDAStep) -> None:
        """After a step: ζ_{n+1}, u_{n+1} and the reported scalars must be finite."""
        zeta = self.method.zeta
        bad = int((~torch.isfinite(zeta)).sum())
        if bad:
            raise _Rejected(f"ζ (the ascent weights) has {bad} of {zeta.numel()} entries not finite")
        for name, param in (("feedforward v", self.policy.feedforward), ("gain Λ", self.policy.gain)):
            bad = int((~torch.isfinite(param)).sum())
            if bad:
                raise _Rejected(f"the step made {bad} of {param.numel()} entries of the {name} not finite")
        for key, value in step.scalars().items():
            if key in SCALARS and not math.isfinite(value):
                raise _Rejected(f"the reported {key} is {value}")
        self.mid_step = False

    def log_step(self, step: GDAStep, elapsed_s: float) -> None:
        scalars = step.scalars()  # built first: the history grows whole
        for key in SCALARS:
            self.history[key].append(scalars[key])
        self.times.append(elapsed_s)
        if self.writer is not None:
            for key, value in scalars.items():
                self.writer.add_scalar(f"train/{key}", value, step.iteration)
            self.writer.add_scalar("train/best_risk", self.tracker.best_risk, step.iteration)
            self.writer.add_scalar("train/lr", self.method.optimizer.param_groups[0]["lr"], step.iteration)
        if step.iteration % int(self.cfg.logging.interval) == 0:
            costs, zeta = self.comm.all_gather(step.costs), self.comm.all_gather(step.zeta)  # every rank's shard
            if self.writer is not None:
                self.writer.add_histogram("train/costs", costs.cpu(), step.iteration)
                self.writer.add_histogram("train/zeta", zeta.cpu(), step.iteration)

    def log_figures(self, costs: Tensor, global_step: int) -> None:
        """Figures of the policy now; ``costs`` is this rank's shard (every rank calls this)."""
        costs = self.comm.all_gather(costs)
        if self.writer is None:
            return
        from . import plots  # matplotlib only once a figure is due

        # rank 0's shard starts at path 0, so these are paths 0..n-1 whatever the number of ranks
        n = min(int(self.cfg.logging.n_trajectories), self.noise.shape[1])
        system64 = self.parts.system
        title = f"{system64.name}, {self.parts.risk!r}, iteration {global_step}"
        if n > 0:
            with torch.no_grad():
                states = simulate(self.parts.train_system, self.policy, self.noise[:, :n],
                                  scheme=self.cfg.scenarios.scheme, keep_states=True).states
            self.writer.add_figure("figures/trajectories", plots.trajectories_figure(
                system64, states.cpu().double(), reference=self.reference["states"], title=title), global_step)
        positive = costs[costs > 0].cpu()
        if positive.numel() > 1:
            self.writer.add_figure("figures/cost_density", plots.cost_density_figure(
                {"training paths": positive}, title=title), global_step)

    def evaluate_training_paths(self) -> dict[str, float]:
        """ρ, mean cost and collision rate of the current policy on the N training paths
        (``final_costs``: this rank's shard)."""
        chunk = self.cfg.algorithm.chunk_size or self.noise.shape[1]
        costs, hits = [], []
        with torch.no_grad():
            for lo in range(0, self.noise.shape[1], chunk):
                roll = simulate(self.parts.train_system, self.policy, self.noise[:, lo:lo + chunk],
                                scheme=self.cfg.scenarios.scheme)
                costs.append(roll.costs)
                hits.append(roll.collided)
        self.final_costs = torch.cat(costs)
        hits = torch.cat(hits)
        n = self.method.n_total
        sums = self.comm.all_reduce_sum_(torch.stack([self.final_costs.double().sum(), hits.double().sum()]))
        cvar = CVAR_05 if not self.comm.distributed else DistributedRisk(CVAR_05, self.comm)
        return {"risk": float(self.method.risk.value(self.final_costs)), "mean_cost": float(sums[0]) / n,
                "collision_rate": float(sums[1]) / n, "cvar_05": float(cvar.value(self.final_costs))}

    def select(self) -> dict[str, float]:
        """The returned policy: the final iterate, or (selection ``best``) the iterate of lowest
        training ρ, u_0 included; returns its figures on the training paths."""
        final = self.evaluate_training_paths()
        self.returned_iteration = self.iteration
        # the tracker itself stays as the iterations left it, so that a resume goes on exactly
        blown = not math.isfinite(final["risk"])  # the last step was never checked: the safeguard's job too
        if self.tracker.best_state is not None and (blown or (self.tracker.selection == "best"
                                                              and self.tracker.best_risk < final["risk"])):
            self.returned_iteration = self.tracker.best_iteration
            # a resume goes on from the last iterate (policy, optimizer, ζ), not from the selected one
            self.last_policy = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
            with torch.no_grad():
                for key, value in self.tracker.best_state["policy"].items():
                    getattr(self.policy, key).copy_(value)
            final = self.evaluate_training_paths()
        return final

    def save(self, name: str, interrupted: bool = False) -> Path:
        """Every rank calls this (ζ is gathered); rank 0 flushes TensorBoard, then writes the file.

        Flushing first means that after a crash the event files hold every step the newest
        checkpoint has (the resume purges the later ones). A state with a NaN or inf is never saved.
        """
        gda_state = self.method.state_dict()
        zeta = self.comm.all_gather(gda_state["zeta"].detach())  # the global ζ (N,): resumable with any K
        path = self.run_dir / "checkpoints" / name
        bad = non_finite_entries({"policy": dict(self.policy.state_dict()), "zeta": zeta,
                                  "optimizer": gda_state["optimizer"]["state"]})
        if bad:
            raise self.diverged(f"the state to save holds non-finite values in {', '.join(bad[:3])}")
        tracker = self.tracker_state()  # a collective under torchrun (the best iterate's ζ is gathered)
        if self.writer is not None:
            self.writer.flush()
        if self.comm.is_main:
            save_checkpoint(path, {
                "config": self.config_yaml, "system": self.parts.system.name, "iteration": gda_state["iteration"],
                "policy": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
                "optimizer": gda_state["optimizer"], "zeta": zeta.cpu(), "world_size": self.comm.world_size,
                "reference": self.reference, "rng": capture_rng_state(), "history": self.history,
                "times": list(self.times), "metrics": dict(self.metrics), "interrupted": interrupted,
                "trainer": tracker,
                **({"last_policy": {k: v.cpu() for k, v in self.last_policy.items()}}
                   if self.last_policy is not None else {}), **({"threshold": gda_state["threshold"]}
                                                    if "threshold" in gda_state else {}),
                **({"convergence": {**self.verdict.to_dict(), "returned_iteration": self.returned_iteration}}
                   if self.verdict is not None else {}),
            })
        if name == "last.pt":
            self.saved_iteration = gda_state["iteration"]
        return path

    def log_hparams(self, cfg: DictConfig, final: dict[str, float], global_step: int) -> None:
        metrics = {f"hparams/{k}": v for k, v in final.items()}
        metrics["hparams/reference_miss"] = self.reference["miss_distance"]
        for summary in hparams(_hparam_dict(cfg, self.parts), metrics):
            self.writer.file_writer.add_summary(summary, global_step)
        for key, value in metrics.items():  # the HParams tab reads metrics from scalars of these tags
            self.writer.add_scalar(key, value, global_step)


def _check_resume(cfg: DictConfig, parts: Parts, resume: dict) -> None:
    if resume["system"] != parts.system.name:
        raise ConfigError(f"resume={cfg.resume}: the checkpoint's system is {resume['system']!r}, "
                          f"the config's is {parts.system.name!r}")
    check_resume_config(resume["config"], cfg, f"resume={cfg.resume}")


_EVENT_SECOND = re.compile(r"events\.out\.tfevents\.(\d+)\.")


def _wait_for_a_later_second(tb_dir: Path) -> None:
    """Sleep (< 1 s) until the clock is past the second in the newest event file's name.

    TensorBoard reads a directory's event files in name order, and a name starts with the
    second it was created in; a resumed run's purge only works if its file comes last.
    """
    seconds = [int(m.group(1)) for p in tb_dir.glob("events.out.tfevents.*") if (m := _EVENT_SECOND.match(p.name))]
    while seconds and time.time() < max(seconds) + 1:
        time.sleep(0.05)


def train(cfg: DictConfig, reference: dict | None = None) -> TrainResult:
    """Run GDA as the config says; returns a :class:`TrainResult`. Raises ConfigError on bad input.

    SIGINT / SIGTERM stop cleanly after the current iteration (see the module docstring):
    ``last.pt`` is written, TensorBoard flushed and closed, and the result has
    ``interrupted=True`` and ``stop_signal``. A KeyboardInterrupt raised inside an iteration
    saves ``last.pt`` too, unless the step had begun changing the state.
    Raises :class:`TrainingDiverged` on non-finite numbers.
    """
    validate(cfg)
    threads = torch.get_num_threads()
    if cfg.logging.num_threads:
        torch.set_num_threads(int(cfg.logging.num_threads))
    result = None
    try:
        # before build_parts: under torchrun with CUDA it makes "cuda" mean this rank's GPU
        comm = Communicator.from_env(timeout_s=float(OmegaConf.select(cfg, "distributed.timeout_s",
                                                                      default=DEFAULT_TIMEOUT_S)),
                                     device=str(cfg.scenarios.device))
        try:
            with GracefulStop() as stop:
                result = _train(cfg, comm, stop, reference)
            return result
        finally:  # interrupted ranks stop anywhere, so only a finished run waits for its peers
            comm.close(wait=result is not None and not result.interrupted)
    finally:
        torch.set_num_threads(threads)  # the thread count is process-wide: give the caller's back


def _train(cfg: DictConfig, comm: Communicator, stop: GracefulStop, reference: dict | None = None) -> TrainResult:
    began = time.perf_counter()
    parts = build_parts(cfg)
    resume = load_checkpoint(cfg.resume) if cfg.get("resume") else None
    if resume is not None:
        _check_resume(cfg, parts, resume)
    warm = load_checkpoint(cfg.warm_start) if cfg.get("warm_start") and resume is None else None
    if warm is not None:
        _check_warm_start(cfg, parts, warm)
    run_dir = Path(cfg.output_dir)
    labels = {"system": parts.system.name, "risk": repr(parts.risk), "n_paths": int(cfg.scenarios.n_paths),
              "dtype": cfg.scenarios.dtype, "device": str(parts.device), "rank": comm.rank,
              "world_size": comm.world_size, "method": str(cfg.algorithm.method)}
    writer = None
    if comm.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(run_dir / "checkpoints")  # a killed predecessor's half-written files
        purge_step = None
        if resume is not None:  # steps >= k were logged after the checkpoint: TensorBoard drops them
            purge_step = int(resume["iteration"])
            _wait_for_a_later_second(run_dir / "tb")
        writer = SummaryWriter(log_dir=str(run_dir / "tb"), purge_step=purge_step)
    run: _Run | None = None
    final: dict[str, float] = {}
    checkpoint: Path | None = None
    interrupted = False
    try:
        if writer is not None:  # at the resumed step: step 0's entries from the first leg stand
            writer.add_text("config", f"```yaml\n{OmegaConf.to_yaml(cfg, resolve=True)}```",
                            0 if resume is None else int(resume["iteration"]))
        if resume is not None:
            reference = resume["reference"]
        elif warm is not None:
            reference = warm["reference"]
        elif reference is None:
            ref = solve_reference(parts.system, continuation=tuple(float(s) for s in cfg.reference.continuation),
                                  iterations=int(cfg.reference.iterations))
            reference = reference_record(ref)
        if writer is not None and resume is None:
            for key in ("miss_distance", "min_clearance", "min_wall_gap", "cost"):
                writer.add_scalar(f"reference/{key}", reference[key], 0)
        run = _Run(cfg, parts, run_dir, writer, reference, resume, comm, warm)
        total = int(cfg.algorithm.iterations)
        log = cfg.logging
        stop.deferring = True  # from here a signal ends the iteration in progress, then the run
        stopped = False
        loop_began = time.perf_counter() - (run.times[-1] if run.times else 0.0)
        with tqdm(total=total, initial=min(run.iteration, total), disable=not (log.progress and comm.is_main),
                  desc=str(cfg.algorithm.method).upper(), unit="it", dynamic_ncols=True) as bar:
            while run.iteration < total and not run.stopped_early:
                if _stop_requested(stop, comm):
                    stopped = True
                    break
                run.set_step_sizes()
                iteration = run.iteration
                try:
                    step = run.method.step(run.oracle, run.cost_oracle)
                    run.check_step(step)
                except _Rejected as rejected:
                    run.recover(str(rejected), iteration)
                    continue
                run.log_step(step, time.perf_counter() - loop_began)
                done = run.iteration
                run.metrics = step.scalars()
                run.stopped_early = run.tracker.converged()
                if log.figure_every and done % int(log.figure_every) == 0 and done < total:
                    run.log_figures(step.costs, done)
                if log.checkpoint_every and done % int(log.checkpoint_every) == 0:
                    checkpoint = run.save("last.pt")
                bar.set_postfix_str(f"ρ(J)={step.risk:.4g} |g|={step.grad_norm:.3g} "
                                    f"coll={100 * step.collision_rate:.2f}%", refresh=False)
                bar.update(1)
        if stopped:  # every rank agreed to stop after this iteration
            interrupted = True
            final = {k: run.metrics[k] for k in ("risk", "mean_cost", "collision_rate") if k in run.metrics}
            checkpoint = run.save("last.pt", interrupted=True)
        else:
            final = run.select()
            run.verdict = run.tracker.verdict(run.stopped_early)
            run.metrics = dict(final)
            run.log_figures(run.final_costs, run.iteration)
            checkpoint = run.save("final.pt")  # the last collective: rank 0's remaining writes keep no one waiting
            if writer is not None:
                _log_final(cfg, run, final)
    except KeyboardInterrupt:
        interrupted = True
        if run is not None:
            final = {k: run.metrics[k] for k in ("risk", "mean_cost", "collision_rate") if k in run.metrics}
            # see the module docstring: the ranks may be mid-collective; and a half-done step is no state
            if not comm.distributed and not run.mid_step:
                checkpoint = run.save("last.pt", interrupted=True)
    finally:
        if writer is not None:
            writer.close()
    tracker = run.tracker if run is not None else None
    return TrainResult(run_dir=run_dir, checkpoint=checkpoint, iterations=run.iteration if run else 0,
                       final=final, history=run.history if run else {}, interrupted=interrupted,
                       reference={k: v for k, v in (reference or {}).items() if not isinstance(v, Tensor)},
                       wall_time_s=time.perf_counter() - began, labels=labels,
                       stop_signal=stop.signum if interrupted else None,
                       convergence=run.verdict if run is not None else None,
                       start=dict(tracker.start) if tracker else {},
                       best_iteration=run.returned_iteration if run else -1,
                       recoveries=tracker.recoveries if tracker else 0,
                       gradient_evaluations=(len(run.history["risk"]) + tracker.rejected) if run else 0,
                       times=list(run.times) if run else [],
                       rejected_at=list(tracker.rejected_at) if tracker else [])


def _check_warm_start(cfg: DictConfig, parts: Parts, warm: dict) -> None:
    """A warm start needs the same system class and shapes; the rest (obstacles, steps sizes,
    risk measure) may differ: that is what a retraining changes."""
    where = f"warm_start={cfg.warm_start}"
    if warm["system"] != parts.system.name:
        raise ConfigError(f"{where}: the checkpoint's system is {warm['system']!r}, the config's is "
                          f"{parts.system.name!r}")
    for key, value in (("system.steps", int(cfg.system.steps)), ("scenarios.n_paths", int(cfg.scenarios.n_paths))):
        saved = OmegaConf.select(OmegaConf.create(warm["config"]), key)
        if saved is not None and int(saved) != value:
            raise ConfigError(f"{where}: {key}={value} differs from the checkpoint's {saved}; the saved "
                              "policy and ζ have its shape")


def _stop_requested(stop: GracefulStop, comm: Communicator) -> bool:
    """Whether to stop before the next iteration; under torchrun the ranks agree (one tiny
    all-reduce), so that all of them stop after the same iteration and can gather ζ to save it."""
    if not comm.distributed:
        return stop.signum is not None
    flag = comm.all_reduce_max(torch.tensor([stop.signum or 0], device=comm.device))
    stop.signum = stop.signum or (int(flag[0]) or None)
    return stop.signum is not None


def _log_final(cfg: DictConfig, run: _Run, final: dict[str, float]) -> None:
    """Rank 0's TensorBoard record of the end of the run."""
    writer = run.writer
    for key, value in final.items():
        writer.add_scalar(f"final/{key}", value, run.iteration)
    if run.history["grad_norm"]:
        from . import plots

        writer.add_figure("figures/gradient_norm", plots.gradient_norm_figure(
            {f"γ = {float(cfg.algorithm.gamma):g}": run.history["grad_norm"]}), run.iteration)
    run.log_hparams(cfg, final, run.iteration)
