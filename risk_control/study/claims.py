"""The study's claims as checks (docs/method.md §5): each a pass/fail line computed from the
measured numbers of a :class:`~.outcome.SystemOutcome`, at one seed (:func:`checks`) or at
every seed (:func:`seed_checks`). Pure functions: nothing here writes files.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..evaluation import EvaluationResult, format_collision, format_interval
from .outcome import SystemOutcome, alpha_label


@dataclass
class Check:
    system: str
    name: str
    passed: bool
    detail: str

    def line(self) -> str:
        return f"[{'PASS' if self.passed else 'FAIL'}] {self.system}: {self.name} — {self.detail}"


def _pct(result: EvaluationResult) -> str:
    return f"{format_collision(result.collision_rate)} on {result.n_paths:,} paths"


def checks(outcome: SystemOutcome) -> list[Check]:
    """The study's checks (docs/method.md §5): conditions 1–5 and the two further ones, from the measured numbers."""
    ev, alphas = outcome.evaluations, outcome.alphas
    by_alpha = [ev[f"gda_a{a:g}"] for a in alphas]
    names = " → ".join(alpha_label(a) for a in alphas)
    rates = [r.collision_rate for r in by_alpha]
    first, last = by_alpha[0], by_alpha[-1]
    out = [Check(outcome.name, "the reference trajectory is collision-free", bool(outcome.reference["collision_free"]),
                 f"min clearance {outcome.reference['min_clearance']:.3f} r, "
                 f"min wall gap {outcome.reference['min_wall_gap']:.3f} m"),
           Check(outcome.name, "the open-loop reference control collides on ≥ 20 % of paths",
                 ev["open_loop"].collision_rate.estimate >= 0.20, _pct(ev["open_loop"])),
           Check(outcome.name, f"{alpha_label(alphas[0])} collides on 0.1–5 %",
                 0.001 <= first.collision_rate.estimate <= 0.05, _pct(first)),
           Check(outcome.name, f"collision % decreases {names} with non-overlapping 95 % intervals",
                 all(a.low > b.high for a, b in zip(rates, rates[1:])),
                 "; ".join(f"{alpha_label(a)} {format_collision(r)}" for a, r in zip(alphas, rates))),
           Check(outcome.name, f"mean cost rises {names}",
                 all(a.mean_cost.estimate < b.mean_cost.estimate for a, b in zip(by_alpha, by_alpha[1:])),
                 "; ".join(f"{alpha_label(a)} {format_interval(r.mean_cost)}" for a, r in zip(alphas, by_alpha)))]
    low, high = last.collision_rate.estimate, first.collision_rate.estimate
    ratio = high / low if low > 0 else float("inf")
    out.append(Check(outcome.name, f"{alpha_label(alphas[-1])} collides ≥ 10× less than {alpha_label(alphas[0])}",
                     high > 0 and ratio >= 10, f"ratio {ratio:.3g}× ({100 * high:.3g} % vs {100 * low:.3g} %)"))
    others = by_alpha[:-1]
    lowest = all(last.cvar_05.estimate < r.cvar_05.estimate for r in others)
    separated = all(last.cvar_05.high < r.cvar_05.low for r in others)
    out.append(Check(outcome.name, f"{alpha_label(alphas[-1])} has the lowest out-of-sample CVaR_0.05 of the "
                             f"{len(alphas)}", lowest,
                     "; ".join(f"{alpha_label(a)} {format_interval(r.cvar_05)}" for a, r in zip(alphas, by_alpha))
                     + ("" if not lowest else " (95 % intervals separate)" if separated
                        else " (95 % intervals overlap)")))
    return out


def seed_checks(per_seed: list[SystemOutcome]) -> list[Check]:
    """Each check of :func:`checks` over every training seed: it passes when it passes at every
    seed, and its detail says how many do, with the failing seeds' numbers (else the first seed's)."""
    by_seed = [(o.seed, checks(o)) for o in per_seed]
    out = []
    for i, first in enumerate(by_seed[0][1]):
        results = [(seed, found[i]) for seed, found in by_seed]
        failing = [(seed, c) for seed, c in results if not c.passed]
        shown = failing or results[:1]
        detail = (f"{len(results) - len(failing)} of {len(results)} seeds pass; "
                  + "; ".join(f"seed {seed}: {c.detail}" for seed, c in shown))
        out.append(Check(first.system, first.name, not failing, detail))
    return out
