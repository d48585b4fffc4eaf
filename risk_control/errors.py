"""The errors every layer above the core raises for a user's input: each message is one line.

:class:`ConfigError` names a configuration key and what was expected; :class:`CheckpointError`
names a file that is missing, unreadable, corrupted or foreign; :class:`WriteError` names a file
that could not be written (nothing was replaced). The command line turns each into
``error: <message>`` and exit status 1. The module imports nothing of the package.
"""
from __future__ import annotations

import os

__all__ = ["ConfigError", "CheckpointError", "WriteError"]


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the key and what was expected."""


class CheckpointError(Exception):
    """A missing, unreadable, corrupted or foreign checkpoint file; the message is one line naming the file."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"checkpoint {self.path}: {reason}")


class WriteError(CheckpointError):
    """A file (a checkpoint, a result) that could not be written: disk full, a size limit, no
    permission. Nothing was replaced; the message is one line naming the file."""

    def __init__(self, path: str | os.PathLike, reason: str):
        Exception.__init__(self, f"{path}: {reason}")
        self.path, self.reason = str(path), reason
