"""Rank 0's TensorBoard record of one training run (risk_control.training.loop drives it).

Per iteration: every :class:`~risk_control.algorithms.gda.GDAStep` scalar, the best risk and the step
size; histograms of the costs and of ζ every ``logging.interval`` iterations. Every
``logging.figure_every`` iterations and at the end: the trajectories (a light sample with the
costliest of the 5 % tail on top), the cost density and tail, v(t) with the gain, and the gain over time. At the
end: the final figures, the convergence verdict, the gradient norm and the HParams summary.

Every rank makes the same calls: the histograms and figures gather every rank's shard first (a
collective), and on ranks other than 0 (``writer`` None) nothing is written.
"""
from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

from ..algorithms.gda import GDAStep
from ..algorithms.schedule import Verdict
from ..config.builders import Parts
from ..evaluation import tail_indices
from ..policy import Policy
from ..risk.distributed import Communicator
from ..simulation import simulate

__all__ = ["TensorBoardLog", "hparam_dict"]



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

    def __init__(self, writer: SummaryWriter | None, cfg: DictConfig, parts: Parts, reference: dict,
                 comm: Communicator):
        self.writer, self.cfg, self.parts, self.reference, self.comm = writer, cfg, parts, reference, comm

    def start(self, resumed_at: int | None) -> None:
        """The config as text and, on a fresh run, the reference solve's figures. A resumed run
        writes the config at the resumed step: step 0's entries from the first leg stand."""
        if self.writer is None:
            return
        self.writer.add_text("config", f"```yaml\n{OmegaConf.to_yaml(self.cfg, resolve=True)}```",
                             0 if resumed_at is None else resumed_at)
        if resumed_at is None:
            for key in ("miss_distance", "min_clearance", "min_wall_gap", "cost"):
                self.writer.add_scalar(f"reference/{key}", self.reference[key], 0)
            for key in ("gradient_norm", "initial_gradient_norm", "iterations", "converged"):  # the solve's test
                if key in self.reference:
                    self.writer.add_scalar(f"reference/{key}", float(self.reference[key]), 0)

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
                system64, states.cpu().double(), reference=self.reference["states"], title=title,
                tail=tail.cpu().double(), tail_label=f"the {worst.numel()} costliest training paths"), global_step)
        positive = costs[costs > 0].cpu()
        if positive.numel() > 1:
            self.writer.add_figure("figures/cost_density", plots.cost_density_figure(
                {"training paths": positive}, title=title), global_step)
        if positive.numel() == costs.numel() and positive.numel() > 1:
            self.writer.add_figure("figures/cost_tail", plots.cost_tail_figure(
                {"training paths": positive}, title=title), global_step)
        self.writer.add_figure("figures/policy", plots.policy_figure(
            {f"iteration {global_step}": policy}, system64.horizon, v_ref=self.reference["feedforward"],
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
        if grad_norms:
            from .. import figures as plots

            writer.add_figure("figures/gradient_norm", plots.gradient_norm_figure(
                {f"γ = {float(self.cfg.algorithm.gamma):g}": grad_norms}), iteration)
        metrics = {f"hparams/{k}": v for k, v in final.items()}
        metrics["hparams/reference_miss"] = self.reference["miss_distance"]
        for summary in hparams(hparam_dict(self.cfg, self.parts), metrics):
            writer.file_writer.add_summary(summary, iteration)
        for key, value in metrics.items():  # the HParams tab reads metrics from scalars of these tags
            writer.add_scalar(key, value, iteration)
