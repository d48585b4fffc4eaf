"""The cost's density (the paper's Fig. 3) and upper tail, and the gradient norm over iterations
for several γ (Fig. 1); docs/method.md §6.

Each function returns a ``matplotlib.figure.Figure`` built without pyplot; nothing here writes files.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter
from torch import Tensor

from ..risk import CVaR

__all__ = ["cost_density_figure", "cost_tail_figure", "gradient_norm_figure"]

def _numpy(name: str, values: Tensor | np.ndarray | Sequence[float]) -> np.ndarray:
    """A finite, non-empty float64 vector, else raise."""
    arr = values.detach().cpu().double().numpy() if isinstance(values, Tensor) else np.asarray(values, float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has {int((~np.isfinite(arr)).sum())} non-finite entries")
    return arr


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
