"""A trained policy taken out of the project: u(t, x) = v(t) + K(t, x − x_ref(t)) as files that run
without risk_control.

* ``policy.pt2`` -- a :mod:`torch.export` program of :class:`FeedbackLaw`: ``u = program(t, x)``
  for times t (N,) and states x (N, n), any N. It needs torch only:
  ``torch.export.load("policy.pt2").module()(t, x)``. It takes t and x in float32 or float64
  (numpy's default, ``torch.from_numpy``) and returns u in their dtype; its numbers are the
  run's, float32 unless the run set ``scenarios.dtype=float64``, so float64 inputs give the
  float32 policy evaluated in float64 arithmetic. (A program traced through a dtype cast would
  refuse float64 with ``Tensor dtype mismatch! Expected: Float, Got: double``; this one casts
  nothing.) The export command says the policy's dtype on stderr when it writes the file.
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
  ``control_limits``  only for a system with limits: (m, 2) float64, [lower, upper] per control
                      (±inf where unbounded); the formula then clips u into them
  ==================  ==========================================================================

  u(t, x) = v[k] + Λ (x − x_ref[k]) with k = ⌊t / Δt⌋ clamped to 0..S−1; with ``gains``,
  u = v[k] + Λ_k (x − x_ref[k]). A feedback that is not linear in the state (the MLP) has no
  such arrays: export it as pt2.

A system with ``control_limits`` (:mod:`risk_control.systems.limits`) saturates the policy's
output in training and evaluation; both files apply the same limits, so the exported u is the
control the actuator was trained to receive: ``clip(u, lower, upper)`` per control.

Nothing half-written is left: a policy with a NaN or an infinity is refused (naming the key),
every file is made in memory, and the files reach the folder together, through a temporary
sibling folder that takes its place; a full disk or a file-size limit leaves the previous export
as it was, and an existing export folder is replaced only whole (see :func:`export_policy`).

Time is mapped to the grid step the way the simulator applies the policy: step k holds on
[t_k, t_{k+1}); a t within 10⁻⁶ Δt below a grid point takes the later step, so that
t = k·Δt computed in floating point lands on step k; t < 0 takes step 0 and t ≥ T the last.
"""
from __future__ import annotations

import copy
import io
import os
import re
import secrets
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from ..errors import WriteError
from ..policy import Policy
from ..systems.limits import check_control_limits, limits_text
from .atomic import fsync_directory, process_runs
from .checkpoint import non_finite_entries

FORMATS = ("pt2", "npz")
_ROUNDING = 1e-6  # of a step: t = k·Δt in floating point lands on step k, not k − 1


class FeedbackLaw(nn.Module):
    """u(t, x) for a batch: buffers only (a gain, or the gains Λ(t_k)), so that its exported
    program carries the numbers; a feedback without a gain schedule is carried as a copy of the
    module, called with each path's grid time; ``limits`` (m, 2), the system's control limits, clip u."""

    def __init__(self, policy: Policy, limits: Tensor | None = None):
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
        # the steps 1..S-1 (integers, exact in any float dtype): k = #{j <= ⌊t / Δt + margin⌋}
        self.register_buffer("step_numbers", torch.arange(1, self.last + 1, dtype=torch.float64))
        self.limited = limits is not None
        if self.limited:  # in the policy's dtype, met like the gains (zeros of the input's dtype)
            self.register_buffer("lower", limits[:, 0].to(policy.feedforward.dtype).clone())
            self.register_buffer("upper", limits[:, 1].to(policy.feedforward.dtype).clone())

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        u = self._unsaturated(t, x)
        if not self.limited:
            return u
        zero = torch.zeros_like(u).sum(0, keepdim=True)  # (1, m) of the input's dtype
        return torch.minimum(torch.maximum(u, self.lower + zero), self.upper + zero)

    def _unsaturated(self, t: Tensor, x: Tensor) -> Tensor:
        # No dtype conversion is traced (an exported .to() asserts its input's dtype, so float64
        # inputs would be refused): the step index is ⌊t / Δt + margin⌋ clamped to 0..S-1, counted
        # by bucketize, and the gains meet the deviation in its dtype by adding zeros of that
        # dtype (exact: the same numbers as before for inputs of the run's dtype; also for N = 0).
        k = torch.bucketize(t / self.dt + _ROUNDING, self.step_numbers, right=True)
        deviation = x - self.reference[k]
        zero = torch.zeros_like(deviation).sum(0, keepdim=True)[:, :1]  # (1, 1): it promotes (a 0-d one would not)
        if self.kind == "gain":
            return self.feedforward[k] + deviation @ (self.gain + zero).T
        if self.kind == "gains":
            return self.feedforward[k] + ((self.gains + zero)[k] @ deviation.unsqueeze(-1)).squeeze(-1)
        inner = torch.empty_like(self.reference[k]).copy_(deviation)  # in the module's own dtype
        return self.feedforward[k] + self.feedback(k * self.dt, inner) + zero


def export_policy(policy: Policy, directory: str | Path, formats=FORMATS, *, system: str = "",
                  control_limits=None, say: Callable[[str], None] = lambda line: None) -> list[Path]:
    """Write ``policy`` as ``policy.<format>`` files in ``directory``; returns their paths.

    ``control_limits``: the system's (``system.control_limits``, or the pairs of a checkpoint's
    ``control_limits``); both files then clip u into them, as the simulators did.

    Nothing is written unless every file can be: the policy must be finite (a NaN or an
    infinity in any of its tensors is refused, naming the key), each file is made in memory,
    then all of them go into a temporary sibling folder that takes ``directory``'s place (see
    :func:`_replace_folder`): a full disk or a file-size limit leaves the previous export
    intact, and an existing export is replaced only whole (``say`` gets a line saying so)."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ValueError(f"formats={list(formats)}; expected a non-empty list of {', '.join(FORMATS)}")
    bad = non_finite_entries(policy.state_dict(), "policy.")
    if bad:
        raise ValueError(f"export: {bad[0]} holds NaN or inf{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}: "
                         "an exported controller must be finite; nothing written")
    limits = check_control_limits(control_limits, int(policy.feedforward.shape[1]), "export: control_limits")
    directory = Path(os.path.abspath(directory))
    law = FeedbackLaw(policy, limits).cpu().eval()  # its own copies: the caller's policy stays where it is
    if "npz" in formats and law.kind == "module":
        raise ValueError(f"export: formats={list(formats)}; npz holds gain matrices and the feedback "
                         f"{type(policy.feedback).__name__} is not linear in the state: export it with formats=[pt2]")
    blobs: dict[str, bytes] = {}  # every file's bytes, made before anything touches the disk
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
        buffer = io.BytesIO()  # in memory: torch's own file writer aborts the process on a failed write
        torch.export.save(program, buffer)
        blobs["policy.pt2"] = buffer.getvalue()
    if "npz" in formats:
        steps = law.feedforward.shape[0]
        gain = "gain" if law.kind == "gain" else "gains[k]"
        arrays = {"feedforward": law.feedforward.numpy(), law.kind: getattr(law, law.kind).numpy(),
                  "reference": law.reference.numpy(), "times": np.linspace(0.0, law.dt * steps, steps + 1),
                  "horizon": np.float64(law.dt * steps), "system": np.str_(system),
                  "formula": np.str_(f"u(t, x) = feedforward[k] + {gain} @ (x - reference[k]), "
                                     "k = clip(floor(t / (horizon / S)), 0, S - 1)")}
        if limits is not None:
            arrays["control_limits"] = limits.numpy()
            arrays["formula"] = np.str_(f"u(t, x) = clip(feedforward[k] + {gain} @ (x - reference[k]), "
                                        "control_limits[:, 0], control_limits[:, 1]), "
                                        "k = clip(floor(t / (horizon / S)), 0, S - 1)")
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        blobs["policy.npz"] = buffer.getvalue()
    _replace_folder(directory, blobs, say)
    return [directory / name for name in blobs]


def export_note(policy: Policy, formats, control_limits=None) -> str:
    """The line the export command prints after the files: how to call policy.pt2 (shapes and
    dtypes) and, for a system with limits, that u comes clipped into them; empty without pt2."""
    if "pt2" not in formats:
        return ""
    n, m = policy.reference.shape[1], policy.feedforward.shape[1]
    dtype = str(policy.feedforward.dtype).removeprefix("torch.")
    limits = check_control_limits(control_limits, m, "export: control_limits")
    clipped = "" if limits is None else f", clipped into the control limits ({limits_text(limits)})"
    return (f"note: policy.pt2 takes t (N,) and x (N, {n}) in float32 or float64 and returns u = program(t, x) "
            f"(N, {m}) in their dtype{clipped}; its numbers are the run's {dtype}")


def _is_export_file(path: Path) -> bool:
    return path.is_file() and path.name in {f"policy.{f}" for f in FORMATS}


def _siblings(directory: Path) -> re.Pattern:
    """The names of ``directory``'s temporary siblings: ``.<name>.<pid>.<random>.staging`` (the
    new export being written) and ``.<name>.<pid>.<random>.old`` (the previous one, being swapped out)."""
    return re.compile(rf"^\.{re.escape(directory.name)}\.(?P<pid>\d+)\.[0-9a-f]+\.(?P<kind>staging|old)$")


def _clean_siblings(directory: Path) -> None:
    """Remove the temporary siblings of killed exports; a previous export that a killed swap left
    as ``.old`` with no folder in its place is put back first."""
    pattern = _siblings(directory)
    for entry in sorted(directory.parent.iterdir(), key=lambda e: e.name.endswith(".staging")):
        match = pattern.match(entry.name)
        if match is None or process_runs(int(match.group("pid"))):
            continue
        if match.group("kind") == "old" and not directory.exists():
            os.rename(entry, directory)
        else:
            shutil.rmtree(entry, ignore_errors=True)


def _replace_folder(directory: Path, blobs: dict[str, bytes], say: Callable[[str], None]) -> None:
    """Make ``directory`` hold exactly ``blobs`` (name → bytes), all or nothing.

    The files are written and fsync'ed in a temporary sibling folder, which then takes the
    folder's place: an absent or empty folder is replaced in one atomic rename; a previous
    export is renamed aside first, then removed. A folder that holds anything but export
    files is refused (replacing it would delete them); so is the current folder or one above it.
    Any OSError (disk full, a file-size limit, no permission) is one :class:`WriteError` and
    leaves the folder as it was."""
    try:
        if directory.exists() and not directory.is_dir():
            raise WriteError(directory, "exists and is not a folder; nothing written")
        if Path.cwd() == directory or directory in Path.cwd().parents:
            raise WriteError(directory, "is the current folder or holds it; export into a folder of its own "
                                        "(output_dir=<new folder>); nothing written")
        previous = sorted(directory.iterdir()) if directory.is_dir() else []
    except OSError as error:  # an unreadable folder, a removed current folder
        raise WriteError(directory, f"cannot be read ({type(error).__name__}: {error.strerror or error}); "
                                    "nothing written") from None
    others = [p.name for p in previous if not _is_export_file(p)]
    if others:
        shown = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
        raise WriteError(directory, f"holds {shown} besides an export; an export folder is replaced only whole, "
                                    "so pass a new or empty output_dir; nothing written")
    token = f".{directory.name}.{os.getpid()}.{secrets.token_hex(4)}"
    staging, old = directory.parent / f"{token}.staging", directory.parent / f"{token}.old"
    current = directory
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        _clean_siblings(directory)
        staging.mkdir()
        for name, data in blobs.items():
            current = directory / name
            with open(staging / name, "xb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
        current = directory
        fsync_directory(staging)
        if previous:  # a non-empty folder cannot be renamed over: move it aside, then put the new one in
            os.rename(directory, old)
            try:
                os.rename(staging, directory)
            except BaseException:
                os.rename(old, directory)
                raise
        else:  # absent, or empty: one atomic rename
            os.rename(staging, directory)
        fsync_directory(directory.parent)
    except BaseException as error:
        shutil.rmtree(staging, ignore_errors=True)
        if isinstance(error, OSError):
            raise WriteError(current, f"could not be written ({type(error).__name__}: {error.strerror or error}); "
                                      "nothing was replaced: the previous export there, if any, is unchanged") from None
        raise
    if previous:
        shutil.rmtree(old, ignore_errors=True)
        say(f"export: replaced the previous export in {directory} whole "
            f"({', '.join(p.name for p in previous)} before; {', '.join(blobs)} now)")
