"""The checks of one value read from a file: each returns the value or raises :class:`Bad` naming the key.

:func:`tensor_value` (type, dtype, dense layout, shape, finiteness, sign), :func:`integer` (range),
:func:`number` (finite, positive or non-negative), :func:`of_type` and :func:`numbers` (a list
of numbers) are the leaves of :mod:`risk_control.io.checkpoint_schema`.
"""
from __future__ import annotations

import math
from typing import Any, Iterable

import torch

__all__ = ["FLOATS", "MAX_INT", "Bad", "shape_text", "tensor_value", "integer", "number", "of_type", "numbers"]

FLOATS = (torch.float32, torch.float64)
MAX_INT = 2**62


class Bad(Exception):
    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}")


def shape_text(shape: Iterable[int]) -> str:
    return "(" + ", ".join(str(int(s)) for s in shape) + ("," if len(tuple(shape)) == 1 else "") + ")"


def tensor_value(value: Any, key: str, shape: tuple | None = None, dtypes: tuple = FLOATS,
            nonnegative: bool = False, why: str = "") -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise Bad(key, f"is {type(value).__name__}, expected a tensor")
    if value.dtype not in dtypes:
        raise Bad(key, f"dtype {str(value.dtype).removeprefix('torch.')}, expected "
                        + " or ".join(str(d).removeprefix("torch.") for d in dtypes))
    if value.layout != torch.strided:
        raise Bad(key, "is not a dense tensor")
    if shape is not None and tuple(value.shape) != tuple(shape):
        raise Bad(key, f"shape {shape_text(value.shape)}, expected {shape_text(shape)}" + (f" ({why})" if why else ""))
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        raise Bad(key, "holds NaN or inf")
    if nonnegative and bool((value < 0).any()):
        raise Bad(key, "holds negative entries")
    return value


def integer(value: Any, key: str, low: int = 0, high: int = MAX_INT) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise Bad(key, f"is {type(value).__name__} {value!r:.40}, expected an integer")
    if not low <= value <= high:
        raise Bad(key, f"is {value}, outside {low} … {high}")
    return value


def number(value: Any, key: str, *, finite: bool = True, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise Bad(key, f"is {type(value).__name__} {value!r:.40}, expected a number")
    value = float(value)
    if math.isnan(value) or (finite and not math.isfinite(value)):
        raise Bad(key, f"is {value}, expected a finite number")
    if (positive and not value > 0) or (nonnegative and value < 0):
        raise Bad(key, f"is {value}, expected a {'positive' if positive else 'non-negative'} number")
    return value


def of_type(value: Any, key: str, kinds: type | tuple) -> Any:
    if isinstance(value, bool) and bool not in (kinds if isinstance(kinds, tuple) else (kinds,)):
        raise Bad(key, "is bool")
    if not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in (kinds if isinstance(kinds, tuple) else (kinds,)))
        raise Bad(key, f"is {type(value).__name__}, expected {names}")
    return value


def numbers(value: Any, key: str, **limits) -> None:
    for i, item in enumerate(of_type(value, key, (list, tuple))):
        number(item, f"{key}.{i}", **limits)
