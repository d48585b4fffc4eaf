"""The convergence benchmark's arithmetic (risk_control.study.convergence): a run's count is the
gradient evaluations until its training ρ first comes within the tolerance of the best known ρ
of its (system, seed), the lowest of the runs made or a lower one given from longer runs."""
import pytest

from risk_control.study.convergence import parse_best_known, table, to_within


def _run(seed, risk, evaluations=None, system="astrobee"):
    evaluations = evaluations or list(range(1, len(risk) + 1))
    return {"system": system, "recipe": "new", "seed": seed, "risk": risk, "evaluations": evaluations,
            "final": min(risk), "diverged": None, "recoveries": 0, "oos_cvar_05": 1.0,
            "oos_collision_rate": 0.0, "converged": True, "wall_s": 1.0}


def test_the_count_is_the_evaluations_until_the_first_iterate_within_the_tolerance():
    """ρ 10, 5, 2.05, 2.0 at evaluations 1, 3, 4, 5 (a rejected step between the first two):
    within 5 % of 2.0 first at the third iterate, counted 4; within 1 % at the last, 5."""
    run = _run(0, [10.0, 5.0, 2.05, 2.0], [1, 3, 4, 5])
    assert to_within(run, 2.0, 0.05) == (4, True)
    assert to_within(run, 2.0, 0.01) == (5, True)
    assert to_within(run, 1.0, 0.01) == (5, False)   # never within: the whole run, marked


def test_a_best_known_from_longer_runs_replaces_the_runs_own_best():
    """Without it the best known of seed 0 is the run's own 2.0 (count 5); given 1.99 from a longer run,
    2.0 is within 3 % of it (count 5) but 2.05 is not; given 1.5, no iterate is within 1 %: not reached."""
    runs = [_run(0, [10.0, 5.0, 2.05, 2.0], [1, 3, 4, 5])]
    _, rows = table(runs, 0.01)
    assert rows[0]["evaluations_to_1pct"] == 5 and rows[0]["best_known"] == 2.0
    _, rows = table(runs, 0.03, {("astrobee", 0): 1.99})
    assert rows[0]["evaluations_to_1pct"] == 5 and rows[0]["best_known"] == 1.99
    markdown, rows = table(runs, 0.01, {("astrobee", 0): 1.5})
    assert not rows[0]["reached"] and "(not reached)" in markdown
    _, rows = table(runs, 0.01, {("astrobee", 0): 3.0})   # a higher "known" never replaces a lower ρ run
    assert rows[0]["best_known"] == 2.0


def test_best_known_items_are_parsed_and_bad_ones_named():
    assert parse_best_known(["astrobee:0=5.648", "unicycle:7=0.51"]) == {("astrobee", 0): 5.648,
                                                                          ("unicycle", 7): 0.51}
    for bad in ("astrobee=5.6", "astrobee:x=5.6", "astrobee:0=abc", "pendulum:0=1.0", "astrobee:0=inf"):
        with pytest.raises(ValueError, match="--best-known"):
            parse_best_known([bad])
