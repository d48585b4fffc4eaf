"""The policy's parts over time: the feedforward v(t) beside v_ref, and the feedback gains K(t)
(one panel per control; a constant gain as bars).

Each function returns a ``matplotlib.figure.Figure`` built without pyplot; nothing here writes files.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.figure import Figure
from torch import Tensor

__all__ = ["policy_figure"]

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
