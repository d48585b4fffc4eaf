"""Markdown tables of evaluation results, with numbers printed to the digits their intervals support.

May import the evaluation's results and statistics.
"""
from __future__ import annotations

import math
from typing import Sequence

from .paths import EvaluationResult
from .statistics import Certificate, Interval

__all__ = ["format_collision", "format_interval", "markdown", "TABLE_ROWS", "markdown_table", "inflation_table",
           "requirement_table"]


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


TABLE_ROWS = ("paths", "seed", "obstacles", "collisions", "collision % [95% CI]",
              "closest to a disc, r: min / q0.1% / q5%", "mean cost [CI]",
              "risk measure", "ρ(J) [CI]", "CVaR_0.05 [CI]", "q50", "q90", "q95", "q99", "q99.9", "wall time (s)")


def format_closest(closest: dict[str, float] | None) -> str:
    """The paths' closest approach to a disc (radii; < 1 entered it): "0.912 / 1.08 / 1.21", or "–"."""
    if closest is None:
        return "–"
    return " / ".join(f"{closest[key]:.3g}" for key in ("min", "q0.1%", "q5%"))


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
                  format_collision(res.collision_rate), format_closest(res.closest), format_interval(res.mean_cost),
                  res.risk_name,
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


def requirement_table(certificates: dict[str, Certificate]) -> str:
    """A section of results.md: per label, the collisions, the rate, its exact one-sided upper bound
    and whether "P(collision) <= ε" is met at that confidence."""
    if not certificates:
        raise ValueError("requirement_table: certificates is empty; expected at least one label")
    first = next(iter(certificates.values()))
    level = f"{100 * first.confidence:g} %"
    rows = [[label, f"{c.collisions:,} of {c.n_paths:,}", f"{_sig(100 * c.collisions / c.n_paths)} %",
             f"{_sig(100 * c.upper_bound)} %", f"{c.probability:g}", "met" if c.met else "not met"]
            for label, c in certificates.items()]
    header = ["", "collisions", "rate", f"upper bound ({level}, one-sided)", "requirement ε",
              f"P(collision) <= ε at {level}"]
    return (f"## Requirement: P(collision) <= {first.probability:g}\n\nMet when the exact one-sided "
            f"Clopper–Pearson upper bound on the collision probability is at most ε: the true probability "
            f"lies below that bound with probability at least {level}.\n\n" + markdown(header, rows))
