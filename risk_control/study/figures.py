"""The study's figures (Fig. 1–5 of one system at its first training seed), drawn by
:mod:`risk_control.figures` from a :class:`~.outcome.SystemOutcome`; returned, not saved.
"""
from __future__ import annotations

from matplotlib.figure import Figure

from .. import figures as plots
from ..evaluation import TAIL_ALPHA, format_collision
from .outcome import SystemOutcome, alpha_label


def figures(per_seed: list[SystemOutcome]) -> dict[str, Figure]:
    """Fig. 1 (gradient norm by γ), Fig. 2 (trajectories of the smallest α, its costliest fresh
    paths on top), Fig. 3 (cost densities by α), Fig. 4 (the cost's tail by α, log axes, VaR and
    CVaR marked) and Fig. 5 (v(t) and Λ by α), of the first training seed."""
    o = per_seed[0]
    histories = {f"γ = {g:.3g}": o.trainings[key]["history"]["grad_norm"] for g, key in o.gamma_keys.items()}
    smallest = alpha_label(o.alphas[-1])
    costs = {alpha_label(a): o.evaluations[f"gda_a{a:g}"].costs for a in o.alphas}
    positive = all(bool((c > 0).all()) for c in costs.values())
    n_costs = next(iter(costs.values())).numel()
    out = {
        f"fig1_gradient_norm_{o.name}.png": plots.gradient_norm_figure(
            histories, title=f"{o.name}, seed {o.seed}: GDA gradient norm, CVaR_{o.settings['gamma_alpha']:g}, by γ"),
        f"fig2_trajectories_{o.name}.png": plots.trajectories_figure(
            o.plot_system, o.trajectories.cpu().double(), reference=o.reference_states,
            tail=None if o.tail is None else o.tail.cpu().double(), tail_label=o.tail_label,
            title=f"{o.name}, seed {o.seed}, GDA {smallest}: collisions "
                  f"{format_collision(o.evaluations[f'gda_a{o.alphas[-1]:g}'].collision_rate)}"),
        f"fig3_cost_density_{o.name}.png": plots.cost_density_figure(
            costs, title=f"{o.name}, seed {o.seed}: cost density on {n_costs:,} fresh paths", log_x=positive),
    }
    if positive:  # the effect of α in one glance: the tails, with each policy's VaR and CVaR
        out[f"fig4_cost_tail_{o.name}.png"] = plots.cost_tail_figure(
            costs, alpha=TAIL_ALPHA, title=f"{o.name}, seed {o.seed}: the cost's tail on {n_costs:,} fresh paths, by α")
    if o.policies:
        out[f"fig5_policy_{o.name}.png"] = plots.policy_figure(
            o.policies, o.plot_system.horizon, v_ref=o.reference_feedforward,
            control_names=o.plot_system.control_names, state_names=o.plot_system.state_names,
            title=f"{o.name}, seed {o.seed}: the GDA feedforward and gain, by α")
    return out
