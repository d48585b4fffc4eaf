"""Upper bounds on the size keys, from the memory a run would need and the memory there is.

Before anything is allocated, the bytes of the training scenarios and the gradient engine's
tape (``scenarios.n_paths``, ``system.steps``, ``algorithm.chunk_size``), of the feedback (its
parameters with their gradient, optimizer moments and copies, ``policy.hidden``, ``policy.depth``,
``policy.segments``, and its per-step work: the activations each path's step keeps), of an
evaluation (its chunk, the kept costs of every checkpoint) and of the figure sample
(``n_trajectories``) are estimated from the shapes, and checked against the
machine's available memory (/proc/meminfo's MemAvailable, else the physical memory). A size
that cannot fit is refused with one :class:`~risk_control.errors.ConfigError` line naming the
key, the estimate and the limit, instead of dying in the allocator (or swapping) later.

The estimates are upper bounds of what the code allocates, per process (a torchrun rank
holds its shard of the paths): bytes per sample-step ≈ itemsize × (d for the noise, plus what
each engine keeps per step: the adjoint the states, reverse mode the autograd graph, the
pathwise engine the fundamental matrices). ``benchmarks/benchmark.py`` measures the adjoint
engine's real peak, which the estimate bounds from above.
"""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import ConfigError

# The fraction of the available memory a run may plan to use: the rest is Python, torch and the OS.
USABLE = 0.8
# Evaluation's documented bound: 10^6 paths within 2 GiB of RSS (README, tests/test_reliability.py).
EVALUATION_BUDGET = 2 * 2**30
EVALUATION_BASE = 600 * 2**20   # the interpreter, torch and matplotlib themselves


def available_bytes() -> int:
    """MemAvailable from /proc/meminfo (Linux), else the physical memory, else 2^63."""
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 2**63


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"


def tape_bytes_per_sample_step(engine: str, n: int, m: int, d: int, itemsize: int) -> int:
    """What a gradient pass keeps per path and grid step, beyond the scenarios themselves."""
    per = {"adjoint": 3 * n + 2 * m + d,               # states, controls, the backward sweep's buffers
           "reverse": 12 * (n + m + d),                 # autograd's saved tensors of every op of a step
           "pathwise": 3 * n + 2 * m + d + 2 * n * n}   # plus the fundamental matrices
    return itemsize * per.get(engine, per["reverse"])


def training_bytes(*, n_paths: int, steps: int, n: int, m: int, d: int, itemsize: int, engine: str,
                   chunk_size: int | None) -> int:
    """The scenario set (S, N, d) and the tape of one gradient pass over ``chunk_size`` paths."""
    chunk = min(chunk_size or n_paths, n_paths)
    scenarios = steps * n_paths * d * itemsize
    tape = steps * chunk * tape_bytes_per_sample_step(engine, n, m, d, itemsize)
    per_path = n_paths * 8 * 8  # costs, ζ, weights, collision flags and their copies
    return scenarios + tape + per_path


def evaluation_bytes(*, n_paths: int, chunk_size: int, steps: int, n: int, d: int, itemsize: int) -> int:
    """The kept costs (float64 and a float32 copy) and three chunks of noise in flight (one per
    worker of evaluation's two, and a shorter last one) with two chunks' states."""
    chunk = min(chunk_size, n_paths)
    return n_paths * 12 + 3 * chunk * steps * d * itemsize + 8 * chunk * n * itemsize


# The copies of the feedback's parameters a training run holds: the weights, their gradient, two
# optimizer moments, the safeguard's snapshot, the best iterate, a checkpoint's copy and a spare.
PARAMETER_COPIES = 8
# A drawn trajectory's own cost in the figure (matplotlib's line and its path), beyond its states.
FIGURE_BYTES_PER_TRAJECTORY = 4096
MLP = "risk_control.feedback.MLPFeedback"
TIME_VARYING = "risk_control.feedback.TimeVaryingFeedback"


def feedback_size(node, n: int, m: int) -> tuple[int, int, str | None]:
    """(parameters, activations per path and step, the size key that drives them) of the feedback a
    ``policy`` config node names (None: the linear gain); a user's own class counts as a gain."""
    target = str(node.get("_target_", "")) if node is not None else ""
    if target == TIME_VARYING:
        segments = int(node.get("segments", 10))
        count = segments + (str(node.get("interpolation", "constant")) == "linear")
        return count * m * n, m * n, "policy.segments"
    if target == MLP:
        hidden, depth = int(node.get("hidden", 16)), int(node.get("depth", 1))
        params = (n + 2) * hidden + (depth - 1) * (hidden + 1) * hidden + (hidden + 1) * m * n
        key = "policy.depth" if depth > hidden else "policy.hidden"
        return params, 2 * depth * hidden + 2 * m * n, key
    return m * n, 0, None


def module_size(module) -> tuple[int, int]:
    """(parameters, activations per path and step) of a built feedback module: its tensors, and
    two numbers (before and after the activation) per output of each of its linear layers."""
    import torch.nn as nn

    params = sum(p.numel() for p in module.parameters()) + sum(b.numel() for b in module.buffers())
    activations = sum(2 * layer.out_features for layer in module.modules() if isinstance(layer, nn.Linear))
    return params, activations


def trajectory_bytes(*, n_trajectories: int, steps: int, n: int, d: int, itemsize: int) -> int:
    """A figure's sample: its noise and states, their float64 copy for the plot and the lines drawn."""
    per = steps * d * itemsize + (steps + 1) * n * (itemsize + 2 * 8)
    return n_trajectories * (per + FIGURE_BYTES_PER_TRAJECTORY)


def check_fits(what: str, key: str, value: int, estimate: int, limit: int | None = None) -> None:
    """ConfigError when ``estimate`` exceeds ``limit`` (default: the usable available memory)."""
    limit = int(USABLE * available_bytes()) if limit is None else limit
    if estimate > limit:
        raise ConfigError(f"{key}={value} needs about {_human(estimate)} for {what}, more than the "
                          f"{_human(limit)} this run may use; lower {key}")
