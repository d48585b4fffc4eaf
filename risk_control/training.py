"""The training loop: config → parts → GDA iterations → TensorBoard logs and checkpoints.

:func:`train` is a plain function of a composed config (conf/train.yaml);
``scripts/train.py`` only wraps it with ``@hydra.main``. It is the only place
that writes files during training, all under ``cfg.output_dir``::

    <run>/tb/                     TensorBoard: train/* scalars every iteration,
                                  cost and ζ histograms, figures, config, hparams
    <run>/checkpoints/last.pt     every logging.checkpoint_every iterations, and on Ctrl-C
    <run>/checkpoints/final.pt    at the end (format: risk_control.checkpoint)

Data flow: the reference (v_ref, x_ref) is solved once in float64 on the CPU;
the policy starts at (v_ref, Λ = 0); the N training scenarios (S, N, d) are
drawn once in the run's dtype and device, keyed by (seed, path); each iteration
is one ``GDA.step`` whose oracle is :func:`weighted_gradient` on those scenarios.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams
from tqdm.auto import tqdm

from .checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .config import ConfigError, Parts, build_parts, validate
from .gda import GDA, GDAStep
from .gradients import weighted_gradient
from .policy import Policy
from .reference import solve_reference
from .sde import NoiseSource, simulate

SCALARS = ("grad_norm", "step_norm", "risk", "objective", "mean_cost", "collision_rate",
           "zeta_max", "zeta_at_upper")


class TrainingDiverged(RuntimeError):
    """The path costs became non-finite (a too-large step); the message is one line."""


@dataclass
class TrainResult:
    """What a run produced. ``final`` holds the final policy's figures on the training paths."""

    run_dir: Path
    checkpoint: Path | None          # final.pt, or last.pt when interrupted (None if nothing to save)
    iterations: int                  # GDA iterations done
    final: dict[str, float]          # risk, mean_cost, collision_rate of u_final on the N training paths
    history: dict[str, list[float]]  # GDAStep.scalars() per iteration
    reference: dict                  # miss_distance, min_clearance, ... of the reference solve
    interrupted: bool = False
    wall_time_s: float = 0.0
    labels: dict = field(default_factory=dict)  # system, risk, n_paths, dtype, device

    def summary(self) -> str:
        """One paragraph: what ran, the final figures and where the outputs went."""
        if not self.final:
            return (f"Interrupted before the first iteration; outputs in {self.run_dir}, "
                    f"checkpoint {self.checkpoint or 'none'}.")
        f, r, lab = self.final, self.reference, self.labels
        head = "Interrupted" if self.interrupted else "Trained"
        return (f"{head} {lab.get('system')} under {lab.get('risk')} for {self.iterations} GDA iterations "
                f"(N={lab.get('n_paths')} paths, {lab.get('dtype')}, {lab.get('device')}) in "
                f"{self.wall_time_s:.1f} s. Final policy on the training paths: ρ(J) = {f['risk']:.4g}, "
                f"mean cost {f['mean_cost']:.4g}, collision rate {100 * f['collision_rate']:.3g} %. "
                f"Reference: terminal miss {r['miss_distance']:.3g} m, min clearance {r['min_clearance']:.3f} r"
                f"{'' if r['collision_free'] else ' (COLLIDES)'}. Outputs in {self.run_dir}: TensorBoard logs "
                f"in tb/ (tensorboard --logdir {self.run_dir / 'tb'}), checkpoint "
                f"{self.checkpoint if self.checkpoint else 'none'}. Evaluate on fresh paths with: "
                f"python scripts/evaluate.py checkpoint={self.run_dir}")


def _reference_record(ref) -> dict:
    return {"feedforward": ref.feedforward.detach().cpu().double(), "states": ref.states.detach().cpu().double(),
            "cost": float(ref.cost), "miss_distance": float(ref.miss_distance),
            "min_clearance": float(ref.min_clearance), "min_wall_gap": float(ref.min_wall_gap),
            "collision_free": bool(ref.collision_free)}


def _hparam_dict(cfg: DictConfig, parts: Parts) -> dict:
    """The swept-over settings as flat primitives: the HParams tab's columns."""
    flat = {"system": parts.system.name, "risk": repr(parts.risk), "optimizer": cfg.optimizer._target_}
    for group in ("risk", "algorithm", "scenarios"):
        for key, value in OmegaConf.to_container(cfg[group], resolve=True).items():
            if not key.startswith("_"):
                flat[f"{group}.{key}"] = value if isinstance(value, (int, float, str, bool)) else str(value)
    flat["system.steps"] = int(cfg.system.steps)
    return flat


class _Run:
    """The live state of one training run and the writes it makes."""

    def __init__(self, cfg: DictConfig, parts: Parts, run_dir: Path, writer: SummaryWriter,
                 reference: dict, resume: dict | None):
        self.cfg, self.parts, self.run_dir, self.writer, self.reference = cfg, parts, run_dir, writer, reference
        self.config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
        system, dtype, device = parts.train_system, parts.dtype, parts.device
        n_paths = int(cfg.scenarios.n_paths)
        self.policy = Policy(reference["feedforward"].to(dtype=dtype, device=device),
                             reference["states"].to(dtype=dtype, device=device), system.horizon)
        self.noise = NoiseSource.for_system(system, int(cfg.scenarios.seed)).increments(
            0, n_paths, dtype=dtype, device=device)
        self.gda = GDA(self.policy, parts.optimizer(self.policy.parameters()), parts.risk, n_paths,
                       beta=float(cfg.algorithm.beta), gamma=float(cfg.algorithm.gamma))
        self.history: dict[str, list[float]] = {k: [] for k in SCALARS}
        self.metrics: dict[str, float] = {}
        if resume is not None:
            self.policy.load_state_dict({k: v.to(dtype=dtype, device=device) for k, v in resume["policy"].items()})
            self.gda.load_state_dict({"zeta": resume["zeta"], "iteration": resume["iteration"],
                                      "optimizer": resume["optimizer"]})
            self.history = {k: list(resume.get("history", {}).get(k, [])) for k in SCALARS}
            if "rng" in resume:
                restore_rng_state(resume["rng"])

    def oracle(self, weights: Tensor):
        a, s = self.cfg.algorithm, self.cfg.scenarios
        rollout = weighted_gradient(self.parts.train_system, self.policy, self.noise, weights, scheme=s.scheme,
                                    chunk_size=a.chunk_size, engine=a.engine)
        finite = torch.isfinite(rollout.costs)
        if not bool(finite.all()):
            raise TrainingDiverged(f"iteration {self.gda.iteration}: {int((~finite).sum())} of {finite.numel()} path "
                                   f"costs are not finite, the run diverged; try a smaller algorithm.eta "
                                   f"(now {a.eta}); the last good state is in checkpoints/last.pt, if any")
        return rollout

    def log_step(self, step: GDAStep) -> None:
        for key, value in step.scalars().items():
            self.writer.add_scalar(f"train/{key}", value, step.iteration)
            self.history[key].append(value)
        if step.iteration % int(self.cfg.logging.interval) == 0:
            self.writer.add_histogram("train/costs", step.costs.cpu(), step.iteration)
            self.writer.add_histogram("train/zeta", step.zeta.cpu(), step.iteration)

    def log_figures(self, costs: Tensor, global_step: int) -> None:
        from . import plots  # matplotlib only once a figure is due

        n = min(int(self.cfg.logging.n_trajectories), self.noise.shape[1])
        system64 = self.parts.system
        title = f"{system64.name}, {self.parts.risk!r}, iteration {global_step}"
        if n > 0:
            with torch.no_grad():
                states = simulate(self.parts.train_system, self.policy, self.noise[:, :n],
                                  scheme=self.cfg.scenarios.scheme, keep_states=True).states
            self.writer.add_figure("figures/trajectories", plots.trajectories_figure(
                system64, states.cpu().double(), reference=self.reference["states"], title=title), global_step)
        positive = costs[costs > 0].cpu()
        if positive.numel() > 1:
            self.writer.add_figure("figures/cost_density", plots.cost_density_figure(
                {"training paths": positive}, title=title), global_step)

    def evaluate_training_paths(self) -> dict[str, float]:
        """ρ, mean cost and collision rate of the current policy on the N training paths."""
        chunk = self.cfg.algorithm.chunk_size or self.noise.shape[1]
        costs, hits = [], []
        with torch.no_grad():
            for lo in range(0, self.noise.shape[1], chunk):
                roll = simulate(self.parts.train_system, self.policy, self.noise[:, lo:lo + chunk],
                                scheme=self.cfg.scenarios.scheme)
                costs.append(roll.costs)
                hits.append(roll.collided)
        self.final_costs = torch.cat(costs)
        return {"risk": float(self.parts.risk.value(self.final_costs)), "mean_cost": float(self.final_costs.mean()),
                "collision_rate": float(torch.cat(hits).double().mean())}

    def save(self, name: str, interrupted: bool = False) -> Path:
        gda_state = self.gda.state_dict()
        path = self.run_dir / "checkpoints" / name
        save_checkpoint(path, {
            "config": self.config_yaml, "system": self.parts.system.name, "iteration": gda_state["iteration"],
            "policy": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
            "optimizer": gda_state["optimizer"], "zeta": gda_state["zeta"].detach().cpu(),
            "reference": self.reference, "rng": capture_rng_state(), "history": self.history,
            "metrics": dict(self.metrics), "interrupted": interrupted,
        })
        return path

    def log_hparams(self, cfg: DictConfig, final: dict[str, float], global_step: int) -> None:
        metrics = {f"hparams/{k}": v for k, v in final.items()}
        metrics["hparams/reference_miss"] = self.reference["miss_distance"]
        for summary in hparams(_hparam_dict(cfg, self.parts), metrics):
            self.writer.file_writer.add_summary(summary, global_step)
        for key, value in metrics.items():  # the HParams tab reads metrics from scalars of these tags
            self.writer.add_scalar(key, value, global_step)


def _check_resume(cfg: DictConfig, parts: Parts, resume: dict) -> None:
    old = OmegaConf.create(resume["config"])
    if resume["system"] != parts.system.name:
        raise ConfigError(f"resume={cfg.resume}: the checkpoint's system is {resume['system']!r}, "
                          f"the config's is {parts.system.name!r}")
    for key in ("scenarios.n_paths", "scenarios.seed", "system.steps"):
        if OmegaConf.select(old, key) != OmegaConf.select(cfg, key):
            raise ConfigError(f"resume={cfg.resume}: {key}={OmegaConf.select(cfg, key)} differs from the "
                              f"checkpoint's {OmegaConf.select(old, key)}; a resumed run keeps its scenarios")


def train(cfg: DictConfig) -> TrainResult:
    """Run GDA as the config says; returns a :class:`TrainResult`. Raises ConfigError on bad input.

    Ctrl-C (KeyboardInterrupt) stops cleanly: ``last.pt`` is written, the
    TensorBoard writer closed, and the result has ``interrupted=True``.
    """
    validate(cfg)
    threads = torch.get_num_threads()
    if cfg.logging.num_threads:
        torch.set_num_threads(int(cfg.logging.num_threads))
    try:
        return _train(cfg)
    finally:
        torch.set_num_threads(threads)  # the thread count is process-wide: give the caller's back


def _train(cfg: DictConfig) -> TrainResult:
    began = time.perf_counter()
    parts = build_parts(cfg)
    resume = load_checkpoint(cfg.resume) if cfg.get("resume") else None
    if resume is not None:
        _check_resume(cfg, parts, resume)
    run_dir = Path(cfg.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    labels = {"system": parts.system.name, "risk": repr(parts.risk), "n_paths": int(cfg.scenarios.n_paths),
              "dtype": cfg.scenarios.dtype, "device": str(parts.device)}
    writer = SummaryWriter(log_dir=str(run_dir / "tb"))
    run: _Run | None = None
    reference: dict = {}
    final: dict[str, float] = {}
    checkpoint: Path | None = None
    interrupted = False
    try:
        writer.add_text("config", f"```yaml\n{OmegaConf.to_yaml(cfg, resolve=True)}```")
        if resume is not None:
            reference = resume["reference"]
        else:
            ref = solve_reference(parts.system, continuation=tuple(float(s) for s in cfg.reference.continuation),
                                  iterations=int(cfg.reference.iterations))
            reference = _reference_record(ref)
        for key in ("miss_distance", "min_clearance", "min_wall_gap", "cost"):
            writer.add_scalar(f"reference/{key}", reference[key], 0)
        run = _Run(cfg, parts, run_dir, writer, reference, resume)
        total = int(cfg.algorithm.iterations)
        log = cfg.logging
        with tqdm(total=total, initial=min(run.gda.iteration, total), disable=not log.progress, desc="GDA",
                  unit="it", dynamic_ncols=True) as bar:
            while run.gda.iteration < total:
                step = run.gda.step(run.oracle)
                run.log_step(step)
                done = run.gda.iteration
                run.metrics = step.scalars()
                if log.figure_every and done % int(log.figure_every) == 0 and done < total:
                    run.log_figures(step.costs, done)
                if log.checkpoint_every and done % int(log.checkpoint_every) == 0:
                    checkpoint = run.save("last.pt")
                bar.set_postfix_str(f"ρ(J)={step.risk:.4g} |g|={step.grad_norm:.3g} "
                                    f"coll={100 * step.collision_rate:.2f}%", refresh=False)
                bar.update(1)
        final = run.evaluate_training_paths()
        run.metrics = dict(final)
        for key, value in final.items():
            writer.add_scalar(f"final/{key}", value, run.gda.iteration)
        run.log_figures(run.final_costs, run.gda.iteration)
        if run.history["grad_norm"]:
            from . import plots

            writer.add_figure("figures/gradient_norm", plots.gradient_norm_figure(
                {f"γ = {float(cfg.algorithm.gamma):g}": run.history["grad_norm"]}), run.gda.iteration)
        run.log_hparams(cfg, final, run.gda.iteration)
        checkpoint = run.save("final.pt")
    except KeyboardInterrupt:
        interrupted = True
        if run is not None:
            final = {k: run.metrics[k] for k in ("risk", "mean_cost", "collision_rate") if k in run.metrics}
            checkpoint = run.save("last.pt", interrupted=True)
    finally:
        writer.close()
    return TrainResult(run_dir=run_dir, checkpoint=checkpoint, iterations=run.gda.iteration if run else 0,
                       final=final, history=run.history if run else {}, interrupted=interrupted,
                       reference={k: v for k, v in reference.items() if not isinstance(v, Tensor)},
                       wall_time_s=time.perf_counter() - began, labels=labels)
