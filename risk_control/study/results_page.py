"""results.md: the study's report page (its header with the machine, versions and commit, the
checks, settings, tables and figures), and the ``## `` sections of it that another command
owns and replaces in place (:func:`with_section`), which republishing the study carries over
(:func:`carry_sections`). Pure functions of their arguments, except that :func:`environment`
reads the machine and ``.git``: nothing here writes files.
"""
from __future__ import annotations

import importlib.metadata
import os
import platform
import shlex
import sys
from pathlib import Path

import torch

from ..evaluation import markdown_table
from .claims import Check
from .outcome import SystemOutcome, alpha_label
from .tables import baseline_commentary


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
                     f"(conf/experiment/{block.experiment}.yaml) sets the system, the risk, α and N; every "
                     f"other knob is the trainer's default (conf/train.yaml).")
    return lines


def compute_seconds(outcome: SystemOutcome) -> float:
    """Wall seconds of every stage of a system at one seed: trainings and evaluations (resume-proof)."""
    sweeps = [r for table in (outcome.fixed, outcome.retrained) for sweep in table.values() for r in sweep]
    return (sum(t["wall_time_s"] for t in outcome.trainings.values())
            + sum(r.wall_time_s for r in [*outcome.evaluations.values(), *sweeps]))


def portable_command(command: str, here: Path | None = None) -> str:
    """The command line as results.md shows it: an absolute path in a ``key=path`` argument becomes
    relative to ``here`` (the working folder) when it lies inside it, else ``key=<its folder>``, so
    that the page names no folder of the machine it was made on."""
    here = (here or Path.cwd()).resolve()
    words = []
    for word in shlex.split(command):
        key, sep, value = word.partition("=")
        if sep and value.startswith("/"):
            path = Path(value)
            value = str(path.relative_to(here)) if path.is_relative_to(here) else f"<the {key} folder>"
        words.append(shlex.quote(f"{key}{sep}{value}") if sep else shlex.quote(word))
    return " ".join(words)


def command_line(invoked_as: str, argv: list[str] | None) -> str:
    """The command a comparison page names: ``invoked_as`` and ``argv`` (default: this process's arguments)."""
    return f"{invoked_as} {' '.join(sys.argv[1:] if argv is None else argv)}".rstrip()


def results_markdown(outcomes: dict[str, list[SystemOutcome]], all_checks: list[Check], env: dict, command: str,
                     wall_s: float, tables: dict[str, str], settings: list[str], config_yaml: str) -> str:
    compute_s = sum(compute_seconds(o) for per in outcomes.values() for o in per) + \
        sum(per[0].reference.get("wall_time_s", 0.0) for per in outcomes.values())
    passed = sum(c.passed for c in all_checks)
    first = next(iter(outcomes.values()))
    n_seeds = len(first)
    head = [
        "# Measured results: the paper's study on both systems, at several training seeds", "",
        f"Generated by `{portable_command(command)}` (every number below comes from that run; this invocation "
        f"took {wall_s / 60:.1f} min, its stages {compute_s / 60:.1f} min of compute in all, resumed parts "
        "included).", "",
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


def carry_sections(old: str, new: str, headings: tuple[str, ...]) -> str:
    """``new`` (the study's results.md) with every ``headings`` section that ``old`` (the
    published file it replaces) has and ``new`` lacks."""
    for heading in headings:
        section = markdown_section(old, heading)
        if section is not None and markdown_section(new, heading) is None:
            new = with_section(new, heading, section)
    return new
