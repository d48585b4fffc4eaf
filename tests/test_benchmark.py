"""scripts/benchmark.py's evaluation section: every row does the work it names, and the
table prints whichever sections were measured.

Timings are never asserted (a slow machine must not fail a test): the rows are checked for
the work they do, the table for what it reports.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import benchmark  # noqa: E402

from risk_control.evaluation import evaluate_policy  # noqa: E402


@pytest.fixture(scope="module")
def problem():
    return benchmark.make_problem(20)


def test_the_project_row_is_evaluate_policys_simulation(problem):
    """The project's evaluation row counts the collisions that evaluate_policy counts on the
    same paths (its chunk pipeline, without the statistics), and the plain loop agrees with it."""
    system, policy = problem
    policy = benchmark.Policy(policy.feedforward, policy.reference, system.horizon, gain=policy.gain * 0)
    n = 3000
    expected = evaluate_policy(system, policy, n_paths=n, seed=benchmark.EVAL_SEED, chunk_size=1000).collisions
    assert expected > 0  # open loop: the noise alone makes some paths collide
    assert benchmark.eval_pass("adjoint", system, policy, n, 1000) == expected / n
    assert benchmark.eval_pass("plain", system, policy, n, 1000) == expected / n
    for noise_only in ("noise", "noise_workers"):
        assert benchmark.eval_pass(noise_only, system, policy, 2500, 1000) == 0.0


def test_the_table_prints_the_sections_that_were_measured():
    """An evaluation-only run (--sections evaluation) prints its rows and each share of the
    noise rates; the missing sections are left out, not a KeyError."""
    row = lambda rate: {"seconds": 1.0, "rate": rate, "rate_min": rate, "rate_max": rate,  # noqa: E731
                        "cpu_seconds": 1.0}
    results = {"machine": {"cpu": "cpu", "cores": 2}, "threads": 2, "omp_wait_policy": "unset", "torch": "2",
               "date": "today", "load_average_start": (0.5, 0.5, 0.5), "training": {},
               "evaluation": {"paths": 10, "chunk": 5, "workers": 2,
                              "methods": {"adjoint": row(30e6), "plain": row(5e6), "noise": row(50e6),
                                          "noise_workers": row(100e6)}}}
    table = benchmark.table(results)
    assert "evaluation, N = 10 in chunks of 5, 2 worker(s)" in table and "training memory" not in table
    assert "(0.60 of the noise rate, 0.30 of the workers' noise rate)" in table
    assert "6.0×" in table  # vs the plain loop


def test_the_sections_are_checked_by_the_parser(capsys):
    """--sections takes training, evaluation, memory and reference only: another name exits with usage
    code 2 and one line naming it and the choices."""
    with pytest.raises(SystemExit) as stop:
        benchmark.main(["--sections", "speed"])
    assert stop.value.code == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--sections: invalid choice: 'speed'" in message  # the choices' quoting varies with Python
    assert all(name in message for name in ("training", "evaluation", "memory"))
