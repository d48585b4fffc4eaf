"""The process group of a run, and the reductions over the scenario set that the risk measures are written in.

Each of K processes (launched by ``torchrun``) simulates a contiguous block of path indices; the
noise of path i depends only on (seed, i) (docs/method.md §4), so a path is the same whichever
rank simulates it. A :class:`Communicator` owns the group (rank, world size, device, the few
collectives GDA needs) and the primitives over the global sample z = the concatenation of every
rank's shard, of which each measure of :mod:`risk_control.risk.measures` is written once:

* ``numel``, ``sums``, ``mean``, ``max`` -- N, Σ z_i, E[z], max z;
* ``kth_largest``, ``median`` -- order statistics;
* ``root`` -- a point of the linear piece on which a nondecreasing piecewise-linear
  F(t) = Σ_i f_i(t) crosses its target (the projections' scalar τ);
* ``top_weights``, ``mass_on_max`` -- weights placed on the largest samples (the argmaxes).

With one process (``Communicator()``, world_size 1) every collective is a no-op and the
primitives are the exact local algorithms: sums and means keep the autograd graph, order
statistics come from ``topk`` and ``median``, ``root`` evaluates F at every knot by prefix sums
over the sorted sample, and ties in the weights are broken by sort order. With K > 1 they are
collective: float64 all-reduces of a few scalars, bisection on values for the order statistics
and the root (until no sample, or no knot, is left inside the bracket), and the samples tied at a
threshold share its weight equally, so that the result does not depend on the sharding. Every
rank must call the same primitives in the same order; collectives run on the tensors' own device
(gloo: CPU, nccl: CUDA).
"""
from __future__ import annotations

import abc
import math
import os
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import Tensor

from ..checks import is_int

__all__ = ["Communicator", "PiecewiseLinear", "LOCAL", "BACKENDS", "DEFAULT_TIMEOUT_S"]

BACKENDS = ("auto", "gloo", "nccl")
# A peer that crashes is seen at once (its sockets close); this bounds the wait on a stuck one.
# Rank 0's writes between two collectives (figures, checkpoints) take seconds, far less.
DEFAULT_TIMEOUT_S = 30.0
# Bisection halves the bracket; 100 halvings take any float64 bracket far below rounding.
_MAX_BISECTIONS = 100


def _env_int(name: str, default: int | None = None) -> int:
    raw = os.environ.get(name)
    if raw is None:
        if default is None:
            raise RuntimeError(f"environment variable {name} is not set; launch with torchrun")
        return default
    try:
        return int(raw)
    except ValueError:
        raise RuntimeError(f"environment variable {name}={raw!r} is not an integer") from None


class PiecewiseLinear(abc.ABC):
    """A nondecreasing, continuous, piecewise-linear F(t) = Σ_i f_i(t) over the global sample, and the
    value ``target`` it crosses; what :meth:`Communicator.root` solves for.

    ``knots`` holds this rank's breakpoints (any order, repeats allowed), ``at(t)`` this rank's part of
    F(t) as a 0-dim tensor, and ``at_knots(knots)`` F at sorted unique ``knots`` when this process holds
    the whole sample (prefix sums over the sorted sample: O(N log N) for every knot at once).
    """

    knots: Tensor
    target: float

    @abc.abstractmethod
    def at(self, t: float) -> Tensor: ...

    @abc.abstractmethod
    def at_knots(self, knots: Tensor) -> Tensor: ...


class Communicator:
    """The process group of one run: rank, world size, device, its collectives and the sample primitives.

    ``Communicator()`` is the single-process one: every collective is a no-op and every primitive
    the local algorithm (module docstring).
    """

    def __init__(self, rank: int = 0, world_size: int = 1, local_rank: int = 0,
                 device: torch.device | str = "cpu", backend: str | None = None):
        if not (isinstance(world_size, int) and world_size >= 1 and 0 <= rank < world_size):
            raise ValueError(f"Communicator: need world_size >= 1 and 0 <= rank < world_size, "
                             f"got rank={rank!r}, world_size={world_size!r}")
        self.rank, self.world_size, self.local_rank = rank, world_size, local_rank
        self.device, self.backend = torch.device(device), backend
        self._owns_group = False

    @classmethod
    def from_env(cls, backend: str = "auto", timeout_s: float = DEFAULT_TIMEOUT_S,
                 device: torch.device | str = "auto") -> "Communicator":
        """Join the process group torchrun describes (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT).

        ``device`` auto: CUDA when available, else CPU; with CUDA each rank takes
        ``cuda:LOCAL_RANK``. ``backend`` auto: nccl on CUDA, gloo on CPU. A collective
        that waits longer than ``timeout_s`` raises, so a dead or stuck peer ends the
        job instead of hanging it. Without WORLD_SIZE (or with 1): single process.
        """
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}; expected one of {BACKENDS}")
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s={timeout_s!r} must be a finite number of seconds > 0")
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" \
            else torch.device(device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device={device} but CUDA is not available here; expected cpu or auto")
        world = _env_int("WORLD_SIZE", 1)
        if world == 1:
            return cls(device=device)
        rank, local_rank = _env_int("RANK"), _env_int("LOCAL_RANK", 0)
        if device.type == "cuda":
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)  # "cuda" without an index now means this rank's GPU
        if backend == "auto":
            backend = "nccl" if device.type == "cuda" else "gloo"
        if backend == "nccl" and device.type != "cuda":
            raise ValueError(f"backend='nccl' needs a CUDA device, got device={device}")
        comm = cls(rank, world, local_rank, device, backend)
        if not dist.is_initialized():
            dist.init_process_group(backend, rank=rank, world_size=world, timeout=timedelta(seconds=timeout_s))
            comm._owns_group = True
        return comm

    @property
    def is_main(self) -> bool:
        """True on rank 0, the only rank that writes logs and checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def shard(self, n_paths: int) -> tuple[int, int]:
        """This rank's contiguous block [start, stop) of path indices 0..n_paths−1; the first
        n_paths mod K ranks take one path more."""
        if not is_int(n_paths) or n_paths < self.world_size:
            raise ValueError(f"n_paths={n_paths!r} must be an integer >= world_size={self.world_size}, "
                             "so that every rank has a path")
        size, extra = divmod(n_paths, self.world_size)
        start = self.rank * size + min(self.rank, extra)
        return start, start + size + (self.rank < extra)

    # ------------------------------------------------------------------ collectives
    def all_reduce_sum_(self, tensor: Tensor) -> Tensor:
        """Sum ``tensor`` over ranks in place; returns it."""
        if self.distributed:
            dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
        return tensor

    def all_reduce_max(self, tensor: Tensor) -> Tensor:
        """The elementwise max over ranks, as a new tensor."""
        out = tensor.clone()
        if self.distributed:
            dist.all_reduce(out, op=dist.ReduceOp.MAX)
        return out

    def broadcast_(self, tensor: Tensor, src: int = 0) -> Tensor:
        """Overwrite ``tensor`` in place with rank ``src``'s; returns it."""
        if self.distributed:
            dist.broadcast(tensor, src=src)
        return tensor

    def all_gather(self, tensor: Tensor) -> Tensor:
        """Concatenate every rank's ``tensor`` (n_r, ...) along dim 0 in rank order; shards may differ in n_r."""
        if not self.distributed:
            return tensor.clone()
        sizes = [torch.zeros(1, dtype=torch.int64, device=tensor.device) for _ in range(self.world_size)]
        dist.all_gather(sizes, torch.tensor([tensor.shape[0]], dtype=torch.int64, device=tensor.device))
        sizes = [int(s) for s in sizes]
        # all_gather needs equal shapes: pad to the longest shard, then trim
        padded = tensor.new_zeros((max(sizes), *tensor.shape[1:]))
        padded[: tensor.shape[0]] = tensor
        pieces = [torch.empty_like(padded) for _ in range(self.world_size)]
        dist.all_gather(pieces, padded)
        return torch.cat([p[:n] for p, n in zip(pieces, sizes)])

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def close(self, wait: bool = True) -> None:
        """Leave the process group, if this communicator created it. ``wait``: first wait for
        every rank (a rank tearing down while a peer still talks to it can abort at exit)."""
        if self._owns_group and dist.is_initialized():
            if wait:
                dist.barrier()
            dist.destroy_process_group()
        self._owns_group = False

    def __enter__(self) -> "Communicator":
        return self

    def __exit__(self, kind, error, traceback) -> None:
        self.close(wait=kind is None)  # after an error the peers may never reach the barrier

    def __repr__(self) -> str:
        return (f"Communicator(rank={self.rank}, world_size={self.world_size}, device={self.device}, "
                f"backend={self.backend})")

    # ---------------------------------------------------------- sample primitives
    def _reduce(self, like: Tensor, *scalars: Tensor | float) -> list[Tensor]:
        """All-reduced sums of a few local scalars in one collective, in float64 (counts stay exact
        up to 2^53), as 0-dim tensors on the device of ``like``."""
        stacked = torch.stack([torch.as_tensor(v, device=like.device).detach().double() for v in scalars])
        return list(self.all_reduce_sum_(stacked).unbind())

    def numel(self, x: Tensor) -> int:
        """N: how many samples the ranks hold together."""
        return int(self._reduce(x, x.numel())[0]) if self.distributed else x.numel()

    def sums(self, *xs: Tensor) -> list[Tensor]:
        """[Σ x_i over the global sample] for each x (a boolean x counts its True entries)."""
        if not self.distributed:
            return [x.sum() for x in xs]
        return self._reduce(xs[0], *(x.sum() for x in xs))

    def mean(self, x: Tensor) -> Tensor:
        """E[x] = Σ x_i / N over the global sample."""
        if not self.distributed:
            return x.mean()
        total, n = self._reduce(x, x.sum(), x.numel())
        return total / n

    def max(self, x: Tensor) -> Tensor:
        """max_i x_i over the global sample."""
        return self._extremes(x)[1] if self.distributed else x.max()

    def _extremes(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Global (min, max) of x in float64; a rank's empty x counts as (inf, −inf)."""
        local = torch.stack([x.max(), -x.min()]).double() if x.numel() else \
            torch.full((2,), -math.inf, dtype=torch.float64, device=x.device)
        top, neg_bottom = self.all_reduce_max(local.detach()).unbind()
        return -neg_bottom, top

    def kth_largest(self, z: Tensor, j: int) -> Tensor:
        """The j-th largest sample (1 <= j <= N), exactly. Sharded: bisect on the count
        c(t) = #{z >= t}, keeping c(a) >= j > c(b), until the samples in [a, b) are all equal."""
        if not self.distributed:
            return torch.topk(z, j).values[-1]
        low, high = self._extremes(z)
        a, b = float(low), float(high) + max(1.0, abs(float(high)))
        while True:  # ends: the bracket shrinks to a midpoint each time, and floats are finite
            low, high = self._extremes(z[(z >= a) & (z < b)])
            m = 0.5 * (a + b)
            if low == high or not a < m < b:
                return high
            count = self.sums(z >= m)[0]
            a, b = (m, b) if count >= j else (a, m)

    def median(self, z: Tensor) -> Tensor:
        """The lower median: the ⌊(N−1)/2⌋+1-th smallest sample, torch.median's."""
        if not self.distributed:
            return z.median()
        n = self.numel(z)
        return self.kth_largest(z, n - (n - 1) // 2)

    def root(self, f: PiecewiseLinear) -> Tensor:
        """A point of the linear piece of ``f`` on which it crosses ``f.target``, as a 0-dim tensor
        (either unbounded end piece included). One process: F at every knot, then the piece by
        counting. Sharded: bisection from a bracket of the knots, until F(m) = target or no knot of any
        rank lies inside; the bracket [k_min − max(1, |k_min|), k_max] holds the crossing for the
        projections' F (each sample on its constant end piece there)."""
        if not self.distributed:
            knots = torch.unique(f.knots)  # sorted ascending
            k = int((f.at_knots(knots) < f.target).sum())
            if k == 0:
                return knots[0] - knots[0].abs().clamp(min=1.0)
            if k == knots.numel():
                return knots[-1] + knots[-1].abs().clamp(min=1.0)
            return 0.5 * (knots[k - 1] + knots[k])
        knots = f.knots
        low, high = (float(v) for v in self._extremes(knots))
        a, b = low - max(1.0, abs(low)), high
        for _ in range(_MAX_BISECTIONS):
            m = 0.5 * (a + b)
            if not a < m < b:
                break
            value, left, right = self._reduce(knots, f.at(m), ((knots > a) & (knots < m)).sum(),
                                              ((knots > m) & (knots < b)).sum())
            if value == f.target:
                return knots.new_tensor(m)
            a, b, inside = (m, b, right) if value < f.target else (a, m, left)
            if inside == 0:  # F is linear on [a, b]
                break
        return knots.new_tensor(0.5 * (a + b))

    def top_weights(self, z: Tensor, k: int, top: float, rest: float) -> Tensor:
        """Weights ``top`` on the k largest samples, ``rest`` on the (k+1)-th (when k < N), 0 below.
        One process: ties go by sort order. Sharded: with t the min(k+1, N)-th largest, the samples above
        t take ``top`` and those equal to t share the remaining mass k·top + rest − #{z > t}·top equally."""
        if not self.distributed:
            wts = torch.zeros_like(z)
            wts[:k] = top
            if k < z.numel():
                wts[k] = rest
            weights = torch.empty_like(z)
            weights[torch.argsort(z, descending=True)] = wts
            return weights
        n = self.numel(z)
        t = self.kth_largest(z, min(k + 1, n))
        above, at = z > t, z == t
        n_above, n_at = (float(v) for v in self.sums(above, at))
        mass = k * top + (rest if k < n else 0.0)
        share = min(max((mass - n_above * top) / n_at, 0.0), top)
        return torch.zeros_like(z).masked_fill_(above, top).masked_fill_(at, share)

    def mass_on_max(self, z: Tensor, mass: float) -> Tensor:
        """Weight ``mass`` on a maximal sample, 0 elsewhere. One process: the first maximal one.
        Sharded: the maximal samples share it equally."""
        if not self.distributed:
            weights = torch.zeros_like(z)
            weights[torch.argmax(z)] = mass
            return weights
        top = z == self.max(z)
        return torch.zeros_like(z).masked_fill_(top, mass / float(self.sums(top)[0]))


LOCAL = Communicator()
"""The single-process communicator: what every measure uses when it is given none."""
