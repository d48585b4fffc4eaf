"""Brownian increments keyed by (seed, path index): the same noise whatever the batching.

Path i sees the same increments whatever the batch, chunk, process or device order. Paths are
grouped in fixed blocks of ``BLOCK`` indices; block b is drawn from its own generator seeded by
(seed, b), then sliced, so any chunking gives the same noise (docs/method.md §4).
:func:`chunk_bounds` is the one chunking of a path range, which every chunked loop of the
package (noise, rollouts, gradients, evaluation, training) walks.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator

import torch
from torch import Tensor

from ..checks import is_int
from ..systems.base import System

__all__ = ["BLOCK", "block_seed", "chunk_bounds", "NoiseSource"]

BLOCK = 1024
_MASK64 = (1 << 64) - 1


def chunk_bounds(n_paths: int, chunk_size: int) -> list[tuple[int, int]]:
    """[(lo, hi), ...]: [0, n_paths) cut into consecutive chunks of ``chunk_size`` paths, the last
    one shorter when chunk_size does not divide n_paths; none when n_paths = 0."""
    if not is_int(chunk_size) or chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size!r} must be a positive integer")
    if not is_int(n_paths) or n_paths < 0:
        raise ValueError(f"n_paths={n_paths!r} must be an integer >= 0")
    return [(lo, min(lo + chunk_size, n_paths)) for lo in range(0, n_paths, chunk_size)]


def _splitmix64(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def block_seed(seed: int, block: int) -> int:
    """A well-mixed 63-bit seed for block ``block`` of stream ``seed``."""
    return _splitmix64(_splitmix64(seed & _MASK64) ^ block) >> 1


class NoiseSource:
    """Brownian increments ``ΔW`` of shape (S, N, d) for path indices [start, stop)."""

    def __init__(self, seed: int, steps: int, noise_dim: int, dt: float):
        if not is_int(seed) or seed < 0:
            raise ValueError(f"seed={seed!r} must be a non-negative integer")
        if steps <= 0 or noise_dim <= 0 or not dt > 0:
            raise ValueError(f"NoiseSource: steps={steps}, noise_dim={noise_dim} and dt={dt} must be > 0")
        self.seed, self.steps, self.noise_dim, self.dt = seed, steps, noise_dim, float(dt)

    @classmethod
    def for_system(cls, system: System, seed: int) -> "NoiseSource":
        return cls(seed, system.steps, system.noise_dim, system.dt)

    def increments(self, start: int, stop: int, *, dtype: torch.dtype = torch.float64,
                   device: torch.device | str = "cpu", out: Tensor | None = None) -> Tensor:
        """ΔW (S, stop − start, d) of paths [start, stop), written into ``out`` if given (a
        contiguous tensor of that shape and dtype, on ``device``: reusing one spares a fresh
        allocation's page faults)."""
        if not 0 <= start <= stop:
            raise ValueError(f"path range [{start}, {stop}) must satisfy 0 <= start <= stop")
        shape = (self.steps, stop - start, self.noise_dim)
        if out is None:
            out = torch.empty(shape, dtype=dtype, device=device)
        elif out.shape != shape or out.dtype != dtype or not out.is_contiguous():
            raise ValueError(f"out: a contiguous {dtype} tensor of shape {shape} expected, got a "
                             f"{'' if out.is_contiguous() else 'non-contiguous '}{out.dtype} tensor of shape "
                             f"{tuple(out.shape)}")
        # one pass: each block is drawn into a reused buffer and scaled straight into its
        # slice of the output (no list of pieces, no concatenation, no second sweep)
        block = torch.empty(self.steps, BLOCK, self.noise_dim, dtype=dtype, device=device)
        scale = math.sqrt(self.dt)
        for b in range(start // BLOCK, -(-stop // BLOCK)):
            gen = torch.Generator(device=device).manual_seed(block_seed(self.seed, b))
            torch.randn(block.shape, generator=gen, dtype=dtype, device=device, out=block)
            lo, hi = max(start - b * BLOCK, 0), min(stop - b * BLOCK, BLOCK)
            offset = b * BLOCK + lo - start
            torch.mul(block[:, lo:hi], scale, out=out[:, offset:offset + hi - lo])
        return out

    def chunks(self, n_paths: int, chunk_size: int, *, offset: int = 0, prefetch: bool = False,
               **kw) -> Iterator[tuple[int, int, Tensor]]:
        """Yield (lo, hi, ΔW of paths offset+lo .. offset+hi) over [0, n_paths) in chunks.

        Memory is bounded by chunk_size (two chunks with ``prefetch``). ``prefetch`` draws
        the next chunk on a worker thread while the caller works on the current one: torch
        releases the GIL inside its kernels, so on a multi-core CPU the noise comes almost
        free. The increments are the same either way (each block has its own generator).
        """
        if chunk_size <= 0:
            raise ValueError(f"chunk_size={chunk_size} must be > 0")
        bounds = chunk_bounds(n_paths, chunk_size)
        draw = lambda lo, hi: self.increments(offset + lo, offset + hi, **kw)  # noqa: E731
        if not prefetch:
            for lo, hi in bounds:
                yield lo, hi, draw(lo, hi)
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="noise") as pool:
            pending = pool.submit(draw, *bounds[0]) if bounds else None
            try:
                for i, (lo, hi) in enumerate(bounds):
                    dw = pending.result()
                    pending = pool.submit(draw, *bounds[i + 1]) if i + 1 < len(bounds) else None
                    yield lo, hi, dw
            finally:  # an early exit (break, an error, Ctrl-C) leaves no draw behind
                if pending is not None:
                    pending.cancel()
