"""What a config may build, by registered name: systems, risk measures, ``torch.optim`` optimizers
and feedback modules.

Nothing read from a file names code to run. A ``_target_`` is looked up in these tables and
the class is called with the node's plain arguments (numbers, strings, booleans, None and
lists of them); there is no ``hydra.utils.instantiate``, so neither a nested ``_target_`` nor
``_args_``/``_recursive_`` can reach an import or a call. A target outside the tables, a
mapping among the arguments or an interpolation left in a checkpoint's config is refused
with one :class:`~risk_control.errors.ConfigError` line before anything is built.

One exception, for the user's own command line: a *trusted* system or policy node (composed
from conf/ by Hydra, i.e. written by whoever runs the command) may name a class that is not
registered yet; its module is imported and the class registered if it is a
:class:`~risk_control.systems.base.System` (a system) or an ``nn.Module`` (a feedback). A module
that cannot be imported is named in the one-line error, with the PYTHONPATH hint.

A config read from a file (a checkpoint's, a study's config.yaml) is never trusted, even once
it becomes the config of a resumed run: :func:`check_file_config` checks it *before anything is
imported*. Its values must be plain (no interpolation: a resolver is code), ``_target_`` may
appear only in its system, risk, optimizer and policy nodes, and each must be a registered class
or one of the classes the command's own configs name (:func:`command_classes`: the composed
config's system and policy nodes, and every option of the system/ and policy/ groups on Hydra's
search path, i.e. conf/ and ``--config-dir``). So a checkpoint of your own system resumes or
evaluates when the command names its config (``--config-dir my_conf``) or the class is
registered (``register_system`` / ``register_feedback``, as a decorator in your module).
"""
from __future__ import annotations

import functools
import math
from typing import Any, Callable

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from torch import nn

from .. import risk as _risk
from ..errors import ConfigError
from ..feedback import LinearFeedback, MLPFeedback, TimeVaryingFeedback
from ..systems import Astrobee, Unicycle
from ..systems.base import System
from .check import find

__all__ = ["register_system", "register_risk", "register_feedback", "admit", "build", "registered", "check_plain",
           "check_plain_tree", "registered_class", "command_classes", "check_file_config", "FILE_GROUPS"]


_SYSTEMS: dict[str, type] = {"risk_control.systems.Unicycle": Unicycle, "risk_control.systems.Astrobee": Astrobee}
_RISKS: dict[str, type] = {f"risk_control.risk.{c.__name__}": c for c in (
    _risk.Expectation, _risk.CVaR, _risk.WorstCase, _risk.MeanCVaR, _risk.MeanUpperSemideviation)}
_OPTIMIZERS: dict[str, type] = {f"torch.optim.{name}": cls for name, cls in vars(torch.optim).items()
                                if isinstance(cls, type) and issubclass(cls, torch.optim.Optimizer)
                                and cls is not torch.optim.Optimizer}
_FEEDBACKS: dict[str, type] = {f"risk_control.feedback.{c.__name__}": c
                               for c in (LinearFeedback, TimeVaryingFeedback, MLPFeedback)}
_TABLES = {"system": _SYSTEMS, "risk": _RISKS, "optimizer": _OPTIMIZERS, "feedback": _FEEDBACKS}
_META = {"system": ("_target_",), "risk": ("_target_",), "optimizer": ("_target_", "_partial_"),
         "feedback": ("_target_",)}
_PLAIN = (str, int, float, bool, type(None))


def _target_of(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_system(cls: type | None = None, *, name: str | None = None) -> Callable | type:
    """Register a :class:`System` subclass under its dotted path (and ``name``, if given), so that
    a checkpoint that names it can be rebuilt. Usable as ``@register_system``."""
    def add(klass: type) -> type:
        if not (isinstance(klass, type) and issubclass(klass, System)):
            raise TypeError(f"register_system: {klass!r} is not a risk_control System subclass")
        for key in (_target_of(klass), name):
            if key:
                _SYSTEMS[key] = klass
        return klass
    return add if cls is None else add(cls)


def register_risk(cls: type) -> type:
    """Register a :class:`~risk_control.risk.RiskMeasure` subclass under its dotted path."""
    if not (isinstance(cls, type) and issubclass(cls, _risk.RiskMeasure)):
        raise TypeError(f"register_risk: {cls!r} is not a risk_control RiskMeasure subclass")
    _RISKS[_target_of(cls)] = cls
    return cls


def register_feedback(cls: type) -> type:
    """Register a feedback ``nn.Module`` class, built as ``cls(state_dim, control_dim, horizon,
    **keys, dtype=...)``, under its dotted path, so that a checkpoint that names it can be rebuilt."""
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise TypeError(f"register_feedback: {cls!r} is not an nn.Module subclass")
    _FEEDBACKS[_target_of(cls)] = cls
    return cls


def admit(kind: str, node: DictConfig | dict) -> type:
    """Register the class a *trusted* node names (the command's own config), without building it,
    so that a checkpoint naming the same class can be rebuilt; returns the class."""
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=True)
    if not isinstance(node, dict):
        raise ConfigError(f"{kind}={node!r} must be a group of keys with a _target_")
    return _lookup(kind, node.get("_target_"), "policy" if kind == "feedback" else kind, trusted=True)


def registered_class(target: str) -> type | None:
    """The class registered under ``target`` in any table, else None (nothing is imported)."""
    for table in _TABLES.values():
        if isinstance(target, str) and target in table:
            return table[target]
    return None


def registered(kind: str) -> list[str]:
    """The names a ``kind`` ("system", "risk", "optimizer", "feedback") node may build."""
    return sorted(_TABLES[kind])


def check_plain(value: Any, where: str) -> None:
    """Raise ConfigError unless ``value`` is plain data: scalars and (nested) lists of them, with no
    interpolation; ``where`` is its full key."""
    if isinstance(value, str) and "${" in value:
        raise ConfigError(f"{where}={value!r} is an interpolation; a config read from a file holds plain values")
    if isinstance(value, float) and not math.isfinite(value):
        return  # inf and nan are data (the constructor judges them)
    if isinstance(value, _PLAIN):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            check_plain(item, f"{where}[{i}]")
        return
    kind = "a mapping" if isinstance(value, dict) else type(value).__name__
    raise ConfigError(f"{where} is {kind}; a registered class takes plain numbers, strings and lists")


def check_plain_tree(value: Any, where: str) -> None:
    """Like :func:`check_plain`, through nested mappings too (a whole config read from a file)."""
    if isinstance(value, dict):
        for key, item in value.items():
            check_plain_tree(item, f"{where}.{key}")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            check_plain_tree(item, f"{where}[{i}]")
    else:
        check_plain(value, where)


def _lookup(kind: str, target: Any, where: str, trusted: bool) -> type:
    table = _TABLES[kind]
    if not isinstance(target, str) or not target:
        raise ConfigError(f"{where}._target_={target!r} must name a registered {kind}")
    if target in table:
        return table[target]
    if trusted and kind in ("system", "feedback"):  # the user's own command line names their own class
        obj, why = find(target)
        if why is not None:
            raise ConfigError(f"{where}._target_={target!r} cannot be imported: {why}")
        if kind == "system" and isinstance(obj, type) and issubclass(obj, System):
            register_system(obj, name=target)
            return obj
        if kind == "feedback" and isinstance(obj, type) and issubclass(obj, nn.Module):
            _FEEDBACKS[target] = obj
            return obj
    hint = {"system": "; register your own with risk_control.config.registry.register_system, or pass its config "
                      "as system=...",
            "feedback": "; register your own with risk_control.config.registry.register_feedback"}.get(kind, "")
    raise ConfigError(f"{where}._target_={target!r} is not a registered {kind}; expected one of "
                      f"{', '.join(registered(kind))}{hint}")


def build(kind: str, node: DictConfig | dict, *, trusted: bool, where: str | None = None,
          context: dict | None = None) -> Any:
    """The object a ``kind`` node names: ``cls(**arguments, **context)`` (an optimizer:
    ``partial(cls, **arguments)``); ``context`` holds what the run fixes and the node may not set
    (a feedback's dimensions, horizon and dtype).

    ``trusted``: the node comes from the command's own composed config, whose interpolations
    are resolved here; otherwise (a checkpoint's config) none may be left.
    """
    where = where or kind
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=trusted)
    if not isinstance(node, dict):
        raise ConfigError(f"{where}={node!r} must be a group of keys with a _target_")
    cls = _lookup(kind, node.get("_target_"), where, trusted)
    arguments = {}
    for key, value in node.items():
        key = str(key)
        if key.startswith("_"):
            if key not in _META[kind]:
                raise ConfigError(f"{where}.{key} is not allowed; a {kind} node takes {', '.join(_META[kind])} "
                                  "and the class's arguments")
            continue
        if context and key in context:
            raise ConfigError(f"{where}.{key} is set by the run ({', '.join(context)}); remove it from the config")
        check_plain(value, f"{where}.{key}")
        arguments[key] = value
    if kind == "optimizer":
        if node.get("_partial_") is not True:
            raise ConfigError(f"{where}._partial_ must be true: the optimizer is built once its parameters are known")
        return functools.partial(cls, **arguments)
    return cls(**arguments, **(context or {}))


# ----------------------------------------------------------------- configs read from files
# The nodes of a training config that name a class, and the table each is looked up in.
FILE_GROUPS = {"system": "system", "risk": "risk", "optimizer": "optimizer", "policy": "feedback"}
_OWN_GROUPS = {"system": "system", "policy": "feedback"}  # the kinds a trusted config may add


def _raw_target(node: Any) -> str | None:
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=False)
    target = node.get("_target_") if isinstance(node, dict) else None
    return target if isinstance(target, str) and target and "${" not in target else None


def command_classes(command: DictConfig | None = None) -> dict[str, dict[str, Any]]:
    """``kind -> {target: its trusted node}`` for the system and feedback classes the command's own
    configs name: ``command``'s (the composed config) system and policy nodes, and every option of
    the system/ and policy/ groups on the running Hydra app's search path (conf/ and
    ``--config-dir``). Nothing is imported; outside a Hydra app only ``command`` counts."""
    out: dict[str, dict[str, Any]] = {kind: {} for kind in _OWN_GROUPS.values()}
    if isinstance(command, DictConfig):
        for group, kind in _OWN_GROUPS.items():
            node = command.get(group) if group in command else None
            if (target := _raw_target(node)) is not None:
                out[kind][target] = node
    try:
        from hydra.core.global_hydra import GlobalHydra
        from hydra.core.object_type import ObjectType

        if not GlobalHydra.instance().is_initialized():
            return out
        sources = GlobalHydra.instance().config_loader().get_sources()
    except Exception:  # noqa: BLE001 - no search path to read: the composed config alone counts
        return out
    for source in sources:
        for group, kind in _OWN_GROUPS.items():
            try:
                options = source.list(group, ObjectType.CONFIG) if source.is_group(group) else []
            except Exception:  # noqa: BLE001 - an unreadable source names nothing
                continue
            for option in options:
                try:
                    node = source.load_config(f"{group}/{option}").config
                except Exception:  # noqa: BLE001 - a broken option names nothing (composing it would say why)
                    continue
                if (target := _raw_target(node)) is not None:
                    out[kind].setdefault(target, node)
    return out


def _targets(value: Any, key: str = "") -> list[tuple[str, Any]]:
    """``(dotted key of the node, its _target_)`` for every mapping under ``value`` holding one."""
    found = []
    if isinstance(value, dict):
        if "_target_" in value:
            found.append((key, value["_target_"]))
        for name, item in value.items():
            found += _targets(item, f"{key}.{name}" if key else str(name))
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            found += _targets(item, f"{key}[{i}]")
    return found


def _refuse_aliases(text: str, where: str) -> None:
    """YAML anchors and aliases are refused before parsing: a few lines of them expand to a config
    of exponential size (no training config written by this project holds one)."""
    import yaml

    try:
        for token in yaml.scan(text, Loader=yaml.SafeLoader):
            if isinstance(token, (yaml.AnchorToken, yaml.AliasToken)):
                raise ConfigError(f"{where} config holds a YAML "
                                  f"{'anchor' if isinstance(token, yaml.AnchorToken) else 'alias'} "
                                  f"(&name or *name); a config read from a file holds plain values")
    except yaml.YAMLError:
        return  # the parser that follows names what is wrong


def check_file_config(config: Any, where: str, command: DictConfig | None = None,
                      unbuilt: tuple[str, ...] = ()) -> DictConfig:
    """A config read from a file (YAML text or a mapping), checked as data before anything in it is
    imported or resolved; returns it as a DictConfig, or raises one ConfigError line prefixed with
    ``where`` (e.g. ``resume=run: the checkpoint's``).

    Its values are plain (an interpolation or resolver is refused), ``_target_`` appears only in the
    :data:`FILE_GROUPS` nodes, and each names a registered class or (a system or a feedback) one of
    :func:`command_classes` ``(command)``, which is then imported as the command's own config would be.
    The groups in ``unbuilt`` are those the command never builds (export builds only the feedback):
    their ``_target_`` must be a dotted name, and is neither looked up nor imported."""
    node = config
    try:
        if isinstance(config, str):
            _refuse_aliases(config, where)
            node = OmegaConf.create(config)
        elif isinstance(config, dict):
            node = OmegaConf.create(config)
    except ConfigError:
        raise
    except Exception as error:  # noqa: BLE001 - YAML that does not parse, values that are no config
        cause = " ".join(str(error).split())[:200] or f"{type(error).__name__}: not a mapping"
        raise ConfigError(f"{where} config is not readable YAML ({cause})") from None
    if not isinstance(node, DictConfig):
        kind = "a list" if isinstance(node, (list, ListConfig)) else type(node).__name__
        raise ConfigError(f"{where} config is {kind}; expected a mapping of config groups")
    try:
        tree = OmegaConf.to_container(node, resolve=False)
        check_plain_tree(tree, "config")
        targets = _targets(tree)
    except ConfigError as error:
        raise ConfigError(f"{where} {error}") from None
    except RecursionError:
        raise ConfigError(f"{where} config is nested too deeply to be a training config") from None
    own = None
    for key, target in targets:
        full = f"config{'.' + key if key else ''}._target_={target!r}"
        if key not in FILE_GROUPS:
            raise ConfigError(f"{where} {full} is not allowed; a config read from a file names classes only in "
                              f"{', '.join(FILE_GROUPS)}")
        kind = FILE_GROUPS[key]
        if not isinstance(target, str) or not target:
            raise ConfigError(f"{where} {full} must name a registered {kind}")
        if target in _TABLES[kind] or (key in unbuilt and all(p.isidentifier() for p in target.split("."))):
            continue
        own = command_classes(command) if own is None else own
        if target in own.get(kind, {}):
            try:  # the command's own config names it: import it as that config would
                _lookup(kind, target, key, trusted=True)
            except ConfigError as error:
                raise ConfigError(f"{where} config.{error}") from None
            continue
        hint = (f"; to use your own, name its config in the command (--config-dir <folder> {key}=<its config>) "
                f"or register it with risk_control.config.registry.register_{kind}" if kind in ("system", "feedback")
                else f"; register your own with risk_control.config.registry.register_{kind}" if kind == "risk" else "")
        raise ConfigError(f"{where} {full} is not a registered {kind} nor a class the command's own configs name "
                          f"(nothing in it was imported); expected one of {', '.join(registered(kind))}{hint}")
    return node
