"""Gradient evaluations to reach within 1 % of the best known training risk: the old recipe
against the new default, per system, over several training seeds.

    python -m risk_control.study.convergence --out outputs/convergence.json   # 5 seeds x 2 systems x 2 recipes
    python -m risk_control.study.convergence --quick                           # a smoke run

(``python scripts/convergence.py`` in a checkout runs the same :func:`main`.)

Both recipes train through risk_control.training.loop.train on the same scenario set per
(system, seed): the default N paths of that seed (conf/scenarios/default.yaml).

- ``old``: the recipe before the robust defaults: constant Adam for 800 iterations, the
  paper's absolute ζ step, the last iterate, no safeguard, no stopping rule, with the step
  sizes that were tuned per system (unicycle: η = 0.02, β = 0.1; Astrobee: v frozen, gain
  step 0.1, β = 0.03).
- ``new``: the library's defaults: only ``system=<name>`` (and the seed) on the command line.
- ``zero``: the defaults, but from the open loop (``algorithm.initial_gain=zero``).

Every returned policy is also evaluated on ``--eval-paths`` fresh paths (evaluation seed
1000003, as the study's): its out-of-sample CVaR_0.05 and collision rate.

The best known training ρ of a (system, seed) is the lowest ρ(J(u_n)) any run of either
recipe reached on it, or a lower one given with ``--best-known`` (from longer runs made apart).
A run's count is the number of gradient evaluations (rejected steps
included) until its training ρ first comes within 1 % of that; a run that never does counts
as its whole budget and is marked. The table gives the median and the worst case over seeds.
Nothing runs at import: the default N is read from the config when :func:`main` runs.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from ..config.builders import checkpoint_parts
from ..config.compose import compose_train
from ..evaluation import evaluate_policy
from ..io.atomic import atomic_write_text
from ..io.checkpoint import load_checkpoint
from ..risk import CVaR
from ..training.loop import train
from ..training.safeguard import TrainingDiverged
from ..training.start import reference_record, solve_config_reference

EVAL_SEED = 1000003  # the study's fresh paths (conf/reproduce.yaml evaluation.seed)
PRESETS = {"unicycle": "unicycle_cvar", "astrobee": "astrobee_cvar"}
OLD = {
    "common": ["algorithm.schedule.name=constant", "algorithm.beta_scale=absolute", "algorithm.step_scale=absolute",
               "algorithm.selection=last", "algorithm.stopping.window=0", "algorithm.safeguard.max_recoveries=0",
               "algorithm.safeguard.tolerance=1e300",
               "algorithm.iterations=800", "reference.solver=lbfgs", "algorithm.initial_gain=zero"],
    "unicycle": ["algorithm.eta=0.02", "algorithm.eta_feedforward=null", "algorithm.eta_gain=null",
                 "algorithm.beta=0.1"],
    "astrobee": ["algorithm.eta=0.1", "algorithm.eta_feedforward=0", "algorithm.eta_gain=0.1", "algorithm.beta=0.03"],
}
QUIET = ["logging.progress=false", "logging.figure_every=null", "logging.checkpoint_every=0",
         "logging.n_trajectories=0", "logging.num_threads=1"]


def default_n_paths() -> int:
    """N of conf/scenarios/default.yaml: the scenario count both recipes train on."""
    return int(compose_train(["output_dir=unused"]).scenarios.n_paths)


RECIPES = ("old", "new", "zero")   # zero: the defaults from the open loop (algorithm.initial_gain=zero)


def overrides(system: str, recipe: str, seed: int, extra: list[str], default_n: int) -> list[str]:
    """The training overrides of one run; ``default_n``: the default N (:func:`default_n_paths`),
    which the old recipe sets over its preset's."""
    base = [f"system={system}", f"scenarios.seed={seed}"]
    if recipe == "old":  # the preset's system, optimizer and risk; its own steps; the default N
        return [f"experiment={PRESETS[system]}", *base, f"scenarios.n_paths={default_n}", *OLD["common"], *OLD[system],
                *extra]
    if recipe == "zero":
        return [*base, "algorithm.initial_gain=zero", *extra]
    return [*base, *extra]


def run_one(system: str, recipe: str, seed: int, extra: list[str], reference: dict, out: str,
            eval_paths: int, default_n: int) -> dict:
    """One training run; returns its training-risk history with the gradient evaluation of each entry."""
    torch.set_num_threads(1)
    cfg = compose_train([*overrides(system, recipe, seed, extra, default_n), *QUIET, f"output_dir={out}"])
    began = time.perf_counter()
    try:
        result = train(cfg, reference=reference)
    except TrainingDiverged as error:
        return {"system": system, "recipe": recipe, "seed": seed, "diverged": str(error), "risk": [], "evaluations": [],
                "wall_s": time.perf_counter() - began}
    rejected = sorted(result.rejected_at)
    evaluations, k = [], 0
    for n in range(len(result.history["risk"])):  # the evaluations spent until iterate n's ρ was known
        while k < len(rejected) and rejected[k] <= n:
            k += 1
        evaluations.append(n + 1 + k)
    wall = time.perf_counter() - began
    parts = checkpoint_parts(load_checkpoint(result.checkpoint))  # the returned policy, in the run's dtype
    fresh = evaluate_policy(parts.system, parts.policy, n_paths=eval_paths, seed=EVAL_SEED, risk=CVaR(0.05),
                            keep_costs=False)
    return {"system": system, "recipe": recipe, "seed": seed, "diverged": None, "risk": result.history["risk"],
            "evaluations": evaluations, "final": result.final["risk"], "budget": int(cfg.algorithm.iterations),
            "n_paths": int(cfg.scenarios.n_paths), "gradient_evaluations": result.gradient_evaluations,
            "recoveries": result.recoveries, "converged": bool(result.convergence and result.convergence.converged),
            "wall_s": wall, "oos_cvar_05": fresh.cvar_05.estimate, "oos_collision_rate": fresh.collision_rate.estimate,
            "eval_paths": eval_paths}


def to_within(run: dict, best: float, tolerance: float) -> tuple[int, bool]:
    """(gradient evaluations until ρ ≤ best + tolerance·|best|, whether it got there)."""
    for risk, count in zip(run["risk"], run["evaluations"]):
        if risk <= best + tolerance * abs(best):
            return count, True
    return (run["evaluations"][-1] if run["evaluations"] else 0), False


def parse_best_known(items: list[str]) -> dict[tuple[str, int], float]:
    """``system:seed=value`` items (a lower ρ from longer runs made apart) as {(system, seed): value}."""
    known = {}
    for item in items:
        key, _, value = item.partition("=")
        system, _, seed = key.partition(":")
        try:
            key, rho = (system, int(seed)), float(value)
        except ValueError:
            raise ValueError(f"--best-known {item!r}: expected system:seed=value, e.g. astrobee:0=5.648") from None
        if system not in PRESETS or not math.isfinite(rho):
            raise ValueError(f"--best-known {item!r}: expected a system of {', '.join(PRESETS)} and a finite value")
        known[key] = rho
    return known


def table(runs: list[dict], tolerance: float, known: dict | None = None) -> tuple[str, list[dict]]:
    """The markdown table and its rows; ``known``: best known ρ per (system, seed) from runs made apart."""
    rows, lines = [], ["| system | recipe | gradient evaluations to 1 %: median | worst | seeds that reach it | "
                       "training ρ (median) | out-of-sample CVaR₀.₀₅: median | worst | collisions (median) | "
                       "wall s (median) |", "|---|---|---|---|---|---|---|---|---|---|"]
    best = dict(known or {})
    for r in runs:
        key = (r["system"], r["seed"])
        candidates = [x for x in r["risk"] if math.isfinite(x)] + ([r["final"]] if r.get("final") is not None else [])
        best[key] = min([best.get(key, math.inf), *candidates])
    for system in dict.fromkeys(r["system"] for r in runs):
        for recipe in RECIPES:
            mine = [r for r in runs if r["system"] == system and r["recipe"] == recipe]
            if not mine:
                continue
            counts = [to_within(r, best[(system, r["seed"])], tolerance) for r in mine]
            reached = sum(ok for _, ok in counts)
            values = [c for c, _ in counts]
            worst = max(values)
            finals = [r.get("final", math.inf) for r in mine]
            oos = [r.get("oos_cvar_05", math.inf) for r in mine]
            hits = [100 * r.get("oos_collision_rate", math.nan) for r in mine]
            lines.append(f"| {system} | {recipe} | {statistics.median(values):g} | {worst}"
                         f"{'' if all(ok for _, ok in counts) else ' (not reached)'} | {reached} of {len(mine)} | "
                         f"{statistics.median(finals):.4g} | {statistics.median(oos):.4g} | {max(oos):.4g} | "
                         f"{statistics.median(hits):.3g} % | {statistics.median(r['wall_s'] for r in mine):.1f} |")
            for r, (count, ok) in zip(mine, counts):
                rows.append({"system": system, "recipe": recipe, "seed": r["seed"], "evaluations_to_1pct": count,
                             "reached": ok, "best_known": best[(system, r["seed"])], "final": r.get("final"),
                             "diverged": r["diverged"], "recoveries": r.get("recoveries"),
                             "oos_cvar_05": r.get("oos_cvar_05"), "oos_collision_rate": r.get("oos_collision_rate"),
                             "converged": r.get("converged"), "wall_s": r["wall_s"]})
    return "\n".join(lines) + "\n", rows


def main(argv: list[str] | None = None) -> int:
    """The benchmark's command line (see the module's docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5])
    parser.add_argument("--recipes", nargs="+", default=["old", "new"], choices=RECIPES,
                        help="which recipes to run (the best known ρ is the lowest of the runs made)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (one torch thread each)")
    parser.add_argument("--tolerance", type=float, default=0.01, help="relative distance to the best known ρ")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="training overrides for every run and the reference solve (e.g. reference.solver=newton)")
    parser.add_argument("--best-known", nargs="*", default=[], metavar="SYSTEM:SEED=RHO",
                        help="a lower training ρ of a (system, seed) from longer runs made apart: astrobee:0=5.648")
    parser.add_argument("--quick", action="store_true", help="N = 256, 60 iterations, one seed: a smoke run")
    parser.add_argument("--out", default=None, help="write the runs and the table as JSON here")
    parser.add_argument("--work-dir", default="outputs/convergence", help="the training runs' folders")
    parser.add_argument("--eval-paths", type=int, default=1_000_000, help="fresh paths per returned policy")
    args = parser.parse_args(argv)
    if not 0 < args.tolerance < 1:
        parser.error(f"--tolerance={args.tolerance} must be in (0, 1)")
    if args.eval_paths < 20:
        parser.error(f"--eval-paths={args.eval_paths} must be at least 20")
    try:
        known = parse_best_known(args.best_known)
    except ValueError as error:
        parser.error(str(error))
    seeds = args.seeds[:1] if args.quick else args.seeds
    extra = [*args.set, *(["algorithm.iterations=60", "scenarios.n_paths=256"] if args.quick else [])]
    eval_paths = min(args.eval_paths, 20000) if args.quick else args.eval_paths
    jobs, default_n = [], default_n_paths()
    for system in args.systems:
        # every recipe uses this system and reference
        cfg = compose_train([f"system={system}", *args.set, "output_dir=unused"])
        ref = solve_config_reference(cfg)
        print(f"{system}: {ref.summary()}", file=sys.stderr, flush=True)
        record = reference_record(ref)
        for seed in seeds:
            for recipe in args.recipes:
                out = str(Path(args.work_dir) / f"{system}_{recipe}_seed{seed}")
                jobs.append((system, recipe, seed, extra, record, out, eval_paths, default_n))
    began = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_one, *job) for job in jobs]
        runs = []
        for future in futures:
            runs.append(future.result())
            r = runs[-1]
            state = f"diverged ({r['diverged']})" if r["diverged"] else \
                f"training ρ {r['final']:.4g}, out-of-sample CVaR_0.05 {r['oos_cvar_05']:.4g}"
            print(f"[{time.perf_counter() - began:6.0f} s] {r['system']} {r['recipe']} seed {r['seed']}: {state}, "
                  f"{len(r['risk'])} iterations in {r['wall_s']:.0f} s", file=sys.stderr, flush=True)
    markdown, rows = table(runs, args.tolerance, known)
    print(markdown)
    if args.out:
        atomic_write_text(Path(args.out), json.dumps({"tolerance": args.tolerance, "seeds": seeds, "table": rows,
                                                      "markdown": markdown, "runs": runs}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
