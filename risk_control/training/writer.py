"""Rank 0's writes of one training run: its TensorBoard record and its checkpoints.

:class:`RunWriter` opens the run folder and its TensorBoard writer, writes the checkpoints
(``checkpoints/last.pt`` and ``final.pt``, flushing TensorBoard first) and closes the writer;
:class:`TensorBoardLog` is what TensorBoard shows.

Per iteration: every :class:`~risk_control.algorithms.gda.GDAStep` scalar, the best risk and the step
size; histograms of the costs and of ζ every ``logging.interval`` iterations. Every
``logging.figure_every`` iterations and at the end: the trajectories (a light sample with the
costliest of the 5 % tail on top), the cost density and tail, v(t) with the gain, and the gain over time. At the
end: the final figures, the convergence verdict, the gradient norm and the HParams summary. With
``logging.figure_every`` null, no figure at all (drawing them costs about a second per run).

Every rank makes the same calls: the histograms and figures gather every rank's shard first (a
collective), and on ranks other than 0 (``writer`` None) nothing is written.
"""
from __future__ import annotations

import re
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

from ..algorithms.gda import GDAStep
from ..algorithms.schedule import Verdict
from ..config.builders import Parts
from ..evaluation import tail_indices
from ..io.atomic import remove_stale_temporaries
from ..io.checkpoint import capture_rng_state, non_finite_entries, save_checkpoint
from ..io.record import Checkpoint
from ..io.run_folder import make_run_dir
from ..policy import Policy
from ..risk import Communicator
from ..simulation import simulate
from ..simulation.reference import Reference
from .safeguard import shard_method_state
from .state import TrainingState

__all__ = ["RunWriter", "TensorBoardLog", "hparam_dict", "checkpoint_payload", "quiet_writer_thread"]



def hparam_dict(cfg: DictConfig, parts: Parts) -> dict:
    """The swept-over settings as flat primitives: the HParams tab's columns."""
    flat = {"system": parts.system.name, "risk": repr(parts.risk), "optimizer": cfg.optimizer._target_}
    for group in ("risk", "algorithm", "scenarios"):
        for key, value in OmegaConf.to_container(cfg[group], resolve=True).items():
            if not key.startswith("_"):
                flat[f"{group}.{key}"] = value if isinstance(value, (int, float, str, bool)) else str(value)
    flat["system.steps"] = int(cfg.system.steps)
    return flat


class TensorBoardLog:
    """What a training run writes to TensorBoard; ``writer`` is None on every rank but 0."""

    def __init__(self, writer: SummaryWriter | None, cfg: DictConfig, parts: Parts, reference: Reference,
                 record: dict, comm: Communicator):
        """``record``: the reference as the checkpoint stores it (the keys an older solve wrote)."""
        self.writer, self.cfg, self.parts, self.reference, self.comm = writer, cfg, parts, reference, comm
        self.record = record

    def start(self, resumed_at: int | None) -> None:
        """The config as text and, on a fresh run, the reference solve's figures. A resumed run
        writes the config at the resumed step: step 0's entries from the first leg stand."""
        if self.writer is None:
            return
        self.writer.add_text("config", f"```yaml\n{OmegaConf.to_yaml(self.cfg, resolve=True)}```",
                             0 if resumed_at is None else resumed_at)
        if resumed_at is None:
            for key in ("miss_distance", "min_clearance", "min_wall_gap", "cost"):
                self.writer.add_scalar(f"reference/{key}", getattr(self.reference, key), 0)
            for key in ("gradient_norm", "initial_gradient_norm", "iterations", "converged"):  # the solve's test
                if key in self.record:
                    self.writer.add_scalar(f"reference/{key}", float(getattr(self.reference, key)), 0)

    def step(self, step: GDAStep, scalars: dict[str, float], best_risk: float, lr: float) -> None:
        """Iteration ``step.iteration``'s scalars, and its histograms when they are due."""
        if self.writer is not None:
            for key, value in scalars.items():
                self.writer.add_scalar(f"train/{key}", value, step.iteration)
            self.writer.add_scalar("train/best_risk", best_risk, step.iteration)
            self.writer.add_scalar("train/lr", lr, step.iteration)
        if step.iteration % int(self.cfg.logging.interval) == 0:
            costs, zeta = self.comm.all_gather(step.costs), self.comm.all_gather(step.zeta)  # every rank's shard
            if self.writer is not None:
                self.writer.add_histogram("train/costs", costs.cpu(), step.iteration)
                self.writer.add_histogram("train/zeta", zeta.cpu(), step.iteration)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def recovery(self, recoveries: int, iteration: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar("train/recoveries", recoveries, iteration)

    def figures(self, policy: Policy, noise: Tensor, costs: Tensor, global_step: int) -> None:
        """Figures of ``policy`` now; ``noise`` and ``costs`` are this rank's training paths."""
        costs = self.comm.all_gather(costs)
        if self.writer is None:
            return
        from .. import figures as plots  # matplotlib only once a figure is due

        # rank 0's shard starts at path 0, so these are paths 0..n-1 whatever the number of ranks
        n = min(int(self.cfg.logging.n_trajectories), noise.shape[1])
        system64 = self.parts.system
        title = f"{system64.name}, {self.parts.risk!r}, iteration {global_step}"
        if n > 0:  # a light sample, and the costliest of the 5 % tail on top (this rank's paths)
            worst = tail_indices(costs[:noise.shape[1]])
            with torch.no_grad():
                states, tail = (simulate(self.parts.train_system, policy, dw, scheme=self.cfg.scenarios.scheme,
                                         keep_states=True).states for dw in (noise[:, :n], noise[:, worst]))
            self.writer.add_figure("figures/trajectories", plots.trajectories_figure(
                system64, states.cpu().double(), reference=self.reference.states, title=title,
                tail=tail.cpu().double(), tail_label=f"the {worst.numel()} costliest training paths"), global_step)
        positive = costs[costs > 0].cpu()
        if positive.numel() > 1:
            self.writer.add_figure("figures/cost_density", plots.cost_density_figure(
                {"training paths": positive}, title=title), global_step)
        if positive.numel() == costs.numel() and positive.numel() > 1:
            self.writer.add_figure("figures/cost_tail", plots.cost_tail_figure(
                {"training paths": positive}, title=title), global_step)
        self.writer.add_figure("figures/policy", plots.policy_figure(
            {f"iteration {global_step}": policy}, system64.horizon, v_ref=self.reference.feedforward,
            control_names=system64.control_names, state_names=system64.state_names, title=title), global_step)
        self.writer.add_figure("figures/gain", plots.gain_figure(
            {f"iteration {global_step}": policy}, system64.horizon, control_names=system64.control_names,
            state_names=system64.state_names, title=title), global_step)

    def final(self, final: dict[str, float], iteration: int, verdict: Verdict | None, returned_iteration: int,
              recoveries: int, grad_norms: list[float]) -> None:
        """The end of the run: its final figures, verdict, gradient-norm figure and HParams."""
        writer = self.writer
        if writer is None:
            return
        for key, value in final.items():
            writer.add_scalar(f"final/{key}", value, iteration)
        if verdict is not None:  # whether it converged, by which criterion, which iterate it returned
            writer.add_scalar("final/converged", float(verdict.converged), iteration)
            writer.add_text("convergence", f"{'converged' if verdict.converged else 'not converged'}: "
                                           f"{verdict.criterion}; returned iterate {returned_iteration}; "
                                           f"{recoveries} recoveries", iteration)
        if grad_norms and self.cfg.logging.figure_every is not None:
            from .. import figures as plots

            writer.add_figure("figures/gradient_norm", plots.gradient_norm_figure(
                {f"γ = {float(self.cfg.algorithm.gamma):g}": grad_norms}), iteration)
        metrics = {f"hparams/{k}": v for k, v in final.items()}
        metrics["hparams/reference_miss"] = self.reference.miss_distance
        for summary in hparams(hparam_dict(self.cfg, self.parts), metrics):
            writer.file_writer.add_summary(summary, iteration)
        for key, value in metrics.items():  # the HParams tab reads metrics from scalars of these tags
            writer.add_scalar(key, value, iteration)


_EVENT_SECOND = re.compile(r"events\.out\.tfevents\.(\d+)\.")


def _wait_for_a_later_second(tb_dir: Path) -> None:
    """Sleep (< 1 s) until the clock is past the second in the newest event file's name.

    TensorBoard reads a directory's event files in name order, and a name starts with the
    second it was created in; a resumed run's purge only works if its file comes last.
    """
    seconds = [int(m.group(1)) for p in tb_dir.glob("events.out.tfevents.*") if (m := _EVENT_SECOND.match(p.name))]
    while seconds and time.time() < max(seconds) + 1:
        time.sleep(0.05)


def checkpoint_payload(state: TrainingState, cfg_yaml: str, parts: Parts, reference: dict, world_size: int,
                       method_state: dict, zeta: Tensor, tracker: dict, interrupted: bool) -> dict:
    """What a checkpoint holds (format: :mod:`risk_control.io.checkpoint`): the config, the policy
    (and the last iterate when the returned one is an earlier one), the method's optimizer state,
    the global ζ, the reference, RNG states, the history, the safeguard's state and the verdict."""
    return {
        "config": cfg_yaml, "system": parts.system.name, "horizon": float(parts.system.horizon),
        **({"control_limits": parts.system.control_limits.double().tolist()}
           if parts.system.control_limits is not None else {}),
        "iteration": method_state["iteration"],
        "policy": {k: v.detach().cpu() for k, v in state.policy.state_dict().items()},
        "optimizer": method_state["optimizer"], "zeta": zeta.cpu(), "world_size": world_size,
        "reference": reference, "rng": capture_rng_state(), "history": state.history.scalars,
        "times": list(state.history.times), "metrics": dict(state.metrics), "interrupted": interrupted,
        "trainer": tracker,
        **({"last_policy": {k: v.cpu() for k, v in state.last_policy.items()}} if state.last_policy is not None
           else {}),
        **({"threshold": method_state["threshold"]} if "threshold" in method_state else {}),
        **({"constraint": {**method_state["constraint"], "xi": method_state["constraint"]["xi"].cpu()}}
           if "constraint" in method_state else {}),
        **({"convergence": {**state.verdict.to_dict(), "returned_iteration": state.returned_iteration}}
           if state.verdict is not None else {}),
    }


class RunWriter:
    """Everything a run writes; on ranks other than 0 only the collectives run and nothing is written.

    Opening it makes the run folder, removes a killed predecessor's half-written checkpoint files
    and opens TensorBoard's writer of ``<run>/tb``; a resume from iteration k drops the steps >= k
    logged after its checkpoint.
    """

    def __init__(self, run_dir: Path, cfg: DictConfig, parts: Parts, comm: Communicator, resume: Checkpoint | None):
        self.run_dir, self.cfg, self.parts, self.comm = run_dir, cfg, parts, comm
        self.config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
        # last.pt's iteration (None: none written by this run or the one it resumes), for messages
        self.saved_iteration: int | None = resume.iteration if resume is not None else None
        self.summary: SummaryWriter | None = None
        self.log: TensorBoardLog | None = None
        if comm.is_main:
            make_run_dir(run_dir, "output_dir")
            remove_stale_temporaries(run_dir / "checkpoints")
            purge_step = None
            if resume is not None:
                purge_step = resume.iteration
                _wait_for_a_later_second(run_dir / "tb")
            self.summary = SummaryWriter(log_dir=str(run_dir / "tb"), purge_step=purge_step)

    def start(self, reference: Reference, record: dict, resumed_at: int | None) -> None:
        """TensorBoard's record of the run, from its reference on; ``record`` is the reference as
        checkpoints store it."""
        self.record = record
        self.log = TensorBoardLog(self.summary, self.cfg, self.parts, reference, record, self.comm)
        self.log.start(resumed_at)

    def save(self, state: TrainingState, name: str, interrupted: bool = False) -> Path:
        """Every rank calls this (ζ is gathered); rank 0 flushes TensorBoard, then writes the file.

        Flushing first means that after a crash the event files hold every step the newest
        checkpoint has (the resume purges the later ones). A state with a NaN or inf is never saved.
        """
        # the global ζ (and ξ) (N,): resumable with any K
        method_state = shard_method_state(state.method.state_dict(), lambda t: self.comm.all_gather(t.detach()))
        zeta = method_state["zeta"]
        path = self.run_dir / "checkpoints" / name
        bad = non_finite_entries({"policy": dict(state.policy.state_dict()), "zeta": zeta,
                                  "optimizer": method_state["optimizer"]["state"],
                                  **({"xi": method_state["constraint"]["xi"]} if "constraint" in method_state else {})})
        if bad:
            raise state.safeguard.divergence(f"the state to save holds non-finite values in {', '.join(bad[:3])}",
                                             state.iteration, self.cfg.algorithm.eta, self.saved_iteration)
        tracker = state.safeguard.state_dict()  # a collective under torchrun (the best iterate's ζ is gathered)
        self.log.flush()
        if self.comm.is_main:
            save_checkpoint(path, checkpoint_payload(state, self.config_yaml, self.parts, self.record,
                                                     self.comm.world_size, method_state, zeta, tracker, interrupted))
        if name == "last.pt":
            self.saved_iteration = method_state["iteration"]
        return path

    def close(self) -> None:
        if self.summary is not None:
            self.summary.close()


def quiet_writer_thread(previous):
    """A thread hook that drops the OSError of TensorBoard's writer thread (disk full): the
    writer raises it again in this thread at its next call, where it ends the run in one line."""
    def hook(args) -> None:
        if not (isinstance(args.exc_value, OSError) and type(args.thread).__name__ == "_AsyncWriterThread"):
            previous(args)
    return hook
