"""The study's building blocks (conf/reproduce.yaml): one system's settings, its training runs
at one training seed, its evaluations, and the stage files that make a rerun with
``resume=true`` skip what is done. :mod:`risk_control.study.reproduce` strings them together.

Every policy, the baselines and the warm-started retrainings included, is trained by
:func:`risk_control.training.loop.train` on a config composed from conf/train.yaml, exactly as
``python scripts/train.py experiment=<system>_cvar risk.alpha=<α> scenarios.seed=<seed>``
would compose it (plus logging keys, which change no number): the study has no training
loop of its own, and the command line reproduces any of its policies.

Stage files, under ``<run>/<system>/``::

    reference.pt                        v_ref, x_ref (float64) and the solve's figures, shared by every seed
    evaluations/open_loop.json          the open loop on the fresh paths (it has no training seed)
    seed<s>/runs/<key>/                 a training run: tb/, checkpoints/final.pt (scripts/evaluate.py reads it)
    seed<s>/trainings/<key>.json        its record: history, wall times, final figures, convergence
    seed<s>/evaluations/<key>.json      EvaluationResult.to_dict() on the fresh paths
    seed<s>/evaluations/<key>.costs.pt  the fresh-path costs (float32), kept for Fig. 3
    seed<s>/inflation/<key>.json        a list of EvaluationResult.to_dict(), one per inflation
"""
from __future__ import annotations

import io
import json
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tqdm.auto import tqdm

from ..config.builders import build_system, resolve_dtype
from ..errors import CheckpointError
from ..io.atomic import atomic_write, atomic_write_text
from ..io.checkpoint import load_checkpoint
from ..errors import ConfigError
from ..config.compose import compose_train
from ..config.resume import override
from ..training.safeguard import TrainingDiverged
from ..training.loop import train
from ..training.start import reference_record, solve_config_reference
from ..evaluation import EvaluationResult, evaluate_policy, inflation_sweep
from ..policy import Policy
from ..risk import CVaR
from ..systems.base import System

METHODS = ("gda", "ru", "exact")
# Logging keys of every study run: no number depends on them (quiet, no periodic files).
QUIET = ("logging.progress=false", "logging.figure_every=null", "logging.checkpoint_every=0",
         "logging.n_trajectories=0", "logging.num_threads=null")


class StudyDiverged(RuntimeError):
    """A training run diverged (a too-large step with no recovery left); the message is one line."""


# ------------------------------------------------------------------ settings
@dataclass
class Common:
    """The study-wide settings (the top level of conf/reproduce.yaml), as plain values."""

    alphas: list[float]
    gamma_alpha: float
    baseline_alpha: float
    inflations: list[float]
    training_seeds: list[int]
    gamma_seeds: int          # how many of training_seeds (the first) also train the γ variants of Fig. 1
    eval_seed: int
    eval_chunk: int
    n_trajectories: int
    progress: bool


@dataclass
class Settings:
    """One system's block of conf/reproduce.yaml, as plain values."""

    name: str
    experiment: str           # conf/experiment/<experiment>.yaml: the system, risk, α and N
    train: list[str]          # further conf/train.yaml overrides for every policy of the system
    retrain: list[str]        # overrides of the warm-started retraining on inflated obstacles
    gammas: list[Any]         # at gamma_alpha; "eps": the dtype's machine epsilon
    n_eval: int
    inflation_n_eval: int

    def overrides(self, seed: int | None = None) -> list[str]:
        seed_part = [] if seed is None else [f"scenarios.seed={seed}"]
        return [f"experiment={self.experiment}", *self.train, *seed_part]

    def config(self, seed: int | None = None, *extra: str) -> DictConfig:
        """The composed training config of this system (at ``seed``), with ``extra`` overrides."""
        return compose_train([*self.overrides(seed), "output_dir=unused", *extra])


def extra_forward_passes(method: str, cfg: DictConfig, iterations: int) -> int:
    """The simulations without gradient a run made beside its gradient evaluations: RU's one
    placing t_0, and, where the engine cannot weigh by the costs of its own sweep (any but the
    adjoint over all paths at once), a baseline's forward pass before each gradient."""
    if method == "gda":
        return 0
    chunk = cfg.algorithm.get("chunk_size")
    one_sweep = cfg.algorithm.engine == "adjoint" and (chunk is None or chunk >= cfg.scenarios.n_paths)
    return int(method == "ru") + (0 if one_sweep else iterations)


def gamma_values(values: list, dtype: torch.dtype) -> list[float]:
    """γ list with ``eps`` read as the machine epsilon of ``dtype``."""
    return [float(torch.finfo(dtype).eps) if v == "eps" else float(v) for v in values]


def key_of(method: str, alpha: float, gamma: float = 0.0, inflation: float | None = None) -> str:
    """A policy's key, e.g. ``gda_a0.05``, ``gda_a0.05_g0.001``, ``retrain_gda_a1_p0.1``."""
    key = f"{method}_a{alpha:g}" + (f"_g{gamma:.3g}" if gamma else "")
    return key if inflation is None else f"retrain_{key}_p{inflation:g}"


# ------------------------------------------------------------------ stage files
class Stages:
    """The run directory's stage files, and the one-line progress log (elapsed time first)."""

    def __init__(self, root: Path, resume: bool, began: float | None = None):
        """``began``: the study's start, ``time.time()`` (wall clock: worker processes share it)."""
        self.root, self.resume, self.began = Path(root), resume, time.time() if began is None else began

    def log(self, text: str) -> None:
        tqdm.write(f"[{time.time() - self.began:7.1f} s] {text}", file=sys.stderr)

    def done(self, rel: str) -> bool:
        return self.resume and (self.root / rel).is_file()

    def write_json(self, rel: str, payload: Any) -> None:
        atomic_write_text(self.root / rel, json.dumps(payload, indent=1) + "\n")

    def read_json(self, rel: str) -> Any:
        return json.loads((self.root / rel).read_text())

    def write_tensors(self, rel: str, payload: Any) -> None:
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        atomic_write(self.root / rel, lambda handle: handle.write(buffer.getvalue()))

    def read_tensors(self, rel: str) -> Any:
        return torch.load(self.root / rel, weights_only=True)


def solve_system_reference(settings: Settings, stages: Stages) -> dict:
    """The system's reference (solved once for every seed), or its stage file."""
    rel = f"{settings.name}/reference.pt"
    if stages.done(rel) or (stages.root / rel).is_file():
        return stages.read_tensors(rel)
    cfg = settings.config()
    began = time.perf_counter()
    ref = solve_config_reference(cfg)
    record = {**reference_record(ref), "summary": ref.summary(), "wall_time_s": time.perf_counter() - began}
    stages.write_tensors(rel, record)
    stages.log(f"{settings.name}: {ref.summary()} ({record['wall_time_s']:.1f} s)")
    return record


# ------------------------------------------------------------------ one system at one seed
class SystemRun:
    """One system at one training seed: its systems (run dtype, and float64 for figures), the
    shared reference, and the train/evaluate stages."""

    def __init__(self, settings: Settings, common: Common, stages: Stages, seed: int):
        self.s, self.c, self.stages, self.seed = settings, common, stages, int(seed)
        self.cfg = settings.config(self.seed)
        self.dtype = resolve_dtype(self.cfg.scenarios.dtype)
        self.scheme = str(self.cfg.scenarios.scheme)
        self.system = build_system(self.cfg.system, dtype=self.dtype)
        self.plot_system = build_system(self.cfg.system)
        self.reference = solve_system_reference(settings, stages)
        self.gammas = gamma_values(settings.gammas, self.dtype)

    def rel(self, *parts: str) -> str:
        return "/".join((self.s.name, f"seed{self.seed}", *parts))

    def system_at(self, inflation: float) -> System:
        return self.system if inflation == 0 else self.system.inflated(inflation)

    def open_loop(self) -> Policy:
        ref = self.reference
        return Policy(ref["feedforward"].to(self.dtype), ref["states"].to(self.dtype), self.system.horizon)

    def _policy(self, state: dict) -> Policy:
        return Policy.from_state(state, self.system.horizon, self.dtype)

    # -------------------------------------------------------------- training
    def run_dir(self, key: str) -> Path:
        return self.stages.root / self.rel("runs", key)

    def train(self, method: str, alpha: float, gamma: float = 0.0, inflation: float | None = None,
              warm: str | None = None) -> tuple[Policy, dict]:
        """Train (or, resumed, load) one policy through the trainer; returns it and its record.
        ``warm``: the key of the trained policy a retraining starts from."""
        key = key_of(method, alpha, gamma, inflation)
        rel = self.rel("trainings", f"{key}.json")
        final = self.run_dir(key) / "checkpoints" / "final.pt"
        if self.stages.done(rel) and final.is_file():
            return self._policy(load_checkpoint(final)["policy"]), self.stages.read_json(rel)
        if self.run_dir(key).exists():  # a killed attempt: start it again from nothing
            shutil.rmtree(self.run_dir(key))
        extra = [f"risk.alpha={alpha}", f"algorithm.gamma={gamma!r}", f"algorithm.method={method}"]
        if inflation is not None:
            warm_file = self.run_dir(warm) / "checkpoints" / "final.pt"
            extra += [*self.s.retrain, f"system.inflation={inflation}", override("warm_start", warm_file)]
        cfg = self.s.config(self.seed, *extra, *QUIET, override("output_dir", self.run_dir(key)))  # any path
        try:
            result = train(cfg, reference=self.reference)
        except (TrainingDiverged, ConfigError, CheckpointError) as error:  # one line naming the run
            raise StudyDiverged(f"{self.s.name} seed {self.seed} {key}: {error}") from None
        if result.interrupted:  # a signal stopped it mid-run: no finished stage (resume trains it anew)
            raise KeyboardInterrupt(result.stop_signal or signal.SIGINT)
        iterations = result.iterations
        record = {"key": key, "method": method, "alpha": alpha, "gamma": gamma, "seed": self.seed,
                  "iterations": iterations, "gradient_evaluations": result.gradient_evaluations,
                  "forward_passes": extra_forward_passes(method, cfg, iterations),
                  "history": {**result.history, "time_s": result.times}, "final": result.final,
                  "start": result.start, "wall_time_s": result.wall_time_s, "recoveries": result.recoveries,
                  "returned_iteration": result.best_iteration,
                  "convergence": result.convergence.to_dict() if result.convergence else None,
                  "overrides": [*self.s.overrides(self.seed), *extra]}
        self.stages.write_json(rel, record)
        f = result.final
        self.stages.log(f"{self.s.name} seed {self.seed}: trained {key} ({iterations} it"
                        f"{', converged' if result.convergence and result.convergence.converged else ''}) in "
                        f"{result.wall_time_s:.1f} s; training paths: ρ = {f['risk']:.4g}, "
                        f"CVaR_0.05 = {f['cvar_05']:.4g}, collisions {100 * f['collision_rate']:.3g} %")
        return self._policy(load_checkpoint(final)["policy"]), record

    # -------------------------------------------------------------- evaluation
    def _common(self, alpha: float | None) -> dict:
        return dict(seed=self.c.eval_seed, chunk_size=self.c.eval_chunk, scheme=self.scheme,
                    risk=CVaR(alpha) if alpha is not None else None, progress=self.c.progress)

    def evaluate(self, key: str, policy: Policy, alpha: float | None, *, inflation: float = 0.0,
                 n_paths: int | None = None, keep_costs: bool = False, rel: str | None = None) -> EvaluationResult:
        """Evaluate (or, resumed, load) ``policy`` on fresh paths; ``keep_costs`` stores the costs too."""
        rel = rel or self.rel("evaluations", f"{key}.json")
        n_paths = n_paths or self.s.n_eval
        costs_rel = rel.replace(".json", ".costs.pt")
        if self.stages.done(rel) and (not keep_costs or self.stages.done(costs_rel)):
            result = EvaluationResult.from_dict(self.stages.read_json(rel))
            if keep_costs:
                result.costs = self.stages.read_tensors(costs_rel)
            return result
        result = evaluate_policy(self.system_at(inflation), policy, n_paths=n_paths, keep_costs=keep_costs,
                                 **self._common(alpha))
        if keep_costs:
            self.stages.write_tensors(costs_rel, result.costs)
        self.stages.write_json(rel, result.to_dict())
        self.stages.log(f"{self.s.name} seed {self.seed}: evaluated {key} on {n_paths:,} fresh paths (obstacles "
                        f"+{100 * inflation:g}%) in {result.wall_time_s:.1f} s: collisions "
                        f"{100 * result.collision_rate.estimate:.3g} %, CVaR_0.05 {result.cvar_05.estimate:.4g}")
        return result

    def evaluate_open_loop(self) -> EvaluationResult:
        """The open loop has no training seed: one evaluation per system, made once (by the first
        seed, or by the workers' reference wave) and read back at every other seed."""
        rel = f"{self.s.name}/evaluations/open_loop.json"
        if (self.stages.root / rel).is_file():  # written whole (atomically) by this run or the resumed one
            return EvaluationResult.from_dict(self.stages.read_json(rel))
        return self.evaluate("open_loop", self.open_loop(), None, rel=rel)

    def sweep(self, key: str, policy: Policy, alpha: float) -> list[EvaluationResult]:
        """The fixed policy against every inflation (common random numbers), or its stage file."""
        rel = self.rel("inflation", f"{key}.json")
        if self.stages.done(rel):
            return [EvaluationResult.from_dict(entry) for entry in self.stages.read_json(rel)]
        began = time.perf_counter()
        results = inflation_sweep(self.system, policy, self.c.inflations, n_paths=self.s.inflation_n_eval,
                                  keep_costs=False, **self._common(alpha))
        self.stages.write_json(rel, [r.to_dict() for r in results])
        self.stages.log(f"{self.s.name} seed {self.seed}: inflation sweep of {key} ({len(results)} levels x "
                        f"{self.s.inflation_n_eval:,} paths) in {time.perf_counter() - began:.1f} s")
        return results
