"""From a Hydra config to the run's parts, and the validation that runs first.

This is the package's one ``instantiate`` site: the system, the risk measure and
the optimizer partial are built here from their ``_target_`` nodes, so that
library constructors only ever see plain numbers, tensors and modules.

:func:`validate` checks a training config and :func:`validate_evaluation` an
evaluation config before any simulation; both raise :class:`ConfigError` with a
one-line message that names the key and the expected range, e.g.
``scenarios.n_paths=-3 must be a positive integer``.
"""
from __future__ import annotations

import functools
import math
import numbers
import os
import uuid
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf

from .gradients import ENGINES
from .policy import Policy
from .risk import RiskMeasure
from .sde import SCHEMES
from .systems.base import System

DTYPES = {"float32": torch.float32, "float64": torch.float64}
DEVICES = ("cpu", "cuda", "auto")
# evaluate_policy's ρ interval cuts the paths into 20 sections (its default ``batches``).
MIN_EVALUATION_PATHS = 20
OptimizerFactory = Callable[[Iterable[torch.Tensor]], torch.optim.Optimizer]


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the key and what was expected."""


# ----------------------------------------------------------------- resolvers
@functools.lru_cache(maxsize=None)
def run_token() -> str:
    """A short token drawn once per process, so two runs started in the same second differ:
    the pid (distinct on one host) in hex, then 4 random hex digits (for hosts sharing a disk)."""
    return f"{os.getpid():x}{uuid.uuid4().hex[:4]}"


def register_resolvers() -> None:
    """Register ``${unique:}`` (see :func:`run_token`) for the run directories in conf/."""
    if not OmegaConf.has_resolver("unique"):
        OmegaConf.register_new_resolver("unique", run_token)


# ----------------------------------------------------------------- checks
_MISSING = object()


def _get(cfg: DictConfig, key: str) -> Any:
    value = OmegaConf.select(cfg, key, default=_MISSING)  # an absent key and '???' both give the default
    if value is _MISSING:
        raise ConfigError(f"{key} is missing from the config")
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))


def _int(cfg: DictConfig, key: str, *, minimum: int, optional: bool = False) -> None:
    value = _get(cfg, key)
    if optional and value is None:
        return
    if not _is_int(value) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ConfigError(f"{key}={value!r} must be {what}{' or null' if optional else ''}")


def _real(cfg: DictConfig, key: str, lo: float, hi: float = math.inf, *, lo_open: bool = False) -> None:
    value = _get(cfg, key)
    rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{']' if math.isfinite(hi) else ')'}"
    if not _is_real(value) or not ((lo < value if lo_open else lo <= value) and value <= hi):
        raise ConfigError(f"{key}={value!r} must be a number in {rng}")


def _choice(cfg: DictConfig, key: str, options: Sequence[str], *, optional: bool = False) -> None:
    value = _get(cfg, key)
    if optional and value is None:
        return
    if value not in options:
        raise ConfigError(f"{key}={value!r} must be one of {', '.join(options)}{' or null' if optional else ''}")


def _device_name(cfg: DictConfig, key: str) -> None:
    value = _get(cfg, key)
    if not isinstance(value, str) or not (value in DEVICES or value.startswith("cuda:")):
        raise ConfigError(f"{key}={value!r} must be one of {', '.join(DEVICES)} (or cuda:<index>)")
    if value.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"{key}={value} but CUDA is not available here; expected cpu or auto")


def _one_line(error: BaseException) -> str:
    # Hydra wraps constructor errors in InstantiationException; the cause says what is wrong.
    cause = error.__cause__ or error
    return " ".join(str(cause).split())


def validate(cfg: DictConfig) -> None:
    """Check a training config (conf/train.yaml) before any simulation; raise :class:`ConfigError`."""
    _int(cfg, "scenarios.n_paths", minimum=1)
    _int(cfg, "scenarios.seed", minimum=0)
    _choice(cfg, "scenarios.scheme", SCHEMES)
    _choice(cfg, "scenarios.dtype", tuple(DTYPES))
    _device_name(cfg, "scenarios.device")
    _int(cfg, "system.steps", minimum=1)
    _real(cfg, "system.horizon", 0.0, lo_open=True)
    for key in ("eta", "beta", "gamma"):
        _real(cfg, f"algorithm.{key}", 0.0)
    _int(cfg, "algorithm.iterations", minimum=0)
    _choice(cfg, "algorithm.engine", ENGINES)
    _int(cfg, "algorithm.chunk_size", minimum=1, optional=True)
    risk = _get(cfg, "risk")
    if "alpha" in risk:
        _real(cfg, "risk.alpha", 0.0, 1.0, lo_open=True)
    for key in ("weight", "c"):
        if key in risk:
            _real(cfg, f"risk.{key}", 0.0, 1.0)
    _int(cfg, "logging.interval", minimum=1)
    _int(cfg, "logging.figure_every", minimum=0)
    _int(cfg, "logging.checkpoint_every", minimum=0)
    _int(cfg, "logging.n_trajectories", minimum=0)
    _int(cfg, "logging.num_threads", minimum=1, optional=True)
    _int(cfg, "reference.iterations", minimum=1)
    continuation = _get(cfg, "reference.continuation")
    if (not isinstance(continuation, ListConfig) or len(continuation) == 0
            or not all(_is_real(s) and s >= 0 for s in continuation) or continuation[-1] != 1.0):
        raise ConfigError(f"reference.continuation={_plain(continuation)!r} must be a list of numbers >= 0 "
                          "ending at 1.0")
    # Whatever the explicit checks above miss, the constructors catch; name the group.
    for group, build in (("system", build_system), ("risk", build_risk)):
        try:
            build(cfg[group])
        except Exception as error:  # noqa: BLE001 - reported as one line naming the group
            raise ConfigError(f"{group}: {_one_line(error)}") from None
    try:
        build_optimizer(cfg.optimizer)([torch.zeros(1, requires_grad=True)])
    except Exception as error:  # noqa: BLE001
        raise ConfigError(f"optimizer: {_one_line(error)}") from None


def validate_evaluation(cfg: DictConfig) -> None:
    """Check an evaluation config (conf/evaluate.yaml); the checkpoint's own checks come after loading."""
    single, several = _get(cfg, "checkpoint"), _get(cfg, "checkpoints")
    if single is not None and not isinstance(single, (str, ListConfig)):
        raise ConfigError(f"checkpoint={single!r} must be a path to a checkpoint file or a run directory")
    if not isinstance(several, ListConfig) or not all(isinstance(p, str) for p in several):
        raise ConfigError(f"checkpoints={_plain(several)!r} must be a list of paths")
    if single is None and len(several) == 0:
        raise ConfigError("checkpoint is missing: pass checkpoint=<file or run dir> or checkpoints=[a,b,...]")
    labels = _get(cfg, "labels")
    if not isinstance(labels, ListConfig):
        raise ConfigError(f"labels={_plain(labels)!r} must be a list of names")
    n_checkpoints = len(checkpoint_paths(cfg))
    if len(labels) not in (0, n_checkpoints):
        raise ConfigError(f"labels has {len(labels)} entries; expected one per checkpoint ({n_checkpoints})")
    _int(cfg, "n_paths", minimum=MIN_EVALUATION_PATHS)
    _int(cfg, "seed", minimum=0, optional=True)
    _int(cfg, "chunk_size", minimum=1)
    _choice(cfg, "scheme", SCHEMES, optional=True)
    _choice(cfg, "dtype", tuple(DTYPES), optional=True)
    _device_name(cfg, "device")
    _int(cfg, "num_threads", minimum=1, optional=True)
    _int(cfg, "inflation_n_paths", minimum=MIN_EVALUATION_PATHS)
    _int(cfg, "n_trajectories", minimum=0)
    inflations = _get(cfg, "inflations")
    if not isinstance(inflations, ListConfig) or not all(_is_real(p) and p >= 0 for p in inflations):
        raise ConfigError(f"inflations={_plain(inflations)!r} must be a list of numbers >= 0 (0.1 is +10%)")


def checkpoint_paths(cfg: DictConfig) -> list[str]:
    """The checkpoints an evaluation config names: ``checkpoint`` (one, or a list) then ``checkpoints``."""
    single = cfg.get("checkpoint")
    paths = [] if single is None else [single] if isinstance(single, str) else list(single)
    return [str(p) for p in paths] + [str(p) for p in cfg.get("checkpoints") or []]


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value


# ----------------------------------------------------------------- builders
def build_system(node: DictConfig, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu") -> System:
    """The system a ``system`` node names (``_target_`` + constructor arguments), moved to dtype/device."""
    system = instantiate(node, _convert_="all")
    if not isinstance(system, System):
        raise ConfigError(f"system._target_={node.get('_target_')!r} does not build a risk_control System")
    return system.to(dtype=dtype, device=device)


def build_risk(node: DictConfig) -> RiskMeasure:
    risk = instantiate(node, _convert_="all")
    if not isinstance(risk, RiskMeasure):
        raise ConfigError(f"risk._target_={node.get('_target_')!r} does not build a risk_control RiskMeasure")
    return risk


def build_optimizer(node: DictConfig) -> OptimizerFactory:
    """``params -> Optimizer`` (the node has ``_partial_: true``)."""
    factory = instantiate(node, _convert_="all")
    if not callable(factory):
        raise ConfigError(f"optimizer._target_={node.get('_target_')!r} must build a callable (set _partial_: true)")
    return factory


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
        config = OmegaConf.create(record["config"])
        dtype = dtype or resolve_dtype(config.scenarios.dtype)
        system = build_system(config.system, dtype=dtype, device=device)
        plot_system = build_system(config.system)
        risk = build_risk(config.risk)
        state = record["policy"]
        policy = Policy(state["feedforward"].to(dtype=dtype, device=device),
                        state["reference"].to(dtype=dtype, device=device), system.horizon,
                        gain=state["gain"].to(dtype=dtype, device=device))
        seed, scheme = int(config.scenarios.seed), str(config.scenarios.scheme)
    except ConfigError:
        raise
    except Exception as error:  # noqa: BLE001 - a checkpoint whose contents do not rebuild
        raise ConfigError(f"{where}: cannot rebuild the policy ({_one_line(error)})") from None
    if system.name != record["system"]:
        raise ConfigError(f"{where}: its config builds {system.name!r} but it records system {record['system']!r}")
    return CheckpointParts(config, system, plot_system, policy, risk, seed, scheme)
