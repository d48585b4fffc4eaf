"""Predicates for argument checks, shared by every layer.

Python's ``bool`` is an ``int``, but ``n_paths=True`` or ``alpha=False`` is always a bug, so
:func:`is_int` and :func:`is_real` refuse booleans; :func:`non_finite` counts the NaN and ±inf
entries of a tensor (path costs, gradients, ζ), the one finiteness check of the package. Each
caller raises its own one-line error naming the value and what it expected.
"""
from __future__ import annotations

import math
import numbers
from typing import Any

import torch

__all__ = ["is_int", "is_real", "non_finite"]


def is_int(value: Any) -> bool:
    """An integer (Python or NumPy), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """A finite real number (an integer included), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))


def non_finite(x: torch.Tensor) -> int:
    """How many entries of ``x`` are NaN or ±inf: one reduction when all are finite, a count only then not."""
    finite = torch.isfinite(x)
    return 0 if bool(finite.all()) else int((~finite).sum())
