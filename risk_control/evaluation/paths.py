"""Out-of-sample evaluation of a trained policy on fresh paths (docs/method.md §6): pure computation.

Simulates a policy on n fresh noise paths, chunk by chunk, and summarises them with the
statistics of :mod:`.statistics`: the collision rate, the mean cost and ρ(J) with confidence
intervals, the quantiles; the obstacle-inflation sweep (the paper's Table 2); and the paths the
figures draw, the costliest tail first. Nothing here writes files (the evaluation command in
:mod:`risk_control.cli.evaluate` does). The caller chooses the evaluation ``seed``: it
must differ from the training seed, so that the paths are fresh and never the training
scenarios; by default it is the training seed + :data:`SEED_OFFSET`. May import the engines,
the simulation, the risk measures and the foundations.
"""
from __future__ import annotations

import math
import os
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Sequence

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..checks import is_int
from ..policy import Policy
from ..risk import Expectation, RiskMeasure
from ..simulation import NoiseSource, Rollout, chunk_bounds, fast_rollout, simulate
from ..systems.base import System
from .statistics import Interval, as_count, closest_quantiles, summary_fields

__all__ = ["SEED_OFFSET", "EvaluationResult", "simulation_threads", "default_workers", "chunk_rollouts",
           "evaluate_policy", "inflation_sweep", "sample_trajectories", "TAIL_ALPHA", "TAIL_LIMIT", "tail_indices",
           "tail_trajectories"]

# The default evaluation seed is the training seed + SEED_OFFSET: fresh paths, never the training
# scenarios, and the same ones for every evaluation of a run.
SEED_OFFSET = 1_000_003


@dataclass
class EvaluationResult:
    """Statistics of one policy on ``n_paths`` fresh paths (noise paths start..start+n_paths of ``seed``)."""

    n_paths: int
    seed: int
    inflation: float
    collisions: int
    collision_rate: Interval
    mean_cost: Interval
    risk_name: str
    risk: Interval
    cvar_05: Interval  # CVaR_0.05 of J always, so that policies compare on one scale
    quantiles: dict[str, float]  # keys of QUANTILES
    costs: Tensor | None  # (n_paths,) float32 on CPU when keep_costs
    wall_time_s: float
    start: int = 0
    scheme: str = "euler"
    closest: dict[str, float] | None = None  # CLOSEST_QUANTILES of the paths' closest approach to a disc, in radii
    closest_values: Tensor | None = None     # (n_paths,) those closest approaches, float64 on CPU, when keep_costs

    def to_dict(self) -> dict:
        """JSON-ready (plain floats, ints, strings), without the costs."""
        return {
            "n_paths": self.n_paths, "seed": self.seed, "start": self.start, "scheme": self.scheme,
            "inflation": self.inflation, "collisions": self.collisions,
            "collision_rate": self.collision_rate.to_dict(), "mean_cost": self.mean_cost.to_dict(),
            "risk_name": self.risk_name, "risk": self.risk.to_dict(), "cvar_05": self.cvar_05.to_dict(),
            "quantiles": dict(self.quantiles), "wall_time_s": self.wall_time_s,
            **({"closest": dict(self.closest)} if self.closest is not None else {}),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "EvaluationResult":
        """The result that :meth:`to_dict` wrote (without the costs)."""
        interval = lambda key: Interval(**data[key])  # noqa: E731
        return cls(n_paths=data["n_paths"], seed=data["seed"], inflation=data["inflation"],
                   collisions=data["collisions"], collision_rate=interval("collision_rate"),
                   mean_cost=interval("mean_cost"), risk_name=data["risk_name"], risk=interval("risk"),
                   cvar_05=interval("cvar_05"), quantiles=dict(data["quantiles"]), costs=None,
                   wall_time_s=data["wall_time_s"], start=data.get("start", 0), scheme=data.get("scheme", "euler"),
                   closest=dict(data["closest"]) if data.get("closest") is not None else None)


@contextmanager
def simulation_threads(device: torch.device | str, workers: int = 2) -> Iterator[None]:
    """On the CPU, torch's threads shared among ``workers`` simulating threads while inside (each
    gets ``threads // workers``, at least one), so that together they do not oversubscribe the
    cores (more busy threads than cores is slower than either alone); after, even on an error,
    the count it had. Elsewhere (CUDA) it changes nothing."""
    threads = torch.get_num_threads()
    if torch.device(device).type != "cpu" or threads <= 1:
        yield
        return
    torch.set_num_threads(max(1, threads // workers))
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def default_workers(device: torch.device | str) -> int:
    """The simulating threads of :func:`chunk_rollouts` by default: two on a CPU with two cores
    or more for this process (each core drawing a chunk's noise and sweeping it keeps both cores
    on the same kind of work, where one drawing while the other sweeps leaves one idle whenever
    the two take different times), whatever torch's thread count (the workers share it, one
    thread each at least); one elsewhere."""
    if torch.device(device).type != "cpu":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return min(2, cores)


def chunk_rollouts(system: System, policy: Policy, *, n_paths: int, seed: int, chunk_size: int, start: int = 0,
                   scheme: str = "euler", workers: int | None = None,
                   closest: bool = False) -> Iterator[tuple[int, int, Rollout]]:
    """Yield (lo, hi, the rollout of noise paths start+lo .. start+hi of stream ``seed``) over
    [0, n_paths), chunk by chunk and in order, under ``torch.no_grad``.

    On the CPU, ``workers`` threads (default :func:`default_workers`) each draw a chunk's noise
    into a reused buffer (no fresh allocation's page faults) and sweep it as one block, the torch
    threads shared among them; torch releases the GIL inside its kernels, so they run on the
    cores at once. Memory: ``workers`` chunks of noise and states in flight, one more for a
    shorter last chunk. Elsewhere (CUDA, whose caching allocator reuses the memory anyway), one
    worker thread draws the next chunk while the device simulates. A path's costs depend on (seed, its index) only,
    never on the workers or the chunking. An early exit (break, an error, Ctrl-C) cancels the chunks not yet begun.
    ``closest``: each rollout also holds the paths' closest approach to a disc (:func:`fast_rollout`).
    """
    workers = default_workers(system.device) if workers is None else workers
    if not is_int(workers) or workers < 1:
        raise ValueError(f"workers={workers!r} must be a positive integer")
    if not is_int(chunk_size) or chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size!r} must be a positive integer")
    source = NoiseSource.for_system(system, seed)
    draw = dict(dtype=system.dtype, device=system.device)
    if torch.device(system.device).type != "cpu":
        with torch.no_grad():
            for lo, hi, dw in source.chunks(n_paths, chunk_size, offset=start, prefetch=True, **draw):
                yield lo, hi, fast_rollout(system, policy, dw, scheme=scheme, chunk_size=hi - lo, closest=closest)
        return
    free: list[Tensor] = []  # the buffers no worker holds; list.pop and append are atomic

    def run(lo: int, hi: int) -> Rollout:
        try:
            dw = free.pop()
        except IndexError:
            dw = None
        if dw is None or dw.shape[1] != hi - lo:
            dw = source.increments(start + lo, start + hi, **draw)
        else:
            source.increments(start + lo, start + hi, **draw, out=dw)
        with torch.no_grad():
            rollout = fast_rollout(system, policy, dw, scheme=scheme, chunk_size=hi - lo, closest=closest)
        free.append(dw)
        return rollout

    bounds = chunk_bounds(n_paths, chunk_size)
    if workers == 1:
        for lo, hi in bounds:
            yield lo, hi, run(lo, hi)
        return
    pending: deque = deque()
    with simulation_threads(system.device, workers), \
            ThreadPoolExecutor(max_workers=workers, thread_name_prefix="evaluate") as pool:
        try:
            for lo, hi in bounds:
                if len(pending) == workers:  # every worker busy: hand over the oldest chunk first
                    done_lo, done_hi, future = pending.popleft()
                    yield done_lo, done_hi, future.result()
                pending.append((lo, hi, pool.submit(run, lo, hi)))
            while pending:
                done_lo, done_hi, future = pending.popleft()
                yield done_lo, done_hi, future.result()
        finally:
            for *_, future in pending:
                future.cancel()


def evaluate_policy(system: System, policy: Policy, *, n_paths: int = 1_000_000, seed: int,
                    chunk_size: int = 65536, risk: RiskMeasure | None = None, scheme: str = "euler",
                    keep_costs: bool = True, progress: bool = False, start: int = 0,
                    confidence: float = 0.95, batches: int = 20, workers: int | None = None,
                    closest: bool = False) -> EvaluationResult:
    """Simulate paths ``start .. start + n_paths`` of noise stream ``seed`` and summarise them.

    Runs under ``torch.no_grad`` in chunks of ``chunk_size`` paths, so the working
    memory is O(chunk_size · n) whatever n_paths; only the costs (n_paths,) are kept.
    The noise of a path depends on (seed, path index) only, so the result does not
    depend on ``chunk_size`` or on ``workers`` (the simulating threads of
    :func:`chunk_rollouts`). ``risk`` defaults to the expectation; ``cvar_05`` is
    reported whatever it is. ``progress`` shows a tqdm bar that disappears when done. ``closest``
    (a system with discs) also summarises each path's closest approach to a disc, in radii: the
    lower quantiles of :data:`~risk_control.evaluation.statistics.CLOSEST_QUANTILES`, the tail of
    the runs that come nearest to an obstacle, which exists even where no path collides. It
    costs a running minimum per disc at every step (the sweep takes up to ~1.8× as long).
    """
    n_paths, chunk_size = as_count("n_paths", n_paths), as_count("chunk_size", chunk_size)
    start = as_count("start", start)
    if n_paths < 2 or chunk_size <= 0 or start < 0:
        raise ValueError(f"evaluate_policy: need n_paths >= 2, chunk_size > 0, start >= 0; "
                         f"got n_paths={n_paths}, chunk_size={chunk_size}, start={start}")
    risk = Expectation() if risk is None else risk
    costs = torch.empty(n_paths, dtype=torch.float64)
    nearest = None  # the closest approaches, once the sweep gives them (it does where there are discs)
    collisions = 0
    began = time.perf_counter()
    bar = tqdm(total=n_paths, unit="path", unit_scale=True, leave=False, disable=not progress, desc="evaluate")
    with bar:
        for lo, hi, rollout in chunk_rollouts(system, policy, n_paths=n_paths, seed=seed, chunk_size=chunk_size,
                                              start=start, scheme=scheme, workers=workers, closest=closest):
            costs[lo:hi] = rollout.costs.to("cpu", torch.float64)
            if rollout.closest is not None:
                nearest = torch.empty(n_paths, dtype=torch.float64) if nearest is None else nearest
                nearest[lo:hi] = rollout.closest.to("cpu", torch.float64)
            collisions += int(rollout.collided.sum())
            bar.update(hi - lo)
    wall = time.perf_counter() - began
    return EvaluationResult(
        n_paths=n_paths, seed=seed, inflation=system.obstacles.inflation if system.obstacles is not None else 0.0,
        **summary_fields(costs, collisions, risk, confidence, batches),
        costs=costs.to(torch.float32) if keep_costs else None,
        wall_time_s=wall, start=start, scheme=scheme,
        closest=closest_quantiles(nearest) if nearest is not None else None,
        closest_values=nearest if keep_costs else None,
    )


def inflation_sweep(system: System, policy: Policy, inflations: Sequence[float] = (0.0, 0.05, 0.10, 0.15, 0.20),
                    **kw) -> list[EvaluationResult]:
    """Evaluate ``policy`` against obstacles inflated by each p in ``inflations`` (0.1 = +10 %).

    Every inflation sees the same noise (same seed and path indices: common random
    numbers). The policy does not look at the obstacles, so each path's states are
    identical across inflations; an inflated disc contains the smaller one, so a
    path that collides at p collides at every p' > p, and the collision count is
    non-decreasing in p path by path, not only in expectation.
    """
    return [evaluate_policy(system.inflated(p), policy, **kw)
            for p in inflations]


def sample_trajectories(system: System, policy: Policy, *, n: int = 100, seed: int,
                        scheme: str = "euler", indices: Sequence[int] | None = None) -> Tensor:
    """States (S+1, n, n_state) of the noise paths 0..n−1 of ``seed`` (or of the paths
    ``indices``, in that order), detached."""
    source = NoiseSource.for_system(system, seed)
    if indices is None:
        n = as_count("n", n)
        if n <= 0:
            raise ValueError(f"sample_trajectories: n={n} must be > 0")
        dw = source.increments(0, n, dtype=system.dtype, device=system.device)
    else:
        picked = [as_count("indices[]", int(i)) for i in indices]
        if not picked:
            raise ValueError("sample_trajectories: indices is empty; expected at least one path index")
        dw = torch.cat([source.increments(i, i + 1, dtype=system.dtype, device=system.device) for i in picked], dim=1)
    with torch.no_grad():
        return simulate(system, policy, dw, scheme=scheme, keep_states=True).states


TAIL_ALPHA = 0.05  # the tail the figures show: the costliest 5 % of the paths
TAIL_LIMIT = 30    # at most this many of them drawn


def tail_indices(costs: Tensor, alpha: float = TAIL_ALPHA, limit: int = TAIL_LIMIT) -> Tensor:
    """Indices of the k = min(⌈α N⌉, ``limit``) (at least 1) largest of ``costs`` (N,), worst first."""
    n = int(costs.numel())
    if n == 0:
        raise ValueError("tail_indices: costs is empty")
    k = max(1, min(math.ceil(alpha * n - 1e-9), int(limit)))
    return torch.topk(costs.detach().float().cpu(), k).indices


def tail_trajectories(system: System, policy: Policy, costs: Tensor, *, seed: int, alpha: float = TAIL_ALPHA,
                      limit: int = TAIL_LIMIT, start: int = 0, scheme: str = "euler") -> tuple[Tensor, str]:
    """The paths a risk-averse reader looks at: the :func:`tail_indices` of the N paths
    ``start .. start + N − 1`` of ``seed`` whose ``costs`` (N,) are given, worst first, as states
    (S+1, k, n), with a legend label saying what they are."""
    worst = tail_indices(costs, alpha, limit)
    states = sample_trajectories(system, policy, seed=seed, scheme=scheme, indices=(worst + int(start)).tolist())
    n, k, tail = int(costs.numel()), worst.numel(), math.ceil(alpha * costs.numel() - 1e-9)
    label = (f"the {k} costliest of {n:,} paths" if k == tail else
             f"the {k} costliest of the {tail:,} in the {100 * alpha:g} % tail of {n:,} paths")
    return states, label
