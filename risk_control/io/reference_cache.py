"""The reference solve once: cached on disk by a digest of everything it depends on.

A training run starts from the deterministic reference (v_ref, x_ref; risk_control/simulation/reference.py),
which takes seconds (unicycle) to half a minute (Astrobee) and is the same for every run, seed
and sweep job on one system. :func:`reference_for` returns the cached solve when one exists
for the digest of

- the system's config node and the ``reference`` group (resolved values),
- the source of the code the solve runs: the simulation package (reference.py, the Newton
  solve and its parts), the systems package and the system class's own module (a user's edited
  system is solved again),
- the versions of risk_control, torch and Python.

So a second run, or every job of a ``-m`` sweep after the first, reuses it, and the run's log
says which. The cache lives in ``$RISK_CONTROL_CACHE`` (default ``$XDG_CACHE_HOME/risk_control``,
i.e. ``~/.cache/risk_control``); ``reference.cache=false`` (or ``RISK_CONTROL_CACHE=off``)
solves every time.

Safe when processes race: each writes its solve to a temporary file and moves it into place
atomically (:func:`risk_control.io.atomic.atomic_write`), so a reader sees a whole file or
none; two solves of one digest are the same numbers, so the last move wins harmlessly. A file
is read with ``torch.load(weights_only=True)`` (tensors and numbers only, nothing to run) and
checked as data by :func:`check_record`: every key's presence and type, v_ref and x_ref float64
of the system's shapes and finite, and x_ref, the cost, the terminal miss, the clearance and
the collision flag recomputed from v_ref, so that a NaN, zeroed, retyped or edited file is never
used; an unreadable or failing file is solved again and replaced, with one log line. A cache
folder that cannot be written costs only the reuse.
"""
from __future__ import annotations

import copy
import hashlib
import inspect
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from omegaconf import DictConfig, OmegaConf

from ..errors import WriteError
from ..simulation import reference as _reference_module
from ..simulation.reference import RECORD_KEYS, reference_figures
from ..systems.base import System
from .atomic import atomic_write

__all__ = ["CACHE_ENV", "CacheEntryError", "cache_dir", "check_record", "config_cache_dir", "reference_digest",
           "reference_for"]


CACHE_ENV = "RISK_CONTROL_CACHE"


def cache_dir() -> Path | None:
    """The cache folder, or None when ``$RISK_CONTROL_CACHE`` is ``off``."""
    chosen = os.environ.get(CACHE_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("off", "0", "false", "") else Path(chosen).expanduser()
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "risk_control"


def config_cache_dir(cfg: DictConfig) -> Path | None:
    """The cache folder a run uses: :func:`cache_dir`, or None when its ``reference.cache`` is false."""
    return cache_dir() if bool(OmegaConf.select(cfg, "reference.cache", default=True)) else None


def _sources(system: System) -> list[Path]:
    solver = Path(_reference_module.__file__).resolve()
    package = solver.parents[1]  # risk_control/simulation/reference.py -> risk_control
    # the solve's own modules (reference.py, the Newton solve, its box step and derivatives) and the systems
    files = {*sorted(solver.parent.glob("*.py")), *sorted((package / "systems").glob("*.py"))}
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


_FIGURES = ("cost", "miss_distance", "min_clearance", "min_wall_gap")  # recomputed from v_ref on reading
_NORMS = ("gradient_norm", "initial_gradient_norm")
_FLAGS = ("collision_free", "converged")
_TEXTS = ("solver", "start")


class CacheEntryError(ValueError):
    """A cached reference record that is not what a solve writes: the reason in one line."""


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _close(stored: float, recomputed: float, tol: float) -> bool:
    if math.isinf(recomputed) or math.isinf(stored):
        return stored == recomputed
    return abs(stored - recomputed) <= tol * (1.0 + abs(recomputed))


def check_record(record, system: System) -> dict:
    """``record`` if it is a reference record of ``system`` as :meth:`Reference.record` writes it,
    else :class:`CacheEntryError` naming the key.

    Checked as data: every key of :data:`RECORD_KEYS` and no other, each of its type; v_ref
    (S, m) and x_ref (S+1, n) float64 tensors of the system's shapes, finite; the figures
    finite numbers (the clearance and wall gap infinite only for a system without obstacles),
    the norms finite and >= 0, the flags bool, the starts' lists of one length. Then recomputed:
    x_ref must be the noiseless rollout of v_ref from the system's x_0, and the cost, the
    terminal miss, the clearance, the wall gap and the collision flag those of that rollout, to
    a tolerance of the rounding (float32 when v_ref is float32-exact or the system float32, else
    float64), so a zeroed or edited file is caught even with consistent types."""
    if not isinstance(record, dict):
        raise CacheEntryError(f"holds a {type(record).__name__}, not a reference record")
    missing = [k for k in RECORD_KEYS if k not in record]
    extra = sorted(str(k) for k in record if k not in RECORD_KEYS)
    if missing or extra:
        raise CacheEntryError(f"keys: {'missing ' + ', '.join(missing) if missing else ''}"
                              f"{'; ' if missing and extra else ''}{'unexpected ' + ', '.join(extra) if extra else ''}")
    expected = {"feedforward": (system.steps, system.control_dim), "states": (system.steps + 1, system.state_dim)}
    for key, shape in expected.items():
        value = record[key]
        if not isinstance(value, torch.Tensor):
            raise CacheEntryError(f"{key} is a {type(value).__name__}, not a tensor")
        if value.dtype != torch.float64:
            raise CacheEntryError(f"{key} is {str(value.dtype).removeprefix('torch.')}, not float64")
        if tuple(value.shape) != shape:
            raise CacheEntryError(f"{key} has shape {tuple(value.shape)}, expected {shape}")
        if not bool(torch.isfinite(value).all()):
            raise CacheEntryError(f"{key} holds NaN or inf")
    for key in (*_FIGURES, *_NORMS):
        value = record[key]
        if not _number(value):
            raise CacheEntryError(f"{key} is a {type(value).__name__}, not a number")
        if math.isnan(value) or (math.isinf(value) and key not in ("min_clearance", "min_wall_gap")):
            raise CacheEntryError(f"{key} is {value}, not a finite number")
        if key in _NORMS and value < 0:
            raise CacheEntryError(f"{key} is {value}, below 0")
    if not (isinstance(record["iterations"], int) and not isinstance(record["iterations"], bool)
            and record["iterations"] >= 0):
        raise CacheEntryError(f"iterations is {record['iterations']!r}, not an integer >= 0")
    for key in _FLAGS:
        if not isinstance(record[key], bool):
            raise CacheEntryError(f"{key} is a {type(record[key]).__name__}, not a bool")
    for key in _TEXTS:
        if not isinstance(record[key], str):
            raise CacheEntryError(f"{key} is a {type(record[key]).__name__}, not a str")
    for key, kind, test in (("start_names", "str", lambda v: isinstance(v, str)), ("start_costs", "number", _number),
                            ("start_valid", "bool", lambda v: isinstance(v, bool))):
        value = record[key]
        if not isinstance(value, list) or not all(test(item) for item in value):
            raise CacheEntryError(f"{key} is not a list of {kind}")
    lengths = {len(record[k]) for k in ("start_names", "start_costs", "start_valid")}
    if len(lengths) != 1:
        raise CacheEntryError("start_names, start_costs and start_valid differ in length")
    if record["start_names"] and record["start"] not in record["start_names"]:
        raise CacheEntryError(f"start {record['start']!r} is none of start_names")
    _check_recomputed(record, system)
    return record


def _check_recomputed(record: dict, system: System) -> None:
    v, states = record["feedforward"], record["states"]
    # the coarser of the solve's precision and the system's (a float32 system's parameters are float32-rounded)
    float32 = (torch.equal(v.float().double(), v) and torch.equal(states.float().double(), states)
               or getattr(system, "dtype", torch.float64) != torch.float64)
    eps = torch.finfo(torch.float32 if float32 else torch.float64).eps
    tol = 10.0 * eps * math.sqrt(system.steps) * (1.0 + float(states.abs().max()))
    exact = copy.deepcopy(system).to(device="cpu", dtype=torch.float64)
    cost, rollout, miss, clearance, wall, free = reference_figures(exact, v)
    gap = float((rollout - states).abs().max())
    if not gap <= tol:
        raise CacheEntryError(f"states is not the rollout of feedforward from the system's x0 (off by {gap:.3g}, "
                              f"tolerance {tol:.2g})")
    for key, value in zip(_FIGURES, (float(cost), miss, clearance, wall)):
        if not _close(float(record[key]), value, tol):
            raise CacheEntryError(f"{key} is {record[key]!r}; the rollout of feedforward gives {value:.6g}")
    grazing = min(abs(clearance - 1.0), abs(wall)) <= tol  # on the boundary the flag is the solve's rounding
    if record["collision_free"] != free and not grazing:
        raise CacheEntryError(f"collision_free is {record['collision_free']}; the rollout of feedforward "
                              f"{'is collision-free' if free else 'collides'}")


def _read(path: Path, system: System) -> dict:
    return check_record(torch.load(path, map_location="cpu", weights_only=True), system)


def reference_for(cfg: DictConfig, system: System, solve: Callable[[], dict],
                  say: Callable[[str], None] = lambda line: None) -> dict:
    """The reference record of the config's solve of ``system``: from the cache when there, else
    ``solve()`` (and cached). ``say`` gets one line saying which."""
    folder = config_cache_dir(cfg)
    if folder is None:
        return solve()
    path = folder / "reference" / f"{system.name}-{reference_digest(cfg, system)}.pt"
    if path.is_file():
        try:
            record = _read(path, system)
        except CacheEntryError as error:  # readable, but not a solve of this system: solve again, replace it
            say(f"reference: the cached solve {path} is unusable ({error}); solving again and replacing it")
        except Exception as error:  # noqa: BLE001 - a damaged or foreign file: solve again, replace it
            say(f"reference: the cached solve {path} is unusable ({type(error).__name__}: {error}); "
                "solving again and replacing it")
        else:
            say(f"reference: reused the cached solve {path}")
            return record
    began = time.perf_counter()
    record = solve()
    try:  # what is cached must pass the reading's checks, or every run would solve it again
        check_record(record, system)
    except CacheEntryError as error:
        say(f"reference: solved in {time.perf_counter() - began:.1f} s; not cached (the solve's record: {error})")
        return record
    try:
        atomic_write(path, lambda handle: torch.save(record, handle))
    except WriteError as error:
        say(f"reference: solved in {time.perf_counter() - began:.1f} s; not cached ({error})")
    else:
        say(f"reference: solved in {time.perf_counter() - began:.1f} s; cached as {path}")
    return record
