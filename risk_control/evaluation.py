"""Out-of-sample evaluation of a trained policy on fresh paths (docs/method.md §6): pure computation.

Collision rate with a binomial confidence interval, mean cost and ρ(J) with
confidence intervals, cost quantiles, the obstacle-inflation sweep (the paper's
Table 2) and Markdown tables. Nothing here writes files; ``scripts/evaluate.py``
does. The caller chooses the evaluation ``seed``: it must differ from the
training seed, so that the paths are fresh and never the training scenarios.
"""
from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Sequence

import torch
from scipy import stats
from torch import Tensor
from tqdm.auto import tqdm

from .adjoint import fast_rollout
from .checks import is_int, is_real
from .policy import Policy
from .risk import CVaR, Expectation, RiskMeasure
from .sde import NoiseSource, simulate
from .systems.base import System

__all__ = ["simulation_threads", "summary_fields", "Interval", "collision_interval", "mean_interval", "risk_interval", "student_t_quantile",
           "EvaluationResult", "evaluate_policy", "inflation_sweep", "sample_trajectories",
           "markdown", "markdown_table", "inflation_table", "format_collision", "format_interval", "QUANTILES"]

QUANTILES = {"q50": 0.50, "q90": 0.90, "q95": 0.95, "q99": 0.99, "q999": 0.999}


@dataclass
class Interval:
    """An estimate with a two-sided confidence interval [low, high] at level ``confidence``."""

    estimate: float
    low: float
    high: float
    confidence: float = 0.95

    def to_dict(self) -> dict:
        return {"estimate": self.estimate, "low": self.low, "high": self.high, "confidence": self.confidence}


# ------------------------------------------------------------------------- checks
def _count(name: str, value: object) -> int:
    if not is_int(value):
        raise ValueError(f"{name}={value!r} must be an integer")
    return int(value)


def _confidence(confidence: object) -> float:
    if not is_real(confidence) or not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} must be a number in (0, 1)")
    return float(confidence)


def _samples(values: object, what: str, at_least: int) -> Tensor:
    """``values`` as a finite float64 CPU vector (N,) with N >= at_least, else raise."""
    if not isinstance(values, Tensor) or values.ndim != 1 or not values.is_floating_point():
        shape = tuple(values.shape) if isinstance(values, Tensor) else type(values).__name__
        raise ValueError(f"{what} must be a 1-D floating tensor (N,), got {shape}")
    if values.numel() < at_least:
        raise ValueError(f"{what} has {values.numel()} entries; expected at least {at_least}")
    values = values.detach().to("cpu", torch.float64)
    if not bool(torch.isfinite(values).all()):
        raise ValueError(f"{what} has {int((~torch.isfinite(values)).sum())} non-finite entries")
    return values


# --------------------------------------------------------------------- statistics
def _normal_quantile(p: float) -> float:
    return float(stats.norm.ppf(p))


def student_t_quantile(p: float, df: int) -> float:
    """The p-quantile of Student's t with integer ``df`` >= 1 (scipy's ``t.ppf``)."""
    df = _count("df", df)
    if df < 1 or not 0 < p < 1:
        raise ValueError(f"student_t_quantile: need 0 < p < 1 and df >= 1, got p={p}, df={df}")
    return float(stats.t.ppf(p, df))


def collision_interval(hits: int, n: int, confidence: float = 0.95) -> Interval:
    """Collision probability ``hits/n`` with a two-sided confidence interval (scipy's
    ``binomtest(...).proportion_ci``).

    * 0 < hits < n: the Wilson score interval (close to nominal coverage even for rates near
      0 and 1, unlike the Wald interval).
    * hits == 0 or hits == n: the exact Clopper–Pearson interval, ``[0, 1 − (α/2)^{1/n}]`` at
      0 hits, α = 1 − confidence. At 95 % its upper end is ≈ 3.689/n: the two-sided bound. The
      "rule of three" 3/n is the one-sided 95 % bound ``1 − α^{1/n}``; it is not what is
      reported here, to keep every interval two-sided at the same level.
    """
    hits, n = _count("hits", hits), _count("n", n)
    confidence = _confidence(confidence)
    if n <= 0 or not 0 <= hits <= n:
        raise ValueError(f"collision_interval: need n > 0 and 0 <= hits <= n, got hits={hits}, n={n}")
    method = "exact" if hits in (0, n) else "wilson"
    ci = stats.binomtest(hits, n).proportion_ci(confidence_level=confidence, method=method)
    return Interval(hits / n, max(float(ci.low), 0.0), min(float(ci.high), 1.0), confidence)


def mean_interval(values: Tensor, confidence: float = 0.95) -> Interval:
    """Sample mean of ``values`` (N,), N >= 2, with the normal (CLT) interval mean ± z·s/√N."""
    x = _samples(values, "mean_interval: values", 2)
    confidence = _confidence(confidence)
    mean, sd = float(x.mean()), float(x.std(unbiased=True))
    half = _normal_quantile(0.5 + confidence / 2) * sd / math.sqrt(x.numel())
    return Interval(mean, mean - half, mean + half, confidence)


def risk_interval(costs: Tensor, risk: RiskMeasure, confidence: float = 0.95, batches: int = 20) -> Interval:
    """Out-of-sample ρ(J) from costs (N,), with a confidence interval by *sectioning*.

    The estimate is ``risk.value`` on all N costs. The costs are cut into
    ``batches`` = B sections of m = ⌊N/B⌋ consecutive paths; θ_b = ρ(section b), and

        ρ̂ ± t_{B−1, (1+c)/2} · S/√B,   S² = Σ_b (θ_b − ρ̂)² / (B − 1)

    (Asmussen & Glynn, *Stochastic Simulation*, §III.5a; Nakayama 2014 for CVaR).
    Why this method: it needs no per-measure variance formula, so it serves every
    risk measure of ``risk.py`` alike; the per-measure delta method would need
    one influence function each (for CVaR, Var((Z − VaR)+)/(α² N), Hong et al. 2014).
    Its assumptions: paths are i.i.d., so sections are independent; each section
    estimate is nearly normal with variance ∝ 1/m, which needs many tail samples
    per section (α·m ≫ 1 for CVaR_α; at N = 10⁶, B = 20, α = 0.05 there are 2500).
    The bias of the small-section estimates only widens S (centring on ρ̂, not on
    the mean of θ_b, keeps the point estimate unbiased to O(1/N)). It does not hold
    for the worst case, whose estimator is not asymptotically normal.
    A remainder of N − B·m paths counts in ρ̂ but not in S.
    """
    batches = _count("batches", batches)
    if batches < 2:
        raise ValueError(f"risk_interval: batches={batches} must be >= 2")
    z = _samples(costs, "risk_interval: costs", batches)
    confidence = _confidence(confidence)
    estimate = float(risk.value(z))
    m = z.numel() // batches
    theta = torch.stack([risk.value(s) for s in z[: batches * m].split(m)])
    spread = float(((theta - estimate) ** 2).sum() / (batches - 1)) ** 0.5
    half = student_t_quantile(0.5 + confidence / 2, batches - 1) * spread / math.sqrt(batches)
    return Interval(estimate, estimate - half, estimate + half, confidence)


def _quantiles(sorted_costs: Tensor) -> dict[str, float]:
    """Linear-interpolation quantiles (numpy's default) of a sorted vector; no size limit."""
    n, out = sorted_costs.numel(), {}
    for key, q in QUANTILES.items():
        pos = q * (n - 1)
        i = min(int(math.floor(pos)), n - 1)
        j = min(i + 1, n - 1)
        out[key] = float(sorted_costs[i] + (pos - i) * (sorted_costs[j] - sorted_costs[i]))
    return out


# --------------------------------------------------------------------- evaluation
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

    def to_dict(self) -> dict:
        """JSON-ready (plain floats, ints, strings), without the costs."""
        return {
            "n_paths": self.n_paths, "seed": self.seed, "start": self.start, "scheme": self.scheme,
            "inflation": self.inflation, "collisions": self.collisions,
            "collision_rate": self.collision_rate.to_dict(), "mean_cost": self.mean_cost.to_dict(),
            "risk_name": self.risk_name, "risk": self.risk.to_dict(), "cvar_05": self.cvar_05.to_dict(),
            "quantiles": dict(self.quantiles), "wall_time_s": self.wall_time_s,
        }


@contextmanager
def simulation_threads(device: torch.device | str) -> Iterator[None]:
    """On the CPU, one torch thread fewer while inside (at least one): the core it frees draws
    the next chunk's noise (``NoiseSource.chunks(prefetch=True)``). Measured on 2 cores over
    10^6 Astrobee paths: 1 simulating thread + the noise worker is 1.3–1.5× faster than 2
    threads without prefetch; 2 threads + the worker, 3 busy threads on 2 cores, is slower than
    either. Elsewhere (CUDA) it changes nothing."""
    threads = torch.get_num_threads()
    if torch.device(device).type != "cpu" or threads <= 1:
        yield
        return
    torch.set_num_threads(threads - 1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def evaluate_policy(system: System, policy: Policy, *, n_paths: int = 1_000_000, seed: int,
                    chunk_size: int = 32768, risk: RiskMeasure | None = None, scheme: str = "euler",
                    keep_costs: bool = True, progress: bool = False, start: int = 0,
                    confidence: float = 0.95, batches: int = 20) -> EvaluationResult:
    """Simulate paths ``start .. start + n_paths`` of noise stream ``seed`` and summarise them.

    Runs under ``torch.no_grad`` in chunks of ``chunk_size`` paths, so the working
    memory is O(chunk_size · n) whatever n_paths; only the costs (n_paths,) are kept.
    The noise of a path depends on (seed, path index) only, so the result does not
    depend on ``chunk_size``. ``risk`` defaults to the expectation; ``cvar_05`` is
    reported whatever it is. ``progress`` shows a tqdm bar that disappears when done.
    """
    n_paths, chunk_size, start = _count("n_paths", n_paths), _count("chunk_size", chunk_size), _count("start", start)
    if n_paths < 2 or chunk_size <= 0 or start < 0:
        raise ValueError(f"evaluate_policy: need n_paths >= 2, chunk_size > 0, start >= 0; "
                         f"got n_paths={n_paths}, chunk_size={chunk_size}, start={start}")
    risk = Expectation() if risk is None else risk
    noise = NoiseSource.for_system(system, seed)
    costs = torch.empty(n_paths, dtype=torch.float64)
    collisions = 0
    began = time.perf_counter()
    bar = tqdm(total=n_paths, unit="path", unit_scale=True, leave=False, disable=not progress, desc="evaluate")
    with torch.no_grad(), simulation_threads(system.device), bar:
        for lo, hi, dw in noise.chunks(n_paths, chunk_size, offset=start, prefetch=True,
                                       dtype=system.dtype, device=system.device):
            rollout = fast_rollout(system, policy, dw, scheme=scheme)  # = simulate, without autograd overhead
            costs[lo:hi] = rollout.costs.to("cpu", torch.float64)
            collisions += int(rollout.collided.sum())
            bar.update(hi - lo)
    wall = time.perf_counter() - began
    return EvaluationResult(
        n_paths=n_paths, seed=seed, inflation=system.obstacles.inflation,
        **summary_fields(costs, collisions, risk, confidence, batches),
        costs=costs.to(torch.float32) if keep_costs else None,
        wall_time_s=wall, start=start, scheme=scheme,
    )


def summary_fields(costs: Tensor, collisions: int, risk: RiskMeasure, confidence: float = 0.95,
                   batches: int = 20) -> dict:
    """The statistics of an :class:`EvaluationResult` from the path costs (N,) and the collision
    count: intervals for the collision rate, the mean, ρ and CVaR_0.05, and the quantiles. Shared
    by :func:`evaluate_policy` and by whoever gathers the costs of several shards."""
    return dict(collisions=collisions, collision_rate=collision_interval(collisions, costs.numel(), confidence),
                mean_cost=mean_interval(costs, confidence), risk_name=repr(risk),
                risk=risk_interval(costs, risk, confidence, batches),
                cvar_05=risk_interval(costs, CVaR(0.05), confidence, batches),
                quantiles=_quantiles(torch.sort(costs).values))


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
        n = _count("n", n)
        if n <= 0:
            raise ValueError(f"sample_trajectories: n={n} must be > 0")
        dw = source.increments(0, n, dtype=system.dtype, device=system.device)
    else:
        picked = [_count("indices[]", int(i)) for i in indices]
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


# ------------------------------------------------------------------------ tables
def _decimals(x: float, digits: int) -> int:
    """Decimals that show ``digits`` significant digits of x (0 for x = 0 or |x| large)."""
    if x == 0 or not math.isfinite(x):
        return 0
    return max(0, digits - 1 - math.floor(math.log10(abs(x))))


def _sig(x: float, digits: int = 3) -> str:
    """x with ``digits`` significant digits, never in scientific notation; 0 prints as "0"."""
    if x == 0:
        return "0"
    return f"{x:.{_decimals(x, digits)}f}"


def format_collision(iv: Interval) -> str:
    """e.g. "0.353 % [0.342, 0.365]"; zero hits: "0 % [0, 0.000369]"."""
    return f"{_sig(100 * iv.estimate)} % [{_sig(100 * iv.low)}, {_sig(100 * iv.high)}]"


def format_interval(iv: Interval) -> str:
    """Estimate and bounds with 3 significant digits, or more if the interval needs them."""
    d = max(_decimals(iv.estimate, 3), _decimals(iv.high - iv.low, 2))
    return f"{iv.estimate:.{d}f} [{iv.low:.{d}f}, {iv.high:.{d}f}]"


def markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub markdown table of string cells, one header row."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


TABLE_ROWS = ("paths", "seed", "obstacles", "collisions", "collision % [95% CI]", "mean cost [CI]",
              "risk measure", "ρ(J) [CI]", "CVaR_0.05 [CI]", "q50", "q90", "q95", "q99", "q99.9", "wall time (s)")


def _pct(inflation: float) -> str:
    return f"+{100 * inflation:g}%"


def markdown_table(results: dict[str, EvaluationResult]) -> str:
    """One column per label (e.g. checkpoint), one row per statistic of ``TABLE_ROWS``.
    The CI header shows the level of the first result."""
    if not results:
        raise ValueError("markdown_table: results is empty; expected at least one label")
    level = f"{100 * next(iter(results.values())).collision_rate.confidence:g}%"
    names = [r.replace("95%", level) for r in TABLE_ROWS]
    cells = {r: [] for r in names}
    for res in results.values():
        q = res.quantiles
        values = [f"{res.n_paths:,}", str(res.seed), _pct(res.inflation), f"{res.collisions:,}",
                  format_collision(res.collision_rate), format_interval(res.mean_cost), res.risk_name,
                  format_interval(res.risk), format_interval(res.cvar_05),
                  *(f"{q[k]:.4g}" for k in ("q50", "q90", "q95", "q99", "q999")), f"{res.wall_time_s:.1f}"]
        for name, value in zip(names, values):
            cells[name].append(value)
    return markdown(["", *results], [[name, *cells[name]] for name in names])


def inflation_table(sweeps: dict[str, list[EvaluationResult]]) -> str:
    """The paper's Table 2: rows "+0%" .. "+20%", one column per label, cells
    "collision % [low, high]"; "–" where a label lacks that inflation."""
    if not sweeps:
        raise ValueError("inflation_table: sweeps is empty; expected at least one label")
    by_label = {label: {round(r.inflation, 12): r for r in sweep} for label, sweep in sweeps.items()}
    inflations = sorted({p for table in by_label.values() for p in table})
    rows = [[_pct(p), *(format_collision(t[p].collision_rate) if p in t else "–" for t in by_label.values())]
            for p in inflations]
    return markdown(["obstacles", *sweeps], rows)
