"""The study's report, as pure functions of its measured results (nothing here writes files).

The checks of SPEC §5 and issue 4 (each a pass/fail line computed from the numbers),
Table 1 (collision % by α), Table 2 (by inflation and α), the baseline comparison and
its commentary, the three figures, and ``results.md`` with the machine and versions.
"""
from __future__ import annotations

import csv
import importlib.metadata
import io
import math
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import torch
from matplotlib.figure import Figure
from torch import Tensor

from . import plots
from .evaluation import EvaluationResult, format_collision, format_interval, inflation_table, markdown_table
from .systems.base import System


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
    settings: dict = field(default_factory=dict)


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


def checks(o: SystemOutcome) -> list[Check]:
    """SPEC §5's conditions 1–5 and issue 4's two further ones, from the measured numbers."""
    ev, alphas = o.evaluations, o.alphas
    by_alpha = [ev[f"gda_a{a:g}"] for a in alphas]
    names = " → ".join(alpha_label(a) for a in alphas)
    rates = [r.collision_rate for r in by_alpha]
    first, last = by_alpha[0], by_alpha[-1]
    out = [Check(o.name, "the reference trajectory is collision-free", bool(o.reference["collision_free"]),
                 f"min clearance {o.reference['min_clearance']:.3f} r, "
                 f"min wall gap {o.reference['min_wall_gap']:.3f} m"),
           Check(o.name, "the open-loop reference control collides on ≥ 20 % of paths",
                 ev["open_loop"].collision_rate.estimate >= 0.20, _pct(ev["open_loop"])),
           Check(o.name, f"{alpha_label(alphas[0])} collides on 0.1–5 %",
                 0.001 <= first.collision_rate.estimate <= 0.05, _pct(first)),
           Check(o.name, f"collision % decreases {names} with non-overlapping 95 % intervals",
                 all(a.low > b.high for a, b in zip(rates, rates[1:])),
                 "; ".join(f"{alpha_label(a)} {format_collision(r)}" for a, r in zip(alphas, rates))),
           Check(o.name, f"mean cost rises {names}",
                 all(a.mean_cost.estimate < b.mean_cost.estimate for a, b in zip(by_alpha, by_alpha[1:])),
                 "; ".join(f"{alpha_label(a)} {format_interval(r.mean_cost)}" for a, r in zip(alphas, by_alpha)))]
    low, high = last.collision_rate.estimate, first.collision_rate.estimate
    ratio = high / low if low > 0 else float("inf")
    out.append(Check(o.name, f"{alpha_label(alphas[-1])} collides ≥ 10× less than {alpha_label(alphas[0])}",
                     high > 0 and ratio >= 10, f"ratio {ratio:.3g}× ({100 * high:.3g} % vs {100 * low:.3g} %)"))
    others = by_alpha[:-1]
    lowest = all(last.cvar_05.estimate < r.cvar_05.estimate for r in others)
    separated = all(last.cvar_05.high < r.cvar_05.low for r in others)
    out.append(Check(o.name, f"{alpha_label(alphas[-1])} has the lowest out-of-sample CVaR_0.05 of the "
                             f"{len(alphas)}", lowest,
                     "; ".join(f"{alpha_label(a)} {format_interval(r.cvar_05)}" for a, r in zip(alphas, by_alpha))
                     + ("" if not lowest else " (95 % intervals separate)" if separated
                        else " (95 % intervals overlap)")))
    return out


# ------------------------------------------------------------------ tables
def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def _csv(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def _row(system: str, label: str, r: EvaluationResult, **extra) -> dict:
    c, m, v = r.collision_rate, r.mean_cost, r.cvar_05
    return {"system": system, "policy": label, **extra, "inflation": r.inflation, "n_paths": r.n_paths,
            "collisions": r.collisions, "collision_pct": 100 * c.estimate, "collision_low_pct": 100 * c.low,
            "collision_high_pct": 100 * c.high, "mean_cost": m.estimate, "mean_cost_low": m.low,
            "mean_cost_high": m.high, "cvar_05": v.estimate, "cvar_05_low": v.low, "cvar_05_high": v.high}


def table1(outcomes: list[SystemOutcome]) -> tuple[str, list[dict]]:
    """Collision % [95 % CI] by α (and the open loop), one column per system; and its rows."""
    keys = [("open_loop", "open-loop reference (v_ref, λ = 0)")] + \
           [(f"gda_a{a:g}", f"GDA, CVaR_{a:g}" if a < 1 else "GDA, α = 1 (risk-neutral)") for a in outcomes[0].alphas]
    md = _markdown(["policy", *(f"{o.name}: collision % [95 % CI]" for o in outcomes)],
                   [[label, *(format_collision(o.evaluations[k].collision_rate) for o in outcomes)]
                    for k, label in keys])
    rows = [_row(o.name, label, o.evaluations[k], key=k) for o in outcomes for k, label in keys]
    return md, rows


def table2(o: SystemOutcome) -> tuple[str, list[dict]]:
    """The paper's Table 2 for one system: rows +0 %..+20 %, a fixed and a retrained column per α."""
    sweeps, rows = {}, []
    for a in o.alphas:
        for mode, table in (("fixed", o.fixed), ("retrained", o.retrained)):
            sweeps[f"{alpha_label(a)} {mode}"] = table[alpha_label(a)]
            rows += [_row(o.name, f"{alpha_label(a)} {mode}", r, alpha=a, mode=mode) for r in table[alpha_label(a)]]
    return inflation_table(sweeps), rows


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


def baseline_keys(o: SystemOutcome) -> list[tuple[str, str]]:
    a = f"{o.baseline_alpha:g}"
    return [("open_loop", BASELINE_LABELS["open_loop"]), ("gda_a1", BASELINE_LABELS["gda_a1"]),
            (f"gda_a{a}", f"{BASELINE_LABELS['gda']}, CVaR_{a}"), (f"ru_a{a}", f"{BASELINE_LABELS['ru']}, CVaR_{a}"),
            (f"exact_a{a}", f"{BASELINE_LABELS['exact']}, CVaR_{a}")]


def baseline_table(o: SystemOutcome) -> tuple[str, list[dict]]:
    header = ["method", "CVaR_0.05 out of sample [95 % CI]", "collision % [95 % CI]", "mean cost [95 % CI]",
              "gradient evaluations", "extra forward passes", "iterations to 1 %", "wall s to 1 %",
              "training wall s", "final training risk"]
    lines, rows = [], []
    for key, label in baseline_keys(o):
        r, t = o.evaluations[key], o.trainings.get(key)
        n, secs = settling(t) if t else (0, 0.0)
        lines.append([label, format_interval(r.cvar_05), format_collision(r.collision_rate),
                      format_interval(r.mean_cost), str(t["gradient_evaluations"]) if t else "0",
                      str(t["forward_passes"]) if t else "0", str(n) if t else "–", f"{secs:.1f}" if t else "–",
                      f"{t['wall_time_s']:.1f}" if t else "–", f"{t['final']['risk']:.4g}" if t else "–"])
        rows.append(_row(o.name, label, r, key=key, gradient_evaluations=t["gradient_evaluations"] if t else 0,
                         forward_passes=t["forward_passes"] if t else 0, iterations_to_1pct=n if t else None,
                         wall_s_to_1pct=secs if t else None, training_wall_s=t["wall_time_s"] if t else None,
                         final_training_risk=t["final"]["risk"] if t else None))
    return _markdown(header, lines), rows


def baseline_commentary(o: SystemOutcome) -> list[str]:
    """Sentences from the numbers: where GDA is not best (and what the measured costs say why)."""
    a = f"{o.baseline_alpha:g}"
    gda_key = f"gda_a{a}"
    gda, tg = o.evaluations[gda_key].cvar_05, o.trainings[gda_key]
    n_gda, s_gda = settling(tg)
    per_it_gda = tg["wall_time_s"] / max(tg["iterations"], 1)
    out = []
    for key, label in baseline_keys(o)[3:]:
        r, t = o.evaluations[key].cvar_05, o.trainings[key]
        n, s = settling(t)
        if r.high < gda.low:
            verdict = (f"{label} reaches a lower out-of-sample CVaR_0.05 than GDA ({r.estimate:.4g} vs "
                       f"{gda.estimate:.4g}, 95 % intervals apart): GDA is not best here")
        elif r.low > gda.high:
            verdict = (f"GDA reaches a lower out-of-sample CVaR_0.05 than {label} "
                       f"({gda.estimate:.4g} vs {r.estimate:.4g})")
        else:
            verdict = (f"GDA and {label} reach the same out-of-sample CVaR_0.05 within the 95 % intervals "
                       f"({gda.estimate:.4g} vs {r.estimate:.4g})")
        per_it = t["wall_time_s"] / max(t["iterations"], 1)
        speed = (f"it settles within 1 % of its final training risk after {n} iterations ({s:.1f} s), GDA after "
                 f"{n_gda} ({s_gda:.1f} s); one iteration costs {per_it:.3g} s against GDA's {per_it_gda:.3g} s")
        if per_it > 1.05 * per_it_gda:
            speed += " (it simulates the paths once more, without gradient, to know J(u_n) before its gradient)"
        ends = (f"to a final training risk of {t['final']['risk']:.4g} against GDA's {tg['final']['risk']:.4g}")
        speed = speed.replace("of its final training risk after", f"of its final training risk ({ends}) after", 1)
        if (n < n_gda or s < s_gda) and t["final"]["risk"] <= 1.01 * tg["final"]["risk"]:
            speed += "; GDA is not the fastest to settle here"
        out.append(f"- {o.name}: {verdict}; {speed}.")
    if any(o.evaluations[key].cvar_05.low > gda.high for key, _ in baseline_keys(o)[3:]):
        out.append(_early_risk_line(o))
    h = tg["history"]
    gap = h["risk"][-1] - h["objective"][-1]
    out.append(f"- {o.name}: at GDA's last iteration ρ(J_n) − E[ζ_n(1 − γζ_n) J_n] = {gap:.3g} "
               f"({100 * gap / abs(h['risk'][-1]):.2g} % of ρ): the part of the tail its ζ, moved by β = "
               f"{o.settings['beta']:g} per step, had not caught up with; exact max has no such gap by construction.")
    return out


def _early_risk_line(o: SystemOutcome) -> str:
    """Why GDA can beat the baselines at an equal budget, with the training risks that show it."""
    a = f"{o.baseline_alpha:g}"
    n = o.settings["n_paths"]
    tail = min(max(math.ceil(o.baseline_alpha * n), 1), n)
    keys = [(f"gda_a{a}", "GDA"), (f"ru_a{a}", "RU"), (f"exact_a{a}", "exact max")]
    iterations = len(o.trainings[keys[0][0]]["history"]["risk"])
    marks = sorted({max(iterations // 10, 1), max(iterations // 3, 1), iterations})
    risks = "; ".join(f"{label} " + " / ".join(f"{o.trainings[key]['history']['risk'][m - 1]:.4g}" for m in marks)
                      for key, label in keys)
    return (f"- {o.name}: why, as far as these runs show: the baselines take their gradient from the ~{tail} worst "
            f"of N = {n} paths from the first iteration on; GDA's ζ starts at 1 (the risk-neutral gradient of all N "
            f"paths) and moves onto the tail as β pushes it. Training CVaR_{a} after {' / '.join(map(str, marks))} "
            f"iterations: {risks}. Every method uses the optimizer and step sizes tuned for GDA; the baselines' "
            f"own best steps were not searched, so this compares the methods at one shared step, not at their best.")


# ------------------------------------------------------------------ figures
def figures(o: SystemOutcome) -> dict[str, Figure]:
    """Fig. 1 (gradient norm by γ), Fig. 2 (trajectories, smallest α), Fig. 3 (cost densities by α)."""
    histories = {f"γ = {g:.3g}": o.trainings[key]["history"]["grad_norm"] for g, key in o.gamma_keys.items()}
    smallest = alpha_label(o.alphas[-1])
    costs = {alpha_label(a): o.evaluations[f"gda_a{a:g}"].costs for a in o.alphas}
    positive = all(bool((c > 0).all()) for c in costs.values())
    n_costs = next(iter(costs.values())).numel()
    return {
        f"fig1_gradient_norm_{o.name}.png": plots.gradient_norm_figure(
            histories, title=f"{o.name}: GDA gradient norm, CVaR_{o.settings['gamma_alpha']:g}, by γ"),
        f"fig2_trajectories_{o.name}.png": plots.trajectories_figure(
            o.plot_system, o.trajectories.cpu().double(), reference=o.reference_states,
            title=f"{o.name}, GDA {smallest}: {o.trajectories.shape[1]} fresh paths"),
        f"fig3_cost_density_{o.name}.png": plots.cost_density_figure(
            costs, title=f"{o.name}: cost density on {n_costs:,} fresh paths", log_x=positive),
    }


# ------------------------------------------------------------------ results.md
def _commit(start: Path) -> str:
    """The commit of the checkout holding ``start``, read from .git without running git."""
    for folder in (start, *start.parents):
        git = folder / ".git"
        if git.is_dir():
            head = (git / "HEAD").read_text().strip()
            if not head.startswith("ref: "):
                return head
            ref = head[5:]
            if (git / ref).is_file():
                return (git / ref).read_text().strip()
            packed = git / "packed-refs"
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


def settings_lines(common, settings: list) -> list[str]:
    """The study's settings in words (``common``: a reproduce_stages.Common; ``settings``: its Settings)."""
    c = common
    lines = [f"- α = {', '.join(f'{a:g}' for a in c.alphas)} (γ = 0), and every system's γ list at "
             f"α = {c.gamma_alpha:g}; baselines at α = {c.baseline_alpha:g}; obstacle inflation "
             f"{', '.join(f'+{100 * p:g}%' for p in c.inflations)}; {str(c.dtype).removeprefix('torch.')}, {c.scheme} "
             f"scheme, gradient engine {c.engine}; training seed {c.training_seed}, evaluation seed {c.eval_seed}"]
    for s in settings:
        system = ", ".join(f"{k}={v}" for k, v in s.system.items() if k != "_target_")
        lines.append(
            f"- {s.name}: {s.system['_target_'].rsplit('.', 1)[-1]}({system}); N = {s.n_paths} scenarios; "
            f"{s.iterations} iterations of {s.optimizer['_target_'].rsplit('.', 1)[-1]} (lr {s.optimizer.get('lr')}, "
            f"feedforward lr {s.lr_feedforward}, gain lr {s.lr_gain}, betas {s.optimizer.get('betas')}; None: lr"
            + (f"; every lr falling linearly to 0 over the last {100 * s.lr_decay:g} %" if s.lr_decay else "") + "), "
            f"β = {s.beta}, γ = {', '.join(f'{g:.3g}' for g in s.gammas)}; retraining {s.retrain_iterations} iterations (feedforward lr {s.retrain_lr_feedforward}, "
            f"gain lr {s.retrain_lr_gain}; None: as trained); Rockafellar–Uryasev t step {s.threshold_lr}·|t|; "
            f"{s.n_eval:,} fresh paths per policy, {s.inflation_n_eval:,} per inflation level")
    return lines


def compute_seconds(o: SystemOutcome) -> float:
    """Wall seconds of every stage of a system: reference, trainings, evaluations (resume-proof)."""
    sweeps = [r for table in (o.fixed, o.retrained) for sweep in table.values() for r in sweep]
    return (o.reference.get("wall_time_s", 0.0) + sum(t["wall_time_s"] for t in o.trainings.values())
            + sum(r.wall_time_s for r in [*o.evaluations.values(), *sweeps]))


def results_markdown(outcomes: list[SystemOutcome], all_checks: list[Check], env: dict, command: str,
                     wall_s: float, tables: dict[str, str], settings: list[str], config_yaml: str) -> str:
    compute_s = sum(compute_seconds(o) for o in outcomes)
    passed = sum(c.passed for c in all_checks)
    head = [
        "# Measured results: the paper's study on both systems", "",
        f"Generated by `{command}` (every number below comes from that run; this invocation took {wall_s / 60:.1f} "
        f"min, its stages {compute_s / 60:.1f} min of compute in all, resumed parts included).", "",
        f"- machine: {env['cpu']}, {env['cores']} cores ({env['torch_threads']} torch thread(s)), {env['platform']}",
        f"- versions: python {env['python']}, torch {env['torch']}, risk_control {env['risk_control']}, "
        f"git commit {env['commit']} (read from .git/HEAD; uncommitted changes are not detected, so run it on a "
        f"clean checkout)", "",
        f"## Checks ({passed} of {len(all_checks)} pass)", "",
        *(f"- {c.line()}" for c in all_checks), "", "## Settings", "", *settings, "",
        "<details><summary>the resolved configuration (conf/reproduce.yaml with the command's overrides)</summary>",
        "", "```yaml", config_yaml.rstrip(), "```", "", "</details>", "",
        "## Table 1: collision % by α (95 % intervals)", "",
        "Every cell: " + "; ".join(f"{o.name} {o.evaluations['open_loop'].n_paths:,} fresh paths" for o in outcomes)
        + f" (evaluation seed {outcomes[0].evaluations['open_loop'].seed}, the same paths for every policy of a "
          f"system; the training scenarios are another noise stream).", "", tables["table1"],
    ]
    body = []
    for o in outcomes:
        n_eval = o.evaluations["open_loop"].n_paths
        labelled = {o.labels[k]: o.evaluations[k] for k in o.labels}
        body += [f"### {o.name}: every policy on the same {n_eval:,} fresh paths", "", markdown_table(labelled)]
    for o in outcomes:
        n = o.fixed[alpha_label(o.alphas[0])][0].n_paths
        body += [f"## Table 2 ({o.name}): collision % by obstacle inflation and α", "",
                 f"Each cell: {n:,} fresh paths (the first {n:,} of the evaluation stream, the same at every "
                 f"inflation). *fixed*: the trained policy faces the bigger obstacles; *retrained*: "
                 f"{o.settings['retrain_iterations']} GDA iterations warm-started from it on the inflated system.",
                 "", tables[f"table2_{o.name}"]]
    for o in outcomes:
        body += [f"## Baselines ({o.name})", "",
                 f"Same {o.settings['n_paths']} training scenarios, same fresh evaluation paths, same budget of "
                 f"{o.settings['iterations']} gradient evaluations each. *extra forward passes*: simulations "
                 f"without gradient on top of them. *to 1 %*: iterations (and seconds) after which the method's "
                 f"own training risk stays within 1 % of its final value.", "", tables[f"baselines_{o.name}"],
                 *baseline_commentary(o), ""]
    body += ["## Figures", ""]
    for o in outcomes:
        body += [f"![Fig. 1 {o.name}](figures/fig1_gradient_norm_{o.name}.png)",
                 f"![Fig. 2 {o.name}](figures/fig2_trajectories_{o.name}.png)",
                 f"![Fig. 3 {o.name}](figures/fig3_cost_density_{o.name}.png)", ""]
    return "\n".join(head + body)


def csv_text(rows: list[dict]) -> str:
    return _csv(rows)
