"""The live state of one training run and the writes it makes (risk_control.training drives it).

:class:`TrainingRun` holds the policy, the method (GDA or a baseline, :mod:`risk_control.methods`)
with its optimizer and ζ, the training scenarios (this rank's shard), the safeguard's
:class:`~risk_control.schedule.Tracker`, the history, and the TensorBoard writer (rank 0). It
gives the gradient and cost oracles (each checked: a non-finite value or a blown-up training
risk raises :class:`Rejected`), the step sizes of each iteration, the recovery from a rejected
step, the returned iterate, and the checkpoint payloads.
"""
from __future__ import annotations

import copy
import logging
import math
import sys
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams
from tqdm.auto import tqdm

from .adjoint import fast_rollout
from .cli import file_log
from .checkpoint import capture_rng_state, non_finite_entries, restore_rng_state, save_checkpoint
from .config import Parts
from .distributed import Communicator, DistributedRisk
from .evaluation import tail_indices
from .gda import GDAStep
from .gradients import weighted_gradient
from .methods import Method
from .policy import Policy
from .risk import CVaR
from .schedule import Tracker, Verdict, lr_factor, problem_scales, scale_steps
from .sde import NoiseSource, simulate

SCALARS = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
           "zeta_max", "zeta_at_upper")
CVAR_05 = CVaR(0.05)  # reported beside the training risk, whatever the risk measure


class TrainingDiverged(RuntimeError):
    """A cost, gradient, ζ or policy entry became non-finite (a too-large step); the message is
    one line naming the iteration and the quantity."""



def _hparam_dict(cfg: DictConfig, parts: Parts) -> dict:
    """The swept-over settings as flat primitives: the HParams tab's columns."""
    flat = {"system": parts.system.name, "risk": repr(parts.risk), "optimizer": cfg.optimizer._target_}
    for group in ("risk", "algorithm", "scenarios"):
        for key, value in OmegaConf.to_container(cfg[group], resolve=True).items():
            if not key.startswith("_"):
                flat[f"{group}.{key}"] = value if isinstance(value, (int, float, str, bool)) else str(value)
    flat["system.steps"] = int(cfg.system.steps)
    return flat


class Rejected(Exception):
    """The iterate about to be stepped from is unusable (non-finite, or far worse than the best):
    the loop recovers (:class:`~risk_control.schedule.Tracker`). Without recoveries left, a
    non-finite iterate is a divergence, and so is a finite one before any iterate improved on the
    start; a ``finite`` one (only too far above the best) after progress ends the run at its best
    iterate, not converged: the steps keep overshooting a policy worth keeping."""

    def __init__(self, message: str, finite: bool = False):
        super().__init__(message)
        self.finite = finite


class TrainingRun:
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
        if str(a.step_scale) != "absolute":  # steps relative to the control's and the deviations' scales
            self.step_scales = self._problem_scales(reference, min(int(cfg.scenarios.n_paths), 256),
                                                    per_state=str(a.step_scale) == "problem")
            scale_steps(self.method.optimizer, [self.policy.feedforward, self.policy.gain], list(self.step_scales))
        # the configured steps, before any loaded optimizer state replaces the groups' lr
        self.base_lrs = [float(g["lr"]) for g in self.method.optimizer.param_groups[:self.method.step_groups]]
        self.tracker = Tracker(selection=str(a.selection), window=int(a.stopping.window), rtol=float(a.stopping.rtol),
                               tolerance=float(a.safeguard.tolerance), shrink=float(a.safeguard.shrink),
                               max_recoveries=int(a.safeguard.max_recoveries),
                               regrow=int(a.safeguard.regrow))
        self.history: dict[str, list[float]] = {k: [] for k in SCALARS}
        self.times: list[float] = []     # wall seconds since the start of the iterations, per iteration
        self.metrics: dict[str, float] = {}
        # last.pt's iteration (None: none written by this run or the one it resumes), for messages
        self.saved_iteration: int | None = resume["iteration"] if resume is not None else None
        self.mid_step = False  # True while a step changes the policy, its optimizer and ζ
        self.stopped_early = False
        self.stalled: str | None = None  # why the safeguard gave up on a finite best iterate, if it did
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

    def _problem_scales(self, reference: dict, n: int, per_state: bool = True) -> tuple[Tensor, Tensor]:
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
        return problem_scales(v_ref, deviations, per_state)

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
        self.policy.load_state_dict(state["policy"])  # copies into the same parameters
        self.method.load_state_dict(state["method"], iteration=iteration)
        self.mid_step = False

    def recover(self, reason: str, iteration: int, finite: bool = False) -> None:
        """Back to the best iterate with smaller steps, going on at ``iteration`` (the iterations
        already logged stay: the count is of steps taken). Without a recovery left: TrainingDiverged;
        but a ``finite`` rejection in a run that has improved on its start goes back to the best
        iterate and ends the run there (``stalled``): what it learned is kept."""
        try:
            self.tracker.recover(lambda state: self.restore(state, iteration))
        except RuntimeError:
            if not (finite and self.tracker.best_state is not None and self.tracker.best_iteration > 0):
                raise self.diverged(reason, iteration) from None
            self.restore(copy.deepcopy(self.tracker.best_state), iteration)
            self.stalled = (f"{self.tracker.failures} steps in a row were undone with no better iterate "
                            f"between them (the last: {reason})")
            line = f"iteration {self.iteration}: {self.stalled}; the run ends at its best iterate"
            tqdm.write(line, file=sys.stderr)
            file_log(line, logging.WARNING)
            return
        if self.writer is not None:
            self.writer.add_scalar("train/recoveries", self.tracker.recoveries, self.iteration)
        line = (f"iteration {self.iteration}: {reason}; back to iteration {self.tracker.best_iteration} with "
                f"the steps × {self.tracker.lr_scale:g} (recovery {self.tracker.failures} of "
                f"{self.tracker.max_recoveries} in a row, {self.tracker.recoveries} in all)")
        tqdm.write(line, file=sys.stderr)
        file_log(line, logging.WARNING)

    # -------------------------------------------------------------- oracles
    def cost_oracle(self):
        """The costs of the current policy on this rank's training paths, without a gradient."""
        with torch.no_grad():
            return fast_rollout(self.parts.train_system, self.policy, self.noise, self.cfg.scenarios.scheme)

    def oracle(self, weights: Tensor):
        """weighted_gradient, with its costs and gradient checked before the step uses them: a
        non-finite value, or a training risk far above the best, is rejected (:class:`Rejected`)."""
        a, s = self.cfg.algorithm, self.cfg.scenarios
        rollout = weighted_gradient(self.parts.train_system, self.policy, self.noise, weights, scheme=s.scheme,
                                    chunk_size=a.chunk_size, engine=a.engine)
        finite = torch.isfinite(rollout.costs)
        bad = self.comm.all_reduce_sum_(torch.stack([(~finite).sum().double()]))
        if int(bad[0]):
            raise Rejected(f"{int(bad[0])} of {self.method.n_total} path costs are not finite")
        for name, param in (("feedforward v", self.policy.feedforward), ("gain Λ", self.policy.gain)):
            bad = int((~torch.isfinite(param.grad)).sum()) if param.grad is not None else 0
            if bad:
                raise Rejected(f"the gradient of the {name} has {bad} of {param.numel()} entries not finite")
        risk = float(self.method.risk.value(rollout.costs))
        if not self.tracker.acceptable(risk):
            raise Rejected(f"the training risk ρ(J) = {risk:.4g} is more than {self.tracker.tolerance:g} "
                           f"(relative) above the best, {self.tracker.best_risk:.4g}", finite=True)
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
            raise Rejected(f"ζ (the ascent weights) has {bad} of {zeta.numel()} entries not finite")
        for name, param in (("feedforward v", self.policy.feedforward), ("gain Λ", self.policy.gain)):
            bad = int((~torch.isfinite(param)).sum())
            if bad:
                raise Rejected(f"the step made {bad} of {param.numel()} entries of the {name} not finite")
        for key, value in step.scalars().items():
            if key in SCALARS and not math.isfinite(value):
                raise Rejected(f"the reported {key} is {value}")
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
        if n > 0:  # a light sample, and the costliest of the 5 % tail on top (this rank's paths)
            worst = tail_indices(costs[:self.noise.shape[1]])
            with torch.no_grad():
                states, tail = (simulate(self.parts.train_system, self.policy, dw, scheme=self.cfg.scenarios.scheme,
                                         keep_states=True).states for dw in (self.noise[:, :n], self.noise[:, worst]))
            self.writer.add_figure("figures/trajectories", plots.trajectories_figure(
                system64, states.cpu().double(), reference=self.reference["states"], title=title,
                tail=tail.cpu().double(), tail_label=f"the {worst.numel()} costliest training paths"), global_step)
        positive = costs[costs > 0].cpu()
        if positive.numel() > 1:
            self.writer.add_figure("figures/cost_density", plots.cost_density_figure(
                {"training paths": positive}, title=title), global_step)
        if positive.numel() == costs.numel() and positive.numel() > 1:
            self.writer.add_figure("figures/cost_tail", plots.cost_tail_figure(
                {"training paths": positive}, title=title), global_step)
        self.writer.add_figure("figures/policy", plots.policy_figure(
            {f"iteration {global_step}": self.policy}, system64.horizon, v_ref=self.reference["feedforward"],
            control_names=system64.control_names, state_names=system64.state_names, title=title), global_step)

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
            self.policy.load_state_dict(self.tracker.best_state["policy"])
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



def log_final(cfg: DictConfig, run: TrainingRun, final: dict[str, float]) -> None:
    """Rank 0's TensorBoard record of the end of the run."""
    writer = run.writer
    for key, value in final.items():
        writer.add_scalar(f"final/{key}", value, run.iteration)
    if run.verdict is not None:  # whether it converged, by which criterion, which iterate it returned
        writer.add_scalar("final/converged", float(run.verdict.converged), run.iteration)
        writer.add_text("convergence", f"{'converged' if run.verdict.converged else 'not converged'}: "
                                       f"{run.verdict.criterion}; returned iterate {run.returned_iteration}; "
                                       f"{run.tracker.recoveries} recoveries", run.iteration)
    if run.history["grad_norm"]:
        from . import plots

        writer.add_figure("figures/gradient_norm", plots.gradient_norm_figure(
            {f"γ = {float(cfg.algorithm.gamma):g}": run.history["grad_norm"]}), run.iteration)
    run.log_hparams(cfg, final, run.iteration)

