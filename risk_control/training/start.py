"""Where a run starts from: a fresh start at the reference solve, a resume, or a warm start.

:func:`resumed_config` reads ``resume=``'s checkpoint as data and puts the command line's
changes on top of its saved config; :func:`check_resume` checks it against the run's parts, and
:func:`warm_start` reads and checks ``warm_start=``'s, before any of it is used. Both come back
as the typed :class:`~risk_control.io.record.Checkpoint`. :func:`solve_config_reference`
is the deterministic solve a fresh run starts from, and :func:`reference_verdict` its one-line
warning when it did not converge.
"""
from __future__ import annotations

import math
import warnings

from omegaconf import DictConfig, OmegaConf

from ..config.builders import Parts, build_feedback, build_system
from ..config.compose import check_file_values, compose_train
from ..config.resume import check_resume_config, check_saved_config, command_line_keys, config_on_resume, override
from ..errors import ConfigError
from ..io.checkpoint import load_checkpoint
from ..io.checkpoint_schema import check_record
from ..io.record import Checkpoint
from ..simulation.reference import Reference, ReferenceWarning, solve_reference
from ..systems.limits import limits_text

__all__ = ["resumed_config", "check_resume", "warm_start", "solve_config_reference", "reference_record",
           "reference_verdict", "limits_line"]


def resumed_config(cfg: DictConfig) -> tuple[DictConfig, Checkpoint | None]:
    """The config to run and ``resume=``'s checkpoint record (None without ``resume``).

    The record is checked as data first: a class its config names is imported only if registered
    or named by this command's own configs, no interpolation in it is resolved, and every key of
    its payload has its type, shape and range."""
    if not cfg.get("resume"):
        return cfg, None
    record = load_checkpoint(cfg.resume)
    saved = check_saved_config(record["config"], f"resume={cfg.resume}", command=cfg)
    check_file_values(saved, f"resume={cfg.resume}: the checkpoint's")
    resume = check_record(record, saved, "resume")
    cfg = config_on_resume(cfg, compose_train([override("resume", cfg.resume)]), resume.config,
                           explicit=command_line_keys())
    return cfg, resume


def check_resume(cfg: DictConfig, parts: Parts, resume: Checkpoint) -> None:
    """The resumed checkpoint is of this system, its config allows the changes, its payload fits."""
    if resume.system != parts.system.name:
        raise ConfigError(f"resume={cfg.resume}: the checkpoint's system is {resume.system!r}, "
                          f"the config's is {parts.system.name!r}")
    check_resume_config(resume.config, cfg, f"resume={cfg.resume}")
    _check_payload(cfg, parts, resume, "resume")


def warm_start(cfg: DictConfig, parts: Parts) -> Checkpoint | None:
    """``warm_start=``'s checkpoint, checked (None without one). A warm start needs the same
    system class and shapes; the rest (obstacles, steps sizes, risk measure) may differ: that is
    what a retraining changes."""
    if not cfg.get("warm_start"):
        return None
    where = f"warm_start={cfg.warm_start}"
    record = load_checkpoint(cfg.warm_start)
    saved = check_saved_config(record["config"], where, command=cfg)
    check_file_values(saved, f"{where}: the checkpoint's")
    warm = check_record(record, saved, "warm_start")
    if warm.system != parts.system.name:
        raise ConfigError(f"{where}: the checkpoint's system is {warm.system!r}, the config's is "
                          f"{parts.system.name!r}")
    for key, value in (("system.steps", int(cfg.system.steps)), ("scenarios.n_paths", int(cfg.scenarios.n_paths))):
        saved = OmegaConf.select(warm.settings, key)
        if saved is not None and int(saved) != value:
            raise ConfigError(f"{where}: {key}={value} differs from the checkpoint's {saved}; the saved "
                              "policy and ζ have its shape")
    _check_payload(cfg, parts, warm, "warm_start")
    return warm


def _check_payload(cfg: DictConfig, parts: Parts, checkpoint: Checkpoint, command: str) -> None:
    """The checkpoint's payload against the schema, with this run's dimensions and feedback module."""
    check_record(checkpoint, checkpoint.settings, command, state_dim=parts.system.state_dim,
                 control_dim=parts.system.control_dim, feedback=build_feedback(cfg.get("policy"), parts.train_system))


def solve_config_reference(cfg: DictConfig, system=None) -> Reference:
    """The reference solve that the config's ``reference`` group asks for, of ``system`` (default:
    ``cfg.system`` in float64 on the CPU)."""
    system = build_system(cfg.system) if system is None else system
    with warnings.catch_warnings():  # the record says whether it converged; the run logs it in one line
        warnings.simplefilter("ignore", ReferenceWarning)
        return solve_reference(system, continuation=tuple(float(s) for s in cfg.reference.continuation),
                               iterations=int(cfg.reference.iterations),
                               solver=str(OmegaConf.select(cfg, "reference.solver", default="lbfgs")))


def reference_record(reference: Reference) -> dict:
    """The reference solve as checkpoints, the cache and the study's stage files store it."""
    return reference.record()


def limits_line(system, feedforward) -> tuple[str, bool] | None:
    """(one line, whether it is a warning) on the system's control limits: which they are, and
    whether v_ref (S, m) leaves them (a reference solved without them, e.g. a warm start's: training
    then starts from it saturated); None for a system without limits."""
    limits = system.control_limits
    if limits is None:
        return None
    box = limits.double().cpu()
    v = feedforward.detach().double().cpu()
    outside = (v < box[:, 0]) | (v > box[:, 1])
    text = f"control limits: {limits_text(box, system.control_names)} (the simulators apply u clipped into them)"
    if not bool(outside.any()):
        return text, False
    steps = int(outside.any(1).sum())
    return (f"{text}; v_ref leaves them at {steps} of {v.shape[0]} steps (solved without them): "
            "training starts from it saturated", True)


def constraint_line(cfg) -> str | None:
    """A warning when a chance constraint's tail holds fewer than 10 training paths (ε N < 10): the
    constraint then holds on the training paths more often than on fresh ones (docs/method.md §7)."""
    c = cfg.get("constraint")
    if c is None:
        return None
    probability, n_paths = float(c.probability), int(cfg.scenarios.n_paths)
    if probability * n_paths >= 10:
        return None
    return (f"constraint.probability={probability:g} puts {probability * n_paths:.3g} of the {n_paths} "
            f"training paths in the constraint's tail; on fresh paths the collision rate can exceed it: "
            f"scenarios.n_paths >= {math.ceil(10 / probability)} gives it 10")


def reference_verdict(record: dict) -> str | None:
    """One line when the reference solve did not pass its first-order test (None when it did, or
    for a record written before the test existed)."""
    if record.get("converged", True):
        return None
    return (f"reference: {record.get('solver', 'the solver')} did not converge (‖∇F‖ = "
            f"{record.get('gradient_norm', float('nan')):.3g} after {record.get('iterations', '?')} iterations, "
            f"{record.get('gradient_norm', float('nan')) / record.get('initial_gradient_norm', float('nan')):.2g} "
            "of its value at the last stage's start): v_ref is an iterate, not a solution")
