"""The study's tables as markdown and as rows (for CSV and JSON): Table 1 (collision % by α),
Table 2 (by obstacle inflation and α), the baseline comparison and its commentary, each cell
mean ± sd across the training seeds (:func:`spread`). Pure functions: nothing here writes files.
"""
from __future__ import annotations

import csv
import io
import statistics

from ..evaluation import EvaluationResult, format_collision, markdown
from .outcome import SystemOutcome, alpha_label


def csv_text(rows: list[dict]) -> str:
    """``rows`` as CSV text, a header of the first row's keys."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def spread(values: list[float], digits: int = 3, scale: float = 1.0) -> str:
    """``mean ± sd`` across seeds (sample standard deviation; one seed: the value alone)."""
    xs = [scale * v for v in values]
    if len(xs) == 1:
        return f"{xs[0]:.{digits}g}"
    return f"{statistics.fmean(xs):.{digits}g} ± {statistics.stdev(xs):.2g}"


def _row(system: str, label: str, result: EvaluationResult, **extra) -> dict:
    rate, mean, cvar = result.collision_rate, result.mean_cost, result.cvar_05
    return {"system": system, "policy": label, **extra, "inflation": result.inflation, "n_paths": result.n_paths,
            "collisions": result.collisions, "collision_pct": 100 * rate.estimate,
            "collision_low_pct": 100 * rate.low, "collision_high_pct": 100 * rate.high,
            "mean_cost": mean.estimate, "mean_cost_low": mean.low, "mean_cost_high": mean.high,
            "cvar_05": cvar.estimate, "cvar_05_low": cvar.low, "cvar_05_high": cvar.high}


def _collisions(results: list[EvaluationResult]) -> str:
    """Collision % as mean ± sd across seeds (one seed: with its 95 % interval)."""
    if len(results) == 1:
        return format_collision(results[0].collision_rate)
    return spread([r.collision_rate.estimate for r in results], scale=100.0) + " %"


def table1(outcomes: dict[str, list[SystemOutcome]]) -> tuple[str, list[dict]]:
    """Collision % by α (and the open loop), mean ± sd across the training seeds, one column per
    system; and its rows, one per (system, policy, seed)."""
    first = next(iter(outcomes.values()))[0]
    keys = [("open_loop", "open-loop reference (v_ref, λ = 0)")] + \
           [(f"gda_a{a:g}", f"GDA, CVaR_{a:g}" if a < 1 else "GDA, α = 1 (risk-neutral)") for a in first.alphas]
    md = markdown(["policy", *(f"{name}: collision % (mean ± sd over {len(per)} seeds)"
                                for name, per in outcomes.items())],
                   [[label, *(_collisions([o.evaluations[k] for o in per]) for per in outcomes.values())]
                    for k, label in keys])
    rows = [_row(o.name, label, o.evaluations[k], key=k, seed=o.seed)
            for per in outcomes.values() for k, label in keys for o in per]
    return md, rows


def table2(per_seed: list[SystemOutcome]) -> tuple[str, list[dict]]:
    """The paper's Table 2 for one system: rows +0 %..+20 %, a fixed and a retrained column per α,
    each cell collision % mean ± sd across seeds; and its rows, one per seed."""
    first, rows, columns = per_seed[0], [], {}
    for a in first.alphas:
        for mode in ("fixed", "retrained"):
            columns[f"{alpha_label(a)} {mode}"] = [getattr(o, mode)[alpha_label(a)] for o in per_seed]
            rows += [_row(o.name, f"{alpha_label(a)} {mode}", r, alpha=a, mode=mode, seed=o.seed)
                     for o in per_seed for r in getattr(o, mode)[alpha_label(a)]]
    inflations = [r.inflation for r in first.fixed[alpha_label(first.alphas[0])]]
    lines = [[f"+{100 * p:g}%", *(_collisions([sweep[i] for sweep in sweeps]) for sweeps in columns.values())]
             for i, p in enumerate(inflations)]
    return markdown(["obstacles", *columns], lines), rows


def settling(record: dict, tolerance: float = 0.01) -> tuple[int, float]:
    """(iterations n, wall seconds) from which the training risk stays within ``tolerance``
    (relative) of the final policy's: the least n with |ρ(J(u_m)) − ρ_final| ≤ tol |ρ_final|
    for every m ≥ n, where u_m is the policy after m iterations (u_n for n = iterations is the final one)."""
    risk, times, final = record["history"]["risk"], record["history"]["time_s"], record["final"]["risk"]
    n = len(risk)
    while n > 0 and abs(risk[n - 1] - final) <= tolerance * abs(final):
        n -= 1
    return n, (times[n - 1] if n > 0 else 0.0)  # times[i]: wall time when iteration i (from u_i) ended


BASELINE_LABELS = {"open_loop": "open-loop reference", "gda_a1": "risk-neutral GDA (α = 1)",
                   "gda": "GDA (this paper)", "ru": "Rockafellar–Uryasev joint descent on (u, t)",
                   "exact": "exact inner max (ζ = argmax)"}


def baseline_keys(outcome: SystemOutcome) -> list[tuple[str, str]]:
    a = f"{outcome.baseline_alpha:g}"
    return [("open_loop", BASELINE_LABELS["open_loop"]), ("gda_a1", BASELINE_LABELS["gda_a1"]),
            (f"gda_a{a}", f"{BASELINE_LABELS['gda']}, CVaR_{a}"), (f"ru_a{a}", f"{BASELINE_LABELS['ru']}, CVaR_{a}"),
            (f"exact_a{a}", f"{BASELINE_LABELS['exact']}, CVaR_{a}")]


def baseline_table(per_seed: list[SystemOutcome]) -> tuple[str, list[dict]]:
    """Every method at equal budget, each cell mean ± sd across seeds; and its rows, one per seed."""
    header = ["method", "CVaR_0.05 out of sample", "collision %", "mean cost", "gradient evaluations",
              "extra forward passes", "iterations to 1 %", "wall s to 1 %", "training wall s", "final training risk",
              "converged"]
    lines, rows = [], []
    for key, label in baseline_keys(per_seed[0]):
        results = [o.evaluations[key] for o in per_seed]
        records = [o.trainings.get(key) for o in per_seed]
        cells = [label, spread([r.cvar_05.estimate for r in results], 4), _collisions(results),
                 spread([r.mean_cost.estimate for r in results], 4)]
        if records[0] is None:
            cells += ["0", "0", "–", "–", "–", "–", "–"]
        else:
            settle = [settling(t) for t in records]
            cells += [spread([t["gradient_evaluations"] for t in records]),
                      spread([t["forward_passes"] for t in records]),
                      spread([n for n, _ in settle]), spread([w for _, w in settle], 2),
                      spread([t["wall_time_s"] for t in records], 2), spread([t["final"]["risk"] for t in records], 4),
                      f"{sum(bool(t['convergence'] and t['convergence']['converged']) for t in records)} "
                      f"of {len(records)}"]
        lines.append(cells)
        for o, r, t in zip(per_seed, results, records):
            n, secs = settling(t) if t else (None, None)
            rows.append(_row(o.name, label, r, key=key, seed=o.seed,
                             gradient_evaluations=t["gradient_evaluations"] if t else 0,
                             forward_passes=t["forward_passes"] if t else 0, iterations_to_1pct=n,
                             wall_s_to_1pct=secs, training_wall_s=t["wall_time_s"] if t else None,
                             final_training_risk=t["final"]["risk"] if t else None,
                             converged=bool(t["convergence"]["converged"]) if t and t["convergence"] else None))
    return markdown(header, lines), rows


def baseline_commentary(per_seed: list[SystemOutcome]) -> list[str]:
    """Sentences from the numbers: at how many seeds GDA beats each baseline out of sample."""
    o = per_seed[0]
    a = f"{o.baseline_alpha:g}"
    gda = [p.evaluations[f"gda_a{a}"].cvar_05 for p in per_seed]
    out = []
    for key, label in baseline_keys(o)[3:]:
        other = [p.evaluations[key].cvar_05 for p in per_seed]
        lower = sum(g.estimate < r.estimate for g, r in zip(gda, other))
        apart = sum(g.high < r.low for g, r in zip(gda, other))
        worse = sum(r.high < g.low for g, r in zip(gda, other))
        out.append(f"- {o.name}: GDA's out-of-sample CVaR_0.05 is lower than {label}'s at {lower} of "
                   f"{len(per_seed)} seeds ({apart} with the 95 % intervals apart; {worse} where the baseline's is "
                   f"lower with the intervals apart): {spread([g.estimate for g in gda], 4)} against "
                   f"{spread([r.estimate for r in other], 4)}.")
    out.append(f"- {o.name}: every method runs through the same trainer (conf/train.yaml's algorithm.method) with "
               f"the same optimizer, step sizes, schedule, safeguard and iterate selection, tuned for GDA; the "
               f"baselines' own best steps were not searched.")
    return out
