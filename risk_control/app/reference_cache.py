"""The reference solve once: cached on disk by a digest of everything it depends on.

A training run starts from the deterministic reference (v_ref, x_ref; risk_control/simulation/reference.py),
which takes seconds (unicycle) to half a minute (Astrobee) and is the same for every run, seed
and sweep job on one system. :func:`reference_for` returns the cached solve when one exists
for the digest of

- the system's config node and the ``reference`` group (resolved values),
- the source of the code the solve runs: reference.py, the systems package and the system
  class's own module (a user's edited system is solved again),
- the versions of risk_control, torch and Python.

So a second run, or every job of a ``-m`` sweep after the first, reuses it, and the run's log
says which. The cache lives in ``$RISK_CONTROL_CACHE`` (default ``$XDG_CACHE_HOME/risk_control``,
i.e. ``~/.cache/risk_control``); ``reference.cache=false`` (or ``RISK_CONTROL_CACHE=off``)
solves every time.

Safe when processes race: each writes its solve to a temporary file and moves it into place
atomically (:func:`risk_control.app.checkpoint.atomic_write`), so a reader sees a whole file or
none; two solves of one digest are the same numbers, so the last move wins harmlessly. A file
is read with ``torch.load(weights_only=True)`` (tensors and numbers only, nothing to run) and
checked against the system's shapes; an unreadable or mismatched file is solved again and
replaced. A cache folder that cannot be written costs only the reuse.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from omegaconf import DictConfig, OmegaConf

from ..simulation import reference as _reference_module
from ..simulation.reference import RECORD_KEYS
from ..systems.base import System
from .checkpoint import WriteError, atomic_write

__all__ = ["reference_for", "reference_digest", "cache_dir", "CACHE_ENV"]

CACHE_ENV = "RISK_CONTROL_CACHE"


def cache_dir() -> Path | None:
    """The cache folder, or None when ``$RISK_CONTROL_CACHE`` is ``off``."""
    chosen = os.environ.get(CACHE_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("off", "0", "false", "") else Path(chosen).expanduser()
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "risk_control"


def _sources(system: System) -> list[Path]:
    solver = Path(_reference_module.__file__).resolve()
    package = solver.parents[1]  # risk_control/simulation/reference.py -> risk_control
    files = {solver, *sorted((package / "systems").glob("*.py"))}
    try:
        files.add(Path(inspect.getsourcefile(type(system))).resolve())
    except (TypeError, OSError):  # a class defined in an interactive session: its name stands for it
        pass
    return sorted(files)


def reference_digest(cfg: DictConfig, system: System) -> str:
    """A hex digest of everything the config's reference solve of ``system`` depends on."""
    from .. import __version__

    hasher = hashlib.sha256()
    settings = {"system": OmegaConf.to_container(cfg.system, resolve=True),
                "reference": {k: v for k, v in OmegaConf.to_container(cfg.reference, resolve=True).items()
                              if k != "cache"},
                "class": f"{type(system).__module__}.{type(system).__qualname__}",
                "versions": [__version__, torch.__version__, sys.version.split()[0]]}
    hasher.update(json.dumps(settings, sort_keys=True, default=str).encode())
    for path in _sources(system):
        hasher.update(path.name.encode())
        hasher.update(path.read_bytes())
    return hasher.hexdigest()[:32]


def _read(path: Path, system: System) -> dict:
    record = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(record, dict) or set(record) != set(RECORD_KEYS):
        raise ValueError(f"keys {sorted(record) if isinstance(record, dict) else type(record).__name__}")
    shapes = (tuple(record["feedforward"].shape), tuple(record["states"].shape))
    expected = ((system.steps, system.control_dim), (system.steps + 1, system.state_dim))
    if shapes != expected:
        raise ValueError(f"shapes {shapes}, expected {expected}")
    return record


def reference_for(cfg: DictConfig, system: System, solve: Callable[[], dict],
                  say: Callable[[str], None] = lambda line: None) -> dict:
    """The reference record of the config's solve of ``system``: from the cache when there, else
    ``solve()`` (and cached). ``say`` gets one line saying which."""
    folder = cache_dir() if bool(OmegaConf.select(cfg, "reference.cache", default=True)) else None
    if folder is None:
        return solve()
    path = folder / "reference" / f"{system.name}-{reference_digest(cfg, system)}.pt"
    if path.is_file():
        try:
            record = _read(path, system)
        except Exception as error:  # noqa: BLE001 - a damaged or foreign file: solve again, replace it
            say(f"reference: the cached solve {path} is unusable ({type(error).__name__}: {error}); solving again")
        else:
            say(f"reference: reused the cached solve {path}")
            return record
    began = time.perf_counter()
    record = solve()
    try:
        atomic_write(path, lambda handle: torch.save(record, handle))
    except WriteError as error:
        say(f"reference: solved in {time.perf_counter() - began:.1f} s; not cached ({error})")
    else:
        say(f"reference: solved in {time.perf_counter() - began:.1f} s; cached as {path}")
    return record
