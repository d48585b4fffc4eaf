"""Command-line glue for scripts/train.py and scripts/evaluate.py: one-line startup errors,
exit codes, and the graceful stop on SIGINT / SIGTERM the trainer installs.

Hydra reports a bad command line (a misspelled key written without ``+``, an
unknown group option, an override it cannot parse) in several lines, before the
task function runs. :class:`StartupErrors` turns that report into the one line
every other refusal gets::

    error: algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, chunk_size, ... (a new key needs +algorithm.etaa=1)

Exit codes of both scripts: 0 done; 1 a bad configuration or checkpoint, or a
diverged run (one line on stderr); 128 + signal number when stopped by a signal
(130 SIGINT, 143 SIGTERM) after writing what the stop promises.
"""
from __future__ import annotations

import io
import logging
import os
import re
import shutil
import signal
import sys
import threading
from pathlib import Path
from typing import Sequence

from .schema import ConfigError, Node, Variants

EXIT_ERROR = 1  # what Hydra exits with on a bad command line, and our scripts on any refusal
_HINT = "Set the environment variable HYDRA_FULL_ERROR=1"


def signal_exit_code(signum: int) -> int:
    """The shell's convention for a process stopped by signal ``signum``: 128 + signum."""
    return 128 + int(signum)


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

    def summary(self, text: str) -> str:
        """One line for Hydra's report ``text``."""
        missing = re.search(r"Could not override '([^']+)'", text)
        if missing and "not in struct" in text:
            key = missing.group(1)
            value = self._override_value(key)
            parent = key.rpartition(".")[0]
            known = _keys_of(self.schema, parent)
            shown = f"{key}={value}" if value is not None else key
            return (f"{shown} is not a config key{'; ' + known if known else ''} "
                    f"(a new key needs +{shown})")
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


class GracefulStop:
    """SIGINT and SIGTERM handlers for a loop of iterations (the trainer's).

    While ``deferring`` is False (before the loop: imports, the reference solve) a signal
    raises KeyboardInterrupt at once, as Python's default SIGINT does. While True, the
    first signal is only recorded in ``signum``: the loop finishes its iteration, checks
    ``signum``, writes its checkpoint and stops. A second signal raises KeyboardInterrupt
    (an impatient user). Installs nothing outside the main thread (Python only delivers
    signals there); the previous handlers come back on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self.deferring = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        first = self.signum is None
        if first:
            self.signum = signum
        if not (self.deferring and first):
            raise KeyboardInterrupt

    def __enter__(self) -> "GracefulStop":
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> bool:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
        return False


def file_log(message: str, level: int = logging.INFO) -> None:
    """Write ``message`` to the run's log file (``train.log``, ``evaluate.log``: Hydra's job
    logging) without repeating it on the console, where the scripts print it plainly."""
    record = logging.LogRecord("risk_control", level, __file__, 0, message, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


def make_run_dir(path: str | os.PathLike, key: str) -> None:
    """Create a run's output folder (and its parents), or refuse with one line naming ``key``."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"{key}={path} cannot be created ({error.strerror or error})") from None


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
