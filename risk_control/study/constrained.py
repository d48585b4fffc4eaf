"""Safety as a requirement against the α knob: risk-neutral policies trained under "P(collision) ≤ ε"
beside the study's α-sweep policies, on the study's fresh paths.

Each constrained policy is ``risk-control train experiment=<system>_cvar risk.alpha=1
constraint=collision constraint.probability=<ε> scenarios.seed=<seed>``: the study's α = 1
(risk-neutral) policy of that training seed with the constraint added, trained by the same trainer
as the CLI, on the study's N paths or, where ε N < 10, on 10/ε (its first N keep their noise).
Each is evaluated on the study's fresh paths (seed 1000003, 10^6 paths by default):
collisions with 95 % intervals, the exact one-sided 95 % Clopper–Pearson bound against ε, the mean
cost and the out-of-sample CVaR_0.05. The α-sweep rows are the study's own
(``docs/tables/table1.json``), evaluated on the same paths, so every comparison is paired. Every
finished (system, ε, seed) writes its result.json atomically and a rerun skips it.

    python scripts/compare_constraint.py                    # both systems, ε = 1e-2 and 1e-3, seeds 11-13
    python scripts/compare_constraint.py --publish docs     # also docs/results.md's section

Writes ``<out>/<system>/eps<ε>/seed<k>/`` (the run and its result.json), ``<out>/results.json``
and ``<out>/table.md``; ``--publish docs`` writes the section of ``docs/results.md`` under
:data:`CONSTRAINT_HEADING` (replaced in place; ``risk-control reproduce publish=true`` keeps it).
Nothing runs at import.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from ..config.compose import compose_train
from ..evaluation import certify
from ..io.atomic import atomic_write_text
from .feedback_comparison import EVALUATION_SEED, train_and_evaluate
from .results_page import command_line, with_section
from .tables import spread

CONSTRAINT_HEADING = "## Safety as a requirement: the collision constraint against the α knob"
SYSTEMS = ("unicycle", "astrobee")
PROBABILITIES = (1e-2, 1e-3)
SEEDS = (11, 12, 13)
ALPHAS = {"gda_a1": "α = 1", "gda_a0.2": "α = 0.2", "gda_a0.05": "α = 0.05"}   # the study's table-1 keys
# training paths in the constraint's tail, at least: ε N < 10 met ε on the training paths but not on
# fresh ones (the unicycle, ε = 1e-3, N = 2000: 0.198 % at seed 13); N is raised to 10/ε where needed
TAIL_PATHS = 10


def _run(system: str, probability: float, seed: int, root: Path, n_paths: int) -> dict:
    """Train, evaluate and certify one (system, ε, seed), or read its finished result."""
    run_dir = root / system / f"eps{probability:g}" / f"seed{seed}"
    done = run_dir / "result.json"
    if done.exists():
        record = json.loads(done.read_text())
        if "active_iterations" not in record:   # written before the activity was recorded
            record.update(_activity(run_dir / "run"))
            atomic_write_text(done, json.dumps(record, indent=1))
        return record
    overrides = [f"experiment={system}_cvar", "risk.alpha=1", "constraint=collision",
                 f"constraint.probability={probability:g}", f"scenarios.seed={seed}", "logging.progress=false",
                 "logging.figure_every=null", f"output_dir={run_dir / 'run'}"]
    preset = int(compose_train(overrides).scenarios.n_paths)
    if preset * probability < TAIL_PATHS:   # the study's N, or enough paths for the constraint's tail
        overrides.append(f"scenarios.n_paths={math.ceil(TAIL_PATHS / probability)}")
    print(f"{system} ε={probability:g} seed {seed}: risk-control train {' '.join(overrides)}", flush=True)
    result, train_s, evaluation = train_and_evaluate(overrides, n_paths)
    certificate = certify(evaluation.collisions, evaluation.n_paths, probability, evaluation.collision_rate.confidence)
    record = {**_activity(run_dir / "run"), "system": system, "probability": probability, "seed": seed,
              "overrides": overrides,
              "train_wall_s": train_s, "iterations": result.iterations,
              "converged": bool(result.convergence and result.convergence.converged),
              "training": {k: result.final[k] for k in ("risk", "constraint_cvar", "constraint_margin_rate",
                                                        "constraint_mu", "collision_rate")},
              "evaluation": evaluation.to_dict(), "requirement": certificate.to_dict()}
    atomic_write_text(done, json.dumps(record, indent=1))
    print(f"  trained in {train_s:.0f} s ({result.iterations} iterations); {certificate.line()}", flush=True)
    return record


def _activity(run_dir: Path) -> dict:
    """How often the constraint acted in a run: its iterations, those with μ̂_n > 0, and μ̂ at the end
    (from its TensorBoard series train/constraint_mu)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    events.Reload()
    mu = [e.value for e in events.Scalars("train/constraint_mu")]
    return {"iterations_logged": len(mu), "active_iterations": sum(m > 0 for m in mu)}


def constrained_label(probability: float) -> str:
    """The row label of the policies trained under P(collision) <= ``probability``."""
    return f"α = 1, P(collision) ≤ {probability:g}"


def _row(label: str, seed: int, collisions: int, n_paths: int, rate: tuple, mean: tuple, cvar: tuple) -> dict:
    return {"label": label, "seed": seed, "collisions": collisions, "n_paths": n_paths, "rate": rate,
            "mean": mean, "cvar": cvar}


def rows(records: list[dict], table1: list[dict], system: str) -> list[dict]:
    """One row per (policy, seed) of ``system``: the study's α policies (at the seeds the records
    have) and the constrained ones; ``rate``, ``mean`` and ``cvar`` are (estimate, low, high)."""
    mine = [r for r in records if r["system"] == system]
    seeds = {r["seed"] for r in mine}
    out = []
    for key, label in ALPHAS.items():
        for t in table1:
            if t.get("system") == system and t.get("key") == key and t.get("seed") in seeds \
                    and t.get("inflation", 0.0) == 0.0:
                out.append(_row(label, t["seed"], t["collisions"], t["n_paths"],
                                (t["collision_pct"] / 100, t["collision_low_pct"] / 100, t["collision_high_pct"] / 100),
                                (t["mean_cost"], t["mean_cost_low"], t["mean_cost_high"]),
                                (t["cvar_05"], t["cvar_05_low"], t["cvar_05_high"])))
    for r in mine:
        e = r["evaluation"]
        triple = lambda key: (e[key]["estimate"], e[key]["low"], e[key]["high"])  # noqa: E731
        out.append(_row(constrained_label(r["probability"]), r["seed"], e["collisions"], e["n_paths"],
                        triple("collision_rate"), triple("mean_cost"), triple("cvar_05")))
    return out


def _labels(system_rows: list[dict]) -> list[str]:
    return list(dict.fromkeys(r["label"] for r in system_rows))


def table(records: list[dict], table1: list[dict]) -> str:
    """Markdown: per system, one row per policy (mean ± sd over the seeds, and how many seeds met
    the requirement, with the multiplier at the end), then every seed's intervals."""
    lines = []
    for system in SYSTEMS:
        mine = rows(records, table1, system)
        if not mine:
            continue
        seeds = sorted({r["seed"] for r in mine})
        sizes = " or ".join(f"{n:,}" for n in sorted({r["n_paths"] for r in mine}))
        lines += [f"### {system}: training seeds {', '.join(map(str, seeds))}, {sizes} fresh paths each",
                  "", "| policy | collision % | mean cost | CVaR₀.₀₅ (out of sample) | requirement met at 95 % | "
                  "μ at the end, per seed | iterations with μ̂ > 0, per seed |", "|---|---|---|---|---|---|---|"]
        for label in _labels(mine):
            sel = [r for r in mine if r["label"] == label]
            constrained = [r for r in records if r["system"] == system and label == constrained_label(r["probability"])]
            met = (f"{sum(r['requirement']['met'] for r in constrained)} of {len(constrained)} seeds"
                   if constrained else "—")
            mu = " / ".join(f"{r['training']['constraint_mu']:.3g}" for r in constrained) if constrained else "—"
            acted = (" / ".join(f"{r['active_iterations']} of {r['iterations_logged']}" for r in constrained)
                     if constrained and all("active_iterations" in r for r in constrained) else "—")
            lines.append(f"| {label} | {spread([100 * r['rate'][0] for r in sel])} | "
                         f"{spread([r['mean'][0] for r in sel], 4)} | {spread([r['cvar'][0] for r in sel], 4)} | "
                         f"{met} | {mu} | {acted} |")
        lines += ["", "Per seed: collision % [95 % interval] and mean cost [95 % interval]:", "",
                  "| policy | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---" * (len(seeds) + 1) + "|"]
        for label in _labels(mine):
            cells = []
            for seed in seeds:
                hit = [r for r in mine if r["label"] == label and r["seed"] == seed]
                if not hit:
                    cells.append("—")
                    continue
                (c, cl, ch), (m, ml, mh) = (100 * x for x in hit[0]["rate"]), hit[0]["mean"]
                cells.append(f"{c:.3f} [{cl:.3f}, {ch:.3f}]; {m:.4g} [{ml:.4g}, {mh:.4g}]")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _sweep_cost_at(alphas: list[dict], rate: float) -> float | None:
    """The α sweep's mean cost at collision rate ``rate``: linear in log(rate) between the two
    α policies whose rates bracket it; None outside the sweep's range (or with a rate of 0)."""
    points = sorted(((r["rate"][0], r["mean"][0]) for r in alphas if r["rate"][0] > 0))
    if rate <= 0:
        return None
    for (r0, m0), (r1, m1) in zip(points, points[1:]):
        if r0 <= rate <= r1:
            w = 0.0 if r1 == r0 else (math.log(rate) - math.log(r0)) / (math.log(r1) - math.log(r0))
            return m0 + w * (m1 - m0)
    return None


def answer(records: list[dict], table1: list[dict]) -> list[str]:
    """For the same collision rate, which costs less on average: each constrained policy against
    the α sweep of its seed (markdown bullets). Where no policy collides, the same rate is none."""
    lines = []
    for system in SYSTEMS:
        mine = rows(records, table1, system)
        for probability in sorted({r["probability"] for r in records if r["system"] == system}, reverse=True):
            group = [r for r in records if r["system"] == system and r["probability"] == probability]
            if group and all(r.get("active_iterations") == 0 for r in group):
                lines.append(f"- {system}, ε = {probability:g}: the constraint never acted (μ̂ = 0 at every "
                             "iteration of every seed): these are unconstrained α = 1 policies.")
        for r in records:
            if r["system"] != system:
                continue
            label = constrained_label(r["probability"])
            ours = next(x for x in mine if x["label"] == label and x["seed"] == r["seed"])
            alphas = [x for x in mine if x["seed"] == r["seed"] and x["label"] in ALPHAS.values()]
            if not alphas:
                continue
            text = (f"- {system}, ε = {r['probability']:g}, seed {r['seed']}: collisions "
                    f"{100 * ours['rate'][0]:.3g} %, mean cost {ours['mean'][0]:.4g}")
            same = [x for x in alphas if x["collisions"] == 0] if ours["collisions"] == 0 else []
            if same:
                cheapest = min(same, key=lambda x: x["mean"][0])
                text += (f"; no collision either at {', '.join(x['label'] for x in same)}, the cheapest of which "
                         f"({cheapest['label']}) has mean cost {cheapest['mean'][0]:.4g}")
                if ours["mean"][0] == cheapest["mean"][0]:
                    text += ": **the same** mean cost"
                else:
                    cheaper = "the constraint" if ours["mean"][0] < cheapest["mean"][0] else cheapest["label"]
                    text += f": **{cheaper}** costs less"
            elif (cost := _sweep_cost_at(alphas, ours["rate"][0])) is not None:
                cheaper = "the constraint" if ours["mean"][0] < cost else "the α knob"
                text += (f"; the α sweep at that rate (log-linear between its policies): mean cost {cost:.4g}, so "
                         f"**{cheaper}** costs {100 * abs(ours['mean'][0] - cost) / cost:.2g} % less")
            else:
                low, high = (f(alphas, key=lambda x: x["rate"][0]) for f in (min, max))
                text += (f"; outside the α sweep's collision rates, {100 * low['rate'][0]:.3g} % ({low['label']}, "
                         f"mean cost {low['mean'][0]:.4g}) to {100 * high['rate'][0]:.3g} % ({high['label']}, "
                         f"mean cost {high['mean'][0]:.4g})")
            text += _dominance(ours, alphas)
            lines.append(text + ".")
    return lines


def _dominance(ours: dict, alphas: list[dict]) -> str:
    """'; it has fewer collisions and a lower mean cost than α = ...' (or the α policies that have
    both against it), from the point estimates; '' where neither holds."""
    def below(a, b):   # a no worse than b on both, better on one
        return (a["collisions"] <= b["collisions"] and a["mean"][0] <= b["mean"][0]
                and (a["collisions"] < b["collisions"] or a["mean"][0] < b["mean"][0]))
    beaten = [x["label"] for x in alphas if below(ours, x)]
    beating = [x["label"] for x in alphas if below(x, ours)]
    if beaten:
        return f"; it has no more collisions and a lower mean cost than {', '.join(beaten)}: it dominates"
    if beating:
        return (f"; {', '.join(beating)} {'has' if len(beating) == 1 else 'have'} no more collisions and a lower "
                "mean cost: the α knob dominates")
    return ""


def _more_paths(records: list[dict]) -> str:
    """' Where ε N < 10 on the study's N, ...': which (system, ε) trained on more paths than the α policies."""
    raised = sorted({(r["system"], r["probability"], o.split("=", 1)[1]) for r in records for o in r["overrides"]
                     if o.startswith("scenarios.n_paths=")})
    if not raised:
        return ""
    return (" Where ε N < 10 on the study's N the constrained policy trained on 10/ε paths, more than the α "
            "policies it is compared with: " + "; ".join(f"{s}, ε = {p:g}: {int(n):,}" for s, p, n in raised) + ".")


def results_section(records: list[dict], table1: list[dict], command: str) -> str:
    """docs/results.md's section (:data:`CONSTRAINT_HEADING`): what was trained, the answer, the table."""
    return "\n".join([
        CONSTRAINT_HEADING, "",
        f"Generated by `{command}`, not by the study's run above (whose publishing keeps this section). Each "
        "constrained policy is the study's α = 1 (risk-neutral) policy of its system and training seed with "
        "`constraint=collision constraint.probability=ε` added (docs/method.md §7); the α rows are the study's own, "
        f"on the same fresh paths (seed {EVALUATION_SEED}). \"Requirement met\" is the exact one-sided 95 % "
        f"Clopper–Pearson bound on the collision probability at most ε.{_more_paths(records)}", "",
        "**For the same collision rate, which costs less on average?**", "", *answer(records, table1), "",
        table(records, table1)]).rstrip() + "\n"


def main(argv: list[str] | None = None, invoked_as: str = "python -m risk_control.study.constrained") -> int:
    """The comparison's command line (the module's docstring); ``invoked_as`` is the command the
    published section names, followed by the arguments."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    parser.add_argument("--probabilities", nargs="+", type=float, default=list(PROBABILITIES))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--paths", type=int, default=1_000_000, help="fresh evaluation paths per policy")
    parser.add_argument("--out", type=Path, default=Path("outputs/constraint_comparison"))
    parser.add_argument("--study-table", type=Path, default=Path("docs/tables/table1.json"),
                        help="the study's table 1 (its α rows)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--publish", type=Path, default=None, help="also write the section of <dir>/results.md")
    args = parser.parse_args(argv)
    if args.paths < 20:
        parser.error(f"--paths={args.paths}; expected at least 20 (the risk interval's 20 sections)")
    for p in args.probabilities:
        if not 0 < p < 1:
            parser.error(f"--probabilities {p:g}; expected each in (0, 1)")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    table1 = json.loads(args.study_table.read_text()) if args.study_table.is_file() else []
    records = [_run(system, p, seed, args.out, args.paths)
               for seed in args.seeds for system in args.systems for p in args.probabilities]
    atomic_write_text(args.out / "results.json", json.dumps(records, indent=1))
    markdown = table(records, table1)
    atomic_write_text(args.out / "table.md", markdown)
    print(markdown)
    print("\n".join(answer(records, table1)))
    if args.publish is not None:
        command = command_line(invoked_as, argv)
        results = args.publish / "results.md"
        atomic_write_text(results, with_section(results.read_text() if results.is_file() else "",
                                                CONSTRAINT_HEADING, results_section(records, table1, command)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
