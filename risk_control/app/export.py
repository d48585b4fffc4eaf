"""A trained policy taken out of the project: u(t, x) = v(t) + Λ (x − x_ref(t)) as files that run
without risk_control.

* ``policy.pt2`` -- a :mod:`torch.export` program of :class:`FeedbackLaw`: ``u = program(t, x)``
  for times t (N,) and states x (N, n), any N. It needs torch only:
  ``torch.export.load("policy.pt2").module()(t, x)``.
* ``policy.npz`` -- the plain arrays (numpy, or any language that reads .npz): ``feedforward``
  v (S, m), ``gain`` Λ (m, n), ``reference`` x_ref (S+1, n), the grid ``times`` (S+1,) and the
  ``horizon``; u(t, x) = v[k] + Λ (x − x_ref[k]) with k = ⌊t / Δt⌋ clamped to 0..S−1.

Time is mapped to the grid step the way the simulator applies the policy: step k holds on
[t_k, t_{k+1}); a t within 10⁻⁶ Δt below a grid point takes the later step, so that
t = k·Δt computed in floating point lands on step k; t < 0 takes step 0 and t ≥ T the last.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from ..policy import Policy
from .checkpoint import atomic_write

FORMATS = ("pt2", "npz")
_ROUNDING = 1e-6  # of a step: t = k·Δt in floating point lands on step k, not k − 1


class FeedbackLaw(nn.Module):
    """u(t, x) for a batch: buffers only, so that its exported program carries the numbers."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.register_buffer("feedforward", policy.feedforward.detach().clone())
        self.register_buffer("gain", policy.gain.detach().clone())
        self.register_buffer("reference", policy.reference.detach().clone())
        self.dt = float(policy.dt)
        self.last = int(policy.steps) - 1

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        k = torch.clamp(torch.floor(t / self.dt + _ROUNDING), 0, self.last).long()
        return self.feedforward[k] + (x - self.reference[k]) @ self.gain.T


def export_policy(policy: Policy, directory: str | Path, formats=FORMATS, *, system: str = "") -> list[Path]:
    """Write ``policy`` as ``policy.<format>`` files in ``directory`` (created); returns their paths.
    Each file is written atomically."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ValueError(f"formats={list(formats)}; expected a non-empty list of {', '.join(FORMATS)}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    law = FeedbackLaw(policy).cpu().eval()  # its own copies: the caller's policy stays where it is
    written = []
    if "pt2" in formats:
        n = law.reference.shape[1]
        example = (torch.zeros(2, dtype=law.gain.dtype), torch.zeros(2, n, dtype=law.gain.dtype))
        paths = torch.export.Dim("paths")
        program = torch.export.export(law, example, dynamic_shapes=({0: paths}, {0: paths}))
        path = directory / "policy.pt2"
        atomic_write(path, lambda handle: torch.export.save(program, handle))
        written.append(path)
    if "npz" in formats:
        steps = law.feedforward.shape[0]
        arrays = {"feedforward": law.feedforward.numpy(), "gain": law.gain.numpy(),
                  "reference": law.reference.numpy(), "times": np.linspace(0.0, law.dt * steps, steps + 1),
                  "horizon": np.float64(law.dt * steps), "system": np.str_(system),
                  "formula": np.str_("u(t, x) = feedforward[k] + gain @ (x - reference[k]), "
                                     "k = clip(floor(t / (horizon / S)), 0, S - 1)")}
        path = directory / "policy.npz"
        atomic_write(path, lambda handle: np.savez(handle, **arrays))
        written.append(path)
    return written
