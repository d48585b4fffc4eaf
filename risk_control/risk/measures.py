"""Coherent risk measures of an empirical cost distribution, and their dual sets.

Everything here is tensor maths on a cost vector ``costs`` of shape (N,): N sample
paths, each with probability 1/N, so ``E[X] = X.mean()``. Every risk measure has the
dual representation ``rho(Z) = max_{zeta in A} E[zeta Z]``, with ``A = d rho(0)``
a closed convex set of densities (mean-1 vectors of shape (N,)). Each class provides

* ``value(costs)``   -> 0-dim tensor, rho(Z) from its closed formula (not via zeta);
* ``project(y)``     -> (N,), exact Euclidean projection of y onto A;
* ``argmax(costs)``  -> (N,), a maximiser zeta* in A with E[zeta* Z] = rho(Z);
* ``lower_bound`` / ``upper_bound`` -> floats bounding every entry of every zeta in A.

Each measure is written once, against a :class:`~risk_control.risk.communicator.Communicator`
(its means, maxima, order statistics, root finding and top weights): every method takes an
optional ``comm``, by default the single-process one whose primitives are the exact local
algorithms; under torchrun each rank passes its shard and the run's communicator, and gets the
measure of the global sample. :class:`DistributedRisk` binds a measure to a communicator.

Gradients: ``value`` keeps the autograd graph (in one process), and its gradient w.r.t.
``costs`` is ``argmax(costs) / N`` (a supergradient at ties). ``project`` and ``argmax``
detach their input and return tensors without a graph. All outputs keep the input's dtype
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
from .communicator import LOCAL, Communicator
from .projections import box_projection, semideviation_projection

__all__ = ["RiskMeasure", "Expectation", "CVaR", "WorstCase", "MeanCVaR",
           "MeanUpperSemideviation", "DistributedRisk", "REGISTRY", "make_risk", "project_box_mean", "var_rank"]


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
def project_box_mean(y: Tensor, lo: float, hi: float, comm: Communicator = LOCAL) -> Tensor:
    """Exact Euclidean projection of ``y`` (N,) onto {lo <= zeta <= hi, mean(zeta) = 1}.

    The solution is ``clip(y - tau, lo, hi)`` with the scalar tau making the mean 1
    (:func:`risk_control.risk.projections.box_projection`); in one process tau is found
    exactly (to rounding) in O(N log N). Requires finite ``lo <= 1 <= hi``; ``hi = math.inf``
    is allowed. Returns (N,), same dtype/device as ``y``, without autograd graph.
    """
    y = _check_vector(y, "y", "project_box_mean").detach()
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and lo <= 1.0 <= hi):
        raise ValueError(f"project_box_mean: need finite lo <= 1 <= hi for the set to be "
                         f"non-empty, got lo={lo}, hi={hi}")
    return _collective(box_projection, y, comm, lo, hi)


# ----------------------------------------------------------------------- CVaR kernels
def var_rank(n: int, alpha: float) -> int:
    """j = ⌈αN⌉ clipped to [1, N]: VaR_α of N equally likely samples is their j-th largest,
    the t at which t + E[(Z − t)+]/α is least."""
    return min(max(math.ceil(n * alpha), 1), n)


def _cvar_value(z: Tensor, alpha: float, comm: Communicator) -> Tensor:
    """inf_t t + E[(Z - t)+]/alpha; the inf is attained at the ceil(alpha N)-th largest
    sample. t stays in the graph: it carries the fractional weight of the gradient."""
    t = comm.kth_largest(z, var_rank(comm.numel(z), alpha))
    return t + comm.mean(torch.relu(z - t)) / alpha


def _cvar_argmax(z: Tensor, alpha: float, comm: Communicator) -> Tensor:
    """Weights 1/alpha on the floor(alpha N) largest samples, the remainder on the next."""
    n = comm.numel(z)
    k = min(n, math.floor(n * alpha))
    # alpha*N may round across an integer; clamping keeps zeta feasible either way
    rem = min(max(n - k / alpha, 0.0), 1.0 / alpha)
    return comm.top_weights(z, k, 1.0 / alpha, rem)


def _collective(hook, x: Tensor, comm: Communicator, *args):
    """``hook(x, *args, comm)`` in one process; sharded, on x in float64, the result cast back to
    x's dtype (detached: the collectives carry no graph)."""
    if not comm.distributed:
        return hook(x, *args, comm)
    return hook(x.detach().double(), *args, comm).to(x.dtype)


# ---------------------------------------------------------------------------- classes
class RiskMeasure(abc.ABC):
    """A coherent risk measure rho on N equally likely samples.

    Subclasses implement ``_value``, ``_project``, ``_argmax`` and the two bounds; the
    public methods validate inputs (1-D, non-empty, floating, finite) first. Each hook takes
    the samples and a :class:`~risk_control.risk.communicator.Communicator`; a measure whose
    hooks reduce only through the communicator's primitives sets ``collective = True`` and then
    holds, unchanged, for a sample sharded across processes (``comm``: the run's communicator,
    each rank passing its shard; default: the single-process one).
    """

    name: ClassVar[str]
    _fields: ClassVar[tuple[str, ...]] = ()  # constructor parameters, for __repr__
    collective: ClassVar[bool] = False

    def value(self, costs: Tensor, comm: Communicator | None = None) -> Tensor:
        """rho(costs) as a 0-dim tensor; costs (N,). Keeps the autograd graph in one process."""
        costs = _check_vector(costs, "costs", f"{type(self).__name__}.value")
        return _collective(self._value, costs, self._communicator(comm))

    def project(self, y: Tensor, comm: Communicator | None = None) -> Tensor:
        """Euclidean projection of y (N,) onto d rho(0); returns (N,), no graph."""
        y = _check_vector(y, "y", f"{type(self).__name__}.project")
        return _collective(self._project, y.detach(), self._communicator(comm))

    def argmax(self, costs: Tensor, comm: Communicator | None = None) -> Tensor:
        """zeta* (N,) in d rho(0) maximising E[zeta costs]; (zeta*costs).mean() = value."""
        costs = _check_vector(costs, "costs", f"{type(self).__name__}.argmax")
        return _collective(self._argmax, costs.detach(), self._communicator(comm))

    def _communicator(self, comm: Communicator | None) -> Communicator:
        if comm is None:
            return LOCAL
        if comm.distributed and not self.collective:
            raise ValueError(f"no collective version of {type(self).__name__}: its maths is not written "
                             "against the communicator; use it in one process")
        return comm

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
    def _value(self, z: Tensor, comm: Communicator) -> Tensor: ...

    @abc.abstractmethod
    def _project(self, y: Tensor, comm: Communicator) -> Tensor: ...

    @abc.abstractmethod
    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor: ...

    def __repr__(self) -> str:
        args = ", ".join(f"{f}={getattr(self, f)!r}" for f in self._fields)
        return f"{type(self).__name__}({args})"


class Expectation(RiskMeasure):
    """rho(Z) = E[Z]; d rho(0) = {zeta = 1}."""

    name = "expectation"
    collective = True
    upper_bound = lower_bound = 1.0

    def _value(self, z: Tensor, comm: Communicator) -> Tensor:
        return comm.mean(z)

    def _project(self, y: Tensor, comm: Communicator) -> Tensor:
        return torch.ones_like(y)

    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor:
        return torch.ones_like(z)


class CVaR(RiskMeasure):
    """rho(Z) = inf_t t + E[(Z - t)+]/alpha, alpha in (0, 1] (mean of the worst alpha
    tail); d rho(0) = {0 <= zeta <= 1/alpha, E[zeta] = 1}."""

    name = "cvar"
    collective = True
    _fields = ("alpha",)
    lower_bound = 0.0

    def __init__(self, alpha: float) -> None:
        self.alpha = _check_param("CVaR", "alpha", alpha, 0.0, 1.0, lo_open=True)

    @property
    def upper_bound(self) -> float:
        return 1.0 / self.alpha

    def _value(self, z: Tensor, comm: Communicator) -> Tensor:
        return _cvar_value(z, self.alpha, comm)

    def _project(self, y: Tensor, comm: Communicator) -> Tensor:
        return box_projection(y, 0.0, self.upper_bound, comm)

    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor:
        return _cvar_argmax(z, self.alpha, comm)


class WorstCase(RiskMeasure):
    """rho(Z) = max Z; d rho(0) = {zeta >= 0, E[zeta] = 1} (the scaled simplex)."""

    name = "worst_case"
    collective = True
    upper_bound = math.inf
    lower_bound = 0.0

    def _value(self, z: Tensor, comm: Communicator) -> Tensor:
        return comm.max(z)

    def _project(self, y: Tensor, comm: Communicator) -> Tensor:
        return box_projection(y, 0.0, math.inf, comm)

    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor:
        return comm.mass_on_max(z, float(comm.numel(z)))  # all the mass N on the maximal sample


class MeanCVaR(RiskMeasure):
    """rho(Z) = (1 - w) E[Z] + w CVaR_alpha(Z), w in [0, 1];
    d rho(0) = {1 - w <= zeta <= 1 - w + w/alpha, E[zeta] = 1}."""

    name = "mean_cvar"
    collective = True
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

    def _value(self, z: Tensor, comm: Communicator) -> Tensor:
        return (1.0 - self.weight) * comm.mean(z) + self.weight * _cvar_value(z, self.alpha, comm)

    def _project(self, y: Tensor, comm: Communicator) -> Tensor:
        return box_projection(y, self.lower_bound, self.upper_bound, comm)

    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor:
        return (1.0 - self.weight) + self.weight * _cvar_argmax(z, self.alpha, comm)


class MeanUpperSemideviation(RiskMeasure):
    """rho(Z) = E[Z] + c E[(Z - E Z)+], c in [0, 1];
    d rho(0) = {1 + h - E[h] : 0 <= h <= c} = {E[zeta] = 1, max zeta - min zeta <= c}.

    The bounds 1 - c and 1 + c hold for every N; for finite N the entries actually
    stay within 1 +- c (N - 1)/N, so a zeta never sits exactly at ``upper_bound``.
    """

    name = "semideviation"
    collective = True
    _fields = ("c",)

    def __init__(self, c: float) -> None:
        self.c = _check_param("MeanUpperSemideviation", "c", c, 0.0, 1.0, lo_open=False)

    @property
    def upper_bound(self) -> float:
        return 1.0 + self.c

    @property
    def lower_bound(self) -> float:
        return 1.0 - self.c

    def _value(self, z: Tensor, comm: Communicator) -> Tensor:
        m = comm.mean(z)
        return m + self.c * comm.mean(torch.relu(z - m))

    def _project(self, y: Tensor, comm: Communicator) -> Tensor:
        return semideviation_projection(y, self.c, comm)

    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor:
        h = self.c * (z > comm.mean(z)).to(z.dtype)
        return 1.0 + h - comm.mean(h)


class DistributedRisk(RiskMeasure):
    """``risk`` bound to the communicator ``comm``: ``value(x)``, ``project(x)``, ``argmax(x)`` are
    ``risk``'s with ``comm``, so that code that holds only a measure (a trainer's reports) measures the
    global sample, each rank passing its shard (n_r,). ``value`` is equal on every rank; ``project``
    and ``argmax`` return this rank's shard of the global ζ. With world_size 1 every call is the
    plain measure's."""

    def __init__(self, risk: RiskMeasure, comm: Communicator):
        if isinstance(risk, DistributedRisk):
            raise ValueError("DistributedRisk: risk is already distributed; wrap the plain risk measure")
        if not isinstance(risk, RiskMeasure):
            raise ValueError(f"DistributedRisk: risk must be a RiskMeasure, got {type(risk).__name__}")
        self.risk, self.comm = risk, risk._communicator(comm)

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.risk.name

    @property
    def collective(self) -> bool:  # type: ignore[override]
        return self.risk.collective

    @property
    def upper_bound(self) -> float:
        return self.risk.upper_bound

    @property
    def lower_bound(self) -> float:
        return self.risk.lower_bound

    def value(self, costs: Tensor, comm: Communicator | None = None) -> Tensor:
        return self.risk.value(costs, self._bound(comm))

    def project(self, y: Tensor, comm: Communicator | None = None) -> Tensor:
        return self.risk.project(y, self._bound(comm))

    def argmax(self, costs: Tensor, comm: Communicator | None = None) -> Tensor:
        return self.risk.argmax(costs, self._bound(comm))

    def _bound(self, comm: Communicator | None) -> Communicator:
        if comm is not None and comm is not self.comm:
            raise ValueError(f"{self!r} is bound to {self.comm!r}; got another communicator {comm!r}")
        return self.comm

    def _value(self, z: Tensor, comm: Communicator) -> Tensor:
        return self.risk._value(z, comm)

    def _project(self, y: Tensor, comm: Communicator) -> Tensor:
        return self.risk._project(y, comm)

    def _argmax(self, z: Tensor, comm: Communicator) -> Tensor:
        return self.risk._argmax(z, comm)

    def __repr__(self) -> str:
        return repr(self.risk)  # logs and labels name the measure, not the plumbing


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
