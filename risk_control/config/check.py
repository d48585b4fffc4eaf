"""A config checked against its schema, and the classes its ``_target_`` names found without importing.

:func:`check` walks a config beside a :class:`~risk_control.config.fields.Node`: every key must be
in the schema, every value must pass its field, and a node with a ``_target_`` is checked against
the signature of the class it names (registered classes only, :mod:`risk_control.config.registry`).
:func:`find` locates a dotted class path for the registry, naming the missing module in one line.
"""
from __future__ import annotations

import difflib
import importlib
import inspect
from typing import Any

from omegaconf import DictConfig, OmegaConf

from ..errors import ConfigError
from .fields import META_KEYS, Field, Node, Text, Variants, show

__all__ = ["PYTHONPATH_HINT", "find", "locate", "variant_node", "check"]


PYTHONPATH_HINT = "is it on PYTHONPATH? (run from its folder with PYTHONPATH=.)"


def _why(error: BaseException) -> str:
    return f"{type(error).__name__}: {' '.join(str(error).split())}"


def find(target: str) -> tuple[Any, str | None]:
    """The object a dotted ``_target_`` names (module attributes, submodules, nested classes), and
    None or why it is not there. It imports: call it only on a *trusted* name (the command's own
    config), never on one read from a file (see :func:`risk_control.config.registry.check_file_config`).

    The reason names the module: ``there is no module 'my_mod'; is it on PYTHONPATH? ...`` or
    ``importing module 'my_mod' failed (NameError: ...)``; it is None when the modules import but
    lack the attribute."""
    parts = target.split(".")
    if not all(part.isidentifier() for part in parts):
        return None, None
    obj: Any = None
    for depth, part in enumerate(parts, 1):
        if depth > 1 and hasattr(obj, part):
            obj = getattr(obj, part)
            continue
        if depth > 1 and not inspect.ismodule(obj):
            return None, None
        module = ".".join(parts[:depth])
        try:
            obj = importlib.import_module(module)
        except ModuleNotFoundError as error:
            if error.name == module:  # this module itself, not one it imports
                if depth == 1:
                    return None, f"there is no module {module!r}; {PYTHONPATH_HINT}"
                return None, None  # the parent imported and has no such attribute
            return None, f"importing module {module!r} failed ({_why(error)}); {PYTHONPATH_HINT}"
        except (Exception, SystemExit) as error:  # noqa: BLE001 - the module's own code raised
            return None, f"importing module {module!r} failed ({_why(error)})"
    return obj, None


def locate(target: str) -> Any:
    """The object a dotted ``_target_`` names, or None (see :func:`find`, which says why)."""
    return find(target)[0]


def _signature_node(target: str, where: str) -> Node:
    """A class the schema does not list: its constructor's keyword names, any value (the constructor checks).

    A registered class (:mod:`risk_control.config.registry`) is taken from the registry, never imported by name."""
    from . import registry  # registry imports this module

    obj, why = registry.registered_class(target), None
    if obj is None:
        obj, why = find(target)
    if not callable(obj):
        raise ConfigError(f"{where}._target_={target!r} must name an importable class{': ' + why if why else ''}")
    try:
        params = list(inspect.signature(obj).parameters.values())
    except (TypeError, ValueError):  # a builtin without a signature: let the constructor judge
        return Node({}, extra=("*",))
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return Node({}, extra=("*",))
    return Node({}, extra=tuple(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)))


def _value(node: DictConfig, key: str, full: str) -> Any:
    try:
        return node[key]
    except Exception as error:  # noqa: BLE001 - an interpolation that does not resolve
        raw = OmegaConf.to_container(node, resolve=False).get(key)
        cause = " ".join(str(error).split("\n")[0].split())
        raise ConfigError(f"{full}={raw!r} cannot be resolved ({cause})") from None


def _first_leaf(value: Any, key: str) -> tuple[str, Any]:
    """The full key and value of the first leaf under a plain container: an unknown nested
    key is named down to its leaf, e.g. ``system.foo.bar=1``."""
    while isinstance(value, dict) and len(value) > 0:
        first = next(iter(value))
        key, value = f"{key}.{first}", value[first]
    return key, value


def variant_node(variants: Variants, target: str, where: str) -> Node:
    """The schema of a :class:`~risk_control.config.fields.Variants` node whose ``_target_`` is ``target``:
    its own for a known class, else the signature of the registered class it names."""
    node = variants.schemas.get(target) or _signature_node(target, where)
    return Node({"_target_": Text(), **node.fields}, extra=(*node.extra, *META_KEYS))


def check(cfg: DictConfig, schema: Node, prefix: str = "", where: str | None = None, *,
          partial: bool = False) -> None:
    """Check ``cfg`` against ``schema``; raise :class:`ConfigError` (one line) at the first problem.

    ``prefix`` is the full key of ``cfg`` plus a dot ("" at the root); ``where`` names the
    node in messages. Unknown keys are reported first: a misspelled key is the likeliest
    cause of what follows. ``partial`` checks only the values present that the schema knows,
    as for a config that a file holds (an older version may have written fewer or other keys).
    """
    allowed = set(schema.fields) | set(schema.extra)
    for key in [] if partial else map(str, cfg.keys()):
        if key in allowed or "*" in schema.extra or (prefix == "" and key == "hydra"):
            continue
        full, value = _first_leaf(OmegaConf.to_container(cfg, resolve=False)[key], prefix + key)
        where = where or prefix.rstrip(".") or "the config"
        known = ", ".join(k for k in sorted(allowed) if k not in META_KEYS) or "no keys"
        near = difflib.get_close_matches(key, [k for k in allowed if k not in META_KEYS], n=1, cutoff=0.6)
        hint = f"; did you mean {prefix}{near[0]}?" if near else ""  # a near miss: the key it meant
        raise ConfigError(f"{full}={show(value)} is not a config key; {where} has {known}{hint}")
    for key, spec in schema.fields.items():
        full = prefix + key
        if key not in cfg or OmegaConf.is_missing(cfg, key):
            if spec.required and not partial:
                raise ConfigError(f"{full} is missing from the config")
            continue
        value = _value(cfg, key, full)
        if isinstance(spec, Field):
            try:
                spec.check(full, value)
            except ConfigError as error:
                raw = cfg._get_node(key)._value()  # an interpolation: say where the value came from
                if isinstance(raw, str) and OmegaConf.is_interpolation(cfg, key):
                    raise ConfigError(f"{error} (it is {raw})") from None
                raise
            continue
        if value is None and spec.nullable:
            continue
        if not isinstance(value, DictConfig):
            raise ConfigError(f"{full}={show(value)} must be a group of keys (a mapping)")
        if isinstance(spec, Variants):
            target = value.get("_target_")
            if not isinstance(target, str) or not target:
                raise ConfigError(f"{full}._target_={target!r} must name the class to build")
            check(value, variant_node(spec, target, full), full + ".", where=f"{full} ({target.rsplit('.', 1)[-1]})",
                  partial=partial)
        else:
            check(value, spec, full + ".", partial=partial)
