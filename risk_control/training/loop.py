"""The training loop: config → parts → GDA iterations → TensorBoard logs and checkpoints.

:func:`train` is a plain function of a composed config (conf/train.yaml);
``scripts/train.py`` only wraps it with ``@hydra.main``. It is the only place
that writes files during training, all under ``cfg.output_dir``::

    <run>/tb/                     TensorBoard: train/* scalars every iteration,
                                  cost and ζ histograms, figures, config, hparams
    <run>/checkpoints/last.pt     every logging.checkpoint_every iterations, and on a stop
    <run>/checkpoints/final.pt    at the end (format: risk_control.io.checkpoint)

Reliability (tests/test_reliability.py): ``resume=`` restores policy, optimizer state, ζ,
iteration, history and the safeguard's state, and nothing else is random, so a stopped-and-resumed
run equals a straight one bitwise (the step schedule is a function of algorithm.iterations: a run
stopped by a signal keeps it; one that ended at k and is resumed to n does so with a constant one);
TensorBoard steps >= the checkpoint's are purged on resume. Events are
flushed before each crash-safe checkpoint, so after a SIGKILL the newest one loads and the
run resumes from it. SIGINT / SIGTERM during the iterations finish the current one, write
``last.pt`` and return with ``stop_signal`` (before them, or a second signal: at once).
A non-finite cost or gradient (checked before the step changes anything) or ζ, policy or
reported scalar (after it) raises :class:`TrainingDiverged` naming the iteration and the
quantity; nothing more is saved, so ``last.pt`` stays the last finite state.

One trainer: ``algorithm.method`` picks GDA or a baseline (Rockafellar–Uryasev, exact inner
max; :mod:`risk_control.algorithms.methods`), and ``scripts/reproduce.py`` trains every policy of the
study through :func:`train`. Convergence without hand-tuning (:mod:`risk_control.algorithms.schedule`):
each iteration sets the steps from the config (``step_scale``: relative to the problem's
scales) times the schedule's factor; an iterate whose training ρ is not finite or far above
the best is rejected, the run goes back to the best state with halved steps (the safeguard);
the returned policy is the best iterate (``selection``), never worse than the start on the
training objective; the stopping rule ends a run whose ρ has settled. The result, TensorBoard
(train/best_risk, train/lr, train/recoveries) and the checkpoint (``convergence``) say whether
it converged and by which criterion. ``warm_start`` begins a run at iteration 0 from a trained
checkpoint (a retraining); ``train(cfg, reference=...)`` reuses a solved reference.

Data flow: the reference (v_ref, x_ref) is solved once in float64 on the CPU;
the policy starts at (v_ref, Λ = 0); the N training scenarios (S, N, d) are
drawn once in the run's dtype and device, keyed by (seed, path); each iteration
is one ``GDA.step`` whose oracle is :func:`weighted_gradient` on those scenarios.

Under ``torchrun --nproc_per_node=K`` each rank draws and simulates only its
contiguous shard of the N paths (:mod:`risk_control.risk.distributed`); GDA all-reduces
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
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import tqdm

from ..algorithms.schedule import Verdict
from ..config.builders import Parts, build_feedback, build_parts, build_system
from ..config.compose import compose_train, validate
from ..config.resume import check_resume_config, check_saved_config, command_line_keys, config_on_resume, override
from ..errors import ConfigError, WriteError
from ..io.atomic import remove_stale_temporaries
from ..io.checkpoint import load_checkpoint
from ..io.checkpoint_schema import check_record
from ..io.reference_cache import reference_for
from ..io.run_folder import file_log, make_run_dir
from ..risk.distributed import DEFAULT_TIMEOUT_S, Communicator
from ..simulation.reference import ReferenceWarning, solve_reference, starts_line
from .run import TrainingRun
from .safeguard import Rejected
from .signals import GracefulStop

__all__ = ["train", "TrainResult", "reference_record", "solve_config_reference"]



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
        f, r, lab, s0 = self.final, self.reference, self.labels, self.start
        head = "Interrupted" if self.interrupted else "Trained"
        first = (f" (the first iterate: ρ(J) = {s0['risk']:.4g}, collision rate {100 * s0['collision_rate']:.3g} %)"
                 if {"risk", "collision_rate"} <= s0.keys() else "")
        verdict = "" if self.convergence is None else (
            f" {'Converged' if self.convergence.converged else 'Not converged'}: {self.convergence.criterion}; "
            f"returned iterate {self.best_iteration}"
            + (f", after {self.recoveries} {'recovery' if self.recoveries == 1 else 'recoveries'} from "
               "too-large steps" if self.recoveries else "") + ".")
        return (f"{head} {lab.get('system')} under {lab.get('risk')} for {self.iterations} GDA iterations "
                f"(N={lab.get('n_paths')} paths, {lab.get('dtype')}, {lab.get('device')}"
                f"{' x %d processes' % lab['world_size'] if lab.get('world_size', 1) > 1 else ''}) in "
                f"{self.wall_time_s:.1f} s. Final policy on the training paths: ρ(J) = {f['risk']:.4g}, "
                f"mean cost {f['mean_cost']:.4g}, collision rate {100 * f['collision_rate']:.3g} %{first}.{verdict} "
                f"Reference: terminal miss {r['miss_distance']:.3g} m, min clearance {r['min_clearance']:.3f} r"
                f"{'' if r['collision_free'] else ' (COLLIDES)'}. Outputs in {self.run_dir}: TensorBoard logs "
                f"in tb/ (tensorboard --logdir {self.run_dir / 'tb'}), checkpoint "
                f"{self.checkpoint if self.checkpoint else 'none'}. Evaluate on fresh paths with: "
                f"{self.evaluate_command or f'risk-control evaluate checkpoint={self.run_dir}'}")


def _say(console: bool):
    """A note for the run's log file (train.log), also on stderr clear of the progress bar when
    ``console`` (with the bar on: a run with it off keeps stderr for its one-line errors)."""
    def say(line: str) -> None:
        if console:
            tqdm.write(line, file=sys.stderr)
        file_log(line)
    return say


def solve_config_reference(cfg: DictConfig, system=None):
    """The reference solve that the config's ``reference`` group asks for, of ``system`` (default:
    ``cfg.system`` in float64 on the CPU): a :class:`~risk_control.simulation.reference.Reference`."""
    system = build_system(cfg.system) if system is None else system
    with warnings.catch_warnings():  # the record says whether it converged; the run logs it in one line
        warnings.simplefilter("ignore", ReferenceWarning)
        return solve_reference(system, continuation=tuple(float(s) for s in cfg.reference.continuation),
                               iterations=int(cfg.reference.iterations),
                               solver=str(OmegaConf.select(cfg, "reference.solver", default="lbfgs")))


def reference_verdict(record: dict) -> str | None:
    """One line when the reference solve did not pass its first-order test (None when it did, or
    for a record written before the test existed)."""
    if record.get("converged", True):
        return None
    return (f"reference: {record.get('solver', 'the solver')} did not converge (‖∇F‖ = "
            f"{record.get('gradient_norm', float('nan')):.3g} after {record.get('iterations', '?')} iterations, "
            f"{record.get('gradient_norm', float('nan')) / record.get('initial_gradient_norm', float('nan')):.2g} "
            "of its value at the last stage's start): v_ref is an iterate, not a solution")


def reference_record(ref) -> dict:
    """The reference solve as a checkpoint stores it (:meth:`Reference.record`)."""
    return ref.record()


def _check_resume(cfg: DictConfig, parts: Parts, resume: dict) -> None:
    if resume["system"] != parts.system.name:
        raise ConfigError(f"resume={cfg.resume}: the checkpoint's system is {resume['system']!r}, "
                          f"the config's is {parts.system.name!r}")
    check_resume_config(resume["config"], cfg, f"resume={cfg.resume}")
    _check_payload(cfg, parts, resume, "resume")


def _check_payload(cfg: DictConfig, parts: Parts, record: dict, command: str) -> None:
    """The checkpoint's payload against the schema, with this run's dimensions and feedback module."""
    check_record(record, OmegaConf.create(record["config"]), command, state_dim=parts.system.state_dim,
                 control_dim=parts.system.control_dim, feedback=build_feedback(cfg.get("policy"), parts.train_system))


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
    resume = load_checkpoint(cfg.resume) if cfg.get("resume") else None
    if resume is not None:  # the run's own saved config, with the command line's changes on top
        # checked as data first: a class it names is imported only if registered or named by this
        # command's own configs, and no interpolation in it is resolved
        saved = check_saved_config(resume["config"], f"resume={cfg.resume}", command=cfg)
        check_record(resume, saved, "resume")  # the payload as data: every key's type, shape, range
        cfg = config_on_resume(cfg, compose_train([override("resume", cfg.resume)]), resume["config"],
                               explicit=command_line_keys())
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
                result = _train(cfg, comm, stop, reference, resume)
            return result
        finally:  # interrupted ranks stop anywhere, so only a finished run waits for its peers
            comm.close(wait=result is not None and not result.interrupted)
    finally:
        torch.set_num_threads(threads)  # the thread count is process-wide: give the caller's back


def _train(cfg: DictConfig, comm: Communicator, stop: GracefulStop, reference: dict | None = None,
           resume: dict | None = None) -> TrainResult:
    """One run, from its parts to its result. It is one function past 60 lines because every write
    in its ``try`` shares one clean-up (the writer closed, the thread hook put back) and one path
    for a full disk; the iterations themselves are :func:`_iterate`."""
    began = time.perf_counter()
    parts = build_parts(cfg)
    if resume is not None:  # the checkpoint train() read
        _check_resume(cfg, parts, resume)
    warm = load_checkpoint(cfg.warm_start) if cfg.get("warm_start") and resume is None else None
    if warm is not None:
        _check_warm_start(cfg, parts, warm)
    run_dir = Path(cfg.output_dir)
    labels = {"system": parts.system.name, "risk": repr(parts.risk), "n_paths": int(cfg.scenarios.n_paths),
              "dtype": cfg.scenarios.dtype, "device": str(parts.device), "rank": comm.rank,
              "world_size": comm.world_size, "method": str(cfg.algorithm.method)}
    writer = _open_writer(run_dir, comm, resume)
    previous_hook = threading.excepthook
    threading.excepthook = _quiet_writer_thread(previous_hook)
    failed: OSError | None = None
    run: TrainingRun | None = None
    final: dict[str, float] = {}
    checkpoint: Path | None = None
    interrupted = False
    try:
        origin = resume if resume is not None else warm
        if origin is not None:
            reference = origin["reference"]
        elif reference is None:  # solved once per system and settings, then read from the cache
            say = _say(bool(cfg.logging.progress) and comm.is_main)
            reference = reference_for(cfg, parts.system,
                                      lambda: reference_record(solve_config_reference(cfg, parts.system)), say=say)
            for line in (starts_line(reference), reference_verdict(reference)):
                if line is not None:
                    say(line)
        run = TrainingRun(cfg, parts, run_dir, writer, reference, resume, comm, warm)
        run.log.start(None if resume is None else int(resume["iteration"]))
        stop.deferring = True  # from here a signal ends the iteration in progress, then the run
        stopped, checkpoint = _iterate(run, cfg, comm, stop)
        if stopped:  # every rank agreed to stop after this iteration
            interrupted = True
            final = {k: run.metrics[k] for k in ("risk", "mean_cost", "collision_rate") if k in run.metrics}
            checkpoint = run.save("last.pt", interrupted=True)
        else:
            final = run.select()
            run.verdict = run.tracker.verdict(run.stopped_early, stalled=run.stalled)
            run.metrics = dict(final)
            run.log_figures(run.final_costs, run.iteration)
            checkpoint = run.save("final.pt")  # the last collective: rank 0's remaining writes keep no one waiting
            run.log.final(final, run.iteration, run.verdict, run.returned_iteration, run.tracker.recoveries,
                          run.history["grad_norm"])
    except KeyboardInterrupt:
        interrupted = True
        if run is not None:
            final = {k: run.metrics[k] for k in ("risk", "mean_cost", "collision_rate") if k in run.metrics}
            # see the module docstring: the ranks may be mid-collective; and a half-done step is no state
            if not comm.distributed and not run.mid_step:
                checkpoint = run.save("last.pt", interrupted=True)
            elif checkpoint is None and run.saved_iteration is not None:  # the loop's last periodic one
                checkpoint = run_dir / "checkpoints" / "last.pt"
    except OSError as error:  # TensorBoard's event file or a figure: disk full, a file-size limit
        failed = error
    finally:
        if writer is not None:
            try:
                writer.close()
            except OSError as error:
                failed = failed or error
            threading.excepthook = previous_hook
    if failed is not None:
        kept = (f"checkpoints/last.pt (iteration {run.saved_iteration}) is kept" if run is not None
                and run.saved_iteration is not None else "no checkpoint was written")
        raise WriteError(run_dir / "tb", f"the run's logs could not be written ({failed.strerror or failed}); {kept}")
    return _result(run, run_dir, checkpoint, final, interrupted, reference, time.perf_counter() - began, labels,
                   stop.signum if interrupted else None)


def _result(run: TrainingRun | None, run_dir: Path, checkpoint: Path | None, final: dict[str, float],
            interrupted: bool, reference: dict | None, wall_time_s: float, labels: dict,
            stop_signal: int | None) -> TrainResult:
    """The :class:`TrainResult` of a run (``run`` None: stopped before its state was built)."""
    tracker = run.tracker if run is not None else None
    return TrainResult(run_dir=run_dir, checkpoint=checkpoint, iterations=run.iteration if run else 0,
                       final=final, history=run.history if run else {}, interrupted=interrupted,
                       reference={k: v for k, v in (reference or {}).items() if not isinstance(v, Tensor)},
                       wall_time_s=wall_time_s, labels=labels, stop_signal=stop_signal,
                       convergence=run.verdict if run is not None else None,
                       start=dict(tracker.start) if tracker else {},
                       best_iteration=run.returned_iteration if run else -1,
                       recoveries=tracker.recoveries if tracker else 0,
                       gradient_evaluations=(len(run.history["risk"]) + tracker.recoveries) if run else 0,
                       times=list(run.times) if run else [],
                       rejected_at=list(tracker.rejected_at) if tracker else [])


def _open_writer(run_dir: Path, comm: Communicator, resume: dict | None) -> SummaryWriter | None:
    """Rank 0 makes the run directory, removes a killed predecessor's half-written checkpoint files
    and opens the TensorBoard writer of ``run_dir/tb``; other ranks write nothing (None). A resume
    from iteration k drops the steps >= k that were logged after its checkpoint."""
    if not comm.is_main:
        return None
    make_run_dir(run_dir, "output_dir")
    remove_stale_temporaries(run_dir / "checkpoints")
    purge_step = None
    if resume is not None:
        purge_step = int(resume["iteration"])
        _wait_for_a_later_second(run_dir / "tb")
    return SummaryWriter(log_dir=str(run_dir / "tb"), purge_step=purge_step)


def _iterate(run: TrainingRun, cfg: DictConfig, comm: Communicator, stop: GracefulStop) -> tuple[bool, Path | None]:
    """The iterations: until the budget, the stopping rule, a safeguard that gave up on a finite
    best iterate, or a stop that every rank agreed on. A rejected step is undone (``run.recover``).
    Returns whether it was stopped, and the last checkpoint it wrote (None if none)."""
    total, log = int(cfg.algorithm.iterations), cfg.logging
    checkpoint = None
    loop_began = time.perf_counter() - (run.times[-1] if run.times else 0.0)
    # The budget is a bound, not a goal (the stopping rule ends a settled run sooner): the bar counts
    # iterations against it, with no ETA, and says where the stopping rule stands.
    with tqdm(total=None, initial=min(run.iteration, total), disable=not (log.progress and comm.is_main),
              desc=str(cfg.algorithm.method).upper(), unit="it", dynamic_ncols=True,
              bar_format=f"{{desc}}: {{n_fmt}} it (≤ {total:,}) [{{elapsed}}, {{rate_fmt}}{{postfix}}]") as bar:
        while run.iteration < total and not run.stopped_early and run.stalled is None:
            if _stop_requested(stop, comm):
                return True, checkpoint
            run.set_step_sizes()
            iteration = run.iteration
            try:
                step = run.method.step(run.oracle, run.cost_oracle)
                run.check_step(step)
            except Rejected as rejected:
                run.recover(str(rejected), iteration, finite=rejected.finite)
                continue
            run.record_step(step, time.perf_counter() - loop_began)
            done = run.iteration
            run.metrics = step.scalars()
            run.stopped_early = run.tracker.converged()
            if log.figure_every and done % int(log.figure_every) == 0 and done < total:
                run.log_figures(step.costs, done)
            if log.checkpoint_every and done % int(log.checkpoint_every) == 0:
                checkpoint = run.save("last.pt")
            bar.set_postfix_str(f"ρ(J)={step.risk:.4g} |g|={step.grad_norm:.3g} "
                                f"coll={100 * step.collision_rate:.2f}% | {stopping_status(run.tracker)}",
                                refresh=False)
            bar.update(1)
    return False, checkpoint


def stopping_status(tracker) -> str:
    """Where the stopping rule stands, for the progress bar: filling its window, or how much the
    training ρ moved over the window against the bound that stops the run."""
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
    return f"stop: Δρ {100 * change:.3g}% over {window} it (stops < {100 * tracker.rtol:g}%)"


def _quiet_writer_thread(previous):
    """A thread hook that drops the OSError of TensorBoard's writer thread (disk full): the
    writer raises it again in this thread at its next call, where it ends the run in one line."""
    def hook(args) -> None:
        if not (isinstance(args.exc_value, OSError) and type(args.thread).__name__ == "_AsyncWriterThread"):
            previous(args)
    return hook


def _check_warm_start(cfg: DictConfig, parts: Parts, warm: dict) -> None:
    """A warm start needs the same system class and shapes; the rest (obstacles, steps sizes,
    risk measure) may differ: that is what a retraining changes."""
    where = f"warm_start={cfg.warm_start}"
    check_record(warm, check_saved_config(warm["config"], where, command=cfg), "warm_start")
    if warm["system"] != parts.system.name:
        raise ConfigError(f"{where}: the checkpoint's system is {warm['system']!r}, the config's is "
                          f"{parts.system.name!r}")
    for key, value in (("system.steps", int(cfg.system.steps)), ("scenarios.n_paths", int(cfg.scenarios.n_paths))):
        saved = OmegaConf.select(OmegaConf.create(warm["config"]), key)
        if saved is not None and int(saved) != value:
            raise ConfigError(f"{where}: {key}={value} differs from the checkpoint's {saved}; the saved "
                              "policy and ζ have its shape")
    _check_payload(cfg, parts, warm, "warm_start")


def _stop_requested(stop: GracefulStop, comm: Communicator) -> bool:
    """Whether to stop before the next iteration; under torchrun the ranks agree (one tiny
    all-reduce), so that all of them stop after the same iteration and can gather ζ to save it."""
    if not comm.distributed:
        return stop.signum is not None
    # The answer is the reduced flag alone, the same on every rank: a signal that lands on this
    # rank after its own flag was read is counted at the next iteration, not now (deciding on the
    # local stop.signum here let one rank stop while its peer stepped on, and both waited out
    # the collective timeout).
    flag = int(comm.all_reduce_max(torch.tensor([stop.signum or 0], device=comm.device))[0])
    if flag:
        stop.signum = stop.signum or flag
    return flag != 0
