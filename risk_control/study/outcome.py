"""What the study measured on one system at one training seed (:class:`SystemOutcome`), the
record that the checks, tables, figures and results.md are computed from; and the α labels they share.

It holds the results, the plotted system and policies, nothing that computes; :mod:`.reproduce`
fills it in from the stages (:mod:`.stages`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from ..evaluation import EvaluationResult
from ..systems.base import System


@dataclass
class SystemOutcome:
    """Everything measured on one system. Keys of ``evaluations``/``trainings`` are policy keys
    (``open_loop``, ``gda_a0.05``, ``ru_a0.05``...); ``labels`` maps them to display names."""

    name: str
    plot_system: System
    reference: dict                                   # the reference solve's figures (no tensors)
    reference_states: Tensor                          # x_ref (S+1, n)
    alphas: list[float]
    baseline_alpha: float
    labels: dict[str, str] = field(default_factory=dict)
    evaluations: dict[str, EvaluationResult] = field(default_factory=dict)
    trainings: dict[str, dict] = field(default_factory=dict)
    gamma_keys: dict[float, str] = field(default_factory=dict)          # γ -> training key (Fig. 1)
    fixed: dict[str, list[EvaluationResult]] = field(default_factory=dict)      # α label -> sweep
    retrained: dict[str, list[EvaluationResult]] = field(default_factory=dict)
    trajectories: Tensor | None = None               # (S+1, n_traj, n) of the smallest α
    tail: Tensor | None = None                       # (S+1, k, n): its costliest fresh paths
    tail_label: str = ""
    policies: dict = field(default_factory=dict)     # α label -> the GDA policy (Fig. 5)
    reference_feedforward: Tensor | None = None      # v_ref (S, m)
    settings: dict = field(default_factory=dict)
    seed: int = 0                                     # the training seed of every policy here


def alpha_label(alpha: float) -> str:
    return f"α={alpha:g}"
