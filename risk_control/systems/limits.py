"""Box limits on the control: what an actuator can apply, per control (docs/method.md §1).

A system declares ``control_limits``: one pair ``[lower, upper]`` per control, where ``None``
(YAML ``null``) leaves that side unbounded. The simulators apply the policy's output through the
projection onto the box, ``sat(u) = min(max(u, lower), upper)`` entry by entry, which is what a
saturating actuator does: the dynamics and the running cost see ``sat(u)``. Its derivative is 1
inside the box (bounds included, as for ``torch.clamp``) and 0 outside, so a control that
saturates on a path passes no gradient back through that path's step: every engine multiplies
∂L/∂u_k by :func:`saturation_mask`. Foundations: imports nothing of the package.
"""
from __future__ import annotations

import math
import numbers
from typing import Any

import torch
from torch import Tensor

__all__ = ["check_control_limits", "saturate", "saturation_mask", "limits_text"]


def _bound(value: Any, side: float) -> float | None:
    """A bound's number (None: unbounded, ``side`` ±inf); None when the value is not a number."""
    if value is None:
        return side
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    value = float(value)
    return None if math.isnan(value) or value == -side else value


def check_control_limits(value: Any, control_dim: int, where: str = "control_limits") -> Tensor | None:
    """The limits as a float64 (m, 2) tensor [lower, upper] (±inf where unbounded), or None.

    ``value``: None (no limits), or ``control_dim`` pairs ``[lower, upper]`` of numbers or None with
    lower < upper (a sequence or an (m, 2) tensor/array). Anything else raises ValueError in one line
    naming the value and what was expected.
    """
    if value is None:
        return None
    expected = (f"{where} must be {control_dim} pair{'s' if control_dim != 1 else ''} [lower, upper], one per "
                "control, each a number or null (unbounded) with lower < upper")
    if isinstance(value, Tensor):
        value = value.detach().cpu().tolist()
    elif hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    try:
        pairs = [list(pair) for pair in value]
    except TypeError:
        raise ValueError(f"{expected}; got {value!r}") from None
    if len(pairs) != control_dim:
        raise ValueError(f"{expected}; got {len(pairs)} entr{'y' if len(pairs) == 1 else 'ies'}: {value!r}")
    rows = []
    for i, pair in enumerate(pairs):
        if len(pair) != 2:
            raise ValueError(f"{expected}; entry {i} is {pair!r}")
        lower, upper = _bound(pair[0], -math.inf), _bound(pair[1], math.inf)
        if lower is None or upper is None or not lower < upper:
            raise ValueError(f"{expected}; entry {i} is {pair!r}")
        rows.append((lower, upper))
    return torch.tensor(rows, dtype=torch.float64)


def saturate(u: Tensor, limits: Tensor | None) -> Tensor:
    """``u`` (..., m) projected onto the box (a new tensor); ``u`` itself when ``limits`` is None."""
    if limits is None:
        return u
    return torch.clamp(u, limits[:, 0].to(u), limits[:, 1].to(u))


def saturation_mask(u: Tensor, limits: Tensor) -> Tensor:
    """∂sat/∂u for the unsaturated control ``u`` (..., m): 1 where lower <= u <= upper, else 0, in u's dtype."""
    lower, upper = limits[:, 0].to(u), limits[:, 1].to(u)
    return ((u >= lower) & (u <= upper)).to(u.dtype)


def limits_text(limits: Tensor | None, names: tuple[str, ...] | None = None) -> str:
    """The limits in one phrase for logs, e.g. ``u0 in [-1, 1], u1 <= 2``; ``none`` without limits."""
    if limits is None:
        return "none"
    parts = []
    for i, (lower, upper) in enumerate(limits.tolist()):
        name = names[i] if names and i < len(names) else f"u{i}"
        if math.isinf(lower) and math.isinf(upper):
            parts.append(f"{name} free")
        elif math.isinf(lower):
            parts.append(f"{name} <= {upper:g}")
        elif math.isinf(upper):
            parts.append(f"{name} >= {lower:g}")
        else:
            parts.append(f"{name} in [{lower:g}, {upper:g}]")
    return ", ".join(parts)
