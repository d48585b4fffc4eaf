"""Crash-safe writes: a file is replaced whole or not at all.

:func:`atomic_write` writes to a temporary file beside the target (``.<name>.<pid>.<random>.tmp``),
fsyncs it, renames it over the target and fsyncs the folder. A crash or Ctrl-C at any point
leaves either the old file or the new one, never a mixture; temporary files of killed writers
are removed on the next write into the folder (:func:`remove_stale_temporaries`).
"""
from __future__ import annotations

import os
import re
import secrets
from pathlib import Path
from typing import IO, Callable

from ..errors import WriteError

# .<target name>.<pid>.<random>.tmp, see atomic_write
_TEMPORARY = re.compile(r"^\.(?P<target>.+)\.(?P<pid>\d+)\.[0-9a-f]+\.tmp$")


# ----------------------------------------------------------------- crash-safe writes
def fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows cannot open directories; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def process_runs(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it runs
        return True
    return True



def remove_stale_temporaries(directory: str | os.PathLike) -> list[Path]:
    """Delete the temporary files in ``directory`` whose writer no longer runs; return them.

    A temporary file is ``.<name>.<pid>.<random>.tmp`` (see :func:`atomic_write`); one whose
    process still runs may be mid-write and is left alone.
    """
    directory, removed = Path(directory), []
    try:
        names = os.listdir(directory)
    except FileNotFoundError:
        return removed
    for name in names:
        match = _TEMPORARY.match(name)
        if match and not process_runs(int(match.group("pid"))):
            try:
                os.unlink(directory / name)
                removed.append(directory / name)
            except FileNotFoundError:  # another process cleaned it first
                pass
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then move it into place atomically.

    Stale temporary files in the directory (from killed writers) are removed first.
    """
    path = Path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(path.parent)
        with open(tmp, "xb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        # Also on Ctrl-C: never leave a half-written temporary file behind.
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(error, OSError):  # disk full, a file-size limit, no permission: one line
            raise WriteError(path, f"could not be written ({type(error).__name__}: {error.strerror or error}); "
                                   "the file there before, if any, is unchanged") from None
        raise
    fsync_directory(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))
