"""Checkpoint files: the format, crash-safe writes and safe, verified loading.

A training run writes ``<run>/checkpoints/last.pt`` every ``logging.checkpoint_every``
iterations (and when stopped by a signal) and ``<run>/checkpoints/final.pt`` at the end.

File layout (the container of format versions 2 and 3), all of it covered by the digest::

    bytes 0..7      MAGIC  b"RCCKPT2\n"
    bytes 8..15     L, the payload's length, unsigned little-endian
    bytes 16..16+L  the payload: ``torch.save`` of the record below
    last 32 bytes   SHA-256 of bytes 0..16+L

:func:`load_checkpoint` checks the magic, that the file is exactly 16 + L + 32 bytes
long and the digest, before it unpickles anything: a file with any byte flipped,
or cut at any length, is refused with one :class:`CheckpointError` naming the file,
and never loads with wrong values. The payload is then read with
``torch.load(weights_only=True)``, which only rebuilds tensors and plain values
(str, int, float, bool, None, lists, tuples, dicts): no code from the file ever
runs, even in a file whose digest is right. Format 1 files (a bare ``torch.save``
archive, no digest) cannot be verified and are refused.

The payload is then data to check, not to trust: before any of it is used, every command that
reads a checkpoint (train ``resume=`` and ``warm_start=``, evaluate, export) passes it through
:func:`risk_control.io.checkpoint_schema.check_record`, the one schema of the record below: every
key's presence, type, dtype, shape against the config's sizes, finiteness and range, refused in
one line naming the file and the key.

The record — keys:

==================  ===========================================================
``format_version``  int, 3 (2: before the policy group; loads as the linear feedback)
``kind``            ``"risk_control.checkpoint"``
``config``          str, the resolved training config as YAML (every group; its
                    ``policy`` node names the feedback module)
``system``          str, the system's name (``"unicycle"``, ``"astrobee"``)
``horizon``         float, the system's T (s): with ``policy``, all an export
                    needs (absent from files written before it: the config's)
``control_limits``  list of m pairs [lower, upper] (floats, ±inf where unbounded): the
                    system's box on u (systems/limits.py); present only for a system with limits
``iteration``       int, GDA iterations done: the policy is u_n, n = iteration
``policy``          ``Policy.state_dict()``: ``feedforward`` v (S, m),
                    ``reference`` x_ref (S+1, n) and the feedback's state
                    ``feedback.*`` (the linear one: ``feedback.gain`` Λ (m, n);
                    format 2: ``gain``), run dtype
``optimizer``       the torch optimizer's ``state_dict()`` (Adam moments, ...)
``zeta``            ζ_n, (N,): the ascent player's weights for the next step
``constraint``      dict, only for a run under a chance constraint: ``xi`` ξ_n (N,),
                    ``mu`` μ_n (float >= 0), ``scale`` the penalty's c (float > 0)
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
``interrupted``     bool, true when written because of a signal or Ctrl-C
==================  ===========================================================

Training draws no global random numbers (the noise is keyed by (seed, path)),
so the RNG states are a record; :func:`restore_rng_state` puts them back.

Writes are crash-safe: the bytes go to a temporary file ``.<name>.<pid>.<random>.tmp``
in the same directory, are flushed and fsync'ed, then ``os.replace`` moves the file
into place and the directory is fsync'ed, so a crash (even SIGKILL) at any moment
leaves the old file or the new one, never a mix. A temporary file left by a killed
writer is removed by the next write to that directory (:func:`remove_stale_temporaries`):
it is stale once the process named in it no longer runs.
"""
from __future__ import annotations

import hashlib
import io
import math
import os
import pickle
import random
import stat
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from ..errors import CheckpointError
from ..feedback import LINEAR_NODE
from ..policy import upgrade_state
from .atomic import atomic_write

FORMAT_VERSION = 3
KIND = "risk_control.checkpoint"  # the file format's name: fixed, whatever module writes it
REQUIRED_KEYS = ("config", "system", "iteration", "policy")
MAGIC = b"RCCKPT2\n"
_LENGTH_BYTES, _DIGEST_BYTES = 8, 32
HEADER_BYTES = len(MAGIC) + _LENGTH_BYTES
_ZIP_MAGIC = b"PK\x03\x04"  # what a bare torch.save archive (format 1) starts with


# ----------------------------------------------------------------- framing
def seal(payload: bytes) -> bytes:
    """MAGIC + length + payload + SHA-256 of all before it: the file layout of the module docstring."""
    head = MAGIC + len(payload).to_bytes(_LENGTH_BYTES, "little")
    return head + payload + hashlib.sha256(head + payload).digest()


def unseal(data: bytes, file: str | os.PathLike) -> bytes:
    """The payload of a sealed file's bytes, after checking magic, length and digest; else CheckpointError."""
    if data.startswith(_ZIP_MAGIC):
        raise CheckpointError(file, "a bare torch.save archive without a digest (format 1 or a foreign file); "
                                    "it cannot be verified, so it is refused")
    if len(data) < HEADER_BYTES + _DIGEST_BYTES:
        if MAGIC.startswith(data[:len(MAGIC)]):
            raise CheckpointError(file, f"truncated: {len(data)} bytes, shorter than any checkpoint")
        raise CheckpointError(file, "not a checkpoint: no risk_control header")
    if data[:len(MAGIC)] != MAGIC:
        raise CheckpointError(file, "not a checkpoint or corrupted: no risk_control header")
    length = int.from_bytes(data[len(MAGIC):HEADER_BYTES], "little")
    expected = HEADER_BYTES + length + _DIGEST_BYTES
    if len(data) != expected:
        raise CheckpointError(file, f"truncated or corrupted: {len(data)} bytes on disk, its header "
                                    f"promises {expected}")
    body = data[:HEADER_BYTES + length]
    if hashlib.sha256(body).digest() != data[HEADER_BYTES + length:]:
        raise CheckpointError(file, "corrupted: its SHA-256 digest does not match its contents")
    return body[HEADER_BYTES:]


# A checkpoint holds a policy, an optimizer state and ζ (N,): far below this, whatever N.
MAX_CHECKPOINT_BYTES = 4 * 2**30


def read_bounded(file: str | os.PathLike, limit: int = MAX_CHECKPOINT_BYTES) -> bytes:
    """The bytes of a sealed file, read only if it is a regular file and only up to the length
    its header declares (plus the digest): a FIFO, a device (a symlink to /dev/zero), a directory
    or a file longer than declared is refused with one CheckpointError, without blocking."""
    try:  # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer forever
        fd = os.open(file, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as error:
        raise CheckpointError(file, f"unreadable ({type(error).__name__}: {error.strerror or error})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(info.st_mode) else "a device" if stat.S_ISCHR(info.st_mode)
                    or stat.S_ISBLK(info.st_mode) else "a socket" if stat.S_ISSOCK(info.st_mode) else "not a file")
            raise CheckpointError(file, f"{kind}, not a regular file; a checkpoint is read only from a regular file")
        if info.st_size > limit:
            raise CheckpointError(file, f"{info.st_size:,} bytes, more than any checkpoint ({limit:,} at most)")
        with os.fdopen(os.dup(fd), "rb") as handle:
            head = handle.read(HEADER_BYTES)
            declared = (int.from_bytes(head[len(MAGIC):HEADER_BYTES], "little") + _DIGEST_BYTES
                        if len(head) == HEADER_BYTES and head.startswith(MAGIC) else info.st_size)
            if HEADER_BYTES + declared != info.st_size and head.startswith(MAGIC):
                raise CheckpointError(file, f"truncated or corrupted: {info.st_size} bytes on disk, its header "
                                            f"promises {HEADER_BYTES + declared}")
            return head + handle.read(min(declared, limit))
    except OSError as error:
        raise CheckpointError(file, f"unreadable ({type(error).__name__}: {error.strerror or error})") from None
    finally:
        os.close(fd)


def non_finite_entries(value: Any, prefix: str = "") -> list[str]:
    """The keys (``policy.gain``, ``optimizer.state.0.exp_avg``...) of every tensor or float
    under ``value`` that holds a NaN or an infinity."""
    if isinstance(value, torch.Tensor):
        finite = not value.is_floating_point() or bool(torch.isfinite(value).all())
        return [] if finite else [prefix.rstrip(".")]
    if isinstance(value, float):
        return [] if math.isfinite(value) else [prefix.rstrip(".")]
    if isinstance(value, dict):
        return [k for key, item in value.items() for k in non_finite_entries(item, f"{prefix}{key}.")]
    if isinstance(value, (list, tuple)):
        return [k for i, item in enumerate(value) for k in non_finite_entries(item, f"{prefix}{i}.")]
    return []


# ----------------------------------------------------------------- save / load
def save_checkpoint(path: str | os.PathLike, payload: dict) -> None:
    """Write ``payload`` (tensors and plain values; see the module docstring) crash-safely to ``path``."""
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise ValueError(f"save_checkpoint: payload lacks the keys {missing}")
    buffer = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, "kind": KIND, **payload}, buffer)
    sealed = seal(buffer.getvalue())
    atomic_write(path, lambda handle: handle.write(sealed))


def resolve_checkpoint_path(path: str | os.PathLike) -> Path:
    """A file stays itself; a run directory gives ``checkpoints/final.pt``, else ``checkpoints/last.pt``."""
    path = Path(path).expanduser()
    if not path.exists():
        raise CheckpointError(path, "no such file or directory")
    if not path.is_dir():
        return path
    found = _run_checkpoint(path)
    if found is None:
        raise CheckpointError(path, "a directory without checkpoints/final.pt or checkpoints/last.pt")
    return found


def _run_checkpoint(folder: Path) -> Path | None:
    """A run directory's checkpoint: ``checkpoints/final.pt``, else ``checkpoints/last.pt`` (or the
    same files in ``folder`` itself); None when it holds none."""
    for inner in (folder / "checkpoints", folder):
        for name in ("final.pt", "last.pt"):
            if (inner / name).is_file():
                return inner / name
    return None


def sweep_runs(path: str | os.PathLike) -> list[Path] | None:
    """The runs of a sweep folder (a ``-m`` multirun: ``<sweep>/<job>/checkpoints/...``) in job
    order, or None when ``path`` is not one: a file, a run, or a folder with no run inside."""
    path = Path(path).expanduser()
    if not path.is_dir() or _run_checkpoint(path) is not None:
        return None
    runs = [child for child in path.iterdir() if child.is_dir() and _run_checkpoint(child) is not None]
    if not runs:
        return None
    def order(run: Path):  # Hydra names a job <number>_<choices>: 10 after 9
        head = run.name.split("_", 1)[0]
        return (0, int(head), run.name) if head.isdigit() else (1, 0, run.name)
    return sorted(runs, key=order)


def run_directory(checkpoint: str | os.PathLike) -> Path | None:
    """The run directory a checkpoint file lives in (``<run>/checkpoints/<file>``), else None."""
    file = Path(checkpoint)
    return file.parent.parent if file.parent.name == "checkpoints" else None


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Load a checkpoint file or a run directory's checkpoint, verified, with ``weights_only=True``.

    Raises :class:`CheckpointError` for a missing, unreadable, corrupted or foreign file.
    The returned dict also carries ``"path"``: the file actually read.
    """
    file = resolve_checkpoint_path(path)
    payload = unseal(read_bounded(file), file)
    try:
        record = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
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
    if version < 3:
        _upgrade_format2(record)
    record["path"] = str(file)
    return record


def _upgrade_format2(record: dict) -> None:
    """A format-2 record in format 3's terms: its policy is the linear feedback (config and state keys)."""
    for key in ("policy", "last_policy"):
        if isinstance(record.get(key), dict):
            record[key] = upgrade_state(record[key])
    config = record["config"]
    if isinstance(config, str) and "\npolicy:" not in "\n" + config:
        record["config"] = config + OmegaConf.to_yaml(OmegaConf.create({"policy": LINEAR_NODE}))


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
