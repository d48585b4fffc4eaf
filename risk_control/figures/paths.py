"""Sample and tail trajectories past the obstacles: the paper's Fig. 2 (docs/method.md §6).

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

from ..systems.base import System

__all__ = ["trajectories_figure", "MAX_PATHS"]


MAX_PATHS = 100  # the paper's Fig. 2 draws 100; more turns the plot into a smear
SAFE, TAIL, HIT, REFERENCE = "tab:blue", "tab:orange", "tab:red", "black"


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
