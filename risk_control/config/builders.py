"""From config nodes to the run's objects: the system, the risk measure, the optimizer partial, the feedback.

Each is built from its ``_target_`` node by registered name only (:mod:`risk_control.config.registry`:
no ``instantiate``, so a config, least of all one read from a checkpoint, cannot name code to
run), and library constructors only ever see plain numbers and lists. :func:`build_parts` builds
what a validated training config needs, :func:`checkpoint_parts` what evaluating a checkpoint
needs (no retraining, no reference solve).
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Callable, Iterable

import torch
from omegaconf import DictConfig, OmegaConf

from ..errors import CheckpointError, ConfigError
from ..feedback import LINEAR_NODE, check_feedback
from ..io.checkpoint_schema import check_record
from ..io.record import Checkpoint
from ..policy import Policy, upgrade_state
from ..risk import RiskMeasure
from ..systems.base import System
from . import registry

__all__ = ["DTYPES", "DEVICES", "OptimizerFactory", "one_line", "build_system", "build_risk", "build_optimizer",
           "build_feedback", "resolve_dtype", "resolve_device", "Parts", "build_parts", "CheckpointParts",
           "checkpoint_parts", "checkpoint_policy"]


DTYPES = {"float32": torch.float32, "float64": torch.float64}
DEVICES = ("cpu", "cuda", "auto")
OptimizerFactory = Callable[[Iterable[torch.Tensor]], torch.optim.Optimizer]


def one_line(error: BaseException) -> str:
    """An exception's message on one line; Hydra wraps constructor errors in
    InstantiationException, so the cause is what says what is wrong."""
    cause = error.__cause__ or error
    return " ".join(str(cause).split())


def build_system(node: DictConfig, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu", trusted: bool = True) -> System:
    """The system a ``system`` node names (a registered ``_target_`` + plain constructor arguments,
    :mod:`risk_control.config.registry`), moved to dtype/device. ``trusted=False`` for a config read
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


def build_feedback(node: DictConfig | dict | None, system: System, *, trusted: bool = True) -> torch.nn.Module:
    """The feedback K_λ a ``policy`` node names (None: the linear gain), built as
    ``cls(state_dim, control_dim, horizon, **keys, dtype=...)`` in the system's dtype and device."""
    context = {"state_dim": system.state_dim, "control_dim": system.control_dim, "horizon": system.horizon,
               "dtype": system.dtype}
    try:
        feedback = registry.build("feedback", LINEAR_NODE if node is None else node, trusted=trusted,
                                  where="policy", context=context)
        feedback = feedback.to(device=system.x0.device)
        check_feedback(feedback, system.state_dim, system.control_dim, system.x0)
    except ConfigError:
        raise
    except (TypeError, ValueError) as error:  # the constructor's own one-line complaint
        raise ConfigError(f"policy: {one_line(error)}") from None
    return feedback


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
    checkpoint: Checkpoint    # the file's checked record: path, system, iteration, ...


@contextlib.contextmanager
def _rebuilding(where: str):
    """Rebuilding from a checkpoint's contents: a payload error (CheckpointError) passes as it is, a
    config error gets the file's name, and anything else is one line saying the policy does not rebuild."""
    try:
        yield
    except CheckpointError:
        raise
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None
    except Exception as error:  # noqa: BLE001 - a checkpoint whose contents do not rebuild
        raise ConfigError(f"{where}: cannot rebuild the policy ({one_line(error)})") from None


def checkpoint_parts(record: dict | Checkpoint, *, dtype: torch.dtype | None = None,
                     device: torch.device | str = "cpu", command: str = "evaluate") -> CheckpointParts:
    """Rebuild system, policy and risk from a loaded checkpoint (see :mod:`risk_control.io.checkpoint`):
    what :func:`~risk_control.io.checkpoint.load_checkpoint` returns, or its checked Checkpoint.

    ``dtype`` None keeps the training dtype. Raises ConfigError naming the file if its config is unusable,
    CheckpointError naming the file and the key if its payload does not match the schema
    (:func:`~risk_control.io.checkpoint_schema.check_record`, for ``command``).
    """
    record = record.record() if isinstance(record, Checkpoint) else record
    where = f"checkpoint {record.get('path', '?')}"
    # the file's config names registered classes (or the command's own, registry.check_file_config):
    # nothing else in it is imported or run, and no interpolation in it is resolved (a resolver is code too)
    config = registry.check_file_config(record.get("config"), f"{where}:")
    from .compose import check_file_values  # compose builds on this module: imported at use
    check_file_values(config, f"{where}:")
    checkpoint = check_record(record, config, command)  # the payload as data, before anything is built from it
    with _rebuilding(where):
        dtype = dtype or resolve_dtype(str(config.scenarios.dtype))
        system = build_system(config.system, dtype=dtype, device=device, trusted=False)
        plot_system = build_system(config.system, trusted=False)
        risk = build_risk(config.risk, trusted=False)
        feedback = build_feedback(config.get("policy"), system, trusted=False)
        check_record(checkpoint, config, command, state_dim=system.state_dim, control_dim=system.control_dim,
                     feedback=feedback)
        policy = Policy.from_state(checkpoint.policy, system.horizon, dtype, device, feedback=feedback)
        seed, scheme = int(config.scenarios.seed), str(config.scenarios.scheme)
    if system.name != checkpoint.system:
        raise ConfigError(f"{where}: its config builds {system.name!r} but it records system {checkpoint.system!r}")
    _check_limits(system, checkpoint.control_limits, where)
    return CheckpointParts(config, system, plot_system, policy, risk, seed, scheme, checkpoint)


def _check_limits(system: System, recorded: list | None, where: str) -> None:
    """The rebuilt system's control limits are the ones the checkpoint records (to float32
    rounding: the record holds the training dtype's numbers)."""
    if recorded is None:
        return
    built = system.control_limits
    same = built is not None and torch.allclose(built.double().cpu(), torch.tensor(recorded, dtype=torch.float64),
                                                rtol=1e-6, atol=0.0)
    if not same:
        shown = None if built is None else built.double().cpu().tolist()
        raise ConfigError(f"{where}: its config builds control_limits={shown} but it records {recorded}")


def checkpoint_policy(record: dict | Checkpoint) -> Policy:
    """The trained policy of a loaded checkpoint from its tensors alone (float64 stays float64):
    no System is built, so a checkpoint of a user's own system exports without its class. The
    feedback module is built by registered name, as :func:`checkpoint_parts` builds it; the horizon
    is the checkpoint's ``horizon`` (older files: the config's ``system.horizon``, else the
    rebuilt system's)."""
    record = record.record() if isinstance(record, Checkpoint) else record
    where = f"checkpoint {record.get('path', '?')}"
    # data only: the system's, risk's and optimizer's names are never looked up nor imported here
    config = registry.check_file_config(record.get("config"), f"{where}:", unbuilt=("system", "risk", "optimizer"))
    with _rebuilding(where):
        checkpoint = check_record(record, config, "export")
        horizon = checkpoint.horizon if checkpoint.horizon is not None else OmegaConf.select(
            config, "system.horizon", default=None)
        if horizon is None:
            return checkpoint_parts(checkpoint, command="export").policy
        state = upgrade_state(checkpoint.policy)
        feedforward, reference = state["feedforward"], state["reference"]
        context = {"state_dim": int(reference.shape[1]), "control_dim": int(feedforward.shape[1]),
                   "horizon": float(horizon), "dtype": feedforward.dtype}
        node = config.get("policy")
        feedback = registry.build("feedback", LINEAR_NODE if node is None else node, trusted=False, where="policy",
                                  context=context)
        check_record(checkpoint, config, "export", feedback=feedback)
        return Policy.from_state(state, float(horizon), feedback=feedback)
