"""What a resumed run may change: the saved config against the command line's.

``resume=<run>`` rebuilds the run's own saved config, with the keys named on the command line
as changes on top (:func:`config_on_resume`). :func:`resume_changes` lists what a config changes
relative to a saved one (``key: old → new``), leaving out the keys a resume may change freely
(:data:`FREE_ON_RESUME`: how long it runs, how it logs, where it computes); the trainer refuses
the others unless ``allow_config_change=true``, and never allows :data:`FIXED_ON_RESUME`, which
fix the shapes of what a checkpoint holds. A saved config is data: plain values only, no
interpolation (:func:`check_saved_config`).
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterable

from omegaconf import DictConfig, OmegaConf

from ..errors import ConfigError
from . import registry
from .fields import show

__all__ = ["FREE_ON_RESUME", "FIXED_ON_RESUME", "ABSENT", "RUN_KEYS", "resume_changes", "describe_changes",
           "check_saved_config", "config_on_resume", "command_line_keys", "check_resume_config",
           "load_file_config", "quote", "override", "shown_value"]


# Keys a resumed run may change freely: how long it runs, how it logs, where and in what
# pieces it computes. A prefix covers its whole group.
FREE_ON_RESUME = ("algorithm.iterations", "algorithm.chunk_size", "logging", "scenarios.device", "reference.cache",
                  "resume", "allow_config_change", "output_dir", "distributed", "hydra")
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


def check_saved_config(saved: Any, where: str, command: DictConfig | None = None) -> DictConfig:
    """A checkpoint's config (YAML text) is data, checked before anything in it is imported or
    resolved (:func:`~risk_control.config.registry.check_file_config`): plain values only, no
    interpolation (a resolver is code), and every class it names registered or named by the
    command's own configs (``command``, the composed command line, and the search path); else one
    ConfigError line prefixed with ``where``. Returns it as a DictConfig."""
    return registry.check_file_config(saved, f"{where}: the checkpoint's", command)


def load_file_config(path: str | os.PathLike, where: str, limit: int = 2**20) -> DictConfig:
    """A YAML config another run wrote (a study's config.yaml), read as data: at most ``limit``
    bytes of a regular file, plain values only (no interpolation or resolver is resolved); else one
    ConfigError line that starts with ``where``."""
    file = Path(path)
    try:
        if not file.is_file():
            raise ConfigError(f"{where}: {file} is not a file")
        if file.stat().st_size > limit:
            raise ConfigError(f"{where}: {file} is {file.stat().st_size:,} bytes; a config is at most {limit:,}")
        text = file.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"{where}: {file} is unreadable ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: {file} is not UTF-8 text") from None
    return registry.check_file_config(text, f"{where}: {file}:")


def quote(value: Any) -> str:
    """``value`` as a quoted Hydra override value that composes back to exactly ``str(value)``:
    any path a filesystem allows (unicode, brackets, commas, ``=``, spaces, quotes, ``${``)."""
    text = re.sub(r"(\\+)(?='|$|\$\{)", lambda m: m.group(1) * 2, str(value))  # backslashes before an escape
    return "'" + text.replace("'", "\\'").replace("${", "\\${") + "'"


def override(key: str, value: Any) -> str:
    """``key='value'``: an override that sets ``key`` to the string ``value`` whatever it holds."""
    return f"{key}={quote(value)}"


def shown_value(value: Any) -> str:
    """``str(value)`` as a command line shows it to a user: bare when Hydra reads it back as that
    same string (``outputs/train/run``), else quoted as :func:`quote` does (``'ü [x],=b'``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    text = str(value)
    try:
        parsed = OverridesParser.create().parse_override(f"key={text}")
        if parsed.is_sweep_override() or parsed.value() != text:
            return quote(text)
    except Exception:  # noqa: BLE001 - Hydra's grammar does not take it bare
        return quote(text)
    return text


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
