"""The constraint-vs-α comparison's tables and answer (risk_control.study.constrained), from
synthetic records: the α sweep's cost at a collision rate is the log-linear interpolation between
the two policies that bracket it; a policy with no collision is compared with the sweep's own
collision-free policies; the section replaces itself in results.md and the study carries it.
"""
import math

import pytest

from risk_control.study import constrained
from risk_control.study.reproduce import CARRIED_SECTIONS
from risk_control.study.results_page import with_section


def _study_row(system, key, seed, collisions, mean):
    n = 1_000_000
    pct = 100 * collisions / n
    return {"system": system, "key": key, "seed": seed, "inflation": 0.0, "n_paths": n, "collisions": collisions,
            "collision_pct": pct, "collision_low_pct": 0.9 * pct, "collision_high_pct": 1.1 * pct,
            "mean_cost": mean, "mean_cost_low": mean - 1e-3, "mean_cost_high": mean + 1e-3,
            "cvar_05": 2 * mean, "cvar_05_low": 2 * mean - 1e-3, "cvar_05_high": 2 * mean + 1e-3}


def _record(system, probability, seed, collisions, mean, mu=0.2):
    n = 1_000_000
    interval = lambda x: {"estimate": x, "low": 0.9 * x, "high": 1.1 * x, "confidence": 0.95}  # noqa: E731
    return {"system": system, "probability": probability, "seed": seed, "overrides": [], "train_wall_s": 1.0,
            "iterations": 10, "converged": True,
            "training": {"risk": mean, "constraint_cvar": -0.01, "constraint_margin_rate": 0.0, "constraint_mu": mu,
                         "collision_rate": 0.0},
            "evaluation": {"collisions": collisions, "n_paths": n, "collision_rate": interval(collisions / n),
                           "mean_cost": interval(mean), "cvar_05": interval(2 * mean)},
            "requirement": {"probability": probability, "collisions": collisions, "n_paths": n,
                            "rate": collisions / n, "upper_bound": 1.2 * collisions / n,
                            "met": 1.2 * collisions / n <= probability, "confidence": 0.95}}


TABLE1 = [_study_row("unicycle", "gda_a1", 11, 12_000, 0.30), _study_row("unicycle", "gda_a0.2", 11, 3_000, 0.34),
          _study_row("unicycle", "gda_a0.05", 11, 600, 0.39), _study_row("unicycle", "open_loop", 11, 400_000, 6.8),
          *(_study_row("astrobee", key, 11, 0, mean) for key, mean in
            (("gda_a1", 5.0), ("gda_a0.2", 5.5), ("gda_a0.05", 5.9)))]


def test_the_sweeps_cost_at_a_rate_is_log_linear_between_its_bracketing_policies():
    """At 0.1 % (between α = 0.2's 0.3 % and α = 0.05's 0.06 %) the sweep's mean cost is 0.34 +
    w (0.39 − 0.34) with w the position of log 0.001 between log 0.003 and log 0.0006; outside
    the sweep's range (or at a rate of 0) there is none."""
    rows = [r for r in constrained.rows([_record("unicycle", 1e-3, 11, 1000, 0.35)], TABLE1, "unicycle")
            if r["label"] in constrained.ALPHAS.values()]
    w = (math.log(0.001) - math.log(0.0006)) / (math.log(0.003) - math.log(0.0006))
    assert constrained._sweep_cost_at(rows, 0.001) == pytest.approx(0.39 + w * (0.34 - 0.39), rel=1e-12)
    assert constrained._sweep_cost_at(rows, 0.0001) is None and constrained._sweep_cost_at(rows, 0.0) is None


def test_the_answer_names_the_cheaper_at_the_same_rate():
    """Each constrained policy gets one bullet: the cheaper at its collision rate (interpolated, or
    among the policies that never collide), or that its rate is outside the sweep's; and which
    policies it dominates (no more collisions, lower mean cost) or is dominated by."""
    records = [_record("unicycle", 1e-3, 11, 1000, 0.35), _record("unicycle", 1e-2, 11, 20_000, 0.29),
               _record("astrobee", 1e-2, 11, 0, 4.9)]
    lines = constrained.answer(records, TABLE1)
    assert len(lines) == 3
    assert "**the constraint** costs" in lines[0]            # 0.35 below the sweep's ≈ 0.366 at 0.1 %
    assert "outside the α sweep's collision rates" in lines[1]   # 2 % is above α = 1's 1.2 %
    assert "no collision either at α = 1, α = 0.2, α = 0.05" in lines[2] and "**the constraint** costs less" in lines[2]
    assert "dominate" not in lines[0]   # fewer collisions than α = 0.2 but dearer; cheaper than α = 0.05 but more
    assert "lower mean cost than α = 1, α = 0.2, α = 0.05: it dominates" in lines[2]
    table = constrained.table(records, TABLE1)
    assert "| α = 1, P(collision) ≤ 0.001 | 0.1 |" in table and "1 of 1 seeds" in table
    assert "open-loop" not in table and "| α = 0.05 |" in table


def test_the_section_replaces_itself_and_the_study_carries_it():
    records = [_record("unicycle", 1e-3, 11, 1000, 0.35)]
    section = constrained.results_section(records, TABLE1, "python scripts/compare_constraint.py")
    page = with_section("# Results\n\n## Other\n\ntext\n", constrained.CONSTRAINT_HEADING, section)
    again = with_section(page, constrained.CONSTRAINT_HEADING, section)
    assert again == page and page.count(constrained.CONSTRAINT_HEADING) == 1 and "## Other" in page
    assert constrained.CONSTRAINT_HEADING in CARRIED_SECTIONS
