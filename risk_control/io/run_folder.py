"""A run's folder: created with a one-line refusal, locked while a process trains in it, its log file.

:func:`make_run_dir` creates a folder or names the key whose path cannot be made;
:func:`file_log` writes a line to the run's log file only (the console gets it plainly).

One training process per run folder: an exclusive lock on ``<run>/.lock`` while it trains.

Two ``train resume=<run>`` at once would both write the run's checkpoints and TensorBoard logs,
and final.pt would hold whichever finished last. :func:`run_lock` takes an exclusive
``fcntl.flock`` on the lock file (never waiting) for the run; a second process is refused with one
:class:`~risk_control.errors.ConfigError` line naming the folder (and the holder's pid).

The kernel releases a flock when its process ends, however it ends, so a lock file left by a
killed process blocks nothing: the next run simply takes it. A run that ends normally (an error
included) removes the file, and the folder when the lock made it and nothing else is in it.
Under torchrun the ranks share one folder: rank 0 holds the lock.
"""
from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
from typing import Iterator

from ..errors import ConfigError

__all__ = ["run_lock", "LOCK_NAME", "make_run_dir", "file_log"]


LOCK_NAME = ".lock"

try:
    import fcntl
except ImportError:  # not POSIX: no lock (the run goes on as before)
    fcntl = None  # type: ignore[assignment]


def _holder(path: Path) -> str:
    try:
        pid = path.read_text().strip()
    except OSError:
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike | None, key: str = "output_dir", folder_key: str = "output_dir"
             ) -> Iterator[None]:
    """Hold ``run_dir``'s lock for the ``with`` block; ConfigError (naming ``key`` and the folder)
    when another living process holds it. The folder is made first (a failure names ``folder_key``,
    the config key of the folder). No folder (a config the checks will refuse) locks nothing."""
    if (fcntl is None or os.environ.get("RANK", "0") not in ("", "0")
            or not isinstance(run_dir, (str, os.PathLike)) or str(run_dir) == ""):
        yield
        return
    folder = Path(run_dir)
    created = [p for p in [folder, *folder.parents] if not p.exists()]  # removed again if left empty
    make_run_dir(folder, folder_key)
    path = folder / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise ConfigError(f"{key}: the run folder {folder} cannot be locked ({error.strerror or error})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise ConfigError(f"{key}: the run folder {folder} is in use by another training process"
                              f"{_holder(path)}; wait for it to end, or train elsewhere") from None
        try:  # the file we locked is still the one at the path (not one a finishing run just removed)
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
    except OSError:
        pass  # the pid is only for the message
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)
        for made in created:  # a run refused before it wrote anything leaves no folder behind
            try:
                made.rmdir()
            except OSError:
                break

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
