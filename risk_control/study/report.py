"""The study's report, as pure functions of its measured results (nothing here writes files).

The study's checks of docs/method.md §5 (each a pass/fail line computed from the numbers),
Table 1 (collision % by α), Table 2 (by inflation and α), the baseline comparison and
its commentary, the three figures, and ``results.md`` with the machine and versions.
"""
from __future__ import annotations

import csv
import importlib.metadata
import io
import os
import platform
import statistics
from dataclasses import dataclass, field
from pathlib import Path

import torch
from matplotlib.figure import Figure
from torch import Tensor

from .. import figures as plots
from ..evaluation import TAIL_ALPHA, EvaluationResult, format_collision, format_interval, markdown, markdown_table
from ..systems.base import System


@dataclass
class SystemOutcome:
    """Everything measured on one system. Keys of ``evaluations``/``trainings`` are policy keys
    (``open_loop``, ``gda_a0.05``, ``ru_a0.05``...); ``labels`` maps them to display names."""

    name: str
    plot_system: System
    reference: dict                                   # the reference solve's figures (no tensors)
    reference_states: Tensor                          # x_ref (S+1, n)
    alphas: list[float]
    baseline_alpha: float
    labels: dict[str, str] = field(default_factory=dict)
    evaluations: dict[str, EvaluationResult] = field(default_factory=dict)
    trainings: dict[str, dict] = field(default_factory=dict)
    gamma_keys: dict[float, str] = field(default_factory=dict)          # γ -> training key (Fig. 1)
    fixed: dict[str, list[EvaluationResult]] = field(default_factory=dict)      # α label -> sweep
    retrained: dict[str, list[EvaluationResult]] = field(default_factory=dict)
    trajectories: Tensor | None = None               # (S+1, n_traj, n) of the smallest α
    tail: Tensor | None = None                       # (S+1, k, n): its costliest fresh paths
    tail_label: str = ""
    policies: dict = field(default_factory=dict)     # α label -> the GDA policy (Fig. 5)
    reference_feedforward: Tensor | None = None      # v_ref (S, m)
    settings: dict = field(default_factory=dict)
    seed: int = 0                                     # the training seed of every policy here


def alpha_label(alpha: float) -> str:
    return f"α={alpha:g}"


# ------------------------------------------------------------------ checks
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


# ------------------------------------------------------------------ tables
def _csv(rows: list[dict]) -> str:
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


# ------------------------------------------------------------------ figures
def figures(per_seed: list[SystemOutcome]) -> dict[str, Figure]:
    """Fig. 1 (gradient norm by γ), Fig. 2 (trajectories of the smallest α, its costliest fresh
    paths on top), Fig. 3 (cost densities by α), Fig. 4 (the cost's tail by α, log axes, VaR and
    CVaR marked) and Fig. 5 (v(t) and Λ by α), of the first training seed."""
    o = per_seed[0]
    histories = {f"γ = {g:.3g}": o.trainings[key]["history"]["grad_norm"] for g, key in o.gamma_keys.items()}
    smallest = alpha_label(o.alphas[-1])
    costs = {alpha_label(a): o.evaluations[f"gda_a{a:g}"].costs for a in o.alphas}
    positive = all(bool((c > 0).all()) for c in costs.values())
    n_costs = next(iter(costs.values())).numel()
    out = {
        f"fig1_gradient_norm_{o.name}.png": plots.gradient_norm_figure(
            histories, title=f"{o.name}, seed {o.seed}: GDA gradient norm, CVaR_{o.settings['gamma_alpha']:g}, by γ"),
        f"fig2_trajectories_{o.name}.png": plots.trajectories_figure(
            o.plot_system, o.trajectories.cpu().double(), reference=o.reference_states,
            tail=None if o.tail is None else o.tail.cpu().double(), tail_label=o.tail_label,
            title=f"{o.name}, seed {o.seed}, GDA {smallest}: collisions "
                  f"{format_collision(o.evaluations[f'gda_a{o.alphas[-1]:g}'].collision_rate)}"),
        f"fig3_cost_density_{o.name}.png": plots.cost_density_figure(
            costs, title=f"{o.name}, seed {o.seed}: cost density on {n_costs:,} fresh paths", log_x=positive),
    }
    if positive:  # the effect of α in one glance: the tails, with each policy's VaR and CVaR
        out[f"fig4_cost_tail_{o.name}.png"] = plots.cost_tail_figure(
            costs, alpha=TAIL_ALPHA, title=f"{o.name}, seed {o.seed}: the cost's tail on {n_costs:,} fresh paths, by α")
    if o.policies:
        out[f"fig5_policy_{o.name}.png"] = plots.policy_figure(
            o.policies, o.plot_system.horizon, v_ref=o.reference_feedforward,
            control_names=o.plot_system.control_names, state_names=o.plot_system.state_names,
            title=f"{o.name}, seed {o.seed}: the GDA feedforward and gain, by α")
    return out


# ------------------------------------------------------------------ results.md
def _git_dir(folder: Path) -> Path | None:
    """``folder``'s git directory: ``.git`` itself, or where a worktree's ``.git`` file points."""
    git = folder / ".git"
    if git.is_dir():
        return git
    if git.is_file():  # a linked worktree (or a submodule): "gitdir: <path>"
        text = git.read_text().strip()
        if text.startswith("gitdir: "):
            target = Path(text[len("gitdir: "):])
            return target if target.is_absolute() else (folder / target).resolve()
    return None


def _commit(start: Path) -> str:
    """The commit of the checkout holding ``start``, read from .git without running git."""
    for folder in (start, *start.parents):
        git = _git_dir(folder)
        if git is None:
            continue
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        # a worktree keeps its HEAD, the branches and packed-refs live in the common directory
        common = git / "commondir"
        shared = (git / common.read_text().strip()).resolve() if common.is_file() else git
        for base in dict.fromkeys((git, shared)):
            if (base / ref).is_file():
                return (base / ref).read_text().strip()
            packed = base / "packed-refs"
            for line in packed.read_text().splitlines() if packed.is_file() else []:
                if line.endswith(" " + ref):
                    return line.split()[0]
        return f"unknown ({ref} not found)"
    return "unknown (not a git checkout)"


def environment(root: Path) -> dict:
    """Machine and versions, for the report's header."""
    cpu = platform.processor() or "unknown"
    if Path("/proc/cpuinfo").is_file():
        names = [ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                 if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    try:
        version = importlib.metadata.version("risk_control")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__, "risk_control": version,
            "commit": _commit(root), "platform": platform.platform()}


def settings_lines(cfg, outcomes: dict[str, list[SystemOutcome]]) -> list[str]:
    """The study's settings in words, and the command that trains any of its policies."""
    seeds = ", ".join(str(o.seed) for o in next(iter(outcomes.values())))
    lines = [f"- α = {', '.join(f'{a:g}' for a in cfg.alphas)} (γ = 0), and every system's γ list at "
             f"α = {cfg.gamma_alpha:g}; baselines at α = {cfg.baselines.alpha:g}; obstacle inflation "
             f"{', '.join(f'+{100 * p:g}%' for p in cfg.inflations)}; training seeds {seeds}; evaluation seed "
             f"{cfg.evaluation.seed}"]
    for name in outcomes:
        block = cfg[name]
        train = " ".join(block.train)
        lines.append(f"- {name}: every policy is `risk-control train experiment={block.experiment}"
                     f"{' ' + train if train else ''} risk.alpha=<α> scenarios.seed=<seed>` (baselines: "
                     f"`algorithm.method=ru|exact`); the retraining adds `{' '.join(block.retrain)} "
                     f"system.inflation=<p> warm_start=<the α policy>`; {block.n_eval:,} fresh paths per policy, "
                     f"{block.inflation_n_eval:,} per inflation level. The experiment preset "
                     f"(conf/experiment/{block.experiment}.yaml) holds every training knob.")
    return lines


def compute_seconds(outcome: SystemOutcome) -> float:
    """Wall seconds of every stage of a system at one seed: trainings and evaluations (resume-proof)."""
    sweeps = [r for table in (outcome.fixed, outcome.retrained) for sweep in table.values() for r in sweep]
    return (sum(t["wall_time_s"] for t in outcome.trainings.values())
            + sum(r.wall_time_s for r in [*outcome.evaluations.values(), *sweeps]))


def results_markdown(outcomes: dict[str, list[SystemOutcome]], all_checks: list[Check], env: dict, command: str,
                     wall_s: float, tables: dict[str, str], settings: list[str], config_yaml: str) -> str:
    compute_s = sum(compute_seconds(o) for per in outcomes.values() for o in per) + \
        sum(per[0].reference.get("wall_time_s", 0.0) for per in outcomes.values())
    passed = sum(c.passed for c in all_checks)
    first = next(iter(outcomes.values()))
    n_seeds = len(first)
    head = [
        "# Measured results: the paper's study on both systems, at several training seeds", "",
        f"Generated by `{command}` (every number below comes from that run; this invocation took {wall_s / 60:.1f} "
        f"min, its stages {compute_s / 60:.1f} min of compute in all, resumed parts included).", "",
        f"- machine: {env['cpu']}, {env['cores']} cores ({env['torch_threads']} torch thread(s)), {env['platform']}",
        f"- versions: python {env['python']}, torch {env['torch']}, risk_control {env['risk_control']}, "
        f"git commit {env['commit']} (read from .git/HEAD; uncommitted changes are not detected, so run it on a "
        f"clean checkout)", "",
        f"Every policy is trained once per training seed ({', '.join(str(o.seed) for o in first)}); a table cell "
        f"reads mean ± sd across the {n_seeds} seeds, and the per-seed values are in tables/*.csv and *.json. "
        f"A check passes only when it passes at every seed.", "",
        f"## Checks ({passed} of {len(all_checks)} pass at every seed)", "",
        *(f"- {c.line()}" for c in all_checks), "", "## Settings", "", *settings, "",
        "<details><summary>the resolved configuration (conf/reproduce.yaml with the command's overrides)</summary>",
        "", "```yaml", config_yaml.rstrip(), "```", "", "</details>", "",
        "## Table 1: collision % by α", "",
        "Every policy on " + "; ".join(f"{name} {per[0].evaluations['open_loop'].n_paths:,} fresh paths"
                                       for name, per in outcomes.items())
        + f" (evaluation seed {first[0].evaluations['open_loop'].seed}, the same paths for every policy and seed of "
          f"a system; the training scenarios are other noise streams).", "", tables["table1"],
    ]
    body = []
    for name, per in outcomes.items():
        for o in per:
            n_eval = o.evaluations["open_loop"].n_paths
            labelled = {o.labels[k]: o.evaluations[k] for k in o.labels}
            body += [f"### {name}, training seed {o.seed}: every policy on the same {n_eval:,} fresh paths", "",
                     markdown_table(labelled)]
    for name, per in outcomes.items():
        o = per[0]
        n = o.fixed[alpha_label(o.alphas[0])][0].n_paths
        body += [f"## Table 2 ({name}): collision % by obstacle inflation and α", "",
                 f"Each cell: mean ± sd over {len(per)} seeds, {n:,} fresh paths each (the first {n:,} of the "
                 f"evaluation stream, the same at every inflation). *fixed*: the trained policy faces the bigger "
                 f"obstacles; *retrained*: `{' '.join(o.settings['retrain'])}` warm-started from it on the inflated "
                 f"system.", "", tables[f"table2_{name}"]]
    for name, per in outcomes.items():
        o = per[0]
        body += [f"## Baselines ({name})", "",
                 f"Same {o.settings['n_paths']} training scenarios per seed, same fresh evaluation paths, same budget "
                 f"of at most {o.settings['iterations']} iterations each (the stopping rule may end a run sooner). "
                 f"*extra forward passes*: simulations without gradient on top of the gradient evaluations. *to 1 %*: "
                 f"iterations (and seconds) after which the method's own training risk stays within 1 % of its "
                 f"returned policy's.", "", tables[f"baselines_{name}"], *baseline_commentary(per), ""]
    body += ["## Figures", ""]
    for name in outcomes:
        body += [f"![Fig. 1 {name}](figures/fig1_gradient_norm_{name}.png)",
                 f"![Fig. 2 {name}](figures/fig2_trajectories_{name}.png)",
                 f"![Fig. 3 {name}](figures/fig3_cost_density_{name}.png)",
                 f"![Fig. 4 {name}](figures/fig4_cost_tail_{name}.png)",
                 f"![Fig. 5 {name}](figures/fig5_policy_{name}.png)", ""]
    return "\n".join(head + body)


def csv_text(rows: list[dict]) -> str:
    return _csv(rows)


# ------------------------------------------------------------------ sections other commands own
# A results.md section that another command writes (scripts/compare_feedback.py --publish), which
# publishing the study keeps: the study's own sections are rewritten, this one is carried over.
FEEDBACK_HEADING = "## Feedback: linear vs time-varying vs MLP at α = 0.05"
CARRIED_SECTIONS = (FEEDBACK_HEADING,)


def markdown_section(text: str, heading: str) -> str | None:
    """The section of ``text`` that starts at the line ``heading`` (a ``## `` heading), up to the
    next ``## `` heading or the end, without trailing blank lines; None when ``text`` has none."""
    lines = text.splitlines()
    if heading not in lines:
        return None
    start = lines.index(heading)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(lines[start:end]).rstrip()


def with_section(text: str, heading: str, section: str) -> str:
    """``text`` with its ``heading`` section replaced by ``section`` (which starts with
    ``heading``), or with ``section`` appended when ``text`` has none. Ends with one newline."""
    if not section.startswith(heading + "\n"):
        raise ValueError(f"section starts with {section.splitlines()[0]!r}; expected the heading {heading!r}")
    old = markdown_section(text, heading)
    if old is None:
        return text.rstrip() + "\n\n" + section.rstrip() + "\n"
    return text.replace(old, section.rstrip(), 1).rstrip() + "\n"


def carry_sections(old: str, new: str) -> str:
    """``new`` (the study's results.md) with every CARRIED_SECTIONS section that ``old`` (the
    published file it replaces) has and ``new`` lacks."""
    for heading in CARRIED_SECTIONS:
        section = markdown_section(old, heading)
        if section is not None and markdown_section(new, heading) is None:
            new = with_section(new, heading, section)
    return new
