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

import math
import re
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
from .cli import GracefulStop
from .config import ConfigError, Parts, build_parts, check_resume_config, validate
from .distributed import DEFAULT_TIMEOUT_S, Communicator
from .gda import GDA, GDAStep
from .gradients import weighted_gradient
from .policy import Policy
from .reference import solve_reference
from .sde import NoiseSource, simulate

SCALARS = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
           "zeta_max", "zeta_at_upper")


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
        return (f"{head} {lab.get('system')} under {lab.get('risk')} for {self.iterations} GDA iterations "
                f"(N={lab.get('n_paths')} paths, {lab.get('dtype')}, {lab.get('device')}"
                f"{' x %d processes' % lab['world_size'] if lab.get('world_size', 1) > 1 else ''}) in "
                f"{self.wall_time_s:.1f} s. Final policy on the training paths: ρ(J) = {f['risk']:.4g}, "
                f"mean cost {f['mean_cost']:.4g}, collision rate {100 * f['collision_rate']:.3g} %. "
                f"Reference: terminal miss {r['miss_distance']:.3g} m, min clearance {r['min_clearance']:.3f} r"
                f"{'' if r['collision_free'] else ' (COLLIDES)'}. Outputs in {self.run_dir}: TensorBoard logs "
                f"in tb/ (tensorboard --logdir {self.run_dir / 'tb'}), checkpoint "
                f"{self.checkpoint if self.checkpoint else 'none'}. Evaluate on fresh paths with: "
                f"python scripts/evaluate.py checkpoint={self.run_dir}")


def _reference_record(ref) -> dict:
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


class _Run:
    """The live state of one training run and the writes it makes."""

    def __init__(self, cfg: DictConfig, parts: Parts, run_dir: Path, writer: SummaryWriter | None,
                 reference: dict, resume: dict | None, comm: Communicator):
        """``writer`` is None on every rank but 0: those ranks compute and never write."""
        self.cfg, self.parts, self.run_dir, self.writer, self.reference = cfg, parts, run_dir, writer, reference
        self.comm = comm
        self.config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
        system, dtype, device = parts.train_system, parts.dtype, parts.device
        start, stop = comm.shard(int(cfg.scenarios.n_paths))  # this rank's paths; all N in one process
        self.policy = Policy(reference["feedforward"].to(dtype=dtype, device=device),
                             reference["states"].to(dtype=dtype, device=device), system.horizon)
        self.noise = NoiseSource.for_system(system, int(cfg.scenarios.seed)).increments(
            start, stop, dtype=dtype, device=device)
        groups = self.policy.parameter_groups(cfg.algorithm.get("eta_feedforward"), cfg.algorithm.get("eta_gain"))
        self.gda = GDA(self.policy, parts.optimizer(groups), parts.risk, stop - start,
                       beta=float(cfg.algorithm.beta), gamma=float(cfg.algorithm.gamma), communicator=comm)
        self.history: dict[str, list[float]] = {k: [] for k in SCALARS}
        self.metrics: dict[str, float] = {}
        # last.pt's iteration (None: none written by this run or the one it resumes), for messages
        self.saved_iteration: int | None = resume["iteration"] if resume is not None else None
        self.mid_step = False  # True while GDA.step changes the policy, its optimizer and ζ
        if resume is not None:
            self.policy.load_state_dict({k: v.to(dtype=dtype, device=device) for k, v in resume["policy"].items()})
            self.gda.load_state_dict({"zeta": resume["zeta"][start:stop], "iteration": resume["iteration"],
                                      "optimizer": resume["optimizer"]})
            self.history = {k: list(resume.get("history", {}).get(k, [])) for k in SCALARS}
            if "rng" in resume:
                restore_rng_state(resume["rng"])
        with torch.no_grad():  # every rank starts from rank 0's u_0, whatever rounding its own solve had
            for tensor in (self.policy.feedforward, self.policy.gain, self.policy.reference):
                comm.broadcast_(tensor)

    def diverged(self, what: str, iteration: int | None = None) -> TrainingDiverged:
        """The error for a non-finite ``what`` in ``iteration`` (default: the one about to run)."""
        iteration = self.gda.iteration if iteration is None else iteration
        kept = ("no checkpoint was written" if self.saved_iteration is None else
                f"checkpoints/last.pt (iteration {self.saved_iteration}) is kept as the last finite state")
        return TrainingDiverged(f"iteration {iteration}: {what}; the run diverged, try a smaller "
                                f"algorithm.eta (now {self.cfg.algorithm.eta}); {kept}")

    def oracle(self, weights: Tensor):
        """weighted_gradient, with its costs and gradient checked before GDA.step uses them."""
        a, s = self.cfg.algorithm, self.cfg.scenarios
        rollout = weighted_gradient(self.parts.train_system, self.policy, self.noise, weights, scheme=s.scheme,
                                    chunk_size=a.chunk_size, engine=a.engine)
        finite = torch.isfinite(rollout.costs)
        if not bool(finite.all()):
            raise self.diverged(f"{int((~finite).sum())} of {finite.numel()} path costs are not finite")
        for name, param in (("feedforward v", self.policy.feedforward), ("gain Λ", self.policy.gain)):
            bad = int((~torch.isfinite(param.grad)).sum()) if param.grad is not None else 0
            if bad:
                raise self.diverged(f"the gradient of the {name} has {bad} of {param.numel()} entries not finite")
        self.mid_step = True
        return rollout

    def check_step(self, step: GDAStep) -> None:
        """After GDA.step: ζ_{n+1}, u_{n+1} and the reported scalars must be finite."""
        zeta = self.gda.zeta
        bad = int((~torch.isfinite(zeta)).sum())
        if bad:
            raise self.diverged(f"ζ (the ascent weights) has {bad} of {zeta.numel()} entries not finite",
                                step.iteration)
        for name, param in (("feedforward v", self.policy.feedforward), ("gain Λ", self.policy.gain)):
            bad = int((~torch.isfinite(param)).sum())
            if bad:
                raise self.diverged(f"the step made {bad} of {param.numel()} entries of the {name} not finite",
                                    step.iteration)
        for key, value in step.scalars().items():
            if not math.isfinite(value):
                raise self.diverged(f"the reported {key} is {value}", step.iteration)
        self.mid_step = False

    def log_step(self, step: GDAStep) -> None:
        for key, value in step.scalars().items():  # scalars() is built first: the history grows whole
            self.history[key].append(value)
            if self.writer is not None:
                self.writer.add_scalar(f"train/{key}", value, step.iteration)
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
        n = self.gda.n_total
        sums = self.comm.all_reduce_sum_(torch.stack([self.final_costs.double().sum(), hits.double().sum()]))
        return {"risk": float(self.gda.risk.value(self.final_costs)), "mean_cost": float(sums[0]) / n,
                "collision_rate": float(sums[1]) / n}

    def save(self, name: str, interrupted: bool = False) -> Path:
        """Every rank calls this (ζ is gathered); rank 0 flushes TensorBoard, then writes the file.

        Flushing first means that after a crash the event files hold every step the newest
        checkpoint has (the resume purges the later ones). A state with a NaN or inf is never saved.
        """
        gda_state = self.gda.state_dict()
        zeta = self.comm.all_gather(gda_state["zeta"].detach())  # the global ζ (N,): resumable with any K
        path = self.run_dir / "checkpoints" / name
        bad = non_finite_entries({"policy": dict(self.policy.state_dict()), "zeta": zeta,
                                  "optimizer": gda_state["optimizer"]["state"]})
        if bad:
            raise self.diverged(f"the state to save holds non-finite values in {', '.join(bad[:3])}")
        if self.writer is not None:
            self.writer.flush()
        if self.comm.is_main:
            save_checkpoint(path, {
                "config": self.config_yaml, "system": self.parts.system.name, "iteration": gda_state["iteration"],
                "policy": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
                "optimizer": gda_state["optimizer"], "zeta": zeta.cpu(), "world_size": self.comm.world_size,
                "reference": self.reference, "rng": capture_rng_state(), "history": self.history,
                "metrics": dict(self.metrics), "interrupted": interrupted,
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


def train(cfg: DictConfig) -> TrainResult:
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
                result = _train(cfg, comm, stop)
            return result
        finally:  # interrupted ranks stop anywhere, so only a finished run waits for its peers
            comm.close(wait=result is not None and not result.interrupted)
    finally:
        torch.set_num_threads(threads)  # the thread count is process-wide: give the caller's back


def _train(cfg: DictConfig, comm: Communicator, stop: GracefulStop) -> TrainResult:
    began = time.perf_counter()
    parts = build_parts(cfg)
    resume = load_checkpoint(cfg.resume) if cfg.get("resume") else None
    if resume is not None:
        _check_resume(cfg, parts, resume)
    run_dir = Path(cfg.output_dir)
    labels = {"system": parts.system.name, "risk": repr(parts.risk), "n_paths": int(cfg.scenarios.n_paths),
              "dtype": cfg.scenarios.dtype, "device": str(parts.device), "rank": comm.rank,
              "world_size": comm.world_size}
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
    reference: dict = {}
    final: dict[str, float] = {}
    checkpoint: Path | None = None
    interrupted = False
    try:
        if writer is not None:  # at the resumed step: step 0's entries from the first leg stand
            writer.add_text("config", f"```yaml\n{OmegaConf.to_yaml(cfg, resolve=True)}```",
                            0 if resume is None else int(resume["iteration"]))
        if resume is not None:
            reference = resume["reference"]
        else:
            ref = solve_reference(parts.system, continuation=tuple(float(s) for s in cfg.reference.continuation),
                                  iterations=int(cfg.reference.iterations))
            reference = _reference_record(ref)
            for key in ("miss_distance", "min_clearance", "min_wall_gap", "cost"):
                if writer is not None:
                    writer.add_scalar(f"reference/{key}", reference[key], 0)
        run = _Run(cfg, parts, run_dir, writer, reference, resume, comm)
        total = int(cfg.algorithm.iterations)
        log = cfg.logging
        stop.deferring = True  # from here a signal ends the iteration in progress, then the run
        stopped = False
        with tqdm(total=total, initial=min(run.gda.iteration, total), disable=not (log.progress and comm.is_main),
                  desc="GDA", unit="it", dynamic_ncols=True) as bar:
            while run.gda.iteration < total:
                if _stop_requested(stop, comm):
                    stopped = True
                    break
                step = run.gda.step(run.oracle)
                run.check_step(step)
                run.log_step(step)
                done = run.gda.iteration
                run.metrics = step.scalars()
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
            final = run.evaluate_training_paths()
            run.metrics = dict(final)
            run.log_figures(run.final_costs, run.gda.iteration)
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
    return TrainResult(run_dir=run_dir, checkpoint=checkpoint, iterations=run.gda.iteration if run else 0,
                       final=final, history=run.history if run else {}, interrupted=interrupted,
                       reference={k: v for k, v in reference.items() if not isinstance(v, Tensor)},
                       wall_time_s=time.perf_counter() - began, labels=labels,
                       stop_signal=stop.signum if interrupted else None)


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
        writer.add_scalar(f"final/{key}", value, run.gda.iteration)
    if run.history["grad_norm"]:
        from . import plots

        writer.add_figure("figures/gradient_norm", plots.gradient_norm_figure(
            {f"γ = {float(cfg.algorithm.gamma):g}": run.history["grad_norm"]}), run.gda.iteration)
    run.log_hparams(cfg, final, run.gda.iteration)
