"""The command line checked before Hydra runs a command: one-line startup errors and exit codes.

Hydra reports a bad command line (a misspelled key written without ``+``, an
unknown group option, an override it cannot parse) in several lines, before the
task function runs. :class:`StartupErrors` turns that report into the one line
every other refusal gets::

    error: algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, ...; did you mean algorithm.eta=1?

A near miss gets the closest key (difflib), a group option its closest option; ``+`` (a key
the composed config lacks) is advised only where no key is near and the node takes its
class's own arguments. :func:`check_arguments` refuses, before Hydra parses anything, what
argparse would answer with its usage (an unknown ``--option``) or the override grammar with
a parser exception (a bare path: ``use checkpoint=<path>``).

Exit codes of both scripts: 0 done; 1 a bad configuration or checkpoint, or a
diverged run (one line on stderr); 128 + signal number when stopped by a signal
(130 SIGINT, 143 SIGTERM) after writing what the stop promises.
"""
from __future__ import annotations

import difflib
import io
import logging
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Sequence

from ..config.fields import Node, Variants

EXIT_ERROR = 1  # what Hydra exits with on a bad command line, and our scripts on any refusal
_HINT = "Set the environment variable HYDRA_FULL_ERROR=1"


def _fields(spec: object) -> dict:
    """The keys a schema node allows: a Node's fields, every variant's for a Variants."""
    if isinstance(spec, Variants):
        return {k: v for node in spec.schemas.values() for k, v in node.fields.items()}
    return dict(spec.fields) if isinstance(spec, Node) else {}


def dotted_keys(schema: Node, prefix: str = "", *, variants: bool = True) -> list[str]:
    """Every key (groups too) the schema knows, as full dotted names (``variants=False``: not
    the keys of a class's arguments)."""
    out = []
    for key, spec in _fields(schema).items():
        out.append(prefix + key)
        if variants or not isinstance(spec, Variants):
            out.extend(dotted_keys(spec, f"{prefix}{key}.", variants=variants))
    return out


def closest_key(key: str, schema: Node) -> str | None:
    """The key a misspelled ``key`` most likely meant: a close sibling (``risk.alpah`` gives
    ``risk.alpha``), else the same name elsewhere (``seed`` gives ``scenarios.seed``), else the
    closest full key; None when nothing is near."""
    keys = dotted_keys(schema)
    parent, _, leaf = key.rpartition(".")
    siblings = [k.rpartition(".")[2] for k in keys if k.rpartition(".")[0] == parent]
    close = difflib.get_close_matches(leaf, siblings, n=1, cutoff=0.6)
    if close:
        return f"{parent}.{close[0]}" if parent else close[0]
    for pool in (dotted_keys(schema, variants=False), keys):  # plain keys first: seed is scenarios.seed
        elsewhere = [k for k in pool if k.rpartition(".")[2] == leaf and k != key]
        if len(elsewhere) == 1:
            return elsewhere[0]
    close = difflib.get_close_matches(key, keys, n=1, cutoff=0.75)
    return close[0] if close else None


def closest(word: str, options) -> str | None:
    """The option closest to ``word`` (difflib), or None."""
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return close[0] if close else None


def _keys_of(schema: Node, dotted: str) -> str | None:
    """What the schema allows under ``dotted`` (a node's full key), as a phrase; None if unknown."""
    node: object = schema
    for part in [p for p in dotted.split(".") if p]:
        node = node.fields.get(part) if isinstance(node, Node) else None
    if isinstance(node, Variants):
        return f"{dotted}'s keys are its _target_ class's arguments (see conf/{dotted}/)"
    if isinstance(node, Node):
        known = ", ".join(sorted(node.fields)) or "no keys"
        return f"{dotted or 'the config'} has {known}"
    return None


class StartupErrors:
    """Hold stderr from ``with`` until :meth:`release` (first thing in the task function).

    If Hydra exits with an error before the task starts, print its report as one line
    (exit code 1 stays); otherwise pass everything held through unchanged.
    ``HYDRA_FULL_ERROR=1`` still gives Hydra's full traceback.
    """

    def __init__(self, schema: Node, argv: Sequence[str] | None = None):
        self.schema = schema
        self.argv = list(sys.argv[1:] if argv is None else argv)
        self._real = None
        self._held = io.StringIO()

    def __enter__(self) -> "StartupErrors":
        self._real, sys.stderr = sys.stderr, self._held
        return self

    def release(self) -> None:
        """Give stderr back and write out whatever was held (warnings, say)."""
        if self._real is not None:
            sys.stderr, self._real = self._real, None
            sys.stderr.write(self._held.getvalue())

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._real is None:
            return False
        text = self._held.getvalue()
        sys.stderr, self._real = self._real, None
        failed = exc_type is SystemExit and exc.code == EXIT_ERROR  # Hydra's exit on a bad command line
        if failed and text.strip():
            print(f"error: {self.summary(text)}", file=sys.stderr)
        else:
            sys.stderr.write(text)
        return False

    def _override_value(self, key: str) -> str | None:
        for arg in self.argv:
            name, sep, value = arg.partition("=")
            if sep and name.lstrip("+~") == key:
                return value
        return None

    def _unparsable(self) -> str | None:
        """The first command-line override Hydra's grammar rejects (flags such as -m are skipped)."""
        from hydra.core.override_parser.overrides_parser import OverridesParser

        parser = OverridesParser.create()
        for arg in self.argv:
            if arg.startswith("-"):
                continue
            try:
                parser.parse_override(arg)
            except Exception:  # noqa: BLE001 - any parse failure names this override
                return arg
        return None

    def _node(self, dotted: str) -> object:
        node: object = self.schema
        for part in [p for p in dotted.split(".") if p]:
            node = _fields(node).get(part)
        return node

    def summary(self, text: str) -> str:
        """One line for Hydra's report ``text``."""
        missing = re.search(r"Could not override '([^']+)'", text)
        if missing and "not in struct" in text:
            key = missing.group(1)
            value = self._override_value(key)
            parent = key.rpartition(".")[0]
            known = _keys_of(self.schema, parent)
            shown = f"{key}={value}" if value is not None else key
            near = closest_key(key, self.schema)
            if near is not None:
                hint = f"; did you mean {near}{'=' + value if value is not None else ''}?"
            elif isinstance(self._node(parent), Variants):  # a class's own argument the config lacks
                hint = f" (a new key needs +{shown})"
            else:
                hint = ""
            return f"{shown} is not a config key{'; ' + known if known else ''}{hint}"
        option = re.search(r"Could not find '([^']+)/([^'/]+)'", text)
        if option:
            group, name = option.group(1), option.group(2)
            listed = re.search(r"Available options in '[^']+':(.*?)(?:Config search path|$)", text, flags=re.S)
            near = closest(name, listed.group(1).split()) if listed else None
            if near is not None:
                text = f"{text.split('Config search path')[0].strip()}; did you mean {group}={near}?"
        if "override_grammar" in text:
            bad = self._unparsable()
            if bad is not None:
                text = f"cannot parse the override {bad!r}: {text}"
        lines = [line.strip() for line in text.splitlines()]
        if "Traceback (most recent call last):" in lines:  # an unexpected exception: its last line says it
            lines = [line for line in lines if line and not line.startswith(_HINT)][-1:]
        kept = []
        for line in lines:
            if line.startswith(_HINT) or line.startswith("Config search path"):
                break
            if line:
                kept.append(line)
        return " ".join(" ".join(kept).split())


def discard_refused_run(directory: str | os.PathLike | None) -> None:
    """Remove Hydra's run directory of a run refused before it wrote anything: it then holds only
    ``.hydra/`` and log files (the refusal is on stderr). Anything else in it (a checkpoint,
    TensorBoard logs) keeps it."""
    if directory is None:
        return
    root = Path(directory)
    if not root.is_dir():
        return
    for entry in root.iterdir():
        if entry.name == ".hydra" and entry.is_dir():
            continue
        if entry.is_file() and entry.suffix == ".log":
            continue
        return
    for handler in logging.getLogger().handlers:  # the log file is about to go
        if isinstance(handler, logging.FileHandler) and Path(handler.baseFilename).parent == root:
            handler.close()
    shutil.rmtree(root, ignore_errors=True)


def hydra_run_dir() -> str | None:
    """The running Hydra app's run directory, or None outside one."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return HydraConfig.get().runtime.output_dir
    except Exception:  # noqa: BLE001 - not inside a Hydra app
        return None


# Hydra's own command-line flags (hydra._internal.utils.get_args_parser): those that take a value,
# and the rest. ``--info`` takes an optional one of _INFO.
_VALUE_FLAGS = ("--cfg", "-c", "--package", "-p", "--config-path", "-cp", "--config-name", "-cn",
                "--config-dir", "-cd", "--experimental-rerun")
_FLAGS = ("--help", "-h", "--hydra-help", "--version", "--resolve", "--run", "-r", "--multirun", "-m",
          "--shell-completion", "-sc", "--info", "-i")
_INFO = ("all", "config", "defaults", "defaults-tree", "plugins", "searchpath")
# what a bare path on each command's line was meant to be
_PATH_KEYS = {"evaluate": "checkpoint", "export": "checkpoint", "train": "resume"}


def _known_flag(flag: str) -> str | None:
    """The Hydra flag ``flag`` names (argparse also takes a unique prefix of a long one), or None."""
    if flag in _VALUE_FLAGS + _FLAGS:
        return flag
    if flag.startswith("--"):
        matches = [f for f in _VALUE_FLAGS + _FLAGS if f.startswith("--") and f.startswith(flag)]
        if len(matches) == 1:
            return matches[0]
    return None


def flags_first(argv: Sequence[str]) -> list[str]:
    """``argv`` with Hydra's flags (and their values) moved before the overrides, in order:
    argparse takes the overrides as one run of positionals, so ``a=1 -m b=1,2`` would leave
    ``b=1,2`` unrecognised."""
    flags, overrides, args, i = [], [], list(argv), 0
    while i < len(args):
        arg = args[i]
        i += 1
        known = _known_flag(arg.partition("=")[0]) if arg.startswith("-") and len(arg) > 1 else None
        if known is None:
            overrides.append(arg)
            continue
        flags.append(arg)
        if "=" not in arg and (known in _VALUE_FLAGS or (known in ("--info", "-i") and i < len(args)
                                                          and args[i] in _INFO)) and i < len(args):
            flags.append(args[i])
            i += 1
    return flags + overrides


def check_arguments(command: str, argv: Sequence[str], schema: Node) -> str | None:
    """The one-line complaint about a command line that Hydra would answer with argparse's usage
    (an unknown ``--option``) or a grammar exception (an argument that is no ``key=value``: a bare
    path gets ``use checkpoint=<path>``); None when Hydra may parse it."""
    import shlex

    args, i = list(argv), 0
    groups = [k for k in dotted_keys(schema)]
    while i < len(args):
        arg = args[i]
        i += 1
        if arg.startswith("-") and len(arg) > 1:
            flag, has_value, value = arg.partition("=")
            known = _known_flag(flag)
            if known == "--experimental-rerun":  # Hydra unpickles the file it names: a pickle can run code
                return ("--experimental-rerun is refused: it unpickles a file (a run's .hydra/config.pickle), and "
                        "a pickle can run code; go on with a run by resume=<run>, which reads its checkpoint as data")
            if known is not None:
                if known in _VALUE_FLAGS and not has_value:
                    i += 1  # its value
                elif known in ("--info", "-i") and not has_value and i < len(args) and args[i] in _INFO:
                    i += 1
                continue
            name = flag.lstrip("-")
            near = name if name in groups else closest_key(name.replace("-", "_"), schema)
            if near is not None:
                return (f"unknown option {flag}: keys and groups are set as key=value, without dashes; "
                        f"did you mean {near}={value if has_value else '<value>'}?")
            flag_near = closest(flag, [f for f in _VALUE_FLAGS + _FLAGS if f.startswith("--")])
            hint = f"; did you mean {flag_near}?" if flag_near else ""
            return f"unknown option {flag}{hint} (risk-control {command} --help lists the options and keys)"
        if "=" in arg or arg.startswith("~"):
            continue
        key = _PATH_KEYS.get(command)
        if key is not None and ("/" in arg or arg.endswith(".pt") or os.path.exists(arg)):
            what = {"checkpoint": "a checkpoint", "resume": "a run to go on with"}[key]
            extra = " (or warm_start=<path> to start a new run from its policy)" if key == "resume" else ""
            return f"{arg!r} is not an override; for {what} use {key}={shlex.quote(arg)}{extra}"
        near = arg if arg in groups else closest_key(arg, schema)
        hint = f"; did you mean {near}=<value>?" if near else ""
        return f"{arg!r} is not an override: arguments are key=value or group=option{hint}"
    return None
