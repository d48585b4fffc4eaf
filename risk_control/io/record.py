"""A checkpoint once validated: the typed record that crosses module boundaries.

:func:`~risk_control.io.checkpoint.load_checkpoint` returns what the file holds, as data to check;
:func:`~risk_control.io.checkpoint_schema.check_record` checks it and returns a :class:`Checkpoint`,
which is what the trainer (resume, warm start), the evaluate command and export use. The file
format is the record of :mod:`risk_control.io.checkpoint`, unchanged: :meth:`Checkpoint.from_record`
reads formats 2 (upgraded on load) and 3, and the writer builds the same record.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from omegaconf import DictConfig, OmegaConf
from torch import Tensor

__all__ = ["Checkpoint"]


@dataclass
class Checkpoint:
    """The keys of a checkpoint's record (:mod:`risk_control.io.checkpoint` documents each); the
    optional ones are None when the file lacks them, so :meth:`record` gives back the keys read."""

    path: str                       # the file read
    config: str                     # the resolved training config, YAML
    system: str                     # the system's name
    iteration: int                  # GDA iterations done: the policy is u_n, n = iteration
    policy: dict[str, Tensor]       # Policy.state_dict() of the returned policy
    horizon: float | None = None
    control_limits: list | None = None  # the system's [lower, upper] per control (±inf: unbounded)
    optimizer: dict | None = None
    zeta: Tensor | None = None      # ζ_n (N,), every path's
    world_size: int | None = None
    reference: dict | None = None   # the reference solve's record (Reference.record())
    rng: dict | None = None
    history: dict[str, list[float]] | None = None  # GDAStep.scalars() per accepted iteration
    times: list[float] | None = None
    metrics: dict[str, float] | None = None
    interrupted: bool | None = None
    trainer: dict | None = None     # the safeguard's tracker state
    convergence: dict | None = None
    last_policy: dict[str, Tensor] | None = None  # the last iterate, when ``policy`` is an earlier one
    threshold: Any = None           # Rockafellar–Uryasev's t
    constraint: dict | None = None  # a chance constraint's ξ (N,), μ and penalty scale c
    format_version: int | None = None

    @classmethod
    def from_record(cls, record: dict) -> "Checkpoint":
        """The typed view of a loaded, checked record."""
        keys = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in record.items() if k in keys})

    def record(self) -> dict:
        """The record as loaded: every key the file held (``kind`` aside), and ``path``."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    @property
    def settings(self) -> DictConfig:
        """The saved config as a DictConfig, unresolved."""
        return OmegaConf.create(self.config)

    def method_state(self, start: int, stop: int) -> dict:
        """The training method's state for paths ``start .. stop`` (this rank's shard of ζ)."""
        state = {"optimizer": self.optimizer, "zeta": self.zeta[start:stop], "iteration": self.iteration}
        if self.threshold is not None:
            state["threshold"] = self.threshold
        if self.constraint is not None:
            state["constraint"] = {**self.constraint, "xi": self.constraint["xi"][start:stop]}
        return state
