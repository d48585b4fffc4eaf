"""Type predicates for argument checks, shared by every layer.

Python's ``bool`` is an ``int``, but ``n_paths=True`` or ``alpha=False`` is always a bug, so
these predicates refuse booleans. Each caller raises its own one-line error naming the value
and what it expected.
"""
from __future__ import annotations

import math
import numbers
from typing import Any

__all__ = ["is_int", "is_real"]


def is_int(value: Any) -> bool:
    """An integer (Python or NumPy), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """A finite real number (an integer included), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))
