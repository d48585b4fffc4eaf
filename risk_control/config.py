"""From a Hydra config to the run's parts, and the validation that runs first.

The system, the risk measure and the optimizer partial are built here from their
``_target_`` nodes, by registered name only (:mod:`risk_control.registry`: no
``instantiate``, so a config, least of all one read from a checkpoint, cannot name code
to run), and library constructors only ever see plain numbers and lists.

:func:`validate` checks a training config and :func:`validate_evaluation` an
evaluation config before any simulation, against the schemas below
(:data:`TRAIN_SCHEMA`, :data:`EVALUATE_SCHEMA`: every key with its type and range,
see :mod:`risk_control.schema`). Both raise :class:`ConfigError` with a one-line
message that names the full key, the value and the bound, e.g.
``scenarios.n_paths=-3 must be a positive integer`` or
``algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, chunk_size, ...``.

:func:`resume_changes` lists what a resumed run's config changes relative to its
checkpoint's (``key: old → new``); the trainer refuses those that change the
problem unless ``allow_config_change=true``.
"""
from __future__ import annotations

import functools
import importlib.util
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
from omegaconf import DictConfig, OmegaConf

from . import memory, registry
from .gda import BETA_SCALES
from .gradients import ENGINES
from .methods import METHODS
from .policy import Policy
from .risk import CVaR, RiskMeasure
from .export import FORMATS as EXPORT_FORMATS
from .schedule import SCHEDULES, SELECTIONS, STEP_SCALES
from .schema import (Bool, Choice, Choices, ConfigError, Discs, Int, Node, Real, RealOrReals, Reals, Text, TextOrTexts,
                     Texts, Variants, check, show)
from .sde import SCHEMES
from .systems.base import System

__all__ = ["ConfigError", "validate", "validate_evaluation", "resume_changes", "describe_changes",
           "check_resume_config", "check_saved_config", "config_on_resume", "command_line_keys", "resume_directory", "TRAIN_SCHEMA", "EVALUATE_SCHEMA",
           "FREE_ON_RESUME", "FIXED_ON_RESUME", "build_parts", "build_system", "build_risk", "build_optimizer",
           "checkpoint_parts", "checkpoint_paths", "check_evaluation_memory", "compose_train", "register_resolvers",
           "run_token", "resolve_device", "resolve_dtype", "Parts", "CheckpointParts"]

DTYPES = {"float32": torch.float32, "float64": torch.float64}
DEVICES = ("cpu", "cuda", "auto")
# evaluate_policy's ρ interval cuts the paths into 20 sections (its default ``batches``).
MIN_EVALUATION_PATHS = 20
# NoiseSource keys its streams by the seed's low 64 bits; larger seeds would alias smaller ones.
MAX_SEED = 2**63 - 1
OptimizerFactory = Callable[[Iterable[torch.Tensor]], torch.optim.Optimizer]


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
    from .checkpoint import CheckpointError, resolve_checkpoint_path, run_directory

    try:
        found = run_directory(resolve_checkpoint_path(resume))
    except CheckpointError:
        return default
    return str(found) if found is not None else default


def _conf_dir() -> Path:
    """The configs' folder: conf/ of the source checkout this package was imported from (a
    checkout, or an editable install of one), else the installed package data ``risk_control.conf``."""
    root = Path(__file__).resolve().parents[1]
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


# ----------------------------------------------------------------- schemas
POSITIVE = dict(lo=0.0, lo_open=True)   # (0, inf)
NON_NEGATIVE = dict(lo=0.0)             # [0, inf)


def _obstacle_fields() -> dict:
    return {"discs": Discs(), "y_max": Real(**POSITIVE), "margin": Real(1.0, lo_open=True),
            "wall_weight": Real(**NON_NEGATIVE), "wall_offset": Real(**NON_NEGATIVE),
            "inflation": Real(-1.0, lo_open=True)}


def _system_fields(state_dim: int) -> dict:
    """The keyword arguments every preset System passes on to the base class (state dimension n)."""
    return {"horizon": Real(**POSITIVE), "steps": Int(1), "x0": RealOrReals(state_dim),
            "goal": Reals(min_length=1, max_length=state_dim), **_obstacle_fields(),
            "obstacle_weight": Real(**NON_NEGATIVE), "goal_weight": Real(**NON_NEGATIVE),
            "goal_metric": RealOrReals(state_dim, **NON_NEGATIVE),
            "tracking_weight": RealOrReals(state_dim, **NON_NEGATIVE),
            "feedforward_weight": Real(**NON_NEGATIVE), "gain_weight": Real(**NON_NEGATIVE)}


SYSTEM_SCHEMA = Variants({
    "risk_control.systems.Unicycle": Node({
        "speed": Real(**POSITIVE), "max_turn_rate": Real(**POSITIVE), "noise_scale": Reals(3, **NON_NEGATIVE),
        **_system_fields(3)}),
    "risk_control.systems.Astrobee": Node({
        "mass": Real(**POSITIVE), "inertia": Real(**POSITIVE), "velocity_noise": Real(**NON_NEGATIVE),
        "rate_noise": Real(**NON_NEGATIVE), **_system_fields(6)}),
})
# Below 1e-9 the dual set's bound 1/α overflows float32 (and below 1/N CVaR is the worst case: risk=worst_case).
_ALPHA = Real(1e-9, 1.0)
RISK_SCHEMA = Variants({
    "risk_control.risk.Expectation": Node({}),
    "risk_control.risk.CVaR": Node({"alpha": _ALPHA}),
    "risk_control.risk.WorstCase": Node({}),
    "risk_control.risk.MeanCVaR": Node({"weight": Real(0.0, 1.0), "alpha": _ALPHA}),
    "risk_control.risk.MeanUpperSemideviation": Node({"c": Real(0.0, 1.0)}),
})
_OPTIONAL_DECAY = Real(**NON_NEGATIVE, required=False)
OPTIMIZER_SCHEMA = Variants({
    "torch.optim.SGD": Node({
        "_partial_": Bool(only=True), "lr": Real(**NON_NEGATIVE), "momentum": Real(0.0, 1.0, hi_open=True),
        "dampening": Real(0.0, 1.0, required=False), "weight_decay": _OPTIONAL_DECAY,
        "nesterov": Bool(required=False)}),
    "torch.optim.Adam": Node({
        "_partial_": Bool(only=True), "lr": Real(**NON_NEGATIVE), "betas": Reals(2, 0.0, 1.0, hi_open=True),
        "eps": Real(**POSITIVE), "weight_decay": _OPTIONAL_DECAY, "amsgrad": Bool(required=False)}),
})
_DEVICE = Choice(DEVICES, prefixes=("cuda:",))

# Checked in this order: the plain groups first, so that a bad algorithm.eta is named as
# such rather than as the optimizer.lr that interpolates it.
TRAIN_SCHEMA = Node({
    "algorithm": Node({"method": Choice(METHODS), "eta": Real(**NON_NEGATIVE),
                       "eta_feedforward": Real(**NON_NEGATIVE, nullable=True),
                       "eta_gain": Real(**NON_NEGATIVE, nullable=True), "beta": Real(**NON_NEGATIVE),
                       "beta_scale": Choice(BETA_SCALES), "step_scale": Choice(STEP_SCALES),
                       "gamma": Real(**NON_NEGATIVE),
                       "iterations": Int(0), "engine": Choice(ENGINES), "chunk_size": Int(1, nullable=True),
                       "schedule": Node({"name": Choice(SCHEDULES), "fraction": Real(0.0, 1.0)}),
                       "selection": Choice(SELECTIONS),
                       "stopping": Node({"window": Int(0), "rtol": Real(**NON_NEGATIVE)}),
                       "safeguard": Node({"tolerance": Real(**POSITIVE), "shrink": Real(0.0, 1.0, lo_open=True,
                                                                                         hi_open=True),
                                          "max_recoveries": Int(0), "regrow": Int(0)}),
                       "ru_threshold_lr": Real(**POSITIVE)}),
    "scenarios": Node({"n_paths": Int(1), "seed": Int(0, MAX_SEED, hi_name="2^63 - 1"), "scheme": Choice(SCHEMES),
                       "dtype": Choice(tuple(DTYPES)), "device": _DEVICE}),
    "logging": Node({"interval": Int(1), "figure_every": Int(0), "checkpoint_every": Int(0),
                     "n_trajectories": Int(0), "progress": Bool(), "num_threads": Int(1, nullable=True)}),
    "reference": Node({"iterations": Int(1), "continuation": Reals(lo=0.0, last=1.0),
                           "cache": Bool(required=False)}),
    "system": SYSTEM_SCHEMA,
    "risk": RISK_SCHEMA,
    "optimizer": OPTIMIZER_SCHEMA,
    "resume": Text(nullable=True),
    "warm_start": Text(nullable=True),
    "allow_config_change": Bool(),
    "output_dir": Text(),
    # torchrun only; absent from conf/ (added with +distributed.timeout_s=...)
    "distributed": Node({"timeout_s": Real(**POSITIVE, required=False)}, required=False),
})

EVALUATE_SCHEMA = Node({
    "system": Variants(SYSTEM_SCHEMA.schemas, required=False, nullable=True),
    "checkpoint": TextOrTexts(nullable=True),
    "checkpoints": Texts(),
    "labels": Texts(names=True),
    "n_paths": Int(MIN_EVALUATION_PATHS),
    "seed": Int(0, MAX_SEED, hi_name="2^63 - 1", nullable=True),
    "chunk_size": Int(1),
    "scheme": Choice(SCHEMES, nullable=True),
    "dtype": Choice(tuple(DTYPES), nullable=True),
    "device": _DEVICE,
    "num_threads": Int(1, nullable=True),
    "progress": Bool(),
    "inflations": Reals(**NON_NEGATIVE),
    "inflation_n_paths": Int(MIN_EVALUATION_PATHS),
    "n_trajectories": Int(0),
    "output_dir": Text(),
    "distributed": Node({"timeout_s": Real(**POSITIVE, required=False)}, required=False),  # as for training
})

EXPORT_SCHEMA = Node({
    "checkpoint": Text(nullable=True),
    "formats": Choices(EXPORT_FORMATS),
    "output_dir": Text(nullable=True),
})


# ----------------------------------------------------------------- checks
def _one_line(error: BaseException) -> str:
    # Hydra wraps constructor errors in InstantiationException; the cause says what is wrong.
    cause = error.__cause__ or error
    return " ".join(str(cause).split())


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
            raise ConfigError(f"{group}: {_one_line(error)}") from None
    try:
        build_optimizer(cfg.optimizer)([torch.zeros(1, requires_grad=True)])
    except ConfigError:
        raise
    except Exception as error:  # noqa: BLE001
        raise ConfigError(f"optimizer: {_one_line(error)}") from None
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


def _check_training_memory(cfg: DictConfig) -> None:
    """The scenarios and the gradient tape must fit in the memory this machine has available."""
    system = build_system(cfg.system, dtype=torch.float32)  # cheap: only the shapes are read
    world = max(int(os.environ.get("WORLD_SIZE", "1")), 1)
    n_paths = -(-int(cfg.scenarios.n_paths) // world)  # this process's shard
    itemsize = torch.finfo(DTYPES[cfg.scenarios.dtype]).bits // 8
    estimate = memory.training_bytes(n_paths=n_paths, steps=int(system.steps), n=system.state_dim,
                                     m=system.control_dim, d=system.noise_dim, itemsize=itemsize,
                                     engine=str(cfg.algorithm.engine), chunk_size=cfg.algorithm.chunk_size)
    chunked = cfg.algorithm.chunk_size is not None
    key, value = ("scenarios.n_paths", int(cfg.scenarios.n_paths))
    if estimate > memory.USABLE * memory.available_bytes() and int(system.steps) > 10 * n_paths:
        key, value = "system.steps", int(system.steps)  # a grid far longer than the path count: name the grid
    memory.check_fits(f"the training scenarios and the {cfg.algorithm.engine} engine's tape (system.steps="
                      f"{int(system.steps)}, {cfg.scenarios.dtype}"
                      f"{', algorithm.chunk_size=' + str(cfg.algorithm.chunk_size) if chunked else ''})",
                      key, value, estimate)


def check_evaluation_memory(n_paths: int, chunk_size: int, system: System, *, key: str = "n_paths",
                            chunk_key: str = "chunk_size", budget: bool = True) -> None:
    """An evaluation's costs and chunks must fit in the available memory, and (``budget``) its
    chunk within the documented 2 GiB of 10^6 paths."""
    itemsize = torch.finfo(system.dtype).bits // 8
    shape = dict(steps=int(system.steps), n=system.state_dim, d=system.noise_dim, itemsize=itemsize)
    memory.check_fits("the kept costs and the chunks in flight", key, n_paths,
                      memory.evaluation_bytes(n_paths=n_paths, chunk_size=chunk_size, **shape))
    if budget:
        chunk_cost = memory.evaluation_bytes(n_paths=min(n_paths, 10**6), chunk_size=chunk_size, **shape)
        memory.check_fits(f"{min(n_paths, 10**6):,} paths in chunks of {chunk_size} (system.steps="
                          f"{int(system.steps)}): evaluation promises 10^6 paths within 2 GiB", chunk_key,
                          chunk_size, chunk_cost + memory.EVALUATION_BASE, memory.EVALUATION_BUDGET)


def validate_evaluation(cfg: DictConfig) -> None:
    """Check an evaluation config (conf/evaluate.yaml); the checkpoint's own checks come after loading."""
    check(cfg, EVALUATE_SCHEMA)
    if cfg.checkpoint is None and len(cfg.checkpoints) == 0:
        raise ConfigError("checkpoint is missing: pass checkpoint=<file or run dir> or checkpoints=[a,b,...]")
    n_checkpoints = len(checkpoint_paths(cfg))
    if len(cfg.labels) not in (0, n_checkpoints):
        raise ConfigError(f"labels has {len(cfg.labels)} entries; expected one per checkpoint ({n_checkpoints})")
    _cuda_present("device", cfg.device)


def checkpoint_paths(cfg: DictConfig) -> list[str]:
    """The checkpoints an evaluation config names: ``checkpoint`` (one, or a list) then
    ``checkpoints``; a sweep folder stands for each of its runs, in job order."""
    from .checkpoint import sweep_runs

    single = cfg.get("checkpoint")
    paths = [] if single is None else [single] if isinstance(single, str) else list(single)
    out = []
    for path in [*paths, *(cfg.get("checkpoints") or [])]:
        runs = sweep_runs(str(path))
        out.extend([str(path)] if runs is None else [str(r) for r in runs])
    return out


# ----------------------------------------------------------------- resume
# Keys a resumed run may change freely: how long it runs, how it logs, where and in what
# pieces it computes. A prefix covers its whole group.
FREE_ON_RESUME = ("algorithm.iterations", "algorithm.chunk_size", "logging", "scenarios.device", "reference.cache", "resume",
                  "allow_config_change", "output_dir", "distributed", "hydra")
# Keys that fix the shapes of what a checkpoint holds (ζ (N,), v (S, m)): never changeable.
FIXED_ON_RESUME = ("system._target_", "system.steps", "scenarios.n_paths")
ABSENT = "(absent)"


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": leaf}`` for a nested dict (a list is one leaf)."""
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_flatten(item, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: value}


def _covered(key: str, prefixes: Iterable[str]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def resume_changes(saved: DictConfig | str, cfg: DictConfig,
                   free: Iterable[str] = FREE_ON_RESUME) -> list[tuple[str, Any, Any]]:
    """``(key, old, new)`` for every leaf where ``cfg`` differs from a saved config (a checkpoint's,
    or a study run's), leaving out the keys under ``free`` (default :data:`FREE_ON_RESUME`); a key
    present on one side only shows :data:`ABSENT`."""
    old_cfg = OmegaConf.create(saved) if isinstance(saved, str) else saved
    old = _flatten(OmegaConf.to_container(old_cfg, resolve=True))
    new = _flatten(OmegaConf.to_container(cfg, resolve=True))
    changes = []
    for key in sorted(set(old) | set(new)):
        before, after = old.get(key, ABSENT), new.get(key, ABSENT)
        if before != after and not _covered(key, free):
            changes.append((key, before, after))
    return changes


def describe_changes(changes: list[tuple[str, Any, Any]]) -> str:
    """``a.b: 1 → 2; c: 'x' → 'y'`` (one line)."""
    text = lambda v: v if v is ABSENT else show(v)  # noqa: E731
    return "; ".join(f"{key}: {text(before)} → {text(after)}" for key, before, after in changes)


def check_saved_config(saved: str, where: str) -> None:
    """A checkpoint's config (YAML text) is data: plain values only, no interpolation (a resolver
    is code); else one ConfigError line prefixed with ``where``."""
    try:
        registry.check_plain_tree(OmegaConf.to_container(OmegaConf.create(saved), resolve=False), "config")
    except ConfigError as error:
        raise ConfigError(f"{where}: the checkpoint's {error}") from None


# Keys of the run being started, never of the checkpoint's run: where it writes, what it resumes.
RUN_KEYS = ("resume", "output_dir", "allow_config_change", "warm_start")


def _leaves(cfg: DictConfig) -> dict[str, Any]:
    """Every leaf of ``cfg`` but the run's own keys, resolved."""
    keep = [key for key in cfg if key not in RUN_KEYS]
    return _flatten(OmegaConf.to_container(OmegaConf.masked_copy(cfg, keep), resolve=True))


def config_on_resume(cfg: DictConfig, base: DictConfig, saved: str, explicit: Iterable[str] = ()) -> DictConfig:
    """The config a ``resume=`` run goes on with: the checkpoint's ``saved`` config (YAML text),
    changed at every leaf where ``cfg`` (the command line's composition) differs from ``base``
    (the same composition without the command line's changes). So a resume restates nothing:
    a sweep job's own overrides come back from its checkpoint, and what the command line does
    change is then allowed or refused by :func:`check_resume_config` as any change is; keys (or
    groups) in ``explicit``, named on the command line, count as changes even at the default. Keys the
    saved config lacks (added to conf/ since) come from ``cfg`` where they belong to the same
    class; :data:`RUN_KEYS` always come from ``cfg``."""
    check_saved_config(saved, f"resume={cfg.get('resume')}")
    out = OmegaConf.create(saved)
    old, new, defaults = _flatten(OmegaConf.to_container(out)), _leaves(cfg), _leaves(base)
    classes = {key[:-len("._target_")] for key in new if key.endswith("._target_")}
    for key, value in new.items():
        owner = next((c for c in classes if key.startswith(c + ".")), None)
        same_class = owner is None or old.get(f"{owner}._target_") == new.get(f"{owner}._target_")
        if value != defaults.get(key, ABSENT) or _covered(key, explicit) or (key not in old and same_class):
            OmegaConf.update(out, key, value, force_add=True)
    raw = OmegaConf.to_container(cfg, resolve=False)
    for key in RUN_KEYS:
        if key in raw:
            out[key] = raw[key]  # output_dir may be an interpolation on resume
    return out


def command_line_keys() -> list[str]:
    """The keys and groups the running Hydra app's command line set (``a.b=1`` gives ``a.b``,
    ``system=astrobee`` gives ``system``); empty outside an app."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.core.override_parser.overrides_parser import OverridesParser

        task = list(HydraConfig.get().overrides.task)
    except Exception:  # noqa: BLE001 - not inside a Hydra app
        return []
    return [o.key_or_group for o in OverridesParser.create().parse_overrides(task)]


def check_resume_config(saved: str, cfg: DictConfig, where: str) -> None:
    """Refuse a resume whose config changes the problem (see :func:`resume_changes`), listing every
    change, unless ``cfg.allow_config_change``; a change of :data:`FIXED_ON_RESUME` always."""
    check_saved_config(saved, where)
    changes = resume_changes(saved, cfg)
    for key, before, after in changes:
        if _covered(key, FIXED_ON_RESUME):
            raise ConfigError(f"{where}: {key}={show(after)} differs from the checkpoint's {show(before)}; the "
                              "saved policy and ζ have its shape, so a resumed run keeps it")
    if changes and not cfg.get("allow_config_change", False):
        raise ConfigError(f"{where}: the config changes the problem ({describe_changes(changes)}); resume with "
                          "the checkpoint's values, or pass allow_config_change=true to go on with these")


# ----------------------------------------------------------------- builders
def build_system(node: DictConfig, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu", trusted: bool = True) -> System:
    """The system a ``system`` node names (a registered ``_target_`` + plain constructor arguments,
    :mod:`risk_control.registry`), moved to dtype/device. ``trusted=False`` for a config read
    from a checkpoint: registered classes only, no interpolation."""
    system = registry.build("system", node, trusted=trusted)
    if not isinstance(system, System):
        raise ConfigError(f"system._target_={node.get('_target_')!r} does not build a risk_control System")
    return system.to(dtype=dtype, device=device)


def build_risk(node: DictConfig, *, trusted: bool = True) -> RiskMeasure:
    risk = registry.build("risk", node, trusted=trusted)
    if not isinstance(risk, RiskMeasure):
        raise ConfigError(f"risk._target_={node.get('_target_')!r} does not build a risk_control RiskMeasure")
    return risk


def build_optimizer(node: DictConfig, *, trusted: bool = True) -> OptimizerFactory:
    """``params -> Optimizer`` (the node has ``_partial_: true``): a registered torch.optim class."""
    return registry.build("optimizer", node, trusted=trusted)


def resolve_dtype(name: str) -> torch.dtype:
    return DTYPES[name]


def resolve_device(name: str) -> torch.device:
    """``auto`` is cuda when available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class Parts:
    """What a training config builds. ``system`` is float64 on the CPU (the reference solve and
    the figures use it); ``train_system`` is the same system in the run's dtype and device."""

    system: System
    train_system: System
    risk: RiskMeasure
    optimizer: OptimizerFactory
    dtype: torch.dtype
    device: torch.device


def build_parts(cfg: DictConfig) -> Parts:
    """Build the parts of a validated training config."""
    dtype = resolve_dtype(cfg.scenarios.dtype)
    device = resolve_device(cfg.scenarios.device)
    return Parts(system=build_system(cfg.system), train_system=build_system(cfg.system, dtype=dtype, device=device),
                 risk=build_risk(cfg.risk), optimizer=build_optimizer(cfg.optimizer), dtype=dtype, device=device)


@dataclass
class CheckpointParts:
    """What a training checkpoint rebuilds for evaluation: no retraining, no reference re-solve."""

    config: DictConfig        # the training config, as saved
    system: System            # in the evaluation dtype and device
    plot_system: System       # float64 on the CPU, for figures
    policy: Policy
    risk: RiskMeasure         # the training risk measure
    training_seed: int
    scheme: str


def checkpoint_parts(record: dict, *, dtype: torch.dtype | None = None,
                     device: torch.device | str = "cpu") -> CheckpointParts:
    """Rebuild system, policy and risk from a loaded checkpoint (see :mod:`risk_control.checkpoint`).

    ``dtype`` None keeps the training dtype. Raises ConfigError naming the file if its config is unusable.
    """
    where = f"checkpoint {record.get('path', '?')}"
    try:
        # the file's config names classes by registered name only: nothing in it is imported or run,
        # and no interpolation in it is resolved (a resolver is code too)
        config = OmegaConf.create(record["config"])
        registry.check_plain_tree(OmegaConf.to_container(config, resolve=False), "config")
        dtype = dtype or resolve_dtype(str(config.scenarios.dtype))
        system = build_system(config.system, dtype=dtype, device=device, trusted=False)
        plot_system = build_system(config.system, trusted=False)
        risk = build_risk(config.risk, trusted=False)
        state = record["policy"]
        policy = Policy.from_state(state, system.horizon, dtype, device)
        seed, scheme = int(config.scenarios.seed), str(config.scenarios.scheme)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None
    except Exception as error:  # noqa: BLE001 - a checkpoint whose contents do not rebuild
        raise ConfigError(f"{where}: cannot rebuild the policy ({_one_line(error)})") from None
    if system.name != record["system"]:
        raise ConfigError(f"{where}: its config builds {system.name!r} but it records system {record['system']!r}")
    return CheckpointParts(config, system, plot_system, policy, risk, seed, scheme)
