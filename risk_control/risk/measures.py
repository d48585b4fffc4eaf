"""Coherent risk measures of an empirical cost distribution, and their dual sets.

Everything here is tensor maths on a cost vector ``costs`` of shape (N,): N sample
paths, each with probability 1/N, so ``E[X] = X.mean()``. Every risk measure has the
dual representation ``rho(Z) = max_{zeta in A} E[zeta Z]``, with ``A = d rho(0)``
a closed convex set of densities (mean-1 vectors of shape (N,)). Each class provides

* ``value(costs)``   -> 0-dim tensor, rho(Z) from its closed formula (not via zeta);
* ``project(y)``     -> (N,), exact Euclidean projection of y onto A;
* ``argmax(costs)``  -> (N,), a maximiser zeta* in A with E[zeta* Z] = rho(Z);
* ``lower_bound`` / ``upper_bound`` -> floats bounding every entry of every zeta in A.

Gradients: ``value`` keeps the autograd graph, and its gradient w.r.t. ``costs`` is
``argmax(costs) / N`` (a supergradient at ties). ``project`` and ``argmax`` detach
their input and return tensors without a graph. All outputs keep the input's dtype
and device.
"""
from __future__ import annotations

import abc
import math
import numbers
from typing import ClassVar

import torch
from torch import Tensor

from ..checks import non_finite

__all__ = ["RiskMeasure", "Expectation", "CVaR", "WorstCase", "MeanCVaR",
           "MeanUpperSemideviation", "REGISTRY", "make_risk", "project_box_mean", "var_rank"]


# --------------------------------------------------------------------------- checks
def _check_vector(x: object, what: str, where: str) -> Tensor:
    """Return ``x`` if it is a non-empty, finite, floating 1-D tensor, else raise."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{where}: {what} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 1 or x.numel() == 0:
        raise ValueError(f"{where}: {what} must be a non-empty 1-D tensor, "
                         f"got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{where}: {what} must be floating point, got dtype {x.dtype}")
    n_bad = non_finite(x)
    if n_bad:
        raise ValueError(f"{where}: got {n_bad} non-finite entries in {what} "
                         f"of shape {tuple(x.shape)}")
    return x


def _check_param(owner: str, pname: str, value: object, lo: float, hi: float,
                 lo_open: bool) -> float:
    """Return ``float(value)`` if it is a real number in the range, else raise ValueError."""
    rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
    # bool is an Integral in Python, but alpha=True is always a bug
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise ValueError(f"{owner}: {pname}={value!r} is not a real number, "
                         f"expected a value in {rng}")
    v = float(value)
    if not ((lo < v if lo_open else lo <= v) and v <= hi):  # NaN fails both
        raise ValueError(f"{owner}: {pname}={v!r} is outside {rng}")
    return v


# ---------------------------------------------------------------------- projections
def _piece_point(knots: Tensor, vals: Tensor, target: float) -> Tensor:
    """A point inside the linear piece on which a nondecreasing piecewise-linear f
    crosses ``target``. ``knots`` (K,) are sorted unique breakpoints, ``vals`` = f(knots).
    The piece may be one of the two unbounded end pieces."""
    k = int((vals < target).sum())
    if k == 0:
        return knots[0] - knots[0].abs().clamp(min=1.0)
    if k == knots.numel():
        return knots[-1] + knots[-1].abs().clamp(min=1.0)
    return 0.5 * (knots[k - 1] + knots[k])


def _box_tau(y: Tensor, tau: Tensor, lo: float, hi: float) -> Tensor:
    """Root of sum(clip(y - t, lo, hi)) = N on the linear piece that contains ``tau``."""
    d = y - tau
    low, high = d <= lo, d >= hi
    mid = ~(low | high)
    m = mid.sum()
    if int(m) == 0:  # f is flat here, so tau itself is a root
        return tau
    # counts are cast first: int tensor * python float would drop to float32
    hi_part = high.sum().to(y.dtype) * hi if math.isfinite(hi) else 0.0  # avoids 0*inf
    rhs = torch.where(mid, y, 0.0).sum() + low.sum().to(y.dtype) * lo + hi_part
    return (rhs - y.numel()) / m


def _project_box_mean(y: Tensor, lo: float, hi: float) -> Tensor:
    n = y.numel()
    if lo == hi:  # the set is the single point zeta = 1
        return torch.ones_like(y)
    # sum(zeta) is fixed, so shifting y only shifts tau; centring keeps prefix sums small
    y = y - y.median()
    ys = torch.sort(y).values
    csum = torch.cat([ys.new_zeros(1), torch.cumsum(ys, 0)])
    # f(t) = sum clip(y - t, lo, hi) is continuous, nonincreasing and linear between
    # the knots y_i - hi, y_i - lo; evaluate it at all knots at once with prefix sums.
    parts = [y - lo] + ([y - hi] if math.isfinite(hi) else [])
    knots = torch.unique(torch.cat(parts))  # sorted ascending
    a = torch.searchsorted(ys, knots + lo, right=True)  # ys[:a] clip to lo
    b = torch.searchsorted(ys, knots + hi) if math.isfinite(hi) else torch.full_like(a, n)
    a = torch.minimum(a, b)  # ys[b:] clip to hi; guards rounding when hi - lo is tiny
    csum_a, csum_b = csum[a], csum[b]
    a, b = a.to(y.dtype), b.to(y.dtype)  # int tensor * python float would give float32
    f = a * lo + (csum_b - csum_a) - (b - a) * knots
    if math.isfinite(hi):
        f = f + (n - b) * hi
    # prefix sums only locate the piece; the root comes from exact masked sums, and a
    # second (Newton) solve repairs a piece misjudged by prefix-sum rounding near a knot
    tau = _box_tau(y, _box_tau(y, _piece_point(knots, -f, -float(n)), lo, hi), lo, hi)
    return torch.clamp(y - tau, lo, hi)


def project_box_mean(y: Tensor, lo: float, hi: float) -> Tensor:
    """Exact Euclidean projection of ``y`` (N,) onto {lo <= zeta <= hi, mean(zeta) = 1}.

    The solution is ``clip(y - tau, lo, hi)`` with the scalar tau making the mean 1.
    tau is found exactly (to rounding) in O(N log N) by locating the linear piece of
    ``t -> sum clip(y - t, lo, hi)`` that crosses N and solving it in closed form.
    Requires finite ``lo <= 1 <= hi``; ``hi = math.inf`` is allowed. Returns (N,),
    same dtype/device as ``y``, without autograd graph.
    """
    y = _check_vector(y, "y", "project_box_mean").detach()
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and lo <= 1.0 <= hi):
        raise ValueError(f"project_box_mean: need finite lo <= 1 <= hi for the set to be "
                         f"non-empty, got lo={lo}, hi={hi}")
    return _project_box_mean(y, lo, hi)


def _semidev_s(w: Tensor, s: Tensor, c: float) -> Tensor:
    """Root of phi(s) = sum(x - clip(x, 0, c)), x = w + s, on the piece containing s."""
    x = w + s
    neg, pos = x < 0, x > c
    m = neg.sum() + pos.sum()
    if int(m) == 0:  # phi is flat (= 0) here
        return s
    return -(torch.where(neg | pos, w, 0.0).sum() - pos.sum().to(w.dtype) * c) / m


def _project_semideviation(y: Tensor, c: float) -> Tensor:
    """Projection onto {1 + h - mean(h) : h in [0, c]^N}. With w = y - 1 the problem is
    min_{h, s} |h - w - s|^2 (it differs from the original by a constant), so
    h = clip(w + s, 0, c) where s solves phi(s) = 0, phi nondecreasing piecewise linear."""
    if c == 0.0:
        return torch.ones_like(y)
    n = y.numel()
    w = y - y.median()  # a shift of w moves s but leaves h, hence zeta, unchanged
    ws = torch.sort(w).values
    csum = torch.cat([ws.new_zeros(1), torch.cumsum(ws, 0)])
    knots = torch.unique(torch.cat([-w, c - w]))
    a = torch.searchsorted(ws, -knots)  # ws[:a] have w + s < 0
    b = torch.maximum(torch.searchsorted(ws, c - knots, right=True), a)  # ws[b:]: > c
    phi = csum[a] + (csum[n] - csum[b])
    a, b = a.to(w.dtype), b.to(w.dtype)
    phi = phi + a * knots + (n - b) * (knots - c)
    s = _semidev_s(w, _semidev_s(w, _piece_point(knots, phi, 0.0), c), c)  # as for box
    h = torch.clamp(w + s, 0.0, c)
    return 1.0 + h - h.mean()


# ----------------------------------------------------------------------- CVaR kernels
def var_rank(n: int, alpha: float) -> int:
    """j = ⌈αN⌉ clipped to [1, N]: VaR_α of N equally likely samples is their j-th largest,
    the t at which t + E[(Z − t)+]/α is least."""
    return min(max(math.ceil(n * alpha), 1), n)


def _cvar_value(z: Tensor, alpha: float) -> Tensor:
    """inf_t t + E[(Z - t)+]/alpha; the inf is attained at the ceil(alpha N)-th largest
    sample. t stays in the graph: it carries the fractional weight of the gradient."""
    j = var_rank(z.numel(), alpha)
    t = torch.topk(z, j).values[-1]
    return t + torch.relu(z - t).mean() / alpha


def _cvar_argmax(z: Tensor, alpha: float) -> Tensor:
    """Weights 1/alpha on the floor(alpha N) largest samples, the remainder on the next."""
    n = z.numel()
    k = min(n, math.floor(n * alpha))
    # alpha*N may round across an integer; clamping keeps zeta feasible either way
    rem = min(max(n - k / alpha, 0.0), 1.0 / alpha)
    wts = torch.zeros_like(z)
    wts[:k] = 1.0 / alpha
    if k < n:
        wts[k] = rem
    zeta = torch.empty_like(z)
    zeta[torch.argsort(z, descending=True)] = wts
    return zeta


# ---------------------------------------------------------------------------- classes
class RiskMeasure(abc.ABC):
    """A coherent risk measure rho on N equally likely samples.

    Subclasses implement ``_value``, ``_project``, ``_argmax`` and the two bounds; the
    public methods validate inputs (1-D, non-empty, floating, finite) first.
    """

    name: ClassVar[str]
    _fields: ClassVar[tuple[str, ...]] = ()  # constructor parameters, for __repr__

    def value(self, costs: Tensor) -> Tensor:
        """rho(costs) as a 0-dim tensor; costs (N,). Keeps the autograd graph."""
        return self._value(_check_vector(costs, "costs", f"{type(self).__name__}.value"))

    def project(self, y: Tensor) -> Tensor:
        """Euclidean projection of y (N,) onto d rho(0); returns (N,), no graph."""
        y = _check_vector(y, "y", f"{type(self).__name__}.project")
        return self._project(y.detach())

    def argmax(self, costs: Tensor) -> Tensor:
        """zeta* (N,) in d rho(0) maximising E[zeta costs]; (zeta*costs).mean() = value."""
        costs = _check_vector(costs, "costs", f"{type(self).__name__}.argmax")
        return self._argmax(costs.detach())

    @property
    @abc.abstractmethod
    def upper_bound(self) -> float:
        """Upper bound on the entries of every zeta in d rho(0) (may be math.inf)."""

    @property
    @abc.abstractmethod
    def lower_bound(self) -> float:
        """Lower bound on the entries of every zeta in d rho(0)."""

    def count_at_upper(self, zeta: Tensor) -> Tensor:
        """How many entries of ``zeta`` sit at the upper bound (to a relative 1e-9), as a 0-dim
        integer tensor on zeta's device; 0 when the bound is infinite."""
        upper = self.upper_bound
        return (zeta >= upper * (1 - 1e-9)).sum() if math.isfinite(upper) else zeta.new_zeros((), dtype=torch.int64)

    @abc.abstractmethod
    def _value(self, z: Tensor) -> Tensor: ...

    @abc.abstractmethod
    def _project(self, y: Tensor) -> Tensor: ...

    @abc.abstractmethod
    def _argmax(self, z: Tensor) -> Tensor: ...

    def __repr__(self) -> str:
        args = ", ".join(f"{f}={getattr(self, f)!r}" for f in self._fields)
        return f"{type(self).__name__}({args})"


class Expectation(RiskMeasure):
    """rho(Z) = E[Z]; d rho(0) = {zeta = 1}."""

    name = "expectation"
    upper_bound = lower_bound = 1.0

    def _value(self, z: Tensor) -> Tensor:
        return z.mean()

    def _project(self, y: Tensor) -> Tensor:
        return torch.ones_like(y)

    def _argmax(self, z: Tensor) -> Tensor:
        return torch.ones_like(z)


class CVaR(RiskMeasure):
    """rho(Z) = inf_t t + E[(Z - t)+]/alpha, alpha in (0, 1] (mean of the worst alpha
    tail); d rho(0) = {0 <= zeta <= 1/alpha, E[zeta] = 1}."""

    name = "cvar"
    _fields = ("alpha",)
    lower_bound = 0.0

    def __init__(self, alpha: float) -> None:
        self.alpha = _check_param("CVaR", "alpha", alpha, 0.0, 1.0, lo_open=True)

    @property
    def upper_bound(self) -> float:
        return 1.0 / self.alpha

    def _value(self, z: Tensor) -> Tensor:
        return _cvar_value(z, self.alpha)

    def _project(self, y: Tensor) -> Tensor:
        return _project_box_mean(y, 0.0, self.upper_bound)

    def _argmax(self, z: Tensor) -> Tensor:
        return _cvar_argmax(z, self.alpha)


class WorstCase(RiskMeasure):
    """rho(Z) = max Z; d rho(0) = {zeta >= 0, E[zeta] = 1} (the scaled simplex)."""

    name = "worst_case"
    upper_bound = math.inf
    lower_bound = 0.0

    def _value(self, z: Tensor) -> Tensor:
        return z.max()

    def _project(self, y: Tensor) -> Tensor:
        return _project_box_mean(y, 0.0, math.inf)

    def _argmax(self, z: Tensor) -> Tensor:
        zeta = torch.zeros_like(z)
        zeta[torch.argmax(z)] = float(z.numel())  # all the mass on one maximal sample
        return zeta


class MeanCVaR(RiskMeasure):
    """rho(Z) = (1 - w) E[Z] + w CVaR_alpha(Z), w in [0, 1];
    d rho(0) = {1 - w <= zeta <= 1 - w + w/alpha, E[zeta] = 1}."""

    name = "mean_cvar"
    _fields = ("weight", "alpha")

    def __init__(self, weight: float, alpha: float) -> None:
        self.weight = _check_param("MeanCVaR", "weight", weight, 0.0, 1.0, lo_open=False)
        self.alpha = _check_param("MeanCVaR", "alpha", alpha, 0.0, 1.0, lo_open=True)

    @property
    def upper_bound(self) -> float:
        # written as 1 + (...) >= 1 so that rounding can never make the set empty
        return 1.0 + self.weight * (1.0 / self.alpha - 1.0)

    @property
    def lower_bound(self) -> float:
        return 1.0 - self.weight

    def _value(self, z: Tensor) -> Tensor:
        return (1.0 - self.weight) * z.mean() + self.weight * _cvar_value(z, self.alpha)

    def _project(self, y: Tensor) -> Tensor:
        return _project_box_mean(y, self.lower_bound, self.upper_bound)

    def _argmax(self, z: Tensor) -> Tensor:
        return (1.0 - self.weight) + self.weight * _cvar_argmax(z, self.alpha)


class MeanUpperSemideviation(RiskMeasure):
    """rho(Z) = E[Z] + c E[(Z - E Z)+], c in [0, 1];
    d rho(0) = {1 + h - E[h] : 0 <= h <= c} = {E[zeta] = 1, max zeta - min zeta <= c}.

    The bounds 1 - c and 1 + c hold for every N; for finite N the entries actually
    stay within 1 +- c (N - 1)/N, so a zeta never sits exactly at ``upper_bound``.
    """

    name = "semideviation"
    _fields = ("c",)

    def __init__(self, c: float) -> None:
        self.c = _check_param("MeanUpperSemideviation", "c", c, 0.0, 1.0, lo_open=False)

    @property
    def upper_bound(self) -> float:
        return 1.0 + self.c

    @property
    def lower_bound(self) -> float:
        return 1.0 - self.c

    def _value(self, z: Tensor) -> Tensor:
        m = z.mean()
        return m + self.c * torch.relu(z - m).mean()

    def _project(self, y: Tensor) -> Tensor:
        return _project_semideviation(y, self.c)

    def _argmax(self, z: Tensor) -> Tensor:
        h = self.c * (z > z.mean()).to(z.dtype)
        return 1.0 + h - h.mean()


# --------------------------------------------------------------------------- registry
REGISTRY: dict[str, type[RiskMeasure]] = {
    cls.name: cls
    for cls in (Expectation, CVaR, WorstCase, MeanCVaR, MeanUpperSemideviation)
}


def make_risk(name: str, **params: float) -> RiskMeasure:
    """Build the risk measure registered as ``name`` with the given parameters,
    e.g. ``make_risk("cvar", alpha=0.05)``. Unknown names raise ValueError."""
    try:
        cls = REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown risk measure {name!r}; known: "
                         f"{', '.join(sorted(REGISTRY))}") from None
    return cls(**params)
