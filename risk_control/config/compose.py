"""From the command line to a checked config: composition, resolvers, validation.

:func:`compose_train` composes conf/train.yaml with overrides, as the scripts do.
:func:`validate` checks a training config and :func:`validate_evaluation` an evaluation config
before any simulation, against the schemas of :mod:`risk_control.config.schema` (every key with
its type and range, see :mod:`risk_control.config.fields`), then what only the constructors can see,
then the memory the run needs. Both raise :class:`ConfigError` with a one-line message that
names the full key, the value and the bound, e.g. ``scenarios.n_paths=-3 must be a positive
integer`` or ``algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, ...``.

The builders (:mod:`risk_control.config.builders`), the schemas and the resume policy
(:mod:`risk_control.config.resume`) live in their own modules.
"""
from __future__ import annotations

import functools
import importlib.util
import math
import os
import uuid
from pathlib import Path
from typing import Iterable

import torch
from omegaconf import DictConfig, OmegaConf

from ..errors import ConfigError
from ..risk import CVaR
from ..systems.base import System
from . import memory
from .builders import (
    DTYPES,
    build_optimizer,
    build_risk,
    build_system,
    one_line,
)
from .check import check
from .schema import EVALUATE_SCHEMA, TRAIN_SCHEMA

__all__ = ["validate", "validate_evaluation", "resume_directory", "checkpoint_paths", "check_evaluation_memory",
           "compose_train", "register_resolvers", "run_token", "CONF_DIR"]



# ----------------------------------------------------------------- resolvers
@functools.lru_cache(maxsize=None)
def run_token() -> str:
    """A short token drawn once per process, so two runs started in the same second differ:
    the pid (distinct on one host) in hex, then 4 random hex digits (for hosts sharing a disk)."""
    return f"{os.getpid():x}{uuid.uuid4().hex[:4]}"


def resume_directory(resume: str | None, default: str) -> str:
    """The run directory a resumed run writes to: that of its checkpoint (``<run>/checkpoints/*.pt``
    or ``<run>``), so that it continues the run's TensorBoard logs and checkpoints; ``default``
    when not resuming, or when the checkpoint is not inside a run directory (or missing: the
    trainer's load then says so)."""
    if not resume:
        return default
    from ..errors import CheckpointError
    from ..io.checkpoint import resolve_checkpoint_path, run_directory

    try:
        found = run_directory(resolve_checkpoint_path(resume))
    except CheckpointError:
        return default
    return str(found) if found is not None else default


def _conf_dir() -> Path:
    """The configs' folder: conf/ of the source checkout this package was imported from (a
    checkout, or an editable install of one), else the installed package data ``risk_control.conf``."""
    root = Path(__file__).resolve().parents[2]  # risk_control/config/compose.py -> the checkout
    if (root / "pyproject.toml").is_file() and (root / "conf" / "train.yaml").is_file():
        return root / "conf"
    spec = importlib.util.find_spec("risk_control.conf")
    if spec is None or not spec.origin:
        raise ImportError("risk_control's configs are missing: neither conf/ beside the package nor the "
                          "package data risk_control.conf (reinstall with pip install .)")
    return Path(spec.origin).resolve().parent


CONF_DIR = _conf_dir()


def compose_train(overrides: Iterable[str]) -> DictConfig:
    """conf/train.yaml with ``overrides``, as ``scripts/train.py`` would compose it (without the
    ``hydra`` node, so pass ``output_dir=...``): inside a running Hydra app through its search
    path, elsewhere from :data:`CONF_DIR`."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_resolvers()
    if GlobalHydra.instance().is_initialized():
        return compose("train", overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=list(overrides))


def config_groups(*groups: str) -> str:
    """``group: option, option`` per line for the named config groups of :data:`CONF_DIR`: what a
    script's ``--help`` lists (``${config_groups:system,risk}``), so that train.py's help does not
    offer reproduce.py's groups, which Hydra's own list would, as they share conf/."""
    return "\n".join(f"{g}: {', '.join(sorted(p.stem for p in (CONF_DIR / g).glob('*.yaml')))}" for g in groups)


def register_resolvers() -> None:
    """Register ``${unique:}`` (see :func:`run_token`), ``${resume_dir:resume,default}`` (see
    :func:`resume_directory`) for the run directories in conf/, and ``${config_groups:...}`` (see
    :func:`config_groups`) for the scripts' help."""
    if not OmegaConf.has_resolver("config_groups"):
        OmegaConf.register_new_resolver("config_groups", config_groups)
    if not OmegaConf.has_resolver("unique"):
        OmegaConf.register_new_resolver("unique", run_token)
    if not OmegaConf.has_resolver("resume_dir"):
        OmegaConf.register_new_resolver("resume_dir", resume_directory)


# ----------------------------------------------------------------- checks
def _cuda_present(key: str, value: str) -> None:
    if value.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"{key}={value} but CUDA is not available here; expected cpu or auto")


def validate(cfg: DictConfig) -> None:
    """Check a training config (conf/train.yaml) before any simulation; raise :class:`ConfigError`."""
    check(cfg, TRAIN_SCHEMA)
    _cuda_present("scenarios.device", cfg.scenarios.device)
    # What the schema cannot see (a user's own System class, cross-key constraints), the
    # constructors catch; name the group.
    for group, build in (("system", build_system), ("risk", build_risk)):
        try:
            build(cfg[group])
        except ConfigError:
            raise
        except Exception as error:  # noqa: BLE001 - reported as one line naming the group
            raise ConfigError(f"{group}: {one_line(error)}") from None
    try:
        build_optimizer(cfg.optimizer)([torch.zeros(1, requires_grad=True)])
    except ConfigError:
        raise
    except Exception as error:  # noqa: BLE001
        raise ConfigError(f"optimizer: {one_line(error)}") from None
    _check_training_memory(cfg)
    method = str(cfg.algorithm.method)
    if method == "ru":
        risk = build_risk(cfg.risk)
        if not (isinstance(risk, CVaR) and risk.alpha < 1):
            raise ConfigError(f"algorithm.method=ru minimises CVaR_α with α < 1; the risk is {risk!r} "
                              "(use risk=cvar with risk.alpha < 1, or algorithm.method=gda|exact)")
    if method != "gda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ConfigError(f"algorithm.method={method} runs in one process; launch it without torchrun")
    if cfg.get("warm_start") and cfg.get("resume"):
        raise ConfigError("warm_start and resume are both set; a resume goes on from its own checkpoint")
    if cfg.get("constraint") is not None:
        _check_constraint(cfg, method)
    if OmegaConf.select(cfg, "system.control_limits") is not None and cfg.reference.get("solver") == "lbfgs":
        raise ConfigError("reference.solver=lbfgs does not see system.control_limits; reference.solver=newton "
                          "(the default) solves the reference in their box")


def _check_constraint(cfg: DictConfig, method: str) -> None:
    """A chance constraint needs GDA, a system with obstacles and a temperature its dtype can sum."""
    from ..systems.margin import check_temperature

    if method != "gda":
        raise ConfigError(f"constraint=collision trains with algorithm.method=gda; got algorithm.method={method}")
    system = build_system(cfg.system, dtype=torch.float64)
    try:
        check_temperature(system, float(cfg.constraint.temperature), DTYPES[cfg.scenarios.dtype])
    except ValueError as error:
        raise ConfigError(str(error)) from None
    tail = float(cfg.constraint.probability) * int(cfg.scenarios.n_paths)
    if tail < 1:
        raise ConfigError(f"constraint.probability={float(cfg.constraint.probability):g} with scenarios.n_paths="
                          f"{int(cfg.scenarios.n_paths)} puts {tail:.3g} paths in the constraint's tail; expected "
                          f"n_paths >= {math.ceil(1 / float(cfg.constraint.probability))}")


def _check_training_memory(cfg: DictConfig) -> None:
    """The feedback, the scenarios, the gradient tape (with the feedback's per-step work) and the
    figure sample must fit in the memory this machine has available: one line naming the key
    that drives the largest part, the estimate and the limit."""
    system = build_system(cfg.system, dtype=torch.float32)  # cheap: only the shapes are read
    world = max(int(os.environ.get("WORLD_SIZE", "1")), 1)
    n_paths = -(-int(cfg.scenarios.n_paths) // world)  # this process's shard
    steps, n, m, d = int(system.steps), system.state_dim, system.control_dim, system.noise_dim
    itemsize = torch.finfo(DTYPES[cfg.scenarios.dtype]).bits // 8
    limit = int(memory.USABLE * memory.available_bytes())
    params, activations, policy_key = memory.feedback_size(cfg.get("policy"), n, m)
    policy_value = int(OmegaConf.select(cfg, policy_key, default=0) or 0) if policy_key else 0
    feedback = params * itemsize * memory.PARAMETER_COPIES
    if policy_key and feedback > limit:
        memory.check_fits(f"the feedback's {params:,} parameters and their {memory.PARAMETER_COPIES - 1} copies "
                          f"(gradient, optimizer moments, snapshots)", policy_key, policy_value, feedback, limit)
    chunk = min(cfg.algorithm.chunk_size or n_paths, n_paths)
    work = 2 * steps * chunk * activations * itemsize  # each step's activations, and their adjoints
    estimate = memory.training_bytes(n_paths=n_paths, steps=steps, n=n, m=m, d=d, itemsize=itemsize,
                                     engine=str(cfg.algorithm.engine), chunk_size=cfg.algorithm.chunk_size)
    figure = memory.trajectory_bytes(n_trajectories=min(int(cfg.logging.n_trajectories), n_paths), steps=steps,
                                     n=n, d=0, itemsize=itemsize)
    total = estimate + feedback + work + figure
    chunked = cfg.algorithm.chunk_size is not None
    setting = (f"system.steps={steps}, {cfg.scenarios.dtype}"
               f"{', algorithm.chunk_size=' + str(cfg.algorithm.chunk_size) if chunked else ''}")
    if policy_key and work > max(estimate, figure):
        memory.check_fits(f"the feedback's per-step work ({activations:,} activations per path and step kept "
                          f"for the gradient, {setting}) with the training scenarios", policy_key, policy_value,
                          total, limit)
    key, value = ("scenarios.n_paths", int(cfg.scenarios.n_paths))
    if total > limit and steps > 10 * n_paths:
        key, value = "system.steps", steps  # a grid far longer than the path count: name the grid
    memory.check_fits(f"the training scenarios and the {cfg.algorithm.engine} engine's tape ({setting})",
                      key, value, total, limit)


def check_evaluation_memory(n_paths: int, chunk_size: int, system: System, *, key: str = "n_paths",
                            chunk_key: str = "chunk_size", budget: bool = True, feedback=None,
                            n_trajectories: int = 0, trajectories_key: str = "n_trajectories") -> None:
    """An evaluation's costs and chunks (with the ``feedback`` module's per-step work on each
    chunk) must fit in the available memory, and (``budget``) its chunk within the documented
    2 GiB of 10^6 paths; so must the figure's sample of ``n_trajectories`` paths."""
    itemsize = torch.finfo(system.dtype).bits // 8
    shape = dict(steps=int(system.steps), n=system.state_dim, d=system.noise_dim, itemsize=itemsize)
    params, activations = memory.module_size(feedback) if feedback is not None else (0, 0)
    work = params * itemsize + 3 * min(chunk_size, n_paths) * activations * itemsize
    memory.check_fits("the kept costs and the chunks in flight", key, n_paths,
                      memory.evaluation_bytes(n_paths=n_paths, chunk_size=chunk_size, **shape) + work)
    if budget:
        chunk_cost = memory.evaluation_bytes(n_paths=min(n_paths, 10**6), chunk_size=chunk_size, **shape) + work
        memory.check_fits(f"{min(n_paths, 10**6):,} paths in chunks of {chunk_size} (system.steps="
                          f"{int(system.steps)}): evaluation promises 10^6 paths within 2 GiB", chunk_key,
                          chunk_size, chunk_cost + memory.EVALUATION_BASE, memory.EVALUATION_BUDGET)
    if n_trajectories > 0:
        memory.check_fits(f"the figure's sample of paths (system.steps={int(system.steps)})", trajectories_key,
                          n_trajectories, memory.trajectory_bytes(n_trajectories=n_trajectories, **shape) + work)


def check_file_values(config: DictConfig, where: str) -> None:
    """The values of a training config read from a file (a checkpoint's), already checked as data
    by :func:`~risk_control.config.registry.check_file_config`, within the training schema's
    types and bounds, so that nothing is built from an out-of-range value; the keys the schema
    knows are checked where present. One ConfigError line prefixed with ``where``."""
    try:
        check(config, TRAIN_SCHEMA, partial=True)
    except ConfigError as error:
        raise ConfigError(f"{where} config: {error}") from None


def validate_evaluation(cfg: DictConfig) -> None:
    """Check an evaluation config (conf/evaluate.yaml); the checkpoint's own checks come after loading."""
    check(cfg, EVALUATE_SCHEMA)
    if cfg.checkpoint is None and len(cfg.checkpoints) == 0:
        raise ConfigError("checkpoint is missing: pass checkpoint=<file or run dir> or checkpoints=[a,b,...]")
    n_checkpoints = len(checkpoint_paths(cfg))
    if len(cfg.labels) not in (0, n_checkpoints):
        raise ConfigError(f"labels has {len(cfg.labels)} entries; expected one per checkpoint ({n_checkpoints})")
    # every checkpoint's costs are kept (float32) for the table and the cost figures
    memory.check_fits(f"the kept costs of {n_checkpoints:,} checkpoints", "n_paths", int(cfg.n_paths),
                      n_checkpoints * int(cfg.n_paths) * 4 + int(cfg.n_paths) * 12)
    _cuda_present("device", cfg.device)


def checkpoint_paths(cfg: DictConfig) -> list[str]:
    """The checkpoints an evaluation config names: ``checkpoint`` (one, or a list) then
    ``checkpoints``; a sweep folder stands for each of its runs, in job order."""
    from ..io.checkpoint import sweep_runs

    single = cfg.get("checkpoint")
    paths = [] if single is None else [single] if isinstance(single, str) else list(single)
    out = []
    for path in [*paths, *(cfg.get("checkpoints") or [])]:
        runs = sweep_runs(str(path))
        out.extend([str(path)] if runs is None else [str(r) for r in runs])
    return out
