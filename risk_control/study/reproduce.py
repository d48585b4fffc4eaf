"""The paper's study in one call (conf/reproduce.yaml; ``python scripts/reproduce.py``).

For each system: solve the reference; train GDA for every α with γ = 0 and for α =
``gamma_alpha`` with every γ; train the two baselines (:mod:`risk_control.algorithms.baselines`)
at ``baselines.alpha`` on the same scenarios and budget; evaluate every policy and the
open loop on the same fresh paths; sweep the obstacle inflation for each α, fixed and
after a warm-started retraining. Then write, under the run directory::

    config.yaml                    the resolved study config
    <system>/...                   stage files (see risk_control.study.stages)
    tables/table1.{md,csv,json}    collision % by α, both systems
    tables/table2.{md,csv,json}    collision % by inflation and α
    tables/baselines.{md,csv,json}
    checks.json                    every pass/fail check with its numbers
    figures/fig{1,2,3}_*_<system>.png
    results.md                     all of it, with machine, versions, commit and command

``publish=true`` copies results.md, the tables (every seed's values) and the figures to ``docs_dir``; the published
results.md keeps the sections another command writes there (CARRIED_SECTIONS: the feedback and constraint
comparisons).
``resume=true`` (the latest run of the same size) or ``resume=<run dir>`` loads every finished stage.
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
import signal
import threading
import time
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from ..config.builders import build_system, resolve_dtype
from ..io.atomic import atomic_write, atomic_write_text
from ..io.run_folder import run_lock
from ..errors import ConfigError
from ..config.compose import check_evaluation_memory, validate
from ..config.schema import MAX_SEED, MIN_EVALUATION_PATHS
from ..config.resume import describe_changes, load_file_config, resume_changes
from ..config.check import check
from ..config.fields import Bool, Field, Int, Ints, Node, Real, Reals, Text, Texts
from .claims import Check, seed_checks
from .constrained import CONSTRAINT_HEADING
from .feedback_comparison import FEEDBACK_HEADING
from .figures import figures
from .outcome import SystemOutcome
from .per_seed import SHARES, study_stages, study_system
from .results_page import carry_sections, environment, results_markdown, settings_lines
from .tables import baseline_table, csv_text, table1, table2
from .stages import Common, Settings, Stages, SystemRun

# The results.md sections that another command writes, which publishing the study carries over.
CARRIED_SECTIONS = (FEEDBACK_HEADING, CONSTRAINT_HEADING)
# Keys that may differ between a run and its resumption: they change no number.
FREE_ON_RESUME = ("resume", "publish", "docs_dir", "progress", "num_threads", "jobs", "strict", "run_dir", "command")


class Gammas(Field):
    """A non-empty list of numbers >= 0 or the word ``eps`` (the dtype's machine epsilon)."""

    def accepts(self, value):
        if not (isinstance(value, (list, tuple)) or OmegaConf.is_list(value)) or len(value) == 0:
            return False
        return all(v == "eps" or (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < math.inf)
                   for v in value)

    def bound(self):
        return "a non-empty list of numbers >= 0 or eps"


SYSTEM_BLOCK = Node({
    "experiment": Text(), "train": Texts(), "retrain": Texts(), "gammas": Gammas(),
    "n_eval": Int(MIN_EVALUATION_PATHS), "inflation_n_eval": Int(MIN_EVALUATION_PATHS),
})
SCHEMA = Node({
    "size": Text(), "systems": Texts(), "alphas": Reals(min_length=2, lo=0.0, hi=1.0, lo_open=True),
    "gamma_alpha": Real(0.0, 1.0, lo_open=True), "inflations": Reals(min_length=1, lo=0.0),
    "training_seeds": Ints(min_length=1, lo=0, hi=MAX_SEED), "gamma_seeds": Int(0),
    "evaluation": Node({"seed": Int(0, MAX_SEED), "chunk_size": Int(1), "n_trajectories": Int(1)}),
    "baselines": Node({"alpha": Real(0.0, 1.0, lo_open=True, hi_open=True)}),
    "num_threads": Int(1, nullable=True), "jobs": Int(1), "progress": Bool(), "publish": Bool(),
    "docs_dir": Text(), "strict": Bool(), "run_dir": Text(), "command": Text(nullable=True),
})  # and resume and the per-system blocks, see _validate


def _validate(cfg: DictConfig) -> None:
    blocks = [str(k) for k in cfg if OmegaConf.is_dict(cfg[k]) and "experiment" in cfg[k]]  # unicycle, astrobee, ...
    check(cfg, Node(SCHEMA.fields, extra=("resume", *blocks)))
    if not (cfg.resume is None or isinstance(cfg.resume, (bool, str))):
        raise ConfigError(f"resume={cfg.resume!r} must be false, true or a run directory")
    for name in cfg.systems:
        if name not in cfg:
            raise ConfigError(f"systems lists {name!r} but the config has no {name} block")
        check(cfg[name], SYSTEM_BLOCK, f"{name}.")
        settings = _settings(cfg, name)
        for seed in (None, int(cfg.training_seeds[0])):  # the composed training config, checked like train.py's
            try:
                train_cfg = settings.config(seed)
                validate(train_cfg)
                system = build_system(train_cfg.system, dtype=resolve_dtype(train_cfg.scenarios.dtype))
                for key in ("n_eval", "inflation_n_eval"):
                    check_evaluation_memory(int(cfg[name][key]), int(cfg.evaluation.chunk_size), system,
                                            key=f"{name}.{key}", chunk_key="evaluation.chunk_size")
            except ConfigError as error:
                raise ConfigError(f"{name} (experiment={settings.experiment}, train={list(settings.train)}): "
                                  f"{error}") from None
            except Exception as error:  # noqa: BLE001 - Hydra's composition errors (an unknown override)
                raise ConfigError(f"{name}.train={list(settings.train)}: {' '.join(str(error).split())}") from None
    alphas = list(cfg.alphas)
    if alphas != sorted(alphas, reverse=True) or len(set(alphas)) != len(alphas):
        raise ConfigError(f"alphas={alphas} must be distinct and in decreasing order (the first is risk-neutral)")
    if 1.0 not in alphas:
        raise ConfigError(f"alphas={alphas} must contain 1 (the risk-neutral baseline)")
    if cfg.gamma_alpha not in alphas:
        raise ConfigError(f"gamma_alpha={cfg.gamma_alpha} must be one of alphas={alphas}")
    if cfg.baselines.alpha not in alphas:
        raise ConfigError(f"baselines.alpha={cfg.baselines.alpha} must be one of alphas={alphas}")
    seeds = list(cfg.training_seeds)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"training_seeds={seeds} must be distinct")
    if cfg.evaluation.seed in seeds:
        raise ConfigError(f"evaluation.seed={cfg.evaluation.seed} is a training seed; evaluation needs fresh paths")


def _settings(cfg: DictConfig, name: str) -> Settings:
    b = cfg[name]
    return Settings(name=name, experiment=str(b.experiment), train=[str(o) for o in b.train],
                    retrain=[str(o) for o in b.retrain], gammas=list(b.gammas), n_eval=int(b.n_eval),
                    inflation_n_eval=int(b.inflation_n_eval))


def _common(cfg: DictConfig) -> Common:
    return Common(alphas=[float(a) for a in cfg.alphas], gamma_alpha=float(cfg.gamma_alpha),
                  baseline_alpha=float(cfg.baselines.alpha), inflations=[float(p) for p in cfg.inflations],
                  training_seeds=[int(s) for s in cfg.training_seeds], gamma_seeds=int(cfg.gamma_seeds),
                  eval_seed=int(cfg.evaluation.seed),
                  eval_chunk=int(cfg.evaluation.chunk_size), n_trajectories=int(cfg.evaluation.n_trajectories),
                  progress=bool(cfg.progress))


def _run_directory(cfg: DictConfig) -> tuple[Path, bool]:
    """The run directory and whether it resumes; a resumed run must have the same config."""
    here = Path(cfg.run_dir)
    if cfg.resume in (False, None):
        return here, False
    if cfg.resume is True:
        runs = sorted((p for p in here.parent.glob("*") if p != here and _size_of(p) == cfg.size),
                      key=lambda p: p.stat().st_mtime)
        if not runs:
            raise ConfigError(f"resume=true: no earlier run of size {cfg.size} under {here.parent}")
        target = runs[-1]
    else:
        target = Path(str(cfg.resume))
        if not (target / "config.yaml").is_file():
            raise ConfigError(f"resume={cfg.resume}: not a study run directory (no config.yaml)")
    # the saved config is data: an interpolation or resolver in it is refused, never resolved
    saved = load_file_config(target / "config.yaml", f"resume={cfg.resume}")
    changed = resume_changes(saved, cfg, free=FREE_ON_RESUME)
    if changed:
        raise ConfigError(f"resume={cfg.resume}: the config differs from {target}'s ({describe_changes(changed)})")
    if here.is_dir() and here != target and not any(here.iterdir()):
        here.rmdir()  # Hydra's fresh, still empty run directory: the work goes on in the old one
    return target, True


def _size_of(run: Path) -> object:
    """The ``size`` an earlier study run's config.yaml names, read as plain text (nothing in it is
    resolved); None when it has no readable one."""
    file = run / "config.yaml"
    try:
        if not file.is_file() or file.stat().st_size > 2**20:
            return None
        raw = OmegaConf.to_container(OmegaConf.create(file.read_text(encoding="utf-8")), resolve=False)
    except Exception:  # noqa: BLE001 - not a study run's config: not a run to resume
        return None
    return raw.get("size") if isinstance(raw, dict) else None


def _exit_with_parent(parent: int, poll_s: float = 0.5) -> None:
    """A worker's initializer: a daemon thread ends the worker once ``parent`` is gone (killed,
    crashed, stopped by a signal), so no orphan keeps computing and writing; the stage files it
    finished remain. SIGINT and SIGTERM are the parent's to handle (a terminal's Ctrl-C reaches
    the whole process group): the worker ignores them outside a training run (whose own handler
    ends it after the iteration in progress), and the parent, stopping, kills it
    (:func:`_stop_workers`)."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    # tqdm's default lock is a multiprocessing one, a named semaphore that a killed worker never
    # unlinks (the resource tracker warns of it at exit); a spawned worker shares it with no one
    tqdm.set_lock(threading.RLock())

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)
    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _job(config_yaml: str, name: str, seed: int | None, share: str | None, root: str, resumed: bool,
         began: float) -> None:
    """One system's reference and its open loop's evaluation (``seed`` None), or one share of its
    stages at one seed (:data:`SHARES`), in a worker process (``jobs`` > 1); everything it makes goes to disk."""
    cfg = OmegaConf.create(config_yaml)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    common = _common(cfg)
    common.progress = False  # the workers' bars would overwrite each other; the one-line logs remain
    stages = Stages(Path(root), resumed, began)
    if seed is None:  # before the seeds' wave, so that no two workers evaluate the shared open loop
        SystemRun(_settings(cfg, name), common, stages, common.training_seeds[0]).evaluate_open_loop()
    else:
        study_stages(SystemRun(_settings(cfg, name), common, stages, seed), share)


def _run_in_workers(cfg: DictConfig, root: Path, resumed: bool, began: float, settings: list[Settings],
                    seeds: list[int]) -> None:
    """Every system's reference and open loop, then every (system, seed), in ``cfg.jobs`` spawned workers; their
    stages go to disk. On an error or a signal (KeyboardInterrupt) the workers are stopped at once
    (:func:`_stop_workers`) and the exception goes on."""
    config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    pool = ProcessPoolExecutor(max_workers=int(cfg.jobs), mp_context=multiprocessing.get_context("spawn"),
                               initializer=_exit_with_parent, initargs=(os.getpid(),))
    try:
        for wave in ([(s.name, None, None) for s in settings],
                     # the longest first, so that the last ones are short: Astrobee's α share, then its
                     # other share, then the unicycle's two
                     sorted([(s.name, seed, share) for s in settings for share in SHARES for seed in seeds],
                            key=lambda job: (job[0] != "astrobee", job[2] != "alphas"))):
            futures = [pool.submit(_job, config_yaml, name, seed, share, str(root), resumed, began)
                       for name, seed, share in wave]
            done, _ = wait(futures, return_when=FIRST_EXCEPTION)  # a worker's error ends the wave at once
            for future in futures:
                if future in done:
                    future.result()  # raises the worker's error
    except BaseException:
        _stop_workers(pool)
        raise
    pool.shutdown(wait=True)


def _stop_workers(pool: ProcessPoolExecutor, wait_s: float = 10.0) -> None:
    """End the pool's workers now (SIGKILL), abandoning the stages they are in.

    Every finished stage is already on disk, written atomically; a stage cut short leaves at
    most a temporary file (removed by the next write beside it) or a training folder that
    resume starts anew. Without the kill, ``shutdown(wait=False)`` and then the interpreter's
    exit (which joins the pool) let each worker finish its whole (system, seed) job first:
    minutes of stage files written after a Ctrl-C.
    """
    pool.shutdown(wait=False, cancel_futures=True)
    workers = multiprocessing.active_children()  # the pool's: the study starts no other process
    for worker in workers:
        worker.kill()
    deadline = time.monotonic() + wait_s
    for worker in workers:
        worker.join(timeout=max(0.0, deadline - time.monotonic()))


def _finished_stages(root: Path) -> int:
    """How many stage files (references, training records, evaluations, sweeps) ``root`` holds."""
    return sum(1 for pattern in ("*/reference.pt", "*/evaluations/*.json", "*/seed*/*/*.json")
               for _ in root.glob(pattern))


def run_study(cfg: DictConfig) -> dict:
    """Run (or resume) the study the config describes and write its outputs; returns a summary.

    With ``jobs`` > 1 the two shares of every (system, seed) (:data:`SHARES`) run in that many
    worker processes (spawned, one torch thread each by default), the references first; this
    process then reads their stage files and writes the report.
    """
    _validate(cfg)
    began = time.time()
    threads = torch.get_num_threads()
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    root = None
    try:
        root, resumed = _run_directory(cfg)
        # one study process per folder: a second resume of it while the first runs is one line
        with run_lock(root, f"resume={cfg.resume}" if resumed else "run_dir", folder_key="run_dir"):
            return _run(cfg, root, resumed, began)
    except KeyboardInterrupt:
        if root is not None and root.is_dir():
            Stages(root, True, began).log(f"stopped: {_finished_stages(root)} finished stages kept in {root}, the "
                                          f"ones in progress abandoned; resume={root} goes on from them")
        raise
    finally:
        torch.set_num_threads(threads)


def _run(cfg: DictConfig, root: Path, resumed: bool, began: float) -> dict:
    """The study's stages in ``root`` (its lock held), then its report."""
    if not resumed:
        atomic_write_text(root / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    stages = Stages(root, resumed, began)
    common = _common(cfg)
    stages.log(f"study {cfg.size} in {root}{' (resumed)' if resumed else ''}: systems "
               f"{', '.join(cfg.systems)} at training seeds {', '.join(map(str, common.training_seeds))}")
    settings = [_settings(cfg, name) for name in cfg.systems]
    if int(cfg.jobs) > 1:
        _run_in_workers(cfg, root, resumed, began, settings, common.training_seeds)
        stages = Stages(root, True, began)  # every stage is on disk now: read, not recompute
    outcomes = {s.name: [study_system(SystemRun(s, common, stages, seed)) for seed in common.training_seeds]
                for s in settings}
    return _write(cfg, root, stages, outcomes, time.time() - began)


def _write(cfg, root: Path, stages: Stages, outcomes: dict[str, list[SystemOutcome]], wall_s: float) -> dict:
    all_checks: list[Check] = [c for name, per_seed in outcomes.items() for c in seed_checks(per_seed)]
    (root / "tables").mkdir(exist_ok=True)
    t1_md, t1_rows = table1(outcomes)
    tables, t2_rows, b_rows = {"table1": t1_md}, [], []
    for name, per_seed in outcomes.items():
        tables[f"table2_{name}"], rows = table2(per_seed)
        t2_rows += rows
        tables[f"baselines_{name}"], rows = baseline_table(per_seed)
        b_rows += rows
    per_system = lambda kind: "\n".join(f"### {n}\n\n{tables[f'{kind}_{n}']}" for n in outcomes)  # noqa: E731
    for name, md, rows in (("table1", t1_md, t1_rows), ("table2", per_system("table2"), t2_rows),
                           ("baselines", per_system("baselines"), b_rows)):
        atomic_write_text(root / "tables" / f"{name}.md", md)
        atomic_write_text(root / "tables" / f"{name}.csv", csv_text(rows))
        atomic_write_text(root / "tables" / f"{name}.json", json.dumps(rows, indent=1) + "\n")
    atomic_write_text(root / "checks.json", json.dumps([c.__dict__ for c in all_checks], indent=1) + "\n")
    names = []
    for per_seed in outcomes.values():
        for name, figure in figures(per_seed).items():
            atomic_write(root / "figures" / name, lambda handle, f=figure: f.savefig(handle, format="png", dpi=80))
            names.append(name)
    command = cfg.command or "risk-control reproduce"
    markdown = results_markdown(outcomes, all_checks, environment(Path(__file__).resolve().parent), command, wall_s,
                                tables, settings_lines(cfg, outcomes), OmegaConf.to_yaml(cfg, resolve=True))
    atomic_write_text(root / "results.md", markdown)
    for c in all_checks:
        stages.log(c.line())
    if cfg.publish:
        docs = Path(cfg.docs_dir)
        (docs / "figures").mkdir(parents=True, exist_ok=True)
        published = docs / "results.md"  # keeps the sections another command owns (CARRIED_SECTIONS)
        atomic_write_text(published, carry_sections(published.read_text() if published.is_file() else "", markdown,
                                                     CARRIED_SECTIONS))
        for name in names:
            shutil.copyfile(root / "figures" / name, docs / "figures" / name)
        (docs / "tables").mkdir(exist_ok=True)  # every seed's values, behind the mean ± sd cells
        for table in sorted((root / "tables").iterdir()):
            shutil.copyfile(table, docs / "tables" / table.name)
        stages.log(f"published results.md, the tables and {len(names)} figures to {docs}")
    passed = sum(c.passed for c in all_checks)
    stages.log(f"done: {passed} of {len(all_checks)} checks pass at every seed; results in {root / 'results.md'}")
    return {"run_dir": str(root), "checks": all_checks, "passed": passed, "wall_time_s": wall_s}
