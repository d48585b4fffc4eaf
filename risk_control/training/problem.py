"""What a training run optimises, fixed for its whole length: the problem and its oracles.

:class:`TrainingProblem` holds the config, the built parts, the reference solve and this rank's
training scenarios (S, N_rank, d), drawn once in the run's dtype and device and keyed by (seed,
path). It answers questions about a policy without changing it: the costs (:meth:`costs`), the
weighted gradient into the policy's ``.grad`` (:meth:`gradient`), the figures on the training
paths (:meth:`training_figures`), the starting policy and the step sizes of each iteration.
"""
from __future__ import annotations

import copy
import math

import torch
from omegaconf import DictConfig
from torch import Tensor

from ..algorithms.constraint import ChanceConstraint
from ..algorithms.schedule import lr_factor, problem_scales
from ..config.builders import Parts, build_feedback
from ..engines import weighted_gradient
from ..engines.compiled import cache_compiled_code
from ..io.record import Checkpoint
from ..io.reference_cache import config_cache_dir
from ..policy import Policy
from ..risk import Communicator, CVaR, RiskMeasure
from ..simulation import NoiseSource, Rollout, chunk_bounds, fast_rollout, simulate
from ..simulation.linearised import LinearisedGain, linearised_gain
from ..simulation.reference import Reference
from ..systems.margin import check_temperature, margin_system, margins
from .safeguard import check_costs

__all__ = ["TrainingProblem", "CVAR_05"]

CVAR_05 = CVaR(0.05)  # reported beside the training risk, whatever the risk measure


class TrainingProblem:
    """The config, the parts, the reference and this rank's training paths (module docstring)."""

    def __init__(self, cfg: DictConfig, parts: Parts, reference: Reference, comm: Communicator):
        self.cfg, self.parts, self.reference, self.comm = cfg, parts, reference, comm
        self.n_paths = int(cfg.scenarios.n_paths)
        self.shard = comm.shard(self.n_paths)  # this rank's paths; all N in one process
        self.system = parts.train_system
        self.scheme = str(cfg.scenarios.scheme)
        self.noise: Tensor | None = None
        self.start_gain: LinearisedGain | None = None   # the linearised start, where the config asks for it
        self.start_policy: Policy | None = None         # (v_ref, Λ₀), set by initial_policy
        c = cfg.get("constraint")
        # a chance constraint's margin system (systems/margin.py): the dynamics with Δt e^{G/τ} as the cost
        self.margin_system = None if c is None else margin_system(
            self.system, check_temperature(self.system, float(c.temperature), parts.dtype))
        if str(cfg.algorithm.engine) == "compiled":   # its compiled code is cached beside the references
            folder = config_cache_dir(cfg)
            cache_compiled_code(None if folder is None else folder / "inductor")

    def initial_policy(self, start: Checkpoint | None, resumed: bool) -> Policy:
        """(v_ref, Λ₀) with the config's feedback, Λ₀ = 0 or (``algorithm.initial_gain=linearised``,
        a feedback linear in δ) the linearised problem's optimal gain; ``start`` a checkpoint whose
        policy it takes (a resume goes on from the last iterate, a warm start from the returned policy)."""
        dtype, device = self.parts.dtype, self.parts.device
        policy = Policy(self.reference.feedforward.to(dtype=dtype, device=device),
                        self.reference.states.to(dtype=dtype, device=device), self.system.horizon,
                        feedback=build_feedback(self.cfg.get("policy"), self.system))
        if str(self.cfg.algorithm.get("initial_gain", "zero")) == "linearised" \
                and callable(getattr(policy.feedback, "gain_schedule", None)):   # an MLP starts from zero
            self.start_gain = linearised_gain(self.system, self.reference.feedforward, self.reference.states,
                                              policy.feedback, self.system.gain_weight)
            policy.feedback.load_state_dict(self.start_gain.state)
        self.start_policy = copy.deepcopy(policy)   # the step sizes' scales are this policy's, on resume too
        if start is not None:
            state = start.last_policy if resumed and start.last_policy is not None else start.policy
            policy.load_state_dict({k: v.to(dtype=dtype, device=device) for k, v in state.items()})
        return policy

    def draw_noise(self) -> None:
        """This rank's training scenarios, once."""
        start, stop = self.shard
        self.noise = NoiseSource.for_system(self.system, int(self.cfg.scenarios.seed)).increments(
            start, stop, dtype=self.parts.dtype, device=self.parts.device)

    # -------------------------------------------------------------- oracles (the policy is only read)
    def costs(self, policy: Policy) -> Rollout:
        """The costs of ``policy`` on this rank's training paths, without a gradient."""
        with torch.no_grad():
            return fast_rollout(self.system, policy, self.noise, self.scheme)

    def gradient(self, policy: Policy, weights: Tensor) -> Rollout:
        """∂/∂(v, λ) of mean(weights · J) accumulated into ``policy``'s ``.grad``; the rollout's costs."""
        a = self.cfg.algorithm
        return weighted_gradient(self.system, policy, self.noise, weights, scheme=self.scheme,
                                 chunk_size=a.chunk_size, engine=a.engine)

    def margin_costs(self, policy: Policy) -> Tensor:
        """Δt e^{G/τ} (n_r,) of ``policy`` on this rank's training paths, without a gradient."""
        with torch.no_grad():
            return fast_rollout(self.margin_system, policy, self.noise, self.scheme).costs

    def margins(self, margin_costs: Tensor) -> Tensor:
        """The collision margins G (n_r,) from :meth:`margin_costs`."""
        return margins(margin_costs, self.margin_system)

    def margin_gradient(self, policy: Policy, weights: Tensor, margin_costs: Tensor) -> None:
        """∂/∂(v, λ) of mean(weights · G) accumulated into ``policy``'s ``.grad``: ∂G = τ ∂J_G / J_G
        of the margin system's cost J_G = Δt e^{G/τ}, one more engine pass."""
        a = self.cfg.algorithm
        tau = self.margin_system.margin_temperature
        weighted_gradient(self.margin_system, policy, self.noise, weights * tau / margin_costs, scheme=self.scheme,
                          chunk_size=a.chunk_size, engine=a.engine)

    def constraint_gradient(self, policy: Policy, rollout: Rollout, constraint: ChanceConstraint,
                            risk: RiskMeasure, n_total: int) -> float:
        """Iterate n under a chance constraint, after its J pass (``rollout``): G_n into
        ``rollout.margins``, the constraint's players read it, and μ̂_n E[ξ_n ∂G] joins ``policy``'s
        ``.grad`` (skipped where μ̂_n = 0: it adds nothing). Returns the merit's constraint term.
        The first iterate's ρ(J_0) fixes the penalty scale: it is read (its costs checked first) only then."""
        start_risk = None
        if constraint.scale is None:
            check_costs(rollout.costs, self.comm, n_total)
            start_risk = float(risk.value(rollout.costs))
        margin_costs = self.margin_costs(policy)
        check_costs(margin_costs, self.comm, n_total, "collision margins")
        rollout.margins = self.margins(margin_costs)
        term = constraint.assess(rollout.margins, start_risk)
        if constraint.pending["mu"] > 0:
            self.margin_gradient(policy, constraint.descent_weights(), margin_costs)
        return term

    def training_figures(self, policy: Policy, risk: RiskMeasure, n_total: int,
                         constraint: ChanceConstraint | None = None) -> tuple[dict[str, float], Tensor]:
        """ρ, mean cost, collision rate and CVaR₀.₀₅ of ``policy`` on the N training paths, and its
        costs on this rank's; with a ``constraint``, also CVaR_ε(G), P(G > 0), the last μ and the
        merit. A path with a non-finite cost (an iterate the safeguard would undo)
        makes ρ, the mean and the CVaR infinite."""
        chunk = self.cfg.algorithm.chunk_size or self.noise.shape[1]
        costs, hits = [], []
        with torch.no_grad():
            for lo, hi in chunk_bounds(self.noise.shape[1], chunk):
                roll = simulate(self.system, policy, self.noise[:, lo:hi], scheme=self.scheme)
                costs.append(roll.costs)
                hits.append(roll.collided)
        final_costs, hits = torch.cat(costs), torch.cat(hits)
        bad = (~torch.isfinite(final_costs)).double().sum()
        sums = self.comm.all_reduce_sum_(torch.stack([final_costs.double().sum(), hits.double().sum(), bad]))
        if float(sums[2]) > 0:
            return ({"risk": math.inf, "mean_cost": math.inf, "collision_rate": float(sums[1]) / n_total,
                     "cvar_05": math.inf}, final_costs)
        figures = {"risk": float(risk.value(final_costs)), "mean_cost": float(sums[0]) / n_total,
                   "collision_rate": float(sums[1]) / n_total, "cvar_05": float(CVAR_05.value(final_costs, self.comm))}
        if constraint is not None:   # the constraint's CVaR and G > 0 rate, and the merit the selection compares
            g = constraint.figures(self.margins(self.margin_costs(policy)))
            figures.update(constraint_cvar=g["cvar"], constraint_margin_rate=g["margin_rate"],
                           constraint_mu=constraint.mu, merit=figures["risk"] + constraint.merit(g["cvar"]))
        return figures, final_costs

    # -------------------------------------------------------------- step sizes
    def step_scales(self, policy: Policy) -> tuple[Tensor | None, list[Tensor] | None]:
        """Per-entry step multipliers of v and of each feedback parameter, or (None, None): none at all.

        ``step_scale`` other than absolute scales v and each gain matrix of a feedback linear in δ
        (Λ_j, (.., m, n)) by the problem's scales; the parameters of any other feedback step by the
        module's ``step_scale`` (1 unless it says otherwise), in every mode."""
        step_scale = str(self.cfg.algorithm.step_scale)
        feedback = policy.feedback_params()
        module_scale = float(getattr(policy.feedback, "step_scale", 1.0))
        affine = policy.gain_schedule() is not None
        if step_scale == "absolute":
            if affine or module_scale == 1.0:
                return None, None
            return None, [torch.full_like(p, module_scale) for p in feedback]
        v_scale, gain_scale = self._problem_scales(min(self.n_paths, 256), per_state=step_scale == "problem")
        return v_scale, [gain_scale if affine and p.shape[-2:] == gain_scale.shape else torch.full_like(p, module_scale)
                         for p in feedback]

    def _problem_scales(self, n: int, per_state: bool) -> tuple[Tensor, Tensor]:
        """:func:`~risk_control.algorithms.schedule.problem_scales` of the start policy (v_ref, Λ₀) on
        training paths 0..n-1: its controls' and deviations' sizes, the same on every rank and on
        resume, whatever the policy is now."""
        dtype, device = self.parts.dtype, self.parts.device
        policy = self.start_policy
        noise = NoiseSource.for_system(self.system, int(self.cfg.scenarios.seed)).increments(0, n, dtype=dtype,
                                                                                               device=device)
        with torch.no_grad():
            states = simulate(self.system, policy, noise, scheme=self.scheme, keep_states=True).states
            deviations = torch.nan_to_num(states - policy.reference[:, None, :], nan=0.0, posinf=0.0, neginf=0.0)
            if self.start_gain is None:   # Λ₀ = 0: the controls are v_ref on every path
                sizes = policy.feedforward.detach()
            else:
                controls = torch.stack([policy(k, states[k]) for k in range(policy.steps)])    # (S, n, m)
                sizes = torch.nan_to_num(controls, nan=0.0, posinf=0.0, neginf=0.0).square().mean(1).sqrt()
        return problem_scales(sizes, deviations, per_state)

    def schedule_factor(self, iteration: int) -> float:
        """The step-size schedule's factor at ``iteration`` of the configured budget."""
        s = self.cfg.algorithm.schedule
        return lr_factor(str(s.name), iteration, int(self.cfg.algorithm.iterations), float(s.fraction))
