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
from torch import Tensor

from .risk import CVaR
from .systems.base import System

__all__ = ["trajectories_figure", "cost_density_figure", "gradient_norm_figure", "MAX_PATHS"]

MAX_PATHS = 100  # the paper's Fig. 2 draws 100; more turns the plot into a smear
SAFE, HIT, REFERENCE = "tab:blue", "tab:red", "black"


def _numpy(name: str, values: Tensor | np.ndarray | Sequence[float]) -> np.ndarray:
    """A finite, non-empty float64 vector, else raise."""
    arr = values.detach().cpu().double().numpy() if isinstance(values, Tensor) else np.asarray(values, float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has {int((~np.isfinite(arr)).sum())} non-finite entries")
    return arr


def trajectories_figure(system: System, states: Tensor, reference: Tensor | None = None,
                        title: str = "") -> Figure:
    """Paths (S+1, N, n) over the corridor and the obstacles, in the plane of ``system.position``.

    Draws the first ``MAX_PATHS`` paths, thin and transparent; those that collide at
    a grid time (``system.collides``) are red and drawn on top, so they show. Discs at
    their true radius (filled) and, if ``system.obstacles.inflation`` > 0, at the
    inflated radius (dashed); the corridor walls; the reference (S+1, n) thick;
    start and goal markers; equal aspect.
    """
    if states.dim() != 3 or states.shape[2] != system.state_dim:
        raise ValueError(f"states must be (S+1, N, n) with n={system.state_dim}, got {tuple(states.shape)}")
    states = states[:, :MAX_PATHS].detach()
    with torch.no_grad():
        hit = system.collides(states).any(0).cpu().numpy()  # (N,)
        xy = system.position(states).cpu().double().numpy()  # (S+1, N, 2)
    obstacles = system.obstacles
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax = fig.add_subplot()
    for centre, r, r_eff in zip(obstacles.centers.tolist(), obstacles.radii.tolist(),
                                obstacles.effective_radii.tolist()):
        ax.add_patch(Circle(centre, r, facecolor="0.75", edgecolor="0.3", zorder=1))
        if obstacles.inflation > 0:
            ax.add_patch(Circle(centre, r_eff, fill=False, edgecolor="0.3", linestyle="--", zorder=1))
    for i in [*np.flatnonzero(~hit), *np.flatnonzero(hit)]:
        ax.plot(xy[:, i, 0], xy[:, i, 1], color=HIT if hit[i] else SAFE, lw=0.8 if hit[i] else 0.6,
                alpha=0.9 if hit[i] else 0.3, zorder=3 if hit[i] else 2)
    if reference is not None:
        ref = system.position(reference.detach()).cpu().double().numpy()
        # above the safe paths, below the colliding ones, which must stay visible
        ax.plot(ref[:, 0], ref[:, 1], color=REFERENCE, lw=2.0, zorder=2.5)
    start = system.position(system.x0).tolist()
    goal = system.position(system.goal).tolist()
    ax.plot(*start, marker="o", color="tab:green", ms=8, ls="none", zorder=5)
    ax.plot(*goal, marker="*", color="tab:orange", mec="black", ms=14, ls="none", zorder=5)
    x_lo = min(xy[..., 0].min(), start[0], goal[0]) - 0.5
    x_hi = max(xy[..., 0].max(), start[0], goal[0]) + 0.5
    y_max = obstacles.y_max
    for side in (1, -1):  # the walls, with the forbidden region shaded beyond them
        ax.axhline(side * y_max, color="black", lw=1.5, zorder=1)
        ax.fill_between([x_lo, x_hi], side * y_max, side * 1.15 * y_max, color="0.85", hatch="//",
                        edgecolor="0.6", lw=0, zorder=0)
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(-1.15 * y_max, 1.15 * y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    n, k = hit.size, int(hit.sum())
    handles = [Line2D([], [], color=SAFE, alpha=0.6, label=f"paths ({n - k} of {n} collision-free)"),
               Line2D([], [], color=HIT, label=f"colliding ({k} of {n})")]
    if reference is not None:
        handles.append(Line2D([], [], color=REFERENCE, lw=2.0, label="reference"))
    handles.append(Patch(facecolor="0.75", edgecolor="0.3", label="obstacle"))
    if obstacles.inflation > 0:
        handles.append(Patch(fill=False, edgecolor="0.3", linestyle="--",
                             label=f"obstacle +{100 * obstacles.inflation:g}%"))
    handles += [Line2D([], [], marker="o", color="tab:green", ls="none", label="start"),
                Line2D([], [], marker="*", color="tab:orange", mec="black", ms=12, ls="none", label="goal")]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize="small", frameon=False)
    ax.set_title(title)
    return fig


def _kde(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Gaussian KDE of samples x on an evenly spaced ``grid``, binned so that it costs
    O(N + G²) rather than O(N·G); bandwidth by Silverman's rule of thumb."""
    spread = min(x.std(), np.subtract(*np.percentile(x, [75, 25])) / 1.349)
    if not spread > 0:
        spread = x.std() if x.std() > 0 else 1e-3 * max(abs(x.mean()), 1.0)
    h = 0.9 * spread * x.size ** -0.2
    step = grid[1] - grid[0]
    counts, _ = np.histogram(x, bins=np.append(grid - step / 2, grid[-1] + step / 2))
    offsets = np.arange(-(grid.size - 1), grid.size) * step
    kernel = np.exp(-0.5 * (offsets / h) ** 2) / (h * math.sqrt(2 * math.pi))
    # full[j] = Σ_i counts[i] K((j − (G−1) − i)·step): grid point g sits at j = g + G − 1
    return np.convolve(counts, kernel)[grid.size - 1: 2 * grid.size - 1] / x.size


def cost_density_figure(costs: dict[str, Tensor | np.ndarray], title: str = "", log_x: bool = True,
                        log_y: bool = False, tail_alpha: float = 0.05) -> Figure:
    """One Gaussian-KDE density of J per label, overlaid (the paper's Fig. 3).

    With ``log_x`` the density is that of log10 J, drawn on a log axis, so that
    the area under each curve is 1 as seen; it needs J > 0. A dashed vertical
    line of the label's colour marks its CVaR at ``tail_alpha`` (0.05 by default).
    ``costs`` maps label -> (N,) costs.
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
    for i, (label, c) in enumerate(samples.items()):
        colour = f"C{i}"
        cvar = float(tail.value(torch.from_numpy(c)))
        ax.plot(10 ** grid if log_x else grid, _kde(scale(c), grid), color=colour, lw=1.5,
                label=f"{label} (mean {c.mean():.4g}, CVaR$_{{{tail_alpha:g}}}$ {cvar:.4g})")
        ax.axvline(cvar, color=colour, ls="--", lw=1.0)
    if log_x:
        ax.set_xscale("log")
    if log_y:
        ax.set_yscale("log")
        ax.set_ylim(bottom=1e-4)
    else:
        ax.set_ylim(bottom=0)
    ax.set_xlabel("cost J")
    ax.set_ylabel("density of $\\log_{10} J$" if log_x else "density of J")
    ax.legend(fontsize="small", title=f"dashed: CVaR$_{{{tail_alpha:g}}}$", title_fontsize="small")
    ax.set_title(title)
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
