"""Linear vs time-varying vs MLP feedback at α = 0.05, on both systems, over training seeds.

Each policy is the study's α = 0.05 run (``risk-control train experiment=<system>_cvar``) with
``policy=<feedback>`` and the per-system feedback settings below, trained by the same trainer
as the CLI; each is then evaluated on the study's fresh paths (evaluation seed 1000003,
10^6 paths by default): collisions with 95 % intervals, mean cost, out-of-sample CVaR_0.05 and
the training wall time. Every finished (system, feedback, seed) writes its own result.json
atomically, and a rerun skips it, so a stopped comparison goes on where it stopped.

    python -m risk_control.study.feedback_comparison                          # seeds 11..15, 10^6 paths
    python -m risk_control.study.feedback_comparison --seeds 0 --paths 100000 # a tuning seed, quickly

(``python scripts/compare_feedback.py`` in a checkout runs the same :func:`main`.)

Writes ``<out>/<system>/<feedback>/seed<k>/`` (the run and its result.json), then
``<out>/results.json`` and ``<out>/table.md`` (mean ± sd over the seeds, and every seed's
intervals); ``--publish docs`` also writes ``docs/feedback_comparison.md`` (which feedback wins
and why, the table with the machine, the versions and the command, the gain figures) and the
feedback section of ``docs/results.md`` (:data:`FEEDBACK_HEADING`, replaced in place;
``risk-control reproduce publish=true`` keeps it). Nothing runs at import.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from .. import __version__
from ..config.builders import checkpoint_parts
from ..config.compose import compose_train
from ..evaluation import EvaluationResult, evaluate_policy
from ..feedback import penalty_scale
from ..io.atomic import atomic_write, atomic_write_text
from ..io.checkpoint import load_checkpoint
from ..risk import CVaR
from ..training.loop import train
from .results_page import command_line, with_section
from .tables import spread

# The results.md section this comparison writes (--publish): publishing the study rewrites its
# own sections and carries this one over (risk_control.study.reproduce.CARRIED_SECTIONS).
FEEDBACK_HEADING = "## Feedback: linear vs time-varying vs MLP at α = 0.05"

SYSTEMS = ("unicycle", "astrobee")
FEEDBACKS = ("linear", "time_varying", "mlp")
# What each feedback adds to the system's experiment preset (tuned on training seed 0, which
# the report does not use). Astrobee's controls are forces of ~0.06 N and a torque of ~1e-4 N·m:
# the MLP's bound is a few times each.
SETTINGS = {
    ("astrobee", "mlp"): ["policy.scale=[0.2,0.2,0.002]"],
}
# What each system's runs add for every feedback: nothing, so every run has the trainer's budget
# and stopping rule (conf/algorithm/gda.yaml) and reports whether it converged.
BUDGET: dict[str, list[str]] = {"unicycle": [], "astrobee": []}
EVALUATION_SEED = 1000003  # the study's (conf/reproduce.yaml)


def _feedback_figures(checkpoint: Path) -> dict:
    """What the feedback does, for the table's "why": the gain ∂u/∂x along x_ref (its Frobenius
    norm, mean and max over t) and the penalty c_λ·penalty_scale·|λ|² it pays in every path's J."""
    parts = checkpoint_parts(load_checkpoint(checkpoint))
    norms = parts.policy.gain_profile().double().square().sum((1, 2)).sqrt()
    with torch.no_grad():
        penalty = float(parts.policy.feedback_penalty()) * parts.system.gain_weight
    return {"gain_norm_mean": float(norms.mean()), "gain_norm_max": float(norms.max()), "gain_penalty": penalty,
            "penalty_scale": penalty_scale(parts.policy.feedback)}


def train_and_evaluate(overrides: list[str], n_paths: int):
    """``risk-control train <overrides>``, then its policy on ``n_paths`` of the study's fresh paths:
    the TrainResult, the training's wall seconds and the EvaluationResult (CVaR_0.05 as its ρ)."""
    start = time.perf_counter()
    result = train(compose_train(overrides))
    train_s = time.perf_counter() - start
    parts = checkpoint_parts(load_checkpoint(result.checkpoint))
    evaluation = evaluate_policy(parts.system, parts.policy, n_paths=n_paths, seed=EVALUATION_SEED,
                                 risk=CVaR(0.05), scheme=parts.scheme, keep_costs=False)
    return result, train_s, evaluation


def _run(system: str, feedback: str, seed: int, root: Path, n_paths: int) -> dict:
    """Train and evaluate one (system, feedback, seed), or read its finished result."""
    run_dir = root / system / feedback / f"seed{seed}"
    done = run_dir / "result.json"
    if done.exists():
        record = json.loads(done.read_text())
        if "penalty_scale" not in record:  # written before these figures were recorded
            record.update(_feedback_figures(run_dir / "run" / "checkpoints" / "final.pt"))
            atomic_write_text(done, json.dumps(record, indent=1))
        return record
    overrides = [f"experiment={system}_cvar", f"policy={feedback}", f"scenarios.seed={seed}",
                 "logging.progress=false", "logging.figure_every=null", f"output_dir={run_dir / 'run'}",
                 *BUDGET[system], *SETTINGS.get((system, feedback), [])]
    print(f"{system} {feedback} seed {seed}: risk-control train {' '.join(overrides)}", flush=True)
    result, train_s, evaluation = train_and_evaluate(overrides, n_paths)
    record = {"system": system, "feedback": feedback, "seed": seed, "overrides": overrides,
              "train_wall_s": train_s, "iterations": len(result.history["risk"]),
              "converged": bool(result.convergence is not None and result.convergence.converged),
              "evaluation": evaluation.to_dict(), **_feedback_figures(result.checkpoint)}
    atomic_write_text(done, json.dumps(record, indent=1))
    rate = evaluation.collision_rate
    print(f"  trained in {train_s:.0f} s; collisions {100 * rate.estimate:.3f} % "
          f"[{100 * rate.low:.3f}, {100 * rate.high:.3f}], CVaR_0.05 {evaluation.cvar_05.estimate:.4g}", flush=True)
    return record


def _iterations(record: dict) -> str:
    """A run's iteration count, marked where it ended without its stopping rule converging."""
    return f"{record['iterations']}{'' if record.get('converged', True) else ' (not converged)'}"


def unfinished(missing: list[tuple[str, str, int]]) -> str:
    """The line under the tables that names the runs not finished (``--finished-only``), or ""."""
    if not missing:
        return ""
    groups: dict[tuple[str, str], list[int]] = {}
    for system, feedback, seed in missing:
        groups.setdefault((system, feedback), []).append(seed)
    named = "; ".join(f"{system} {feedback} at seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}"
                      for (system, feedback), seeds in groups.items())
    return f"\nNot finished when these tables were written (their cells read —): {named}.\n"


def table(records: list[dict]) -> str:
    """Markdown: per system, one row per feedback (mean ± sd over seeds), then every seed's intervals."""
    lines = []
    for system in SYSTEMS:
        mine = [r for r in records if r["system"] == system]
        if not mine:
            continue
        seeds = sorted({r["seed"] for r in mine})
        n_paths = mine[0]["evaluation"]["n_paths"]
        lines += [f"### {system}: α = 0.05, training seeds {', '.join(map(str, seeds))}, {n_paths:,} fresh paths each",
                  "", "| feedback | collision % | mean cost | CVaR_0.05 (out of sample) | training wall time (s) |"
                  " iterations, per seed | gain ‖∂u/∂x‖ along x_ref: mean / max over t | its penalty in J |",
                  "|---|---|---|---|---|---|---|---|"]
        for feedback in FEEDBACKS:
            rows = [r for r in mine if r["feedback"] == feedback]
            if not rows:
                continue
            pick = lambda key: [r["evaluation"][key]["estimate"] for r in rows]  # noqa: E731
            lines.append(f"| {feedback} | {spread([100 * v for v in pick('collision_rate')])} | "
                         f"{spread(pick('mean_cost'), 4)} | {spread(pick('cvar_05'), 4)} | "
                         f"{spread([r['train_wall_s'] for r in rows])} | "
                         f"{' / '.join(_iterations(r) for r in rows)} | "
                         f"{spread([r['gain_norm_mean'] for r in rows])} / "
                         f"{spread([r['gain_norm_max'] for r in rows])} | "
                         f"{spread([r['gain_penalty'] for r in rows])} |")
        lines += ["", "Per seed, collision % with its 95 % interval:", "",
                  "| feedback | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---" * (len(seeds) + 1) + "|"]
        for feedback in FEEDBACKS:
            cells = []
            for seed in seeds:
                row = [r for r in mine if r["feedback"] == feedback and r["seed"] == seed]
                if row:
                    rate = EvaluationResult.from_dict(row[0]["evaluation"]).collision_rate
                    cells.append(f"{100 * rate.estimate:.3f} [{100 * rate.low:.3f}, {100 * rate.high:.3f}]")
                else:
                    cells.append("—")
            lines.append(f"| {feedback} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


# What each feedback's penalty c_λ·penalty_scale·|λ|² is laid on (the scale is read from the runs).
PENALTIES = {
    "linear": ("Λ", "the paper's"),
    "time_varying": ("Λ_j summed over the segments", "1/M, so a constant profile costs what the linear gain costs"),
    "mlp": ("the network's weights", "which does not price the gain the network makes"),
}


def _penalties(records: list[dict]) -> str:
    """'<feedback>, c_λ·<scale>·|λ|² on <what> (<remark>)' for each feedback in ``records``."""
    parts = []
    for feedback, (what, remark) in PENALTIES.items():
        scales = sorted({r["penalty_scale"] for r in records if r["feedback"] == feedback})
        if scales:
            parts.append(f"{feedback}, c_λ·{' or '.join(f'{x:g}' for x in scales)}·|λ|² on {what} ({remark})")
    return "; ".join(parts)


def _lower_at(rows: list[dict], others: list[dict], value) -> str:
    """"k of n seeds": at how many of the seeds both have, ``value`` of rows is below others'."""
    theirs = {r["seed"]: value(r) for r in others}
    pairs = [(value(r), theirs[r["seed"]]) for r in rows if r["seed"] in theirs]
    return f"{sum(a < b for a, b in pairs)} of {len(pairs)} seed{'s' * (len(pairs) != 1)}"


def study_agreement(records: list[dict], table1: list[dict]) -> str | None:
    """A line on whether the linear rows are the study's own α = 0.05 policies: their collisions
    and CVaR_0.05 against the study's table 1 (docs/tables/table1.json, key gda_a0.05) at
    every (system, seed) both have; None when they share none."""
    study = {(row["system"], row["seed"]): row for row in table1 if row.get("key") == "gda_a0.05"}
    pairs = [(r["evaluation"], study[(r["system"], r["seed"])]) for r in records
             if r["feedback"] == "linear" and (r["system"], r["seed"]) in study]
    if not pairs:
        return None
    same = sum(ours["collisions"] == theirs["collisions"] and ours["cvar_05"]["estimate"] == theirs["cvar_05"]
               for ours, theirs in pairs)
    return (f"The linear rows are the study's α = 0.05 policies: their collision counts and CVaR₀.₀₅ equal "
            f"tables/table1.json's at {same} of {len(pairs)} (system, seed) pairs.")


def verdict(records: list[dict]) -> list[str]:
    """Which feedback wins on each system, and the figures that say why: markdown bullets.

    The winner is the lowest out-of-sample CVaR_0.05 (the risk every policy was trained on),
    with the seeds at which it beats each other feedback; each other feedback's gain along x_ref,
    penalty and training time are given as multiples of the linear gain's."""
    lines = []
    for system in SYSTEMS:
        mine = [r for r in records if r["system"] == system]
        by = {f: [r for r in mine if r["feedback"] == f] for f in FEEDBACKS}
        by = {f: rows for f, rows in by.items() if rows}
        if not by:
            continue
        # compared on the seeds every feedback ran (a feedback still running has fewer; the table has all)
        common = set.intersection(*({r["seed"] for r in rows} for rows in by.values()))
        partial = any(len(rows) > len(common) for rows in by.values())
        by = {f: [r for r in rows if r["seed"] in common] for f, rows in by.items()}
        mine = [r for rows in by.values() for r in rows]
        mean = lambda f, get: statistics.fmean(get(r) for r in by[f])  # noqa: E731
        cvar = lambda r: r["evaluation"]["cvar_05"]["estimate"]  # noqa: E731
        collisions = lambda r: 100 * r["evaluation"]["collision_rate"]["estimate"]  # noqa: E731
        best = min(by, key=lambda f: mean(f, cvar))
        fewest = min(by, key=lambda f: mean(f, collisions))
        n_seeds = len({r["seed"] for r in mine})
        seeds = f"{n_seeds} seed{'s' * (n_seeds > 1)}" + (
            f", {', '.join(map(str, sorted(common)))}: those every feedback ran" if partial else "")
        text = (f"- **{system}** ({seeds}): the lowest out-of-sample CVaR₀.₀₅ is "
                f"**{best}**'s, {mean(best, cvar):.4g}")
        others = [f for f in by if f != best]
        if others:
            lower = lambda other: _lower_at(by[best], by[other], cvar)  # noqa: E731
            text += (" (" + "; ".join(f"{other} {mean(other, cvar):.4g}, lower at {lower(other)}" for other in others)
                     + ")")
        hits, paths = (sum(r["evaluation"][key] for r in by[fewest]) for key in ("collisions", "n_paths"))
        tied = [f for f in by if mean(f, collisions) == mean(fewest, collisions)]
        if len(tied) > 1:   # no one fewer: say so rather than name the first of the tie
            text += (f"; the fewest collisions: {', '.join(f'**{f}**' for f in tied)} alike, "
                     f"{mean(fewest, collisions):.3g} % ({hits:,} of {paths:,} paths each).")
        else:
            text += (f"; the fewest collisions, **{fewest}**'s: {mean(fewest, collisions):.3g} % "
                     f"({hits:,} of {paths:,} paths")
            text += f"; linear {mean('linear', collisions):.3g} %)." if "linear" in by and fewest != "linear" else ")."
        lines.append(text)
        if "linear" not in by:
            continue
        for f in by:
            if f == "linear":
                continue
            ratio = lambda key: mean(f, lambda r: r[key]) / mean("linear", lambda r: r[key])  # noqa: E731
            lines.append(f"  - {f}: its gain ‖∂u/∂x‖ along x_ref averages {ratio('gain_norm_mean'):.2g}× the linear "
                         f"gain's (peak {ratio('gain_norm_max'):.2g}×), for {ratio('gain_penalty'):.2g}× its penalty "
                         f"in J; it trains in {ratio('train_wall_s'):.2g}× the linear gain's time.")
    lines += ["", "What each pays for its gain (c_λ·penalty_scale·|λ|² in every path's cost): " + _penalties(records)
              + ". A feedback that wins with a gain several times the linear one's, for less penalty, wins on a gain "
              "its price does not charge."]
    return lines


def _own_overrides() -> str:
    """BUDGET and SETTINGS as text: what the comparison adds to the study's presets."""
    every = [f"{system}: `{' '.join(o)}`" for system, o in BUDGET.items() if o]
    return "; ".join(every + [f"{system} {feedback}: `{' '.join(o)}`" for (system, feedback), o in SETTINGS.items()])


def results_section(records: list[dict], command: str, table1: list[dict],
                    missing: list[tuple[str, str, int]] = ()) -> str:
    """docs/results.md's feedback section (:data:`FEEDBACK_HEADING`): the verdict, the check
    against the study's table 1 (``table1``: its rows, or [] without one), then the table (and
    the runs not finished, ``missing``)."""
    agreement = study_agreement(records, table1)
    return "\n".join([
        FEEDBACK_HEADING, "",
        f"Generated by `{command}`, not by the study's run above (whose publishing keeps this section). "
        "Every policy is the study's α = 0.05 policy of its system and training seed, with `policy=<feedback>`; "
        f"the evaluation paths are the study's (seed {EVALUATION_SEED}). The comparison's own overrides "
        f"({_own_overrides()}) were tried on training seed 0, which no row uses. The gain figures are in "
        "[feedback_comparison.md](feedback_comparison.md).", "",
        *verdict(records), *(["", agreement] if agreement else []), "",
        table(records) + unfinished(list(missing))]).rstrip() + "\n"


def main(argv: list[str] | None = None, invoked_as: str = "python -m risk_control.study.feedback_comparison") -> int:
    """The comparison's command line (see the module's docstring); ``invoked_as`` is the command
    that the published pages name, followed by the arguments."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    parser.add_argument("--feedbacks", nargs="+", choices=FEEDBACKS, default=list(FEEDBACKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[11, 12, 13, 14, 15])
    parser.add_argument("--paths", type=int, default=1_000_000, help="fresh evaluation paths per policy")
    parser.add_argument("--out", type=Path, default=Path("outputs/feedback_comparison"))
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--publish", type=Path, default=None, help="also write <dir>/feedback_comparison.md")
    parser.add_argument("--finished-only", action="store_true",
                        help="train nothing: write the tables (and pages) from the finished runs, naming the others")
    args = parser.parse_args(argv)
    if args.paths < 20:
        parser.error(f"--paths={args.paths}; expected at least 20 (the risk interval's 20 sections)")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    records, missing = [], []
    for seed in args.seeds:  # seed-major: an early stop still compares every feedback
        for system in args.systems:
            for feedback in args.feedbacks:
                if args.finished_only and not (args.out / system / feedback / f"seed{seed}" / "result.json").exists():
                    missing.append((system, feedback, seed))
                    continue
                records.append(_run(system, feedback, seed, args.out, args.paths))
    atomic_write_text(args.out / "results.json", json.dumps(records, indent=1))
    markdown = table(records) + unfinished(missing)
    atomic_write_text(args.out / "table.md", markdown)
    print(markdown)
    if args.publish is not None:
        command = command_line(invoked_as, argv)
        header = ("# Feedback comparison: linear vs time-varying vs MLP at α = 0.05\n\n"
                  f"Generated by `{command}` on "
                  f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; python "
                  f"{platform.python_version()}, torch {torch.__version__}, risk_control {__version__}. "
                  "Each run is `risk-control train` with the overrides in results.json "
                  f"(`{args.out}/results.json`); the evaluation paths are the study's (seed {EVALUATION_SEED}).\n\n")
        figures = _gain_figures(records, args.out, args.publish)
        links = "".join(f"\n![the feedback gains of {name}]({path.name})\n" for name, path in figures.items())
        atomic_write_text(args.publish / "feedback_comparison.md", header + "\n".join(verdict(records)) + "\n\n"
                          + markdown + links)
        results, study_table = args.publish / "results.md", args.publish / "tables" / "table1.json"
        table1 = json.loads(study_table.read_text()) if study_table.is_file() else []
        atomic_write_text(results, with_section(results.read_text() if results.is_file() else "", FEEDBACK_HEADING,
                                                results_section(records, command, table1, missing)))
    return 0


def _gain_figures(records: list[dict], root: Path, folder: Path) -> dict[str, Path]:
    """Per system, the gain along x_ref of each feedback at the first seed (plots.gain_figure)."""
    from .. import figures as plots

    written = {}
    for system in SYSTEMS:
        mine = [r for r in records if r["system"] == system]
        if not mine:
            continue
        seed = min(r["seed"] for r in mine)
        policies, parts = {}, None
        for feedback in FEEDBACKS:
            file = root / system / feedback / f"seed{seed}" / "run" / "checkpoints" / "final.pt"
            if file.exists():
                parts = checkpoint_parts(load_checkpoint(file))
                policies[feedback] = parts.policy
        if parts is None:
            continue
        figure = plots.gain_figure(policies, parts.system.horizon, control_names=parts.system.control_names,
                                   state_names=parts.system.state_names,
                                   title=f"{system}, training seed {seed}: ∂u/∂x along x_ref, by feedback")
        path = folder / f"feedback_gain_{system}.png"
        atomic_write(path, lambda handle: figure.savefig(handle, format="png", dpi=110))
        written[system] = path
    return written


if __name__ == "__main__":
    sys.exit(main())
