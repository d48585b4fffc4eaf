"""Statistics of an out-of-sample evaluation (docs/method.md §6): confidence intervals and quantiles.

The collision rate's binomial interval (Wilson; Clopper–Pearson at 0 or N hits) and its exact
one-sided upper bound (a safety requirement's certificate), the mean's normal interval, ρ(J)'s
interval by sectioning, and the cost quantiles, all from scipy's distributions. Pure functions
of the path costs and counts: nothing is simulated here. May import the risk measures and the
foundations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..checks import is_int, is_real, non_finite
from ..risk import CVaR, RiskMeasure

__all__ = ["QUANTILES", "Interval", "Certificate", "as_count", "student_t_quantile", "collision_interval",
           "collision_upper_bound", "certify", "mean_interval", "risk_interval", "quantiles", "summary_fields",
           "CLOSEST_QUANTILES", "closest_quantiles"]

QUANTILES = {"q50": 0.50, "q90": 0.90, "q95": 0.95, "q99": 0.99, "q999": 0.999}


def _stats():
    """scipy.stats, imported at first use: the import takes about a second, and a training run,
    which imports this layer for its tail figures, never computes an interval."""
    from scipy import stats
    return stats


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
def as_count(name: str, value: object) -> int:
    """``value`` as an int (a bool is not one), else a one-line error naming ``name``."""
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
    bad = non_finite(values)
    if bad:
        raise ValueError(f"{what} has {bad} non-finite entries")
    return values


# --------------------------------------------------------------------- statistics
def _normal_quantile(p: float) -> float:
    return float(_stats().norm.ppf(p))


def student_t_quantile(p: float, df: int) -> float:
    """The p-quantile of Student's t with integer ``df`` >= 1 (scipy's ``t.ppf``)."""
    df = as_count("df", df)
    if df < 1 or not 0 < p < 1:
        raise ValueError(f"student_t_quantile: need 0 < p < 1 and df >= 1, got p={p}, df={df}")
    return float(_stats().t.ppf(p, df))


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
    hits, n = as_count("hits", hits), as_count("n", n)
    confidence = _confidence(confidence)
    if n <= 0 or not 0 <= hits <= n:
        raise ValueError(f"collision_interval: need n > 0 and 0 <= hits <= n, got hits={hits}, n={n}")
    method = "exact" if hits in (0, n) else "wilson"
    ci = _stats().binomtest(hits, n).proportion_ci(confidence_level=confidence, method=method)
    return Interval(hits / n, max(float(ci.low), 0.0), min(float(ci.high), 1.0), confidence)


def collision_upper_bound(hits: int, n: int, confidence: float = 0.95) -> float:
    """The exact one-sided Clopper–Pearson upper confidence bound on the collision probability p
    from ``hits`` collisions on ``n`` independent paths: the p at which P(Bin(n, p) <= hits) =
    1 − confidence, i.e. the ``confidence`` quantile of Beta(hits + 1, n − hits) (1 when hits = n).
    The true p lies below it with probability at least ``confidence``, whatever p is; at 0 hits it
    is 1 − (1 − confidence)^{1/n}, about 3/n at 95 % (the rule of three)."""
    hits, n = as_count("hits", hits), as_count("n", n)
    confidence = _confidence(confidence)
    if n <= 0 or not 0 <= hits <= n:
        raise ValueError(f"collision_upper_bound: need n > 0 and 0 <= hits <= n, got hits={hits}, n={n}")
    if hits == n:
        return 1.0
    return float(_stats().beta.ppf(confidence, hits + 1, n - hits))


@dataclass
class Certificate:
    """Whether fresh paths certify "P(collision) <= probability" at ``confidence``: ``met`` when
    the exact one-sided upper bound on the collision probability is at most ``probability``."""

    probability: float
    collisions: int
    n_paths: int
    upper_bound: float
    confidence: float
    met: bool

    def to_dict(self) -> dict:
        return {"probability": self.probability, "collisions": self.collisions, "n_paths": self.n_paths,
                "rate": self.collisions / self.n_paths, "upper_bound": self.upper_bound,
                "confidence": self.confidence, "met": self.met}

    def line(self) -> str:
        """One line: the requirement, the verdict, the rate and its bound (percentages)."""
        verdict = "met" if self.met else "not met"
        return (f"requirement P(collision) <= {self.probability:g}: {verdict} at {100 * self.confidence:g} % "
                f"({self.collisions:,} of {self.n_paths:,} paths, rate {100 * self.collisions / self.n_paths:.4g} %, "
                f"one-sided upper bound {100 * self.upper_bound:.4g} %)")


def certify(hits: int, n: int, probability: float, confidence: float = 0.95) -> Certificate:
    """The :class:`Certificate` of a collision requirement ``probability`` in (0, 1) from ``hits`` of ``n`` paths."""
    if not (is_real(probability) and 0 < probability < 1):
        raise ValueError(f"certify: probability={probability!r}; expected a number in (0, 1)")
    bound = collision_upper_bound(hits, n, confidence)
    return Certificate(float(probability), int(hits), int(n), bound, _confidence(confidence),
                       bound <= float(probability))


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
    risk measure of :mod:`risk_control.risk` alike; the per-measure delta method would need
    one influence function each (for CVaR, Var((Z − VaR)+)/(α² N), Hong et al. 2014).
    Its assumptions: paths are i.i.d., so sections are independent; each section
    estimate is nearly normal with variance ∝ 1/m, which needs many tail samples
    per section (α·m ≫ 1 for CVaR_α; at N = 10⁶, B = 20, α = 0.05 there are 2500).
    The bias of the small-section estimates only widens S (centring on ρ̂, not on
    the mean of θ_b, keeps the point estimate unbiased to O(1/N)). It does not hold
    for the worst case, whose estimator is not asymptotically normal.
    A remainder of N − B·m paths counts in ρ̂ but not in S.
    """
    batches = as_count("batches", batches)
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


def quantiles(sorted_costs: Tensor, levels: dict[str, float] = QUANTILES) -> dict[str, float]:
    """Linear-interpolation quantiles (numpy's default) of a sorted vector at ``levels`` (name ->
    probability); no size limit."""
    n, out = sorted_costs.numel(), {}
    for key, q in levels.items():
        pos = q * (n - 1)
        i = min(int(math.floor(pos)), n - 1)
        j = min(i + 1, n - 1)
        out[key] = float(sorted_costs[i] + (pos - i) * (sorted_costs[j] - sorted_costs[i]))
    return out


# The lower tail of the paths' closest approach to a disc (in radii): its minimum over all paths,
# then the 0.01 %, 0.1 %, 1 %, 5 % and 50 % quantiles: the runs that come closest to an obstacle.
CLOSEST_QUANTILES = {"min": 0.0, "q0.01%": 1e-4, "q0.1%": 1e-3, "q1%": 0.01, "q5%": 0.05, "q50%": 0.5}


def closest_quantiles(closest: Tensor) -> dict[str, float]:
    """The quantiles of :data:`CLOSEST_QUANTILES` of the paths' closest approaches (N,) (numpy's
    linear interpolation): a path whose value is below 1 entered a disc."""
    return quantiles(torch.sort(_samples(closest, "closest_quantiles: closest", 1)).values, CLOSEST_QUANTILES)


def summary_fields(costs: Tensor, collisions: int, risk: RiskMeasure, confidence: float = 0.95,
                   batches: int = 20) -> dict:
    """The statistics of an :class:`EvaluationResult` from the path costs (N,) and the collision
    count: intervals for the collision rate, the mean, ρ and CVaR_0.05, and the quantiles. Shared
    by :func:`evaluate_policy` and by whoever gathers the costs of several shards."""
    return dict(collisions=collisions, collision_rate=collision_interval(collisions, costs.numel(), confidence),
                mean_cost=mean_interval(costs, confidence), risk_name=repr(risk),
                risk=risk_interval(costs, risk, confidence, batches),
                cvar_05=risk_interval(costs, CVaR(0.05), confidence, batches),
                quantiles=quantiles(torch.sort(costs).values))
