"""The training loop: config → parts → GDA iterations → TensorBoard logs and checkpoints.

The loop is the only code that changes a run's :class:`~risk_control.training.state.TrainingState`:
it builds the state from the :class:`~risk_control.training.problem.TrainingProblem` (and a
resumed or warm-start checkpoint), steps it, undoes rejected steps through the
:class:`~risk_control.training.safeguard.Safeguard`, selects the returned iterate and hands the
state to the :class:`~risk_control.training.writer.RunWriter` to save.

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

Under ``torchrun --nproc_per_node=K`` each rank draws and simulates only its
contiguous shard of the N paths (:mod:`risk_control.risk.communicator`); GDA all-reduces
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
import logging
import math
import sys
import threading
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from tqdm.auto import tqdm

from ..algorithms.constraint import ChanceConstraint
from ..algorithms.methods import make_method
from ..algorithms.schedule import scale_steps
from ..config.builders import Parts, build_parts
from ..config.compose import validate
from ..engines.compiled import take_compile_notes
from ..errors import WriteError
from ..io.checkpoint import restore_rng_state
from ..io.record import Checkpoint
from ..io.reference_cache import reference_for
from ..io.run_folder import file_log
from ..risk import DEFAULT_TIMEOUT_S, Communicator
from ..simulation.reference import Reference, starts_line
from .problem import TrainingProblem
from .result import TrainResult, train_result
from .safeguard import Rejected, Safeguard, check_state, stopping_status
from .signals import GracefulStop, stop_requested
from .start import (
    check_resume,
    constraint_line,
    limits_line,
    reference_record,
    reference_verdict,
    resumed_config,
    solve_config_reference,
    warm_start,
)
from .state import SCALARS, History, TrainingState
from .writer import RunWriter, quiet_writer_thread

__all__ = ["train"]


def train(cfg: DictConfig, reference: dict | None = None) -> TrainResult:
    """Run GDA as the config says; returns a :class:`TrainResult`. Raises ConfigError on bad input.

    ``reference``: a solved reference's record (:meth:`Reference.record`) to start from instead
    of the config's solve. SIGINT / SIGTERM stop cleanly after the current iteration (see the
    module docstring): ``last.pt`` is written, TensorBoard flushed and closed, and the result has
    ``interrupted=True`` and ``stop_signal``. A KeyboardInterrupt raised inside an iteration
    saves ``last.pt`` too, unless the step had begun changing the state.
    Raises :class:`~risk_control.training.safeguard.TrainingDiverged` on non-finite numbers.
    """
    cfg, resume = resumed_config(cfg)  # the run's own saved config, with the command line's changes on top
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


def _say(console: bool):
    """A note for the run's log file (train.log), also on stderr clear of the progress bar when
    ``console`` (with the bar on: a run with it off keeps stderr for its one-line errors)."""
    def say(line: str) -> None:
        if console:
            tqdm.write(line, file=sys.stderr)
        file_log(line)
    return say


def _warn(line: str) -> None:
    tqdm.write(line, file=sys.stderr)
    file_log(line, logging.WARNING)


def _reference(cfg: DictConfig, parts: Parts, comm: Communicator, origin: Checkpoint | None,
               given: dict | None) -> dict:
    """The reference record the run starts from: a checkpoint's, the caller's, or the cache's solve."""
    if origin is not None:
        return origin.reference
    if given is not None:
        return given
    say = _say(bool(cfg.logging.progress) and comm.is_main)  # solved once per system and settings, then cached
    record = reference_for(cfg, parts.system, lambda: reference_record(solve_config_reference(cfg, parts.system)),
                           say=say)
    for line in (starts_line(record), reference_verdict(record)):
        if line is not None:
            say(line)
    return record


def _train(cfg: DictConfig, comm: Communicator, stop: GracefulStop, reference: dict | None = None,
           resume: Checkpoint | None = None) -> TrainResult:
    """One run, from its parts to its result. It is one function past 60 lines because every write
    in its ``try`` shares one clean-up (the writer closed, the thread hook put back) and one path
    for a full disk; the iterations themselves are :func:`_iterate`."""
    began = time.perf_counter()
    parts = build_parts(cfg)
    if resume is not None:  # the checkpoint train() read
        check_resume(cfg, parts, resume)
    warm = warm_start(cfg, parts) if resume is None else None
    run_dir = Path(cfg.output_dir)
    labels = {"system": parts.system.name, "risk": repr(parts.risk), "n_paths": int(cfg.scenarios.n_paths),
              "dtype": cfg.scenarios.dtype, "device": str(parts.device), "rank": comm.rank,
              "world_size": comm.world_size, "method": str(cfg.algorithm.method),
              **({"constraint": float(cfg.constraint.probability)} if cfg.get("constraint") is not None else {})}
    writer = RunWriter(run_dir, cfg, parts, comm, resume)
    previous_hook = threading.excepthook
    threading.excepthook = quiet_writer_thread(previous_hook)
    failed: OSError | None = None
    state: TrainingState | None = None
    final: dict[str, float] = {}
    checkpoint: Path | None = None
    interrupted = False
    try:
        reference = _reference(cfg, parts, comm, resume if resume is not None else warm, reference)
        problem = TrainingProblem(cfg, parts, Reference.from_record(reference), comm)
        writer.start(problem.reference, reference, None if resume is None else resume.iteration)
        state, base_lrs = _initial_state(problem, resume, warm)
        if (limits := limits_line(problem.system, problem.reference.feedforward)) is not None and comm.is_main:
            (_warn if limits[1] else _say(bool(cfg.logging.progress)))(limits[0])
        if (tail := constraint_line(cfg)) is not None and comm.is_main:
            _warn(tail)
        if problem.start_gain is not None and comm.is_main:   # algorithm.initial_gain=linearised
            (_say(bool(cfg.logging.progress)) if problem.start_gain.converged else _warn)(problem.start_gain.summary())
        stop.deferring = True  # from here a signal ends the iteration in progress, then the run
        stopped, checkpoint = _iterate(problem, state, writer, base_lrs, stop)
        if stopped:  # every rank agreed to stop after this iteration
            interrupted = True
            final = _last_figures(state)
            checkpoint = writer.save(state, "last.pt", interrupted=True)
        else:
            final = _select(problem, state)
            state.verdict = state.safeguard.tracker.verdict(state.stopped_early, stalled=state.stalled)
            state.metrics = dict(final)
            if cfg.logging.figure_every is not None:  # null: no figures
                writer.log.figures(state.policy, problem.noise, state.final_costs, state.iteration)
            # the last collective: rank 0's remaining writes keep no one waiting
            checkpoint = writer.save(state, "final.pt")
            writer.log.final(final, state.iteration, state.verdict, state.returned_iteration,
                             state.safeguard.tracker.recoveries, state.history.scalars["grad_norm"])
    except KeyboardInterrupt:
        interrupted = True
        if state is not None:
            final = _last_figures(state)
            # see the module docstring: the ranks may be mid-collective; and a half-done step is no state
            if not comm.distributed and not state.mid_step:
                checkpoint = writer.save(state, "last.pt", interrupted=True)
            elif checkpoint is None and writer.saved_iteration is not None:  # the loop's last periodic one
                checkpoint = run_dir / "checkpoints" / "last.pt"
    except OSError as error:  # TensorBoard's event file or a figure: disk full, a file-size limit
        failed = error
    finally:
        if writer.summary is not None:
            try:
                writer.close()
            except OSError as error:
                failed = failed or error
            threading.excepthook = previous_hook
    if failed is not None:
        kept = (f"checkpoints/last.pt (iteration {writer.saved_iteration}) is kept" if state is not None
                and writer.saved_iteration is not None else "no checkpoint was written")
        raise WriteError(run_dir / "tb", f"the run's logs could not be written ({failed.strerror or failed}); {kept}")
    return train_result(state, run_dir, checkpoint, final, interrupted, reference, time.perf_counter() - began, labels,
                   stop.signum if interrupted else None)


def _last_figures(state: TrainingState) -> dict[str, float]:
    return {k: state.metrics[k] for k in ("risk", "mean_cost", "collision_rate") if k in state.metrics}


def _initial_state(problem: TrainingProblem, resume: Checkpoint | None,
                   warm: Checkpoint | None) -> tuple[TrainingState, list[float]]:
    """The state at the run's first iteration (fresh at (v_ref, Λ₀), resumed, or warm-started)
    and the configured step of each scheduled group, which the schedule and the safeguard scale."""
    cfg, comm, a = problem.cfg, problem.comm, problem.cfg.algorithm
    policy = problem.initial_policy(resume if resume is not None else warm, resumed=resume is not None)
    problem.draw_noise()
    start, stop = problem.shard
    groups = policy.parameter_groups(a.get("eta_feedforward"), a.get("eta_gain"))
    method = make_method(str(a.method), policy, problem.parts.optimizer, groups, problem.parts.risk, stop - start,
                         beta=float(a.beta), gamma=float(a.gamma), beta_scale=str(a.beta_scale), communicator=comm,
                         cost_oracle=lambda: problem.costs(policy), threshold_lr=float(a.ru_threshold_lr))
    if cfg.get("constraint") is not None:  # ξ and μ: the chance constraint's players
        c = cfg.constraint
        beta = None if c.get("beta") is None else float(c.beta)
        method.constraint = ChanceConstraint(float(c.probability), stop - start, beta=beta,
                                             penalty=float(c.penalty), like=policy.feedforward, communicator=comm,
                                             integral=float(c.integral))
    v_scale, gain_scale = problem.step_scales(policy)
    if v_scale is not None or gain_scale is not None:
        params = list(policy.params())
        scale_steps(method.optimizer, params, [v_scale if v_scale is not None else torch.ones_like(params[0])]
                    + gain_scale)
    # the configured steps, before any loaded optimizer state replaces the groups' lr
    base_lrs = [float(g["lr"]) for g in method.optimizer.param_groups[:method.step_groups]]
    state = TrainingState(policy, method, Safeguard(cfg.algorithm, comm, problem.shard), History())
    if resume is not None:
        method.load_state_dict(resume.method_state(start, stop))
        state.history = History.from_checkpoint(resume)
        if resume.trainer is not None:
            state.safeguard.load_state_dict(resume.trainer, like=policy.feedforward)
        if resume.rng is not None:
            restore_rng_state(resume.rng)
    elif warm is not None:
        method.load_state_dict(warm.method_state(start, stop), iteration=0)
    with torch.no_grad():  # every rank starts from rank 0's u_0, whatever rounding its own solve had
        for tensor in (*policy.params(), *policy.buffers()):
            comm.broadcast_(tensor)
    return state, base_lrs


# ------------------------------------------------------------------ the iterations
def _set_step_sizes(problem: TrainingProblem, state: TrainingState, base_lrs: list[float]) -> None:
    """Every scheduled group's lr = its configured step × the schedule's factor × the safeguard's shrink."""
    factor = problem.schedule_factor(state.iteration)
    for group, base in zip(state.method.optimizer.param_groups, base_lrs):
        group["lr"] = base * factor * state.safeguard.tracker.lr_scale


def _oracles(problem: TrainingProblem, state: TrainingState):
    """The gradient and cost oracles of one step: the gradient oracle's iterate is checked by the
    safeguard (:class:`Rejected`) and observed by its tracker before the step may use it."""
    say = _say(bool(problem.cfg.logging.progress) and problem.comm.is_main)

    def gradient(weights: Tensor):
        rollout = problem.gradient(state.policy, weights)
        for line in take_compile_notes():   # algorithm.engine=compiled: each graph's one-off compile, timed
            say(line)
        n_total, constraint, term = state.method.n_total, state.method.constraint, None
        if constraint is not None:  # G_n, its gradient with the weights μ̂_n ξ_n, and the merit's term
            term = problem.constraint_gradient(state.policy, rollout, constraint, state.method.risk, n_total)
        risk = state.safeguard.check_iterate(rollout, state.policy, state.method.risk, n_total, term)
        start = state.safeguard.start_figures(rollout, risk, n_total)  # the first iterate: unless resumed or warm
        # the tracker keeps, selects and stops on ρ, or with a constraint on the merit ρ + c·max(0, CVaR_ε(G))
        state.safeguard.tracker.observe(state.iteration, risk if term is None else risk + term, state.snapshot, start)
        state.mid_step = True
        return rollout

    return gradient, lambda: problem.costs(state.policy)


def _recover(problem: TrainingProblem, state: TrainingState, writer: RunWriter, reason: str, iteration: int,
             finite: bool = False) -> None:
    """Back to the best iterate with smaller steps, going on at ``iteration`` (the iterations
    already logged stay: the count is of steps taken). Without a recovery left: TrainingDiverged;
    but a ``finite`` rejection in a run that has improved on its start goes back to the best
    iterate and ends the run there (``stalled``): what it learned is kept."""
    tracker = state.safeguard.tracker
    try:
        tracker.recover(lambda snapshot: state.restore(snapshot, iteration))
    except RuntimeError:
        if not (finite and tracker.best_state is not None and tracker.best_iteration > 0):
            raise state.safeguard.divergence(reason, iteration, problem.cfg.algorithm.eta,
                                             writer.saved_iteration) from None
        state.restore(copy.deepcopy(tracker.best_state), iteration)
        state.stalled = (f"{tracker.failures} steps in a row were undone with no better iterate "
                         f"between them (the last: {reason})")
        _warn(f"iteration {state.iteration}: {state.stalled}; the run ends at its best iterate")
        return
    writer.log.recovery(tracker.recoveries, state.iteration)
    _warn(f"iteration {state.iteration}: {reason}; back to iteration {tracker.best_iteration} with "
          f"the steps × {tracker.lr_scale:g} (recovery {tracker.failures} of "
          f"{tracker.max_recoveries} in a row, {tracker.recoveries} in all)")


def _iterate(problem: TrainingProblem, state: TrainingState, writer: RunWriter, base_lrs: list[float],
             stop: GracefulStop) -> tuple[bool, Path | None]:
    """The iterations: until the budget, the stopping rule, a safeguard that gave up on a finite
    best iterate, or a stop that every rank agreed on. A rejected step is undone (:func:`_recover`).
    Returns whether it was stopped, and the last checkpoint it wrote (None if none)."""
    cfg, comm = problem.cfg, problem.comm
    total, log = int(cfg.algorithm.iterations), cfg.logging
    checkpoint = None
    gradient, costs = _oracles(problem, state)
    loop_began = time.perf_counter() - (state.history.times[-1] if state.history.times else 0.0)
    # The budget is a bound, not a goal (the stopping rule ends a settled run sooner): the bar counts
    # iterations against it, with no ETA, and says where the stopping rule stands.
    with tqdm(total=None, initial=min(state.iteration, total), disable=not (log.progress and comm.is_main),
              desc=str(cfg.algorithm.method).upper(), unit="it", dynamic_ncols=True,
              bar_format=f"{{desc}}: {{n_fmt}} it (≤ {total:,}) [{{elapsed}}, {{rate_fmt}}{{postfix}}]") as bar:
        while state.iteration < total and not state.stopped_early and state.stalled is None:
            if stop_requested(stop, comm):
                return True, checkpoint
            _set_step_sizes(problem, state, base_lrs)
            iteration = state.iteration
            try:
                step = state.method.step(gradient, costs)
                check_state(state.method.zeta, state.policy, step.scalars(), SCALARS,  # ζ, (ξ,) u and scalars finite
                            state.method.constraint)
                state.mid_step = False
            except Rejected as rejected:
                _recover(problem, state, writer, str(rejected), iteration, finite=rejected.finite)
                continue
            scalars = step.scalars()  # built first: the history grows whole
            state.history.append(scalars, time.perf_counter() - loop_began)
            writer.log.step(step, scalars, state.safeguard.tracker.best_risk,
                            state.method.optimizer.param_groups[0]["lr"])
            done = state.iteration
            state.metrics = step.scalars()
            state.stopped_early = state.safeguard.tracker.converged()
            if log.figure_every and done % int(log.figure_every) == 0 and done < total:
                writer.log.figures(state.policy, problem.noise, step.costs, done)
            if log.checkpoint_every and done % int(log.checkpoint_every) == 0:
                checkpoint = writer.save(state, "last.pt")
            bar.set_postfix_str(f"ρ(J)={step.risk:.4g} |g|={step.grad_norm:.3g} "
                                f"coll={100 * step.collision_rate:.2f}% | {stopping_status(state.safeguard.tracker)}",
                                refresh=False)
            bar.update(1)
    return False, checkpoint


def _select(problem: TrainingProblem, state: TrainingState) -> dict[str, float]:
    """The returned policy: the final iterate, or (selection ``best``) the iterate of lowest
    training ρ, u_0 included; returns its figures on the training paths."""
    risk, n_total, tracker = state.method.risk, state.method.n_total, state.safeguard.tracker
    constraint = state.method.constraint
    final, state.final_costs = problem.training_figures(state.policy, risk, n_total, constraint)
    state.returned_iteration = state.iteration
    # the tracker itself stays as the iterations left it, so that a resume goes on exactly
    blown = not math.isfinite(final["risk"])  # the last step was never checked: the safeguard's job too
    better = tracker.selection == "best" and tracker.best_risk < final.get("merit", final["risk"])
    if tracker.best_state is not None and (blown or better):
        state.returned_iteration = tracker.best_iteration
        # a resume goes on from the last iterate (policy, optimizer, ζ), not from the selected one
        state.last_policy = {k: v.detach().clone() for k, v in state.policy.state_dict().items()}
        state.policy.load_state_dict(tracker.best_state["policy"])
        final, state.final_costs = problem.training_figures(state.policy, risk, n_total, constraint)
    return final
