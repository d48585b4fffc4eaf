"""risk_control.study.feedback_comparison's publishing, and the results.md sections it shares with the study.

The comparison's verdict is computed from its records (which feedback has the lowest
out-of-sample CVaR_0.05, at how many seeds it beats the linear gain, and each gain, penalty and
training time as a multiple of the linear one's); these tests check it on records whose answer
is known by construction. Its section of docs/results.md is replaced in place, and the study's
publishing (risk_control.study.reproduce) keeps it; the section helpers are checked here, the
study's use of them in tests/test_reproduce.py.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from risk_control.evaluation import EvaluationResult, Interval
from risk_control.study import feedback_comparison
from risk_control.study.feedback_comparison import FEEDBACK_HEADING
from risk_control.study.reproduce import CARRIED_SECTIONS
from risk_control.study.results_page import carry_sections, markdown_section, with_section

ROOT = Path(__file__).resolve().parents[1]


def _record(system: str, feedback: str, seed: int, cvar: float, collision: float, gain: float = 1.0,
            penalty: float = 1.0, wall: float = 10.0) -> dict:
    point = lambda x: Interval(x, x * 0.9, x * 1.1)  # noqa: E731
    evaluation = EvaluationResult(n_paths=1000, seed=1000003, inflation=0.0, collisions=round(collision * 1000),
                                  collision_rate=point(collision), mean_cost=point(cvar / 2), risk_name="CVaR",
                                  risk=point(cvar), cvar_05=point(cvar), quantiles={}, costs=None, wall_time_s=1.0)
    return {"system": system, "feedback": feedback, "seed": seed, "overrides": [], "train_wall_s": wall,
            "iterations": 100, "evaluation": evaluation.to_dict(), "gain_norm_mean": gain,
            "gain_norm_max": 2 * gain, "gain_penalty": penalty,
            "penalty_scale": {"linear": 1.0, "time_varying": 0.1, "mlp": 0.01}[feedback]}


# The unicycle: time_varying has the lowest mean CVaR and beats linear at seeds 1 and 2, not at 3;
# the MLP has the fewest collisions with 3× the linear gain for half its penalty.
RECORDS = [
    _record("unicycle", "linear", 1, 1.00, 0.0020), _record("unicycle", "linear", 2, 1.00, 0.0020),
    _record("unicycle", "linear", 3, 1.00, 0.0020),
    _record("unicycle", "time_varying", 1, 0.80, 0.0015), _record("unicycle", "time_varying", 2, 0.80, 0.0015),
    _record("unicycle", "time_varying", 3, 1.10, 0.0015),
    *(_record("unicycle", "mlp", s, 0.95, 0.001, gain=3.0, penalty=0.5, wall=40.0) for s in (1, 2, 3)),
]


def test_verdict_names_the_winner_its_seeds_and_the_ratios():
    lines = feedback_comparison.verdict(RECORDS)
    head = lines[0]
    assert head.startswith("- **unicycle** (3 seeds): the lowest out-of-sample CVaR₀.₀₅ is **time_varying**'s, 0.9 ")
    assert "(linear 1, lower at 2 of 3 seeds; mlp 0.95, lower at 2 of 3 seeds)" in head
    assert "the fewest collisions, **mlp**'s: 0.1 % (3 of 3,000 paths; linear 0.2 %)" in head
    mlp = next(line for line in lines if line.startswith("  - mlp:"))
    assert "averages 3× the linear gain's (peak 3×), for 0.5× its penalty in J; it trains in 4×" in mlp
    assert not any("astrobee" in line for line in lines)  # no records, no verdict
    assert "time_varying, c_λ·0.1·|λ|² on Λ_j summed over the segments (1/M," in lines[-1]
    assert "mlp, c_λ·0.01·|λ|² on the network's weights (which does not price the gain the network makes)" in lines[-1]


def test_the_table_marks_a_run_that_did_not_converge():
    """A run that ended at its budget (or stalled) shows "(not converged)" beside its iteration
    count; a converged run, or a record from before the flag, shows the bare count."""
    records = [dict(RECORDS[0], converged=True), dict(RECORDS[1], converged=False), RECORDS[2]]
    text = feedback_comparison.table(records)
    assert "| 100 / 100 (not converged) / 100 |" in text


def test_verdict_compares_on_the_seeds_every_feedback_ran():
    """A feedback with fewer seeds (a run still going) is compared on the seeds all share: the
    means and the per-seed wins read those seeds only, and the line names them."""
    records = RECORDS[:6] + [_record("unicycle", "mlp", 2, 0.5, 0.001)]   # the MLP at seed 2 only
    head = feedback_comparison.verdict(records)[0]
    assert head.startswith("- **unicycle** (1 seed, 2: those every feedback ran): the lowest out-of-sample "
                           "CVaR₀.₀₅ is **mlp**'s, 0.5 ")
    assert "(linear 1, lower at 1 of 1 seed; time_varying 0.8, lower at 1 of 1 seed)" in head


def test_verdict_names_a_tie_in_collisions_as_a_tie():
    """Two feedbacks with the same (here no) collisions are named together, not the first alone."""
    records = [_record("astrobee", "linear", s, 5.7, 0.0) for s in (1, 2)] + \
              [_record("astrobee", "time_varying", s, 2.8, 0.0) for s in (1, 2)]
    head = feedback_comparison.verdict(records)[0]
    assert "the fewest collisions: **linear**, **time_varying** alike, 0 % (0 of 2,000 paths each)." in head


def test_verdict_without_a_linear_row_names_the_winner_only():
    lines = feedback_comparison.verdict([r for r in RECORDS if r["feedback"] != "linear"])
    assert "(mlp 0.95, lower at 2 of 3 seeds)" in lines[0]
    assert lines[0].endswith("the fewest collisions, **mlp**'s: 0.1 % (3 of 3,000 paths).")
    assert "linear" not in lines[0]
    assert not any(line.startswith("  - ") for line in lines)


def test_the_linear_rows_are_checked_against_the_studys_table():
    """Equal collision counts and CVaR at both (system, seed) pairs the study has; one changed
    count makes it 1 of 2; no shared pair, no line."""
    module = feedback_comparison
    linear = [r for r in RECORDS if r["feedback"] == "linear"]
    table1 = [{"system": "unicycle", "seed": seed, "key": "gda_a0.05", "collisions": 2,
               "cvar_05": 1.0} for seed in (1, 2)] + [{"system": "unicycle", "seed": 1, "key": "gda_a1",
                                                      "collisions": 99, "cvar_05": 3.0}]
    assert module.study_agreement(linear, table1).endswith("at 2 of 2 (system, seed) pairs.")
    table1[1]["collisions"] = 3
    assert module.study_agreement(linear, table1).endswith("at 1 of 2 (system, seed) pairs.")
    assert module.study_agreement(linear, []) is None


def test_section_helpers_replace_append_and_refuse():
    study = "# Results\n\n## Checks\n\nok\n\n## Figures\n\n![f](f.png)\n"
    section = f"{FEEDBACK_HEADING}\n\nfirst\n\n### unicycle\n\n| a |"
    once = with_section(study, FEEDBACK_HEADING, section)
    assert once == study + "\n" + section + "\n"
    assert with_section(once, FEEDBACK_HEADING, section) == once  # idempotent
    # in the middle: replaced where it stands; the sections around it stay byte for byte
    middle = "# R\n\n## A\n\na\n\n" + section + "\n\n## B\n\nb\n"
    replaced = with_section(middle, FEEDBACK_HEADING, f"{FEEDBACK_HEADING}\n\nsecond")
    assert replaced == "# R\n\n## A\n\na\n\n" + f"{FEEDBACK_HEADING}\n\nsecond" + "\n\n## B\n\nb\n"
    assert markdown_section(replaced, "## B") == "## B\n\nb" and markdown_section(replaced, "## C") is None
    with pytest.raises(ValueError, match="expected the heading"):
        with_section(study, FEEDBACK_HEADING, "## Something else\n\nx")


def test_carry_sections_keeps_the_comparison_and_drops_the_old_study():
    assert FEEDBACK_HEADING in CARRIED_SECTIONS  # the study's publishing carries the comparison's section
    old = f"# old\n\n## Checks\n\nstale\n\n{FEEDBACK_HEADING}\n\nkept\n"
    new = "# new\n\n## Checks\n\nfresh\n"
    assert carry_sections(old, new, CARRIED_SECTIONS) == new + f"\n{FEEDBACK_HEADING}\n\nkept\n"
    assert carry_sections("", new, CARRIED_SECTIONS) == new  # nothing published before
    own = new + f"\n{FEEDBACK_HEADING}\n\nits own\n"
    assert carry_sections(old, own, CARRIED_SECTIONS) == own  # a section the new file has is not overwritten


def test_publish_writes_the_results_section_in_place(tmp_path, monkeypatch):
    """--publish replaces docs/results.md's feedback section (the rest stays byte for byte) and
    writes feedback_comparison.md, from the finished records (no training here: _run is the
    records' lookup); a second publish gives the same file."""
    module = feedback_comparison
    lookup = {(r["system"], r["feedback"], r["seed"]): r for r in RECORDS}
    monkeypatch.setattr(module, "_run", lambda system, feedback, seed, root, n_paths: lookup[(system, feedback, seed)])
    docs, out = tmp_path / "docs", tmp_path / "out"
    (docs / "tables").mkdir(parents=True)
    (docs / "tables" / "table1.json").write_text(json.dumps(
        [{"system": "unicycle", "seed": s, "key": "gda_a0.05", "collisions": 2, "cvar_05": 1.0} for s in (1, 2, 3)]))
    study = "# Results\n\n## Checks\n\nok\n"
    (docs / "results.md").write_text(study + f"\n{FEEDBACK_HEADING}\n\nan old comparison\n")
    args = ["--systems", "unicycle", "--seeds", "1", "2", "3", "--out", str(out), "--publish", str(docs)]
    assert module.main(args, invoked_as="python scripts/compare_feedback.py") == 0
    results = (docs / "results.md").read_text()
    assert results.startswith(study + "\n" + FEEDBACK_HEADING) and "an old comparison" not in results
    section = markdown_section(results, FEEDBACK_HEADING)
    assert f"`python scripts/compare_feedback.py {' '.join(args)}`" in section
    assert "**time_varying**'s, 0.9" in section and "| time_varying | 0.15 ± 0 |" in section
    assert "equal tables/table1.json's at 3 of 3 (system, seed) pairs" in section
    assert "(astrobee mlp: `policy.scale=[0.2,0.2,0.002]`)" in section
    assert "**time_varying**'s, 0.9" in (docs / "feedback_comparison.md").read_text()
    assert json.loads((out / "results.json").read_text()) == [lookup[(s, f, k)] for k in (1, 2, 3)
                                                              for s in ("unicycle",)
                                                              for f in ("linear", "time_varying", "mlp")]
    assert module.main(args, invoked_as="python scripts/compare_feedback.py") == 0
    assert (docs / "results.md").read_text() == results


def test_finished_only_trains_nothing_and_names_what_is_missing(tmp_path, monkeypatch):
    """--finished-only reads the runs whose result.json exists, trains none of the others, and the
    tables and the published section name the unfinished ones."""
    module = feedback_comparison
    out, docs = tmp_path / "out", tmp_path / "docs"
    docs.mkdir()
    for r in RECORDS:
        if not (r["feedback"] == "mlp" and r["seed"] > 1):   # the MLP finished at seed 1 only
            folder = out / r["system"] / r["feedback"] / f"seed{r['seed']}"
            folder.mkdir(parents=True)
            (folder / "result.json").write_text(json.dumps(r))

    def no_training(overrides, n_paths):
        raise AssertionError(f"trained {overrides}")

    monkeypatch.setattr(module, "train_and_evaluate", no_training)
    args = ["--systems", "unicycle", "--seeds", "1", "2", "3", "--out", str(out), "--finished-only",
            "--publish", str(docs)]
    assert module.main(args) == 0
    note = "Not finished when these tables were written (their cells read —): unicycle mlp at seeds 2, 3."
    assert note in (out / "table.md").read_text()
    assert note in markdown_section((docs / "results.md").read_text(), FEEDBACK_HEADING)
    assert len(json.loads((out / "results.json").read_text())) == 7


def test_the_script_is_the_modules_main():
    """scripts/compare_feedback.py and ``python -m risk_control.study.feedback_comparison`` run the
    same command line (here refusing too few paths before any training)."""
    for command in ([str(ROOT / "scripts" / "compare_feedback.py")], ["-m", "risk_control.study.feedback_comparison"]):
        proc = subprocess.run([sys.executable, *command, "--paths", "10"], cwd=ROOT, capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 2 and "--paths=10; expected at least 20" in proc.stderr, proc.stderr
