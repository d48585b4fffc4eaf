"""The live state of one training run (risk_control.training.loop drives it).

:class:`TrainingRun` holds the policy, the method (GDA or a baseline, :mod:`risk_control.algorithms.methods`)
with its optimizer and ζ, the training scenarios (this rank's shard), the safeguard's
:class:`~risk_control.algorithms.schedule.Tracker` and the history. It gives the gradient and cost oracles
(checked by :mod:`risk_control.training.safeguard`), the step sizes of each iteration, the recovery from a
rejected step and the returned iterate; :func:`checkpoint_payload` is what a checkpoint of it
holds, and its :class:`~risk_control.training.writer.TensorBoardLog` what TensorBoard shows.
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
from tqdm.auto import tqdm

from ..algorithms.gda import GDAStep
from ..algorithms.methods import Method
from ..algorithms.schedule import Tracker, Verdict, lr_factor, problem_scales, scale_steps
from ..config.builders import Parts, build_feedback
from ..engines import weighted_gradient
from ..io.checkpoint import capture_rng_state, non_finite_entries, restore_rng_state, save_checkpoint
from ..io.run_folder import file_log
from ..policy import Policy
from ..risk import CVaR
from ..risk.distributed import Communicator, DistributedRisk
from ..simulation import NoiseSource, fast_rollout, simulate
from .safeguard import Rejected, check_costs, check_gradient, check_state
from .writer import TensorBoardLog

SCALARS = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
           "zeta_max", "zeta_at_upper")
CVAR_05 = CVaR(0.05)  # reported beside the training risk, whatever the risk measure


class TrainingDiverged(RuntimeError):
    """A cost, gradient, ζ or policy entry became non-finite (a too-large step); the message is
    one line naming the iteration and the quantity."""



class TrainingRun:
    """The live state of one training run and the writes it makes."""

    def __init__(self, cfg: DictConfig, parts: Parts, run_dir: Path, writer: SummaryWriter | None,
                 reference: dict, resume: dict | None, comm: Communicator, warm: dict | None = None):
        """``writer`` is None on every rank but 0: those ranks compute and never write. ``warm``: a
        checkpoint record to start from (policy, ζ, optimizer state) at iteration 0."""
        self.cfg, self.parts, self.run_dir, self.reference = cfg, parts, run_dir, reference
        self.comm = comm
        self.log = TensorBoardLog(writer, cfg, parts, reference, comm)
        self.config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
        a = cfg.algorithm
        system, dtype, device = parts.train_system, parts.dtype, parts.device
        start, stop = comm.shard(int(cfg.scenarios.n_paths))  # this rank's paths; all N in one process
        self.policy = Policy(reference["feedforward"].to(dtype=dtype, device=device),
                             reference["states"].to(dtype=dtype, device=device), system.horizon,
                             feedback=build_feedback(cfg.get("policy"), system))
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
        v_scale, gain_scale = self._step_scales(reference, str(a.step_scale), min(int(cfg.scenarios.n_paths), 256))
        if v_scale is not None or gain_scale is not None:
            params = list(self.policy.params())
            scale_steps(self.method.optimizer, params,
                        [v_scale if v_scale is not None else torch.ones_like(params[0])] + gain_scale)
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
            for tensor in (*self.policy.params(), *self.policy.buffers()):
                comm.broadcast_(tensor)

    @property
    def iteration(self) -> int:
        return self.method.iteration

    def _step_scales(self, reference: dict, step_scale: str, n: int) -> tuple[Tensor | None, list[Tensor] | None]:
        """Per-entry step multipliers of v and of each feedback parameter, or (None, None): none at all.

        ``step_scale`` other than absolute scales v and each gain matrix of a feedback linear in δ
        (Λ_j, (.., m, n)) by the problem's scales; the parameters of any other feedback step by the
        module's ``step_scale`` (1 unless it says otherwise), in every mode."""
        feedback = self.policy.feedback_params()
        module_scale = float(getattr(self.policy.feedback, "step_scale", 1.0))
        affine = self.policy.gain_schedule() is not None
        if step_scale == "absolute":
            if affine or module_scale == 1.0:
                return None, None
            return None, [torch.full_like(p, module_scale) for p in feedback]
        v_scale, gain_scale = self._problem_scales(reference, n, per_state=step_scale == "problem")
        return v_scale, [gain_scale if affine and p.shape[-2:] == gain_scale.shape else torch.full_like(p, module_scale)
                         for p in feedback]

    def _problem_scales(self, reference: dict, n: int, per_state: bool = True) -> tuple[Tensor, Tensor]:
        """:func:`~risk_control.algorithms.schedule.problem_scales` of the open loop (v_ref, Λ = 0) on training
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
        self.log.recovery(self.tracker.recoveries, self.iteration)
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
        check_costs(rollout.costs, self.comm, self.method.n_total)
        check_gradient(self.policy)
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
        check_state(self.method.zeta, self.policy, step.scalars(), SCALARS)
        self.mid_step = False

    def record_step(self, step: GDAStep, elapsed_s: float) -> None:
        """An accepted iteration: into the history and TensorBoard."""
        scalars = step.scalars()  # built first: the history grows whole
        for key in SCALARS:
            self.history[key].append(scalars[key])
        self.times.append(elapsed_s)
        self.log.step(step, scalars, self.tracker.best_risk, self.method.optimizer.param_groups[0]["lr"])

    def log_figures(self, costs: Tensor, global_step: int) -> None:
        """Figures of the policy now; ``costs`` is this rank's shard (every rank calls this)."""
        self.log.figures(self.policy, self.noise, costs, global_step)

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
        bad = (~torch.isfinite(self.final_costs)).double().sum()
        sums = self.comm.all_reduce_sum_(torch.stack([self.final_costs.double().sum(), hits.double().sum(), bad]))
        if float(sums[2]) > 0:  # an iterate the safeguard would undo (a run ending mid-recovery): no finite ρ
            return {"risk": math.inf, "mean_cost": math.inf, "collision_rate": float(sums[1]) / n, "cvar_05": math.inf}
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
        self.log.flush()
        if self.comm.is_main:
            save_checkpoint(path, checkpoint_payload(self, gda_state, zeta, tracker, interrupted))
        if name == "last.pt":
            self.saved_iteration = gda_state["iteration"]
        return path


def checkpoint_payload(run: TrainingRun, method_state: dict, zeta: Tensor, tracker: dict, interrupted: bool) -> dict:
    """What a checkpoint of ``run`` holds (format: risk_control.io.checkpoint): the config, the policy
    (and the last iterate when the returned one is an earlier one), the method's optimizer state,
    the global ζ, the reference, RNG states, the history, the safeguard's state and the verdict."""
    return {
        "config": run.config_yaml, "system": run.parts.system.name, "horizon": float(run.parts.system.horizon),
        "iteration": method_state["iteration"],
        "policy": {k: v.detach().cpu() for k, v in run.policy.state_dict().items()},
        "optimizer": method_state["optimizer"], "zeta": zeta.cpu(), "world_size": run.comm.world_size,
        "reference": run.reference, "rng": capture_rng_state(), "history": run.history,
        "times": list(run.times), "metrics": dict(run.metrics), "interrupted": interrupted,
        "trainer": tracker,
        **({"last_policy": {k: v.cpu() for k, v in run.last_policy.items()}} if run.last_policy is not None else {}),
        **({"threshold": method_state["threshold"]} if "threshold" in method_state else {}),
        **({"convergence": {**run.verdict.to_dict(), "returned_iteration": run.returned_iteration}}
           if run.verdict is not None else {}),
    }
