"""The study's building blocks (conf/reproduce.yaml): one system's settings, its training
runs (GDA and the two baselines), its evaluations, and the stage files that make a rerun
with ``resume=true`` skip what is done. :mod:`risk_control.reproduce` strings them together.

Stage files, under ``<run>/<system>/``::

    reference.pt                 v_ref, x_ref (float64) and the solve's quality figures
    policies/<key>.pt            each trained policy (risk_control.checkpoint format; its
                                 ``config`` rebuilds it, so scripts/evaluate.py reads it too)
    evaluations/<key>.json       EvaluationResult.to_dict() on the fresh paths
    evaluations/<key>.costs.pt   the fresh-path costs (float32), kept for Fig. 3
    inflation/<key>.json         a list of EvaluationResult.to_dict(), one per inflation
"""
from __future__ import annotations

import io
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from torch import Tensor
from tqdm.auto import tqdm

from .adjoint import fast_rollout
from .baselines import ExactMax, RockafellarUryasev, value_at_risk
from .checkpoint import atomic_write, atomic_write_text, load_checkpoint, save_checkpoint
from .config import ConfigError, build_optimizer, build_system
from .evaluation import EvaluationResult, Interval, evaluate_policy, inflation_sweep
from .gda import GDA
from .gradients import ENGINES, weighted_gradient
from .policy import Policy
from .reference import solve_reference
from .risk import CVaR
from .sde import NoiseSource
from .systems.base import System

CVAR_05 = CVaR(0.05)
METHODS = ("gda", "ru", "exact")


class StudyDiverged(RuntimeError):
    """A training run's path costs became non-finite (a too-large step); the message is one line."""


# ------------------------------------------------------------------ settings
@dataclass
class Common:
    """The study-wide settings (the top level of conf/reproduce.yaml), as plain values."""

    alphas: list[float]
    gamma_alpha: float
    baseline_alpha: float
    inflations: list[float]
    dtype: torch.dtype
    scheme: str
    engine: str               # the gradient engine of every method (weighted_gradient's)
    chunk_size: int | None    # training paths per gradient pass
    training_seed: int
    eval_seed: int
    eval_chunk: int
    eval_engine: str | None   # passed to evaluate_policy(engine=...) when set
    n_trajectories: int
    progress: bool


@dataclass
class Settings:
    """One system's block of conf/reproduce.yaml, as plain values."""

    name: str
    system: dict              # the system node: _target_ and constructor arguments
    optimizer: dict           # the optimizer node (_partial_: true)
    reference_iterations: int
    continuation: list[float]
    n_paths: int
    iterations: int
    lr_feedforward: float | None   # None: the optimizer's lr
    lr_gain: float | None
    lr_decay: float           # the last fraction of a training's iterations over which every lr falls linearly to 0
    beta: float
    gammas: list[float]
    retrain_iterations: int
    retrain_lr_feedforward: float | None   # None: the training step sizes
    retrain_lr_gain: float | None
    threshold_lr: float       # Rockafellar–Uryasev: t's step as a fraction of |t|
    n_eval: int
    inflation_n_eval: int


def resolve_engine(name: str) -> str:
    """``auto``: the adjoint engine where weighted_gradient has it, else reverse mode."""
    if name == "auto":
        return "adjoint" if "adjoint" in ENGINES else "reverse"
    if name not in ENGINES:
        raise ConfigError(f"engine={name!r}; expected auto or one of {', '.join(ENGINES)}")
    return name


def tail_decay(optimizer: torch.optim.Optimizer, iterations: int, fraction: float
               ) -> torch.optim.lr_scheduler.LambdaLR | None:
    """Every group's lr constant, then falling linearly to 0 over the last ``fraction`` of
    ``iterations`` (None when fraction is 0): a constant Adam step keeps kicking the gain near
    the optimum (Astrobee), and a run's last iterate is the policy it hands on."""
    keep = iterations - max(int(round(fraction * iterations)), 0)
    if keep >= iterations:
        return None
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: 1.0 if i < keep else
                                             max(iterations - i, 0) / (iterations - keep))


def gamma_values(values: list, dtype: torch.dtype) -> list[float]:
    """γ list with ``eps`` read as the machine epsilon of ``dtype``."""
    return [float(torch.finfo(dtype).eps) if v == "eps" else float(v) for v in values]


def key_of(method: str, alpha: float, gamma: float = 0.0, inflation: float | None = None) -> str:
    """A policy's file key, e.g. ``gda_a0.05``, ``gda_a0.05_g0.001``, ``retrain_gda_a1_p0.1``."""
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


def result_from_dict(d: dict) -> EvaluationResult:
    """The EvaluationResult that ``to_dict`` wrote (without costs)."""
    iv = lambda key: Interval(**d[key])  # noqa: E731
    return EvaluationResult(
        n_paths=d["n_paths"], seed=d["seed"], inflation=d["inflation"], collisions=d["collisions"],
        collision_rate=iv("collision_rate"), mean_cost=iv("mean_cost"), risk_name=d["risk_name"], risk=iv("risk"),
        cvar_05=iv("cvar_05"), quantiles=dict(d["quantiles"]), costs=None, wall_time_s=d["wall_time_s"],
        start=d.get("start", 0), scheme=d.get("scheme", "euler"))


# ------------------------------------------------------------------ one system
class SystemRun:
    """One system's parts: the systems (run dtype, and float64 for figures), the reference,
    the training scenarios, and the train/evaluate stages over them."""

    def __init__(self, settings: Settings, common: Common, stages: Stages):
        self.s, self.c, self.stages = settings, common, stages
        self.node = OmegaConf.create(settings.system)
        self.system = build_system(self.node, dtype=common.dtype)
        self.plot_system = build_system(self.node)
        self.reference = self._reference()
        self.noise = None  # the N training scenarios (S, N, d), drawn on first use

    def rel(self, *parts: str) -> str:
        return "/".join((self.s.name, *parts))

    def _reference(self) -> dict:
        rel = self.rel("reference.pt")
        if self.stages.done(rel):
            return self.stages.read_tensors(rel)
        began = time.perf_counter()
        ref = solve_reference(self.plot_system, continuation=tuple(self.s.continuation),
                              iterations=self.s.reference_iterations)
        record = {"feedforward": ref.feedforward.double(), "states": ref.states.double(), "cost": ref.cost,
                  "miss_distance": ref.miss_distance, "min_clearance": ref.min_clearance,
                  "min_wall_gap": ref.min_wall_gap, "collision_free": bool(ref.collision_free),
                  "summary": ref.summary(), "wall_time_s": time.perf_counter() - began}
        self.stages.write_tensors(rel, record)
        self.stages.log(f"{self.s.name}: {ref.summary()} ({record['wall_time_s']:.1f} s)")
        return record

    def system_at(self, inflation: float) -> System:
        return self.system if inflation == 0 else self.system.with_obstacles(self.system.obstacles.inflated(inflation))

    def open_loop(self) -> Policy:
        dtype = self.c.dtype
        return Policy(self.reference["feedforward"].to(dtype), self.reference["states"].to(dtype), self.system.horizon)

    # -------------------------------------------------------------- training
    def _optimizer(self, policy: Policy, extra: list[dict] = ()) -> torch.optim.Optimizer:
        groups = policy.parameter_groups(self.s.lr_feedforward, self.s.lr_gain)
        return build_optimizer(OmegaConf.create(self.s.optimizer))(groups + list(extra))

    def train(self, method: str, alpha: float, gamma: float = 0.0, inflation: float | None = None,
              warm: dict | None = None) -> tuple[Policy, dict]:
        """Train (or, resumed, load) one policy; returns it and its training record."""
        key = key_of(method, alpha, gamma, inflation)
        rel = self.rel("policies", f"{key}.pt")
        if self.stages.done(rel):
            record = load_checkpoint(self.stages.root / rel)
            return self._policy(record["policy"]), record["study"]
        if self.noise is None:  # the same N scenarios for every method and inflation
            self.noise = NoiseSource.for_system(self.system, self.c.training_seed).increments(
                0, self.s.n_paths, dtype=self.c.dtype)
        system = self.system_at(inflation or 0.0)
        policy = self._policy(warm["policy"]) if warm else self.open_loop()
        iterations = self.s.retrain_iterations if inflation is not None else self.s.iterations
        began = time.perf_counter()
        record = self._loop(method, system, policy, alpha, gamma, iterations, warm, key)
        record["wall_time_s"] = time.perf_counter() - began
        config = {"system": {**self.s.system, "inflation": float(inflation or 0.0)},
                  "risk": {"_target_": "risk_control.risk.CVaR", "alpha": float(alpha)},
                  "scenarios": {"n_paths": self.s.n_paths, "seed": self.c.training_seed, "scheme": self.c.scheme,
                                "dtype": str(self.c.dtype).removeprefix("torch."), "device": "cpu"},
                  "algorithm": {"method": method, "beta": self.s.beta, "gamma": gamma, "iterations": iterations,
                                "engine": self.c.engine, "warm_start": warm is not None},
                  "optimizer": self.s.optimizer}
        save_checkpoint(self.stages.root / rel, {
            "config": OmegaConf.to_yaml(OmegaConf.create(config)), "system": self.system.name,
            "iteration": iterations, "policy": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
            "optimizer": record.pop("_optimizer"), "zeta": record.pop("_zeta"), "reference": dict(self.reference),
            "history": record["history"],
            "metrics": record["final"], "interrupted": False, "study": record})
        f = record["final"]
        self.stages.log(f"{self.s.name}: trained {key} ({iterations} it) in {record['wall_time_s']:.1f} s; "
                        f"training paths: ρ = {f['risk']:.4g}, CVaR_0.05 = {f['cvar_05']:.4g}, "
                        f"collisions {100 * f['collision_rate']:.3g} %")
        return policy, record

    def _policy(self, state: dict) -> Policy:
        dtype = self.c.dtype
        return Policy(state["feedforward"].to(dtype), state["reference"].to(dtype), self.system.horizon,
                      gain=state["gain"].to(dtype))

    def _loop(self, method: str, system: System, policy: Policy, alpha: float, gamma: float, iterations: int,
              warm: dict | None, key: str) -> dict:
        c, noise, n = self.c, self.noise, self.s.n_paths

        def gradient_oracle(weights: Tensor):
            rollout = weighted_gradient(system, policy, noise, weights, scheme=c.scheme, chunk_size=c.chunk_size,
                                        engine=c.engine)
            bad = int((~torch.isfinite(rollout.costs)).sum())
            if bad:
                raise StudyDiverged(f"{self.s.name} {key}: {bad} of {n} path costs are not finite at iteration "
                                    f"{len(history.get('risk', []))}: the run diverged; try a smaller step "
                                    f"({self.s.name}.optimizer.lr, .lr_gain, .lr_feedforward)")
            return rollout

        def cost_oracle():
            return fast_rollout(system, policy, noise, c.scheme)

        risk, forward, history = CVaR(alpha), 0, {}
        if method == "gda":
            runner = GDA(policy, self._optimizer(policy), risk, n, beta=self.s.beta, gamma=gamma)
            if warm is not None:
                runner.load_state_dict({"zeta": warm["zeta"], "iteration": 0, "optimizer": warm["optimizer"]})
                # the loaded state brings the training step sizes (before any decay); a retraining may set its own
                for group, lr in zip(runner.optimizer.param_groups, (self.s.retrain_lr_feedforward,
                                                                     self.s.retrain_lr_gain)):
                    trained = group.pop("initial_lr", group["lr"])  # a tail decay left lr near 0
                    group["lr"] = trained if lr is None else float(lr)
            step = lambda: runner.step(gradient_oracle)  # noqa: E731
        elif method == "ru":
            costs0 = cost_oracle().costs
            forward += 1
            threshold = torch.tensor(value_at_risk(costs0, alpha), dtype=c.dtype, requires_grad=True)
            optimizer = self._optimizer(policy, [{"params": [threshold]}])
            runner = RockafellarUryasev(policy, optimizer, alpha, threshold, n)

            def step():
                # t's step is relative (a fraction of |t|): the costs fall by orders of magnitude
                # while training (Astrobee: ~5000 → ~40), so no absolute step both tracks and settles
                optimizer.param_groups[-1]["lr"] = self.s.threshold_lr * max(abs(float(threshold.detach())), 1e-12)
                return runner.step(gradient_oracle, cost_oracle)
        elif method == "exact":
            runner = ExactMax(policy, self._optimizer(policy), risk, n)
            step = lambda: runner.step(gradient_oracle, cost_oracle)  # noqa: E731
        else:
            raise ConfigError(f"method={method!r}; expected one of {METHODS}")
        decay = tail_decay(runner.optimizer, iterations, self.s.lr_decay)
        began = time.perf_counter()
        for _ in tqdm(range(iterations), desc=f"{self.s.name} {key}", unit="it", leave=False,
                      disable=not c.progress, dynamic_ncols=True):
            record = step()
            if decay is not None:
                decay.step()
            for name, value in {**record.scalars(), "cvar_05": float(CVAR_05.value(record.costs)),
                                "time_s": time.perf_counter() - began}.items():
                history.setdefault(name, []).append(value)
            forward += getattr(record, "forward_passes", 1) - 1
        final = cost_oracle()
        zeta = runner.zeta if method == "gda" else torch.ones(n, dtype=c.dtype)
        return {"key": key, "method": method, "alpha": alpha, "gamma": gamma, "iterations": iterations,
                "gradient_evaluations": iterations, "forward_passes": forward, "history": history,
                "threshold": float(runner.threshold.detach()) if method == "ru" else None,
                "final": {"risk": float(risk.value(final.costs)), "cvar_05": float(CVAR_05.value(final.costs)),
                          "mean_cost": float(final.costs.mean()),
                          "collision_rate": float(final.collided.double().mean())},
                "_optimizer": runner.optimizer.state_dict(), "_zeta": zeta.detach().cpu()}

    def warm_state(self, key: str) -> dict:
        """Policy, ζ and optimizer state of a trained GDA policy: the warm start of a retraining."""
        record = load_checkpoint(self.stages.root / self.rel("policies", f"{key}.pt"))
        return {"policy": record["policy"], "zeta": record["zeta"].to(self.c.dtype), "optimizer": record["optimizer"]}

    # -------------------------------------------------------------- evaluation
    def _common(self, alpha: float | None) -> dict:
        kw = dict(seed=self.c.eval_seed, chunk_size=self.c.eval_chunk, scheme=self.c.scheme,
                  risk=CVaR(alpha) if alpha is not None else None, progress=self.c.progress)
        if self.c.eval_engine:
            kw["engine"] = self.c.eval_engine
        return kw

    def evaluate(self, key: str, policy: Policy, alpha: float | None, *, inflation: float = 0.0,
                 n_paths: int | None = None, keep_costs: bool = False) -> EvaluationResult:
        """Evaluate (or, resumed, load) ``policy`` on fresh paths; ``keep_costs`` stores the costs too."""
        rel = self.rel("evaluations", f"{key}.json")
        n_paths = n_paths or self.s.n_eval
        costs_rel = rel.replace(".json", ".costs.pt")
        if self.stages.done(rel) and (not keep_costs or self.stages.done(costs_rel)):
            result = result_from_dict(self.stages.read_json(rel))
            if keep_costs:
                result.costs = self.stages.read_tensors(costs_rel)
            return result
        result = evaluate_policy(self.system_at(inflation), policy, n_paths=n_paths, keep_costs=keep_costs,
                                 **self._common(alpha))
        if keep_costs:
            self.stages.write_tensors(costs_rel, result.costs)
        self.stages.write_json(rel, result.to_dict())
        self.stages.log(f"{self.s.name}: evaluated {key} on {n_paths:,} fresh paths (obstacles "
                        f"+{100 * inflation:g}%) in {result.wall_time_s:.1f} s: collisions "
                        f"{100 * result.collision_rate.estimate:.3g} %, CVaR_0.05 {result.cvar_05.estimate:.4g}")
        return result

    def sweep(self, key: str, policy: Policy, alpha: float) -> list[EvaluationResult]:
        """The fixed policy against every inflation (common random numbers), or its stage file."""
        rel = self.rel("inflation", f"{key}.json")
        if self.stages.done(rel):
            return [result_from_dict(d) for d in self.stages.read_json(rel)]
        began = time.perf_counter()
        results = inflation_sweep(self.system, policy, self.c.inflations, n_paths=self.s.inflation_n_eval,
                                  keep_costs=False, **self._common(alpha))
        self.stages.write_json(rel, [r.to_dict() for r in results])
        self.stages.log(f"{self.s.name}: inflation sweep of {key} ({len(results)} levels x "
                        f"{self.s.inflation_n_eval:,} paths) in {time.perf_counter() - began:.1f} s")
        return results
