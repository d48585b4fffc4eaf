"""``risk-control <command> --help``: the command's groups, then every key of its composed config
with its value, its range (from the schema, :mod:`risk_control.config.schema`) and what it
means (the comment beside it in its conf/ file).

The config is the one the command line composes (``--config-dir``, ``system=...`` and every
override apply), got from Hydra's own ``--cfg all``; nothing runs.
"""
from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path
from typing import Callable, Sequence

from omegaconf import DictConfig, OmegaConf

from ..config.check import variant_node
from ..config.fields import META_KEYS, Field, Node, Variants
from ..errors import ConfigError

__all__ = ["render_help", "yaml_comments"]


_KEY = re.compile(r"^(?P<indent>\s*)(?P<key>[A-Za-z_][\w]*)\s*:(?P<rest>.*)$")


def _comment(rest: str) -> str:
    """The trailing ``# comment`` of a YAML line's value part ('' when none; a # in quotes is kept)."""
    quote = None
    for i, char in enumerate(rest):
        if char in "'\"":
            quote = None if quote == char else quote or char
        elif char == "#" and quote is None and (i == 0 or rest[i - 1].isspace()):
            return rest[i + 1:].strip()
    return ""


def yaml_comments(text: str) -> dict[str, str]:
    """``{dotted key: its comment}`` for a YAML file's text: the comment on the key's line and the
    comment lines that continue it, else the comment block right above the key."""
    out: dict[str, str] = {}
    stack: list[tuple[int, str]] = []  # (indent, key) of the enclosing mappings
    above: list[str] = []
    last: str | None = None
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            body = stripped.lstrip("#").strip()
            if last is not None and out.get(last) and len(line) - len(line.lstrip()) > 0:
                out[last] += " " + body   # a trailing comment continued on the next lines
            elif not body.startswith("@"):
                above.append(body)
            continue
        match = _KEY.match(line)
        if not match or stripped.startswith("-"):
            above, last = [], None if not stripped else last
            continue
        indent = len(match.group("indent"))
        while stack and stack[-1][0] >= indent:
            stack.pop()
        dotted = ".".join([k for _, k in stack] + [match.group("key")])
        stack.append((indent, match.group("key")))
        comment = _comment(match.group("rest"))
        out[dotted] = comment or " ".join(above)
        last = dotted if comment else None
        above = []
    return {k: v for k, v in out.items() if v}


def _leaves(value, prefix: str = ""):
    if isinstance(value, dict) and value:
        for key, item in value.items():
            yield from _leaves(item, f"{prefix}{key}.")
    else:
        yield prefix[:-1], value


def _spec(schema: Node, dotted: str, cfg: DictConfig):
    """The schema's Field for a full key (a Variants picks its ``_target_``'s node), or None."""
    node: object = schema
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if isinstance(node, Variants):
            target = OmegaConf.select(cfg, ".".join(parts[:i] + ["_target_"]), default=None)
            try:
                node = variant_node(node, str(target), ".".join(parts[:i])) if target else None
            except ConfigError:  # a class that does not import: no ranges to show
                return None
        if not isinstance(node, Node):
            return None
        node = node.fields.get(part)
    return node if isinstance(node, Field) else None


def _own_class(schema: Node, key: str, cfg: DictConfig) -> str:
    """For a key of a class the schema does not list (a user's own): who checks it."""
    group = key.split(".")[0]
    spec = schema.fields.get(group)
    target = OmegaConf.select(cfg, f"{group}._target_", default=None)
    if isinstance(spec, Variants) and target and target not in spec.schemas and not key.endswith("._target_"):
        return f"checked by {str(target).rsplit('.', 1)[-1]}'s constructor"
    return ""


def _show(value) -> str:
    """A value as it is written on the command line."""
    if isinstance(value, bool) or value is None:
        return {True: "true", False: "false", None: "null"}[value]
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(map(_show, value)) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_show(v)}" for k, v in value.items()) + "}"
    return str(value)


def _short(text: str, limit: int = 200) -> str:
    """A long comment cut after its first sentence(s) that fit ``limit`` characters."""
    if len(text) <= limit:
        return text
    cut = text.rfind(". ", 0, limit)
    return text[:cut + 1] if cut > 40 else text[:limit].rstrip() + "…"


def _sources(full: DictConfig) -> list[Path]:
    sources = OmegaConf.select(full, "hydra.runtime.config_sources", default=[]) or []
    return [Path(s.path) for s in sources if s.get("schema") == "file" and s.get("path")]


def _groups_line(dirs: Sequence[Path], groups: Sequence[str]) -> str:
    rows = []
    for group in groups:
        options = sorted({p.stem for d in dirs for p in (d / group).glob("*.yaml")})
        rows.append(f"{group}: {', '.join(options)}")
    return "\n".join(rows)


def render_help(command: str, compose: Callable[[], str], schema: Node, primary: str,
                groups: Sequence[str], usage: str) -> str:
    """The help text of ``command``: ``compose()`` returns Hydra's ``--cfg all`` YAML of the
    command line; ``primary`` is the command's config file name (train), ``groups`` its own groups."""
    full = OmegaConf.create(compose())
    dirs = _sources(full)
    choices = OmegaConf.to_container(OmegaConf.select(full, "hydra.runtime.choices", default={}) or {})
    comments: dict[str, str] = {}
    for directory in dirs:
        if (directory / f"{primary}.yaml").is_file():
            comments.update({k: v for k, v in yaml_comments((directory / f"{primary}.yaml").read_text()).items()
                             if k not in comments})
    for group, choice in choices.items():
        if choice is None or "/" in group:
            continue
        for directory in dirs:
            file = directory / group / f"{choice}.yaml"
            if file.is_file():
                comments.update({f"{group}.{k}": v for k, v in yaml_comments(file.read_text()).items()})
                break
    cfg = OmegaConf.masked_copy(full, [k for k in full if k != "hydra"])
    rows, told = [], set()
    for key, value in _leaves(OmegaConf.to_container(cfg, resolve=False)):
        if key.rpartition(".")[2] in META_KEYS[1:] or key == "":
            continue
        spec = _spec(schema, key, cfg)
        bound = (spec.bound() + (" or null" if spec.nullable else "") if spec is not None
                 else _own_class(schema, key, cfg))
        parent = key.rpartition(".")[0]
        meaning = comments.get(key, "")
        if not meaning and parent in comments and parent not in told:  # a group's comment, at its first key
            meaning, _ = comments[parent], told.add(parent)
        text = " ".join(part for part in (f"[{bound}]" if bound else "", _short(meaning)) if part)
        rows.append((f"{key}={_show(value)}", text))
    width = min(max((len(k) for k, _ in rows), default=0), 40)
    lines = [f"  {k:<{width}}  {t}".rstrip() if len(k) <= width else f"  {k}\n  {'':<{width}}  {t}".rstrip()
             for k, t in rows]
    chosen = ", ".join(f"{g}={choices[g]}" for g in groups if choices.get(g) is not None)
    return (f"{usage}\n\n== Configuration groups ==\nCompose your configuration from those groups "
            f"(group=option)\n\n{_groups_line(dirs, groups)}\n\n== Config ==\nOverride anything in the "
            f"config (key=value); each key with its value now{' (' + chosen + ')' if chosen else ''}, "
            f"[what it may be] and what it means:\n\n" + "\n".join(lines) +
            "\n\nHydra's own flags (--cfg job, --info, ...): --hydra-help")


def capture_stdout(run: Callable[[], object]) -> str:
    """What ``run()`` prints on stdout."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        run()
    return buffer.getvalue()
