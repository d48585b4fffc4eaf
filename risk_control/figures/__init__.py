"""Figures (matplotlib) of paths, costs and policies, for TensorBoard, the evaluate command and the study.

* :mod:`.paths` -- sample and tail trajectories past the obstacles;
* :mod:`.costs` -- the cost's density and tail, and gradient norms over iterations;
* :mod:`.policy` -- the feedforward v(t) and the gains K(t).

Each function returns a ``matplotlib.figure.Figure`` and draws no window. The layer may import
the core only; matplotlib is imported when this package is.
"""
from __future__ import annotations

from .costs import cost_density_figure, cost_tail_figure, gradient_norm_figure
from .paths import MAX_PATHS, trajectories_figure
from .policy import gain_figure, policy_figure

__all__ = ["MAX_PATHS", "trajectories_figure", "cost_density_figure", "cost_tail_figure", "gradient_norm_figure",
           "policy_figure", "gain_figure"]
