"""Sharding the scenario set across processes: a small communicator and the collective risk maths.

Each of K processes (launched by ``torchrun``) simulates a contiguous block of path
indices; the noise of path i depends only on (seed, i) (docs/method.md §4), so a path is the
same whichever rank simulates it. The algorithm stays the single-machine one:

* gradients: each rank's mean over its n_r paths, weighted by n_r/N and summed
  (one all-reduce of O(parameters) per iteration, done by :class:`~risk_control.algorithms.gda.GDA`);
* the ζ projection is global: its scalar τ is found by collective bisection,
  a few scalars per step, then solved in closed form from all-reduced sums;
* risk values are global: CVaR's VaR by collective bisection, then the tail sum.

With ``world_size == 1`` every method delegates to the local code, so single-process
results are bitwise unchanged. Collectives run on the tensors' own device (gloo: CPU,
nccl: CUDA). Every rank must call the same collective methods in the same order.
"""
from __future__ import annotations

import math
import os
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import Tensor

from ..checks import is_int
from .measures import CVaR, Expectation, MeanCVaR, MeanUpperSemideviation, RiskMeasure, WorstCase, var_rank

__all__ = ["Communicator", "DistributedRisk", "BACKENDS", "DEFAULT_TIMEOUT_S"]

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


class Communicator:
    """The process group of one run: rank, world size, device, and the few collectives GDA needs.

    ``Communicator()`` is the single-process one: every collective is a no-op.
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


# ------------------------------------------------------------------- collective kernels
def _sums(comm: Communicator, like: Tensor, *values: Tensor | float) -> list[float]:
    """All-reduced sums of a few local scalars, in float64 (counts stay exact up to 2^53),
    on the device of ``like``."""
    stacked = torch.stack([torch.as_tensor(v, dtype=torch.float64, device=like.device) for v in values])
    return comm.all_reduce_sum_(stacked).tolist()


def _extremes(comm: Communicator, x: Tensor) -> tuple[float, float]:
    """Global (min, max) of x; an empty x gives (inf, −inf)."""
    local = torch.stack([x.max(), -x.min()]) if x.numel() else x.new_full((2,), -math.inf)
    top, neg_bottom = comm.all_reduce_max(local.double()).tolist()
    return -neg_bottom, top


def _bisect_root(comm: Communicator, total, knots: Tensor, a: float, b: float) -> float:
    """A point of [a, b] on the linear piece where the global nondecreasing piecewise-linear
    function F = Σ_ranks total(t) crosses 0, given F(a) <= 0 <= F(b). The knots (breakpoints)
    of F are the union of every rank's ``knots``; bisect until no knot is left inside."""
    for _ in range(_MAX_BISECTIONS):
        m = 0.5 * (a + b)
        if not a < m < b:
            break
        value, left, right = _sums(comm, knots, total(m), ((knots > a) & (knots < m)).sum(),
                                   ((knots > m) & (knots < b)).sum())
        if value == 0.0:
            return m
        a, b, inside = (m, b, right) if value < 0.0 else (a, m, left)
        if inside == 0:  # F is linear on [a, b]
            break
    return 0.5 * (a + b)


def _project_box_mean(comm: Communicator, y: Tensor, lo: float, hi: float) -> Tensor:
    """Global Euclidean projection onto {lo <= ζ <= hi, mean ζ = 1}: ζ = clip(y − τ, lo, hi)."""
    if lo == hi:  # the set is the single point ζ = 1
        return torch.ones_like(y)
    n = _sums(comm, y, y.numel())[0]
    y_min, y_max = _extremes(comm, y.double())
    shift = 0.5 * (y_min + y_max)  # τ moves with a shift of y; centring keeps the sums small
    yc = y.double() - shift
    finite = math.isfinite(hi)
    knots = torch.cat([yc - lo, yc - hi]) if finite else yc - lo
    # F(t) = N − Σ clip(y − t, lo, hi) is nondecreasing; at t = min y − 1 every entry is >= 1
    # (F <= 0), at t = max y − lo every entry is lo <= 1 (F >= 0)
    tau = _bisect_root(comm, lambda t: y.numel() - torch.clamp(yc - t, lo, hi).sum(), knots,
                       y_min - shift - 1.0, y_max - shift - lo)
    for _ in range(2):  # closed form on tau's piece; the second pass repairs a piece misjudged by rounding
        d = yc - tau
        low, high = d <= lo, (d >= hi if finite else torch.zeros_like(d, dtype=torch.bool))
        mid = ~(low | high)
        s_mid, n_low, n_high, n_mid = _sums(comm, yc, torch.where(mid, yc, 0.0).sum(), low.sum(), high.sum(),
                                            mid.sum())
        if n_mid == 0:  # F is flat here, so tau is a root already
            break
        tau = (s_mid + n_low * lo + (n_high * hi if finite else 0.0) - n) / n_mid
    return torch.clamp(yc - tau, lo, hi).to(y.dtype)


def _project_semideviation(comm: Communicator, y: Tensor, c: float) -> Tensor:
    """Global projection onto {1 + h − mean h : 0 <= h <= c}: h = clip(w + s, 0, c), w = y − 1,
    with s the root of φ(s) = Σ (w + s − clip(w + s, 0, c)) (see risk._project_semideviation)."""
    if c == 0.0:
        return torch.ones_like(y)
    n = _sums(comm, y, y.numel())[0]
    y_min, y_max = _extremes(comm, y.double())
    shift = 0.5 * (y_min + y_max)
    w = y.double() - shift  # any shift of w = y − 1 moves s but leaves ζ unchanged
    knots = torch.cat([-w, c - w])
    # φ(−max w) <= 0 (every x <= 0) and φ(c − min w) >= 0 (every x >= c)
    s = _bisect_root(comm, lambda t: (w + t - torch.clamp(w + t, 0.0, c)).sum(), knots,
                     shift - y_max, c + shift - y_min)
    for _ in range(2):  # as for the box
        x = w + s
        neg, pos = x < 0, x > c
        s_out, n_pos, n_out = _sums(comm, w, torch.where(neg | pos, w, 0.0).sum(), pos.sum(), (neg | pos).sum())
        if n_out == 0:
            break
        s = -(s_out - n_pos * c) / n_out
    h = torch.clamp(w + s, 0.0, c)
    return (1.0 + h - _sums(comm, h, h.sum())[0] / n).to(y.dtype)


def _kth_largest(comm: Communicator, z: Tensor, j: int) -> float:
    """The j-th largest entry (1 <= j <= N) of the global sample, exactly: bisect on the count
    c(t) = #{z >= t} keeping c(a) >= j > c(b), until the samples in [a, b) are all equal."""
    z_min, z_max = _extremes(comm, z)
    a, b = z_min, z_max + max(1.0, abs(z_max))
    while True:  # ends: the bracket shrinks to a midpoint each time, and floats are finite
        low, high = _extremes(comm, z[(z >= a) & (z < b)])
        m = 0.5 * (a + b)
        if low == high or not a < m < b:
            return high
        count = _sums(comm, z, (z >= m).sum())[0]
        a, b = (m, b) if count >= j else (a, m)


def _cvar_parts(comm: Communicator, z: Tensor, alpha: float) -> tuple[float, float]:
    """(VaR t = the ceil(αN)-th largest sample, N) of the global sample z (float64)."""
    n = int(_sums(comm, z, z.numel())[0])
    return _kth_largest(comm, z, var_rank(n, alpha)), float(n)


def _cvar_value(comm: Communicator, z: Tensor, alpha: float) -> float:
    t, n = _cvar_parts(comm, z, alpha)
    return t + _sums(comm, z, torch.relu(z - t).sum())[0] / n / alpha


def _cvar_argmax(comm: Communicator, z: Tensor, alpha: float) -> Tensor:
    """1/α above the VaR t; samples tied at t share the remaining mass equally (a maximiser
    that does not depend on how the paths are sharded)."""
    t, n = _cvar_parts(comm, z, alpha)
    above, at = z > t, z == t
    n_above, n_at = _sums(comm, z, above.sum(), at.sum())
    share = min(max((n - n_above / alpha) / n_at, 0.0), 1.0 / alpha)
    zeta = torch.zeros_like(z)  # torch.where on two Python numbers would give float32
    return zeta.masked_fill_(above, 1.0 / alpha).masked_fill_(at, share)


# ------------------------------------------------------------------------- the wrapper
class DistributedRisk(RiskMeasure):
    """A risk measure of the global cost vector, each rank holding its shard (n_r,).

    Same interface as the wrapped ``risk``; ``value`` returns a 0-dim tensor equal on every
    rank (detached when world_size > 1), ``project`` and ``argmax`` this rank's shard of
    the global ζ. With world_size 1 every call is the wrapped risk's own.
    """

    _SUPPORTED = (Expectation, CVaR, WorstCase, MeanCVaR, MeanUpperSemideviation)

    def __init__(self, risk: RiskMeasure, comm: Communicator):
        if isinstance(risk, DistributedRisk):
            raise ValueError("DistributedRisk: risk is already distributed; wrap the plain risk measure")
        if not isinstance(risk, RiskMeasure):
            raise ValueError(f"DistributedRisk: risk must be a RiskMeasure, got {type(risk).__name__}")
        if comm.distributed and type(risk) not in self._SUPPORTED:
            raise ValueError(f"DistributedRisk: no collective version of {type(risk).__name__}; expected one of "
                             f"{', '.join(c.__name__ for c in self._SUPPORTED)}")
        self.risk, self.comm = risk, comm

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.risk.name

    @property
    def upper_bound(self) -> float:
        return self.risk.upper_bound

    @property
    def lower_bound(self) -> float:
        return self.risk.lower_bound

    def value(self, costs: Tensor) -> Tensor:
        if not self.comm.distributed:
            return self.risk.value(costs)
        return super().value(costs)

    def project(self, y: Tensor) -> Tensor:
        if not self.comm.distributed:
            return self.risk.project(y)
        return super().project(y)

    def argmax(self, costs: Tensor) -> Tensor:
        if not self.comm.distributed:
            return self.risk.argmax(costs)
        return super().argmax(costs)

    # the collective versions; inputs are already checked (finite 1-D) by RiskMeasure
    def _value(self, z: Tensor) -> Tensor:
        risk, comm, z64 = self.risk, self.comm, z.detach().double()
        if isinstance(risk, WorstCase):
            return z.new_tensor(_extremes(comm, z64)[1])
        total, n = _sums(comm, z64, z64.sum(), z.numel())
        mean = total / n
        if isinstance(risk, Expectation):
            out = mean
        elif isinstance(risk, CVaR):
            out = _cvar_value(comm, z64, risk.alpha)
        elif isinstance(risk, MeanCVaR):
            out = (1.0 - risk.weight) * mean + risk.weight * _cvar_value(comm, z64, risk.alpha)
        else:  # MeanUpperSemideviation
            out = mean + risk.c * _sums(comm, z64, torch.relu(z64 - mean).sum())[0] / n
        return z.new_tensor(out)

    def _project(self, y: Tensor) -> Tensor:
        if isinstance(self.risk, Expectation):
            return torch.ones_like(y)
        if isinstance(self.risk, MeanUpperSemideviation):
            return _project_semideviation(self.comm, y, self.risk.c)
        return _project_box_mean(self.comm, y, self.lower_bound, self.upper_bound)

    def _argmax(self, z: Tensor) -> Tensor:
        risk, comm, z64 = self.risk, self.comm, z.double()
        if isinstance(risk, Expectation):
            zeta = torch.ones_like(z64)
        elif isinstance(risk, WorstCase):  # all the mass on the maximal samples, shared equally
            top = z64 == _extremes(comm, z64)[1]
            n, n_top = _sums(comm, z64, z.numel(), top.sum())
            zeta = torch.zeros_like(z64).masked_fill_(top, n / n_top)
        elif isinstance(risk, CVaR):
            zeta = _cvar_argmax(comm, z64, risk.alpha)
        elif isinstance(risk, MeanCVaR):
            zeta = (1.0 - risk.weight) + risk.weight * _cvar_argmax(comm, z64, risk.alpha)
        else:  # MeanUpperSemideviation
            total, n = _sums(comm, z64, z64.sum(), z.numel())
            h = risk.c * (z64 > total / n).to(z64.dtype)
            zeta = 1.0 + h - _sums(comm, h, h.sum())[0] / n
        return zeta.to(z.dtype)

    def __repr__(self) -> str:
        return repr(self.risk)  # logs and labels name the measure, not the plumbing
