"""The fields a configuration schema is made of: every key of conf/ with its type and range.

A schema is a :class:`Node` of :class:`Field` leaves (and nested nodes).
:func:`~risk_control.config.check.check` walks a composed config against it and raises :class:`ConfigError`
with ONE line naming the full key, the value and the bound, for

* a value of the wrong type or out of range: ``algorithm.eta=-0.1 must be a number in [0, inf)``;
* a key the schema does not know (a misspelling added with ``+``):
  ``algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, chunk_size, ...``;
* a required key that is absent or ``???``: ``scenarios.seed is missing from the config``.

Groups whose node is built by ``instantiate`` (system, risk, optimizer) are
:class:`Variants`: their schema is chosen by ``_target_``. A ``_target_`` the
schema does not list (a user's own System subclass) gets its keys from the
class's constructor signature and its ranges from the constructor itself.
"""
from __future__ import annotations

import difflib
import math
import numbers
from abc import ABC, abstractmethod
from typing import Any, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf

from ..checks import is_int, is_real
from ..errors import ConfigError

__all__ = ["Field", "Int", "Real", "Bool", "Text", "Choice", "Reals", "RealOrReals", "Discs", "Texts", "TextOrTexts",
           "Node", "Variants", "show", "META_KEYS"]


# Keys Hydra's instantiate reads; any instantiable node may carry them.
META_KEYS = ("_target_", "_partial_", "_convert_", "_recursive_", "_args_")


def show(value: Any) -> str:
    """``value`` as a message shows it: containers as plain lists and dicts, strings quoted,
    booleans and None as YAML writes them (true, false, null)."""
    if isinstance(value, (DictConfig, ListConfig)):
        value = OmegaConf.to_container(value, resolve=False)
    if isinstance(value, bool) or value is None:
        return {True: "true", False: "false", None: "null"}[value]
    return repr(value)


def _is_list(value: Any) -> bool:
    return isinstance(value, (ListConfig, list, tuple))


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    left = "(" if lo_open or not math.isfinite(lo) else "["
    right = ")" if hi_open or not math.isfinite(hi) else "]"
    return f"{left}{lo:g}, {hi:g}{right}"


# ----------------------------------------------------------------- leaves
class Field(ABC):
    """A leaf: ``accepts(value)`` says whether a value is allowed, ``bound()`` says what is.

    ``nullable`` also admits None; ``required=False`` lets the key be absent.
    """

    def __init__(self, *, nullable: bool = False, required: bool = True):
        self.nullable, self.required = nullable, required

    @abstractmethod
    def accepts(self, value: Any) -> bool:
        """Whether ``value`` is allowed."""

    @abstractmethod
    def bound(self) -> str:
        """What is allowed, for the error message."""

    def check(self, key: str, value: Any) -> None:
        if value is None and self.nullable:
            return
        if not self.accepts(value):
            raise ConfigError(f"{key}={show(value)} must be {self.bound()}{' or null' if self.nullable else ''}")


class Int(Field):
    """An integer (not a bool) in [lo, hi]."""

    def __init__(self, lo: float = -math.inf, hi: float = math.inf, *, hi_name: str | None = None, **kw):
        super().__init__(**kw)
        self.lo, self.hi, self.hi_name = lo, hi, hi_name or str(hi)

    def accepts(self, value):
        return is_int(value) and self.lo <= value <= self.hi

    def bound(self):
        if self.lo == 1 and not math.isfinite(self.hi):
            return "a positive integer"
        if not math.isfinite(self.hi):
            return f"an integer >= {self.lo}"
        return f"an integer in [{self.lo}, {self.hi_name}]"


class Real(Field):
    """A finite number (an int is fine, a bool is not) in [lo, hi], either end open as asked."""

    def __init__(self, lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
                 hi_open: bool = False, **kw):
        super().__init__(**kw)
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open

    def accepts(self, value):
        if not is_real(value):
            return False
        v = float(value)
        return (self.lo < v if self.lo_open else self.lo <= v) and (v < self.hi if self.hi_open else v <= self.hi)

    def bound(self):
        if not (math.isfinite(self.lo) or math.isfinite(self.hi)):
            return "a finite number"
        return f"a number in {_interval(self.lo, self.hi, self.lo_open, self.hi_open)}"


class Bool(Field):
    """true or false; ``only`` pins one of them (an optimizer's ``_partial_: true``)."""

    def __init__(self, only: bool | None = None, **kw):
        super().__init__(**kw)
        self.only = only

    def accepts(self, value):
        return isinstance(value, bool) and (self.only is None or value is self.only)

    def bound(self):
        return "true or false" if self.only is None else str(self.only).lower()


class Text(Field):
    """A non-empty string (a path, a class name)."""

    def accepts(self, value):
        return isinstance(value, str) and value != ""

    def bound(self):
        return "a non-empty string"


class Choice(Field):
    """One of a few strings; ``prefixes`` also admits strings that start with one (``cuda:1``)."""

    def __init__(self, options: Sequence[str], *, prefixes: Sequence[str] = (), **kw):
        super().__init__(**kw)
        self.options, self.prefixes = tuple(options), tuple(prefixes)

    def accepts(self, value):
        return isinstance(value, str) and (value in self.options or value.startswith(self.prefixes))

    def bound(self):
        extra = "".join(f" (or {p}<index>)" for p in self.prefixes)
        return f"one of {', '.join(self.options)}{extra}"

    def check(self, key: str, value: Any) -> None:
        try:
            super().check(key, value)
        except ConfigError as error:  # a near miss of one option: name it
            near = difflib.get_close_matches(value, self.options, n=1) if isinstance(value, str) else []
            raise ConfigError(f"{error}; did you mean {key}={near[0]}?" if near else str(error)) from None


class Choices(Choice):
    """A non-empty list of distinct strings, each one of ``options``."""

    def accepts(self, value):
        return (_is_list(value) and len(value) > 0 and len(set(map(str, value))) == len(value)
                and all(super(Choices, self).accepts(v) for v in value))

    def bound(self):
        return f"a non-empty list of distinct names from {', '.join(self.options)}"


class Reals(Field):
    """A list of numbers, each in [lo, hi]: exactly ``length`` of them (None: at least
    ``min_length``), ending at ``last`` when given (the reference continuation ends at 1.0)."""

    def __init__(self, length: int | None = None, lo: float = -math.inf, hi: float = math.inf, *,
                 lo_open: bool = False, hi_open: bool = False, min_length: int = 0,
                 max_length: int | None = None, last: float | None = None, **kw):
        super().__init__(**kw)
        self.length, self.min_length, self.max_length, self.last = length, min_length, max_length, last
        self.item = Real(lo, hi, lo_open=lo_open, hi_open=hi_open)

    def accepts(self, value):
        if not _is_list(value):
            return False
        items = list(value)
        size_ok = len(items) == self.length if self.length is not None else \
            self.min_length <= len(items) <= (self.max_length or len(items))
        return (size_ok and all(self.item.accepts(v) for v in items)
                and (self.last is None or (len(items) > 0 and items[-1] == self.last)))

    def bound(self):
        if self.length is not None:
            count = f"{self.length} "
        elif self.max_length:
            count = f"{self.min_length} to {self.max_length} "
        else:
            count = f"at least {self.min_length} " if self.min_length else ""
        item = self.item
        bounded = math.isfinite(item.lo) or math.isfinite(item.hi)
        rng = f" in {_interval(item.lo, item.hi, item.lo_open, item.hi_open)}" if bounded else ""
        end = f" ending at {self.last:.1f}" if self.last is not None else ""
        return f"a list of {count}numbers{rng}{end}"


class Ints(Field):
    """A list of at least ``min_length`` integers (not bools), each in [lo, hi]."""

    def __init__(self, *, min_length: int = 0, lo: float = -math.inf, hi: float = math.inf, **kw):
        super().__init__(**kw)
        self.min_length, self.item = min_length, Int(lo, hi)

    def accepts(self, value):
        return _is_list(value) and len(value) >= self.min_length and all(self.item.accepts(v) for v in value)

    def bound(self):
        return f"a list of at least {self.min_length} {self.item.bound().replace('an integer', 'integers')}"


class RealOrReals(Reals):
    """One number in [lo, hi] (the same for every entry) or a list of ``length`` such numbers."""

    def accepts(self, value):
        return self.item.accepts(value) or super().accepts(value)

    def bound(self):
        return f"{self.item.bound()} or {super().bound()}"


class Discs(Field):
    """A list of obstacles ``[c_x, c_y, r]``: finite numbers, radius r > 0."""

    def accepts(self, value):
        return _is_list(value) and all(_is_list(d) and len(d) == 3 and all(is_real(v) for v in d) and d[2] > 0
                                       for d in value)

    def bound(self):
        return "a list of discs [c_x, c_y, r] with r > 0"


class ControlLimits(Field):
    """Box limits on the control: ``length`` pairs ``[lower, upper]``, one per control, each end a
    finite number or None (unbounded), lower < upper (:mod:`risk_control.systems.limits`)."""

    def __init__(self, length: int, **kw):
        super().__init__(**kw)
        self.length = length

    def accepts(self, value):
        def pair(p):
            return (_is_list(p) and len(p) == 2 and all(v is None or is_real(v) for v in p)
                    and (p[0] is None or p[1] is None or p[0] < p[1]))
        return _is_list(value) and len(value) == self.length and all(pair(p) for p in value)

    def bound(self):
        return (f"a list of {self.length} pair{'s' if self.length != 1 else ''} [lower, upper], one per control, "
                "each a number or null (unbounded) with lower < upper")


class Texts(Field):
    """A list of strings (paths); ``names`` also admits numbers (a label such as 0.05)."""

    def __init__(self, names: bool = False, **kw):
        super().__init__(**kw)
        self.names = names

    def accepts(self, value):
        kinds = (str, numbers.Real) if self.names else (str,)
        return _is_list(value) and all(isinstance(v, kinds) and not isinstance(v, bool) for v in value)

    def bound(self):
        return "a list of names" if self.names else "a list of paths"


class TextOrTexts(Texts):
    """A non-empty string or a list of strings."""

    def accepts(self, value):
        return (isinstance(value, str) and value != "") or super().accepts(value)

    def bound(self):
        return "a path or a list of paths"


# ----------------------------------------------------------------- nodes
class Node:
    """A mapping key -> Field | Node | Variants. No other key is allowed in it, except the names
    in ``extra`` (any value; ``"*"`` admits every key)."""

    def __init__(self, fields: dict, *, required: bool = True, nullable: bool = False,
                 extra: Sequence[str] = ()):
        self.fields, self.required, self.nullable, self.extra = dict(fields), required, nullable, tuple(extra)


class Variants:
    """An instantiable node whose schema is chosen by its ``_target_`` (see the module docstring)."""

    def __init__(self, schemas: dict[str, Node], *, required: bool = True, nullable: bool = False):
        self.schemas, self.required, self.nullable = dict(schemas), required, nullable
