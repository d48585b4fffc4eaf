"""The paper's figures (docs/method.md §6): sample trajectories (Fig. 2), cost densities (Fig. 3)
and the gradient norm over iterations for several γ (Fig. 1).

Each function returns a ``matplotlib.figure.Figure`` built without pyplot, so no
global backend or figure registry is touched; ``fig.savefig`` renders it with
Agg. Nothing here writes files: the scripts save the figures.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from matplotlib.ticker import FuncFormatter
from torch import Tensor

from ..risk import CVaR
from ..systems.base import System

__all__ = ["trajectories_figure", "cost_density_figure", "cost_tail_figure", "policy_figure",
           "gradient_norm_figure", "MAX_PATHS"]

MAX_PATHS = 100  # the paper's Fig. 2 draws 100; more turns the plot into a smear
SAFE, TAIL, HIT, REFERENCE = "tab:blue", "tab:orange", "tab:red", "black"


def _numpy(name: str, values: Tensor | np.ndarray | Sequence[float]) -> np.ndarray:
    """A finite, non-empty float64 vector, else raise."""
    arr = values.detach().cpu().double().numpy() if isinstance(values, Tensor) else np.asarray(values, float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has {int((~np.isfinite(arr)).sum())} non-finite entries")
    return arr


def _drawn_paths(system: System, states: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of paths (S+1, N, n): their positions (S+1, N, 2), whether each touches an obstacle or a
    wall at a grid time (N,), and (k, 2) the position of each colliding path's first contact."""
    with torch.no_grad():
        touching = system.collides(states)  # (S+1, N)
        hit = touching.any(0)
        first = touching.float().argmax(0)  # the first True of each column
        xy = system.position(states)
        contact = xy[first, torch.arange(states.shape[1], device=states.device)][hit]
    return xy.cpu().double().numpy(), hit.cpu().numpy(), contact.cpu().double().numpy()


def _terminal_note(system: System, xy: np.ndarray, goal: Sequence[float], reference: Tensor | None) -> str:
    """Where the paths end: their mean distance to the goal at T (and the reference's), and
    whether the training cost asks them to be there at all (the base class's g = 0 does not)."""
    miss = float(np.hypot(xy[-1, :, 0] - goal[0], xy[-1, :, 1] - goal[1]).mean())
    text = f"terminal miss |p(T) − p_goal|: paths' mean {miss:.2f} m"
    if reference is not None:
        end = system.position(reference.detach()[-1]).tolist()
        text += f", reference {math.hypot(end[0] - goal[0], end[1] - goal[1]):.2f} m"
    if type(system).terminal_cost is System.terminal_cost:
        text += "\n(g = 0: training tracks x_ref and avoids obstacles; it has no terminal cost)"
    return text


def _draw_paths(ax, system: System, drawn: dict, reference: Tensor | None) -> int:
    """The sample light, the tail on top, the reference thick, then every colliding path red with
    an × at its first contact (last, so that it stays visible). Returns how many collide."""
    xy, hit, _ = drawn["sample"]
    for i in np.flatnonzero(~hit):
        ax.plot(xy[:, i, 0], xy[:, i, 1], color=SAFE, lw=0.5, alpha=0.25, zorder=2)
    if "tail" in drawn:
        xy_t, hit_t, _ = drawn["tail"]
        for i in np.flatnonzero(~hit_t):
            ax.plot(xy_t[:, i, 0], xy_t[:, i, 1], color=TAIL, lw=0.9, alpha=0.8, zorder=3)
    if reference is not None:
        ref = system.position(reference.detach()).cpu().double().numpy()
        ax.plot(ref[:, 0], ref[:, 1], color=REFERENCE, lw=2.0, zorder=2.5)
    hits = 0
    for xy_g, hit_g, contact in drawn.values():
        for i in np.flatnonzero(hit_g):
            ax.plot(xy_g[:, i, 0], xy_g[:, i, 1], color=HIT, lw=0.9, alpha=0.9, zorder=4)
        if contact.size:
            ax.plot(contact[:, 0], contact[:, 1], marker="x", color=HIT, ms=7, mew=1.6, ls="none", zorder=6)
        hits += int(hit_g.sum())
    return hits


def trajectories_figure(system: System, states: Tensor, reference: Tensor | None = None,
                        title: str = "", tail: Tensor | None = None, tail_label: str = "",
                        note: str = "") -> Figure:
    """Paths (S+1, N, n) over the corridor and the obstacles, in the plane of ``system.position``.

    The first ``MAX_PATHS`` paths are a light sample, thin and transparent. ``tail`` (S+1, k, n),
    when given, are the paths that matter for a risk-averse policy, e.g. the worst of the α-tail
    by cost: drawn on top in orange, described by ``tail_label``. Every path that collides at a
    grid time (``system.collides``) is red with an × at its first contact, above the others, so
    that it shows. Discs at their true radius (filled) and, if ``system.obstacles.inflation`` > 0,
    at the inflated radius (dashed); the corridor walls; the reference (S+1, n) thick; start and
    goal markers; in a corner, the sample's and the reference's terminal miss, then ``note``. The
    axes are cropped to the corridor and the paths' extent, with equal aspect.
    """
    for name, paths in (("states", states), ("tail", tail)):
        if paths is not None and (paths.dim() != 3 or paths.shape[2] != system.state_dim):
            raise ValueError(f"{name} must be (S+1, N, n) with n={system.state_dim}, got {tuple(paths.shape)}")
    groups = [("sample", states[:, :MAX_PATHS].detach())]
    if tail is not None and tail.shape[1] > 0:
        groups.append(("tail", tail.detach()))
    obstacles = system.obstacles
    start = system.position(system.x0).tolist()
    goal = system.position(system.goal).tolist()
    drawn = {name: _drawn_paths(system, paths) for name, paths in groups}
    xs = np.concatenate([xy[..., 0].ravel() for xy, _, _ in drawn.values()] + [np.array([start[0], goal[0]])])
    x_lo, x_hi = xs.min() - 0.3, xs.max() + 0.3
    y_max = obstacles.y_max
    y_lim = 1.06 * y_max
    width = 10.0
    fig = Figure(figsize=(width, min(6.0, max(2.6, width * 2 * y_lim / (x_hi - x_lo)) + 1.1)), layout="constrained")
    ax = fig.add_subplot()
    _draw_corridor(ax, obstacles, x_lo, x_hi, y_lim)
    hits = _draw_paths(ax, system, drawn, reference)
    ax.plot(*start, marker="o", color="tab:green", ms=8, ls="none", zorder=5)
    ax.plot(*goal, marker="*", color="tab:orange", mec="black", ms=14, ls="none", zorder=5)
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(-y_lim, y_lim)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    note = "\n".join(filter(None, [_terminal_note(system, drawn["sample"][0], goal, reference), note]))
    if note:
        ax.text(0.005, 0.985, note, transform=ax.transAxes, va="top", ha="left", fontsize="small",
                bbox={"facecolor": "white", "edgecolor": "0.7", "alpha": 0.85}, zorder=7)
    tail_n = drawn["tail"][1].size if "tail" in drawn else None
    tail_hits = int(drawn["tail"][1].sum()) if "tail" in drawn else 0
    handles = _trajectory_legend(drawn["sample"][1].size, tail_n, tail_label, hits, reference is not None,
                                 obstacles.inflation, tail_hits=tail_hits)
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4), fontsize="small",
               frameon=False)
    ax.set_title(title)
    return fig


def _draw_corridor(ax, obstacles, x_lo: float, x_hi: float, y_lim: float) -> None:
    """The discs at their true radius (filled) and, when inflated, at the inflated one (dashed);
    the walls at ±y_max with the forbidden region beyond them shaded up to ±y_lim."""
    for centre, r, r_eff in zip(obstacles.centers.tolist(), obstacles.radii.tolist(),
                                obstacles.effective_radii.tolist()):
        ax.add_patch(Circle(centre, r, facecolor="0.75", edgecolor="0.3", zorder=1))
        if obstacles.inflation > 0:
            ax.add_patch(Circle(centre, r_eff, fill=False, edgecolor="0.3", linestyle="--", zorder=1))
    for side in (1, -1):
        ax.axhline(side * obstacles.y_max, color="black", lw=1.5, zorder=1)
        ax.fill_between([x_lo, x_hi], side * obstacles.y_max, side * y_lim, color="0.85", hatch="//",
                        edgecolor="0.6", lw=0, zorder=0)


def _trajectory_legend(n_sample: int, n_tail: int | None, tail_label: str, hits: int, reference: bool,
                       inflation: float, tail_hits: int = 0) -> list:
    """The legend entries of :func:`trajectories_figure`, in drawing order. The tail's orange
    entry shows only when an orange line is drawn: a tail path that collides is drawn red, so a
    tail that collides throughout is named in the red entry instead."""
    handles = [Line2D([], [], color=SAFE, alpha=0.6, label=f"a sample of {n_sample} paths")]
    name = tail_label or f"tail ({n_tail} paths)"
    colliding = f"colliding, × first contact ({hits} drawn)"
    if n_tail is not None and tail_hits < n_tail:
        shown = name if tail_hits == 0 else f"{name}; {tail_hits} of them collide (red)"
        handles.append(Line2D([], [], color=TAIL, label=shown))
    elif n_tail is not None:
        colliding += f": all of {name}"
    handles.append(Line2D([], [], color=HIT, marker="x", label=colliding))
    if reference:
        handles.append(Line2D([], [], color=REFERENCE, lw=2.0, label="reference"))
    handles.append(Patch(facecolor="0.75", edgecolor="0.3", label="obstacle"))
    if inflation > 0:
        handles.append(Patch(fill=False, edgecolor="0.3", linestyle="--", label=f"obstacle +{100 * inflation:g}%"))
    return handles + [Line2D([], [], marker="o", color="tab:green", ls="none", label="start"),
                      Line2D([], [], marker="*", color="tab:orange", mec="black", ms=12, ls="none", label="goal")]


def _bandwidth(x: np.ndarray) -> float:
    """Silverman's rule of thumb."""
    spread = min(x.std(), np.subtract(*np.percentile(x, [75, 25])) / 1.349)
    if not spread > 0:
        spread = x.std() if x.std() > 0 else 1e-3 * max(abs(x.mean()), 1.0)
    return 0.9 * spread * x.size ** -0.2


def _kde(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Gaussian KDE of samples x on an evenly spaced ``grid``, binned so that it costs
    O(N + G²) rather than O(N·G); bandwidth by Silverman's rule of thumb."""
    h = _bandwidth(x)
    step = grid[1] - grid[0]
    counts, _ = np.histogram(x, bins=np.append(grid - step / 2, grid[-1] + step / 2))
    offsets = np.arange(-(grid.size - 1), grid.size) * step
    kernel = np.exp(-0.5 * (offsets / h) ** 2) / (h * math.sqrt(2 * math.pi))
    # full[j] = Σ_i counts[i] K((j − (G−1) − i)·step): grid point g sits at j = g + G − 1
    return np.convolve(counts, kernel)[grid.size - 1: 2 * grid.size - 1] / x.size


def cost_density_figure(costs: dict[str, Tensor | np.ndarray], title: str = "", log_x: bool = True,
                        log_y: bool = True, tail_alpha: float = 0.05) -> Figure:
    """One Gaussian-KDE density of J per label, overlaid (the paper's Fig. 3).

    With ``log_x`` the density is that of log10 J, drawn on a log axis, so that
    the area under each curve is 1 as seen; it needs J > 0. With ``log_y`` (the
    default) the density axis is logarithmic down to the bump a single path makes,
    so that the tail (a few costly paths in 10⁶) shows beside the bulk, as in
    :func:`cost_tail_figure`; ``log_y=False`` is the paper's linear axis, where the
    tail is invisible. A dashed vertical line of the label's colour marks its CVaR
    at ``tail_alpha`` (0.05 by default). ``costs`` maps label -> (N,) costs.
    """
    if not costs:
        raise ValueError("cost_density_figure: costs is empty; expected at least one label")
    samples = {label: _numpy(f"costs[{label!r}]", c) for label, c in costs.items()}
    if log_x:
        for label, c in samples.items():
            if c.min() <= 0:
                raise ValueError(f"costs[{label!r}] has min {c.min():g} <= 0; log_x=True needs J > 0")
    scale = np.log10 if log_x else (lambda v: v)
    pooled = np.concatenate([scale(c) for c in samples.values()])
    pad = 0.05 * (pooled.max() - pooled.min()) or 0.5
    grid = np.linspace(pooled.min() - pad, pooled.max() + pad, 512)
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    tail = CVaR(tail_alpha)
    peak = 0.0
    for i, (label, c) in enumerate(samples.items()):
        colour = f"C{i}"
        cvar = float(tail.value(torch.from_numpy(c)))
        density = _kde(scale(c), grid)
        peak = max(peak, float(density.max()))
        ax.plot(10 ** grid if log_x else grid, density, color=colour, lw=1.5,
                label=f"{label} (mean {c.mean():.4g}, CVaR$_{{{tail_alpha:g}}}$ {cvar:.4g})")
        ax.axvline(cvar, color=colour, ls="--", lw=1.0)
    if log_x:
        ax.set_xscale("log")
        plain = FuncFormatter(lambda value, _: f"{value:g}")  # 2, not 2 × 10⁰
        ax.xaxis.set_major_formatter(plain)
        ax.xaxis.set_minor_formatter(plain)
    if log_y:
        ax.set_yscale("log")
        # one path's kernel peaks at 1 / (N h √(2π)): the floor shows every path, not the KDE's underflow
        single = min(1.0 / (c.size * _bandwidth(scale(c)) * math.sqrt(2 * math.pi)) for c in samples.values())
        ax.set_ylim(0.3 * single, 3.0 * peak)
    else:
        ax.set_ylim(bottom=0)
    ax.set_xlabel("cost J")
    ax.set_ylabel(("density of $\\log_{10} J$" if log_x else "density of J") + (" (log scale)" if log_y else ""))
    ax.legend(fontsize="small", title=f"dashed: CVaR$_{{{tail_alpha:g}}}$", title_fontsize="small")
    ax.set_title(title)
    return fig


def cost_tail_figure(costs: dict[str, Tensor | np.ndarray], alpha: float = 0.05, title: str = "") -> Figure:
    """The tail of each label's cost distribution: P(J > c) against c on log axes, so that the
    1 % and the 0.01 % of the worst paths are as readable as the bulk. Each curve marks its
    VaR_α (●, where the curve crosses P = α, the dotted line) and CVaR_α (dashed vertical line,
    the mean cost beyond the VaR): a risk-averse policy moves both left. ``costs`` maps
    label -> (N,) costs, which must be > 0 for the log axis.
    """
    if not costs:
        raise ValueError("cost_tail_figure: costs is empty; expected at least one label")
    if not 0 < alpha < 1:
        raise ValueError(f"cost_tail_figure: alpha={alpha} must be in (0, 1)")
    fig = Figure(figsize=(7, 4.2), layout="constrained")
    ax = fig.add_subplot()
    risk, floor = CVaR(alpha), 1.0
    for i, (label, values) in enumerate(costs.items()):
        c = np.sort(_numpy(f"costs[{label!r}]", values))
        if c[0] <= 0:
            raise ValueError(f"costs[{label!r}] has min {c[0]:g} <= 0; the log axis needs J > 0")
        n = c.size
        # P(J > c_(k)) = (n − k)/n for the k-th smallest (1-based): drawn at ~2000 levels, denser in the tail
        keep = np.unique(np.concatenate([np.linspace(0, n - 1, 500).astype(int),
                                         n - np.unique(np.geomspace(1, n, 1500).astype(int))]))
        survival = (n - 1 - keep) / n
        shown = survival > 0
        colour = f"C{i}"
        var = float(c[max(0, math.ceil(n * (1 - alpha)) - 1)])
        cvar = float(risk.value(torch.from_numpy(c)))
        ax.step(c[keep][shown], survival[shown], where="post", color=colour, lw=1.5,
                label=f"{label}: VaR {var:.4g}, CVaR {cvar:.4g}")
        ax.plot([var], [alpha], marker="o", color=colour, ms=6, zorder=5)
        ax.axvline(cvar, color=colour, ls="--", lw=1.0)
        floor = min(floor, 1.0 / n)
    ax.axhline(alpha, color="0.4", ls=":", lw=1.0)
    ax.set_xscale("log")
    ax.set_yscale("log")
    plain = FuncFormatter(lambda value, _: f"{value:g}")  # 30, not 3 × 10¹
    ax.xaxis.set_major_formatter(plain)
    ax.xaxis.set_minor_formatter(plain)
    ax.set_ylim(floor / 2, 1.2)
    ax.set_xlabel("cost c")
    ax.set_ylabel("P(J > c)")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize="small", title=f"α = {alpha:g}: ● VaR$_α$, dashed CVaR$_α$", title_fontsize="small")
    ax.set_title(title)
    return fig


def policy_figure(policies: dict[str, "object"], horizon: float, v_ref: Tensor | None = None,
                  control_names: Sequence[str] | None = None, state_names: Sequence[str] | None = None,
                  title: str = "") -> Figure:
    """What each policy u(t, x) = v(t) + K(t, x − x_ref(t)) learned: the feedforward v(t) per
    control against the reference's ``v_ref`` (S, m; dotted), and the feedback gain Λ (m × n) as
    a heat map per label, on one colour scale (its mean over time where it varies:
    :func:`gain_figure` shows it along t). ``policies`` maps label ->
    :class:`~risk_control.policy.Policy`."""
    if not policies:
        raise ValueError("policy_figure: policies is empty; expected at least one label")
    first = next(iter(policies.values()))
    profiles = {label: p.gain_profile().cpu().double().numpy() for label, p in policies.items()}
    m, n = next(iter(profiles.values())).shape[1:]
    controls = list(control_names or [f"u{j}" for j in range(m)])
    states = list(state_names or [f"x{j}" for j in range(n)])
    fig = Figure(figsize=(4.0 + 3.2 * len(policies), 2.1 * m + 0.6), layout="constrained")
    grid = fig.add_gridspec(m, 1 + len(policies), width_ratios=[2.2] + [max(1.0, n / 6)] * len(policies))
    steps = first.feedforward.shape[0]
    t = np.arange(steps + 1) * horizon / steps
    reference = None if v_ref is None else v_ref.detach().cpu().double().numpy()
    axes = [fig.add_subplot(grid[j, 0]) for j in range(m)]
    for i, (label, policy) in enumerate(policies.items()):
        v = policy.feedforward.detach().cpu().double().numpy()
        for j, ax in enumerate(axes):
            ax.step(t, np.append(v[:, j], v[-1, j]), where="post", color=f"C{i}", lw=1.2, label=label)
    for j, ax in enumerate(axes):
        if reference is not None:
            ax.step(t, np.append(reference[:, j], reference[-1, j]), where="post", color="black", ls=":", lw=1.0,
                    label="v_ref")
        ax.set_ylabel(f"feedforward of {controls[j]}")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize="x-small", ncol=2)
    axes[-1].set_xlabel("t [s]")
    gains = {label: profile.mean(0) for label, profile in profiles.items()}
    bound = max(float(np.abs(g).max()) for g in gains.values()) or 1.0
    for i, (label, gain) in enumerate(gains.items()):
        ax = fig.add_subplot(grid[:, 1 + i])
        image = ax.imshow(gain, cmap="RdBu_r", vmin=-bound, vmax=bound, aspect="auto")
        ax.set_xticks(range(n), states, rotation=90, fontsize="x-small")
        ax.set_yticks(range(m), controls, fontsize="x-small")
        varies = bool(np.ptp(profiles[label], axis=0).max() > 0)
        ax.set_title(f"{'mean Λ(t)' if varies else 'Λ'}, {label}", fontsize="small")
    fig.colorbar(image, ax=fig.axes[-1], shrink=0.8, label="gain")
    fig.suptitle(title)
    return fig


def gain_figure(policies: dict[str, "object"], horizon: float, control_names: Sequence[str] | None = None,
                state_names: Sequence[str] | None = None, title: str = "") -> Figure:
    """The feedback gain over time, ∂u/∂x along x_ref (:meth:`~risk_control.policy.Policy.gain_profile`):
    one panel per control, one line per state entry Λ_ij(t), one line style per label; a
    time-varying gain shows where along the path the feedback works hardest. When every
    policy's gain is constant in t (the linear feedback) there is nothing along t to show:
    the panels are then bars, one group per state entry and one bar per label, Λ_ij itself."""
    if not policies:
        raise ValueError("gain_figure: policies is empty; expected at least one label")
    profiles = {label: p.gain_profile().cpu().double().numpy() for label, p in policies.items()}
    steps, m, n = next(iter(profiles.values())).shape
    controls = list(control_names or [f"u{j}" for j in range(m)])
    states = list(state_names or [f"x{j}" for j in range(n)])
    if all(float(np.ptp(profile, axis=0).max()) == 0.0 for profile in profiles.values()):
        return _constant_gain_figure({label: profile[0] for label, profile in profiles.items()}, controls, states,
                                     title)
    t = np.arange(steps + 1) * horizon / steps
    fig = Figure(figsize=(8 + 1.5 * len(profiles), 2.2 * m + 0.8), layout="constrained")
    axes = fig.subplots(m, 1, sharex=True, squeeze=False)[:, 0]
    styles = ("-", "--", ":", "-.")
    for i, (label, profile) in enumerate(profiles.items()):
        for row, ax in enumerate(axes):
            for col in range(n):
                ax.step(t, np.append(profile[:, row, col], profile[-1, row, col]), where="post", color=f"C{col}",
                        ls=styles[i % len(styles)], lw=1.2, label=f"{states[col]}, {label}" if row == 0 else None)
    for row, ax in enumerate(axes):
        ax.set_ylabel(f"∂{controls[row]}/∂x")
        ax.grid(True, alpha=0.3)
    fig.legend(fontsize="x-small", loc="outside right upper")  # beside the panels: the lines stay visible
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def _constant_gain_figure(gains: dict[str, np.ndarray], controls: list[str], states: list[str],
                          title: str) -> Figure:
    """Constant gains Λ (m × n) per label as grouped bars: one panel per control (row of Λ)."""
    m, n = next(iter(gains.values())).shape
    fig = Figure(figsize=(max(6.0, 1.0 + 0.9 * n * max(1, len(gains)) ** 0.5), 2.0 * m + 1.0), layout="constrained")
    axes = fig.subplots(m, 1, sharex=True, squeeze=False)[:, 0]
    width = 0.8 / len(gains)
    x = np.arange(n)
    for i, (label, gain) in enumerate(gains.items()):
        for row, ax in enumerate(axes):
            ax.bar(x + (i - (len(gains) - 1) / 2) * width, gain[row], width=width, color=f"C{i}",
                   label=label if row == 0 else None)
    for row, ax in enumerate(axes):
        ax.axhline(0.0, color="black", lw=0.8)
        ax.set_ylabel(f"∂{controls[row]}/∂x")
        ax.grid(True, axis="y", alpha=0.3)
    axes[-1].set_xticks(x, states)
    axes[-1].set_xlabel("state entry x_j (the gain is constant along the path: Λ_ij for every t)")
    axes[0].legend(fontsize="x-small", ncol=min(len(gains), 3))
    fig.suptitle(title)
    return fig


def gradient_norm_figure(histories: dict[str, Sequence[float]], title: str = "") -> Figure:
    """Gradient norm ‖E[ζ(1 − γζ)∇J]‖_U against the iteration, log scale, one line per
    label (e.g. "γ = 0.1"): the paper's Fig. 1. Exact zeros leave a gap on the log axis."""
    if not histories:
        raise ValueError("gradient_norm_figure: histories is empty; expected at least one label")
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    for label, history in histories.items():
        norms = _numpy(f"histories[{label!r}]", history)
        if (norms < 0).any():
            raise ValueError(f"histories[{label!r}] has negative entries; a norm is >= 0")
        ax.plot(np.arange(norms.size), np.where(norms > 0, norms, np.nan), lw=1.2, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("gradient norm $\\|E[\\zeta(1-\\gamma\\zeta)\\nabla J]\\|_U$")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title(title)
    return fig
