"""A trained policy taken out of the project: u(t, x) = v(t) + K(t, x − x_ref(t)) as files that run
without risk_control.

* ``policy.pt2`` -- a :mod:`torch.export` program of :class:`FeedbackLaw`: ``u = program(t, x)``
  for times t (N,) and states x (N, n), any N. It needs torch only:
  ``torch.export.load("policy.pt2").module()(t, x)``. **Its inputs are in the run's dtype**,
  float32 unless the run set ``scenarios.dtype=float64``: an exported program checks the dtype
  of what it is given, so float64 arrays (numpy's default) must be cast first,
  ``program(t.float(), x.float())``; otherwise torch refuses them with
  ``Tensor dtype mismatch! Expected: Float, Got: double``. The export command says the dtype
  on stderr when it writes the file.
* ``policy.npz`` -- the plain arrays (numpy, or any language that reads .npz), in the run's dtype:

  ==================  ==========================================================================
  ``feedforward``     v (S, m)
  ``gain``            Λ (m, n) -- or ``gains`` Λ(t_k) (S, m, n) for a time-varying gain
  ``reference``       x_ref (S+1, n)
  ``times``           the grid t_0..t_S (S+1,), float64
  ``horizon``         T, a float64 scalar
  ``system``          the system's name (a string: ``str(d["system"])``), e.g. ``"unicycle"``
  ``formula``         how the arrays make u, as a string: ``u(t, x) = feedforward[k] + gain @
                      (x - reference[k]), k = clip(floor(t / (horizon / S)), 0, S - 1)``
  ==================  ==========================================================================

  u(t, x) = v[k] + Λ (x − x_ref[k]) with k = ⌊t / Δt⌋ clamped to 0..S−1; with ``gains``,
  u = v[k] + Λ_k (x − x_ref[k]). A feedback that is not linear in the state (the MLP) has no
  such arrays: export it as pt2.

Time is mapped to the grid step the way the simulator applies the policy: step k holds on
[t_k, t_{k+1}); a t within 10⁻⁶ Δt below a grid point takes the later step, so that
t = k·Δt computed in floating point lands on step k; t < 0 takes step 0 and t ≥ T the last.
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from ..policy import Policy
from .checkpoint import atomic_write

FORMATS = ("pt2", "npz")
_ROUNDING = 1e-6  # of a step: t = k·Δt in floating point lands on step k, not k − 1


class FeedbackLaw(nn.Module):
    """u(t, x) for a batch: buffers only (a gain, or the gains Λ(t_k)), so that its exported
    program carries the numbers; a feedback without a gain schedule is carried as a copy of the
    module, called with each path's grid time."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.register_buffer("feedforward", policy.feedforward.detach().clone())
        self.register_buffer("reference", policy.reference.detach().clone())
        with torch.no_grad():
            schedule = policy.gain_schedule()
        self.kind = "module" if schedule is None else "gain" if schedule.dim() == 2 else "gains"
        if schedule is None:
            self.feedback = copy.deepcopy(policy.feedback).requires_grad_(False)
        else:
            self.register_buffer(self.kind, schedule.detach().clone())
        self.dt = float(policy.dt)
        self.last = int(policy.steps) - 1

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        k = torch.clamp(torch.floor(t / self.dt + _ROUNDING), 0, self.last).long()
        deviation = x - self.reference[k]
        if self.kind == "gain":
            return self.feedforward[k] + deviation @ self.gain.T
        if self.kind == "gains":
            return self.feedforward[k] + (self.gains[k] @ deviation.unsqueeze(-1)).squeeze(-1)
        return self.feedforward[k] + self.feedback(k * self.dt, deviation)


def export_policy(policy: Policy, directory: str | Path, formats=FORMATS, *, system: str = "") -> list[Path]:
    """Write ``policy`` as ``policy.<format>`` files in ``directory`` (created); returns their paths.
    Each file is written atomically."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ValueError(f"formats={list(formats)}; expected a non-empty list of {', '.join(FORMATS)}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    law = FeedbackLaw(policy).cpu().eval()  # its own copies: the caller's policy stays where it is
    if "npz" in formats and law.kind == "module":
        raise ValueError(f"export: formats={list(formats)}; npz holds gain matrices and the feedback "
                         f"{type(policy.feedback).__name__} is not linear in the state: export it as pt2")
    written = []
    if "pt2" in formats:
        n = law.reference.shape[1]
        dtype = law.feedforward.dtype
        example = (torch.zeros(2, dtype=dtype), torch.zeros(2, n, dtype=dtype))
        paths = torch.export.Dim("paths")
        try:
            program = torch.export.export(law, example, dynamic_shapes=({0: paths}, {0: paths}))
        except Exception as error:  # noqa: BLE001 - a user's module torch.export cannot trace
            raise ValueError(f"export: the feedback {type(policy.feedback).__name__} does not export as a torch "
                             f"program with per-path times ({type(error).__name__}: "
                             f"{' '.join(str(error).split())[:200]})") from None
        path = directory / "policy.pt2"
        atomic_write(path, lambda handle: torch.export.save(program, handle))
        written.append(path)
    if "npz" in formats:
        steps = law.feedforward.shape[0]
        gain = "gain" if law.kind == "gain" else "gains[k]"
        arrays = {"feedforward": law.feedforward.numpy(), law.kind: getattr(law, law.kind).numpy(),
                  "reference": law.reference.numpy(), "times": np.linspace(0.0, law.dt * steps, steps + 1),
                  "horizon": np.float64(law.dt * steps), "system": np.str_(system),
                  "formula": np.str_(f"u(t, x) = feedforward[k] + {gain} @ (x - reference[k]), "
                                     "k = clip(floor(t / (horizon / S)), 0, S - 1)")}
        path = directory / "policy.npz"
        atomic_write(path, lambda handle: np.savez(handle, **arrays))
        written.append(path)
    return written
