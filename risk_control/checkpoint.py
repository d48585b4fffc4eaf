"""Checkpoint files: the format, atomic writes and safe loading.

A training run writes ``<run>/checkpoints/last.pt`` every ``logging.checkpoint_every``
iterations (and on Ctrl-C) and ``<run>/checkpoints/final.pt`` at the end. A
checkpoint is a ``torch.save``'d dict of tensors and plain Python values only
(str, int, float, bool, None, lists, tuples, dicts), so it loads with
``torch.load(path, weights_only=True)`` and no code from the file ever runs.

Format version 1 — keys:

==================  ===========================================================
``format_version``  int, 1
``kind``            ``"risk_control.checkpoint"``
``config``          str, the resolved training config as YAML (every group)
``system``          str, the system's name (``"unicycle"``, ``"astrobee"``)
``iteration``       int, GDA iterations done: the policy is u_n, n = iteration
``policy``          ``Policy.state_dict()``: ``feedforward`` v (S, m),
                    ``gain`` Λ (m, n), ``reference`` x_ref (S+1, n), run dtype
``optimizer``       the torch optimizer's ``state_dict()`` (Adam moments, ...)
``zeta``            ζ_n, (N,): the ascent player's weights for the next step
``reference``       dict: ``feedforward`` v_ref (S, m) and ``states`` x_ref
                    (S+1, n) in float64, ``cost``, ``miss_distance`` (m),
                    ``min_clearance`` (radii), ``min_wall_gap`` (m),
                    ``collision_free`` (bool)
``rng``             dict: ``torch`` (ByteTensor), ``cuda`` (list of
                    ByteTensors, one per device; empty without CUDA),
                    ``python`` (``random.getstate()``), ``numpy`` (dict of
                    ``bit_generator``, ``key`` (list of int), ``pos``,
                    ``has_gauss``, ``cached_gaussian``)
``history``         dict str → list of float: every iteration's
                    ``GDAStep.scalars()`` (grad_norm, step_norm, risk,
                    objective, mean_cost, collision_rate, zeta_max,
                    zeta_at_upper), index i = iteration i
``metrics``         dict str → float: the last figures logged (for a final
                    checkpoint, the final policy on the training paths)
``interrupted``     bool, true when written on Ctrl-C
==================  ===========================================================

Training draws no global random numbers (the noise is keyed by (seed, path)),
so the RNG states are a record; :func:`restore_rng_state` puts them back.

Writes are atomic: the file is written to a temporary file in the same
directory, flushed and fsync'ed, moved into place with ``os.replace`` and the
directory is fsync'ed, so a crash leaves either the old file or the new one.
"""
from __future__ import annotations

import os
import pickle
import random
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Callable, IO

import numpy as np
import torch

FORMAT_VERSION = 1
KIND = "risk_control.checkpoint"
REQUIRED_KEYS = ("config", "system", "iteration", "policy")


class CheckpointError(Exception):
    """A missing, unreadable or foreign checkpoint file; the message is one line naming the file."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"checkpoint {self.path}: {reason}")


# ----------------------------------------------------------------- atomic writes
def _fsync_directory(directory: Path) -> None:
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


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then move it into place atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        # Also on Ctrl-C: never leave a half-written temporary file behind.
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_directory(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


# ----------------------------------------------------------------- save / load
def save_checkpoint(path: str | os.PathLike, payload: dict) -> None:
    """Write ``payload`` (tensors and plain values; see the module docstring) atomically to ``path``."""
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise ValueError(f"save_checkpoint: payload lacks the keys {missing}")
    record = {"format_version": FORMAT_VERSION, "kind": KIND, **payload}
    atomic_write(path, lambda handle: torch.save(record, handle))


def resolve_checkpoint_path(path: str | os.PathLike) -> Path:
    """A file stays itself; a run directory gives ``checkpoints/final.pt``, else ``checkpoints/last.pt``."""
    path = Path(path).expanduser()
    if not path.exists():
        raise CheckpointError(path, "no such file or directory")
    if not path.is_dir():
        return path
    for folder in (path / "checkpoints", path):
        for name in ("final.pt", "last.pt"):
            if (folder / name).is_file():
                return folder / name
    raise CheckpointError(path, "a directory without checkpoints/final.pt or checkpoints/last.pt")


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Load a checkpoint file or a run directory's checkpoint with ``weights_only=True``.

    Raises :class:`CheckpointError` for a missing, unreadable or foreign file.
    The returned dict also carries ``"path"``: the file actually read.
    """
    file = resolve_checkpoint_path(path)
    try:
        if not zipfile.is_zipfile(file):  # torch.save writes a zip archive; anything else is foreign or torn
            raise CheckpointError(file, "not a checkpoint: not a torch.save archive (a torn write or another file)")
        record = torch.load(file, map_location=map_location, weights_only=True)
    except CheckpointError:
        raise
    except pickle.UnpicklingError:
        raise CheckpointError(file, "not a checkpoint: it holds objects other than tensors and plain values "
                                    "(the weights_only loader refused it)") from None
    except Exception as error:  # noqa: BLE001 - any failure here means "not readable as a checkpoint"
        text = " ".join(str(error).split())
        first = text.split(". ")[0][:200]  # torch's messages go on for paragraphs; the first sentence says it
        raise CheckpointError(file, f"unreadable ({type(error).__name__}: {first})") from None
    if not isinstance(record, dict) or record.get("kind") != KIND or "format_version" not in record:
        raise CheckpointError(file, "not a risk_control checkpoint (no format_version/kind)")
    version = record["format_version"]
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(file, f"format version {version!r} is newer than this code reads ({FORMAT_VERSION})")
    missing = [k for k in REQUIRED_KEYS if k not in record]
    if missing:
        raise CheckpointError(file, f"lacks the keys {missing}")
    record["path"] = str(file)
    return record


# ----------------------------------------------------------------- RNG states
def capture_rng_state() -> dict[str, Any]:
    """Every global RNG state, as tensors and primitives (loadable with weights_only)."""
    bit_generator, key, pos, has_gauss, cached = np.random.get_state()
    cuda = [s.cpu() for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() else []
    return {
        "torch": torch.get_rng_state(),
        "cuda": cuda,
        "python": random.getstate(),
        "numpy": {"bit_generator": str(bit_generator), "key": [int(k) for k in key], "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
    }


def restore_rng_state(state: dict[str, Any]) -> None:
    """Put back the states :func:`capture_rng_state` recorded (CUDA only when available here)."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"][: torch.cuda.device_count()])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state((n["bit_generator"], np.asarray(n["key"], dtype=np.uint32), n["pos"],
                         n["has_gauss"], n["cached_gaussian"]))
