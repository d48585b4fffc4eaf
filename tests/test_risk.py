"""Tests of risk_control.risk: closed-form values, exact dual projections, argmax,
coherence axioms, input validation and the registry.

References are independent of the code under test: scipy's SLSQP (a general QP
solver), a brentq root of the KKT condition, and scipy's exact bounded least squares.
"""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import brentq, lsq_linear, minimize

from risk_control.risk import (REGISTRY, CVaR, Expectation, MeanCVaR,
                               MeanUpperSemideviation, RiskMeasure, WorstCase,
                               make_risk, project_box_mean, var_rank)

F64 = torch.float64

# alpha*N for the input sizes used below (N = 1, 8, 12, 17, 37) covers: integer
# (0.25*8, 0.25*12), non-integer (0.3*17), below one (0.05*12, 0.05*17) and alpha = 1.
MEASURES = [
    Expectation(), CVaR(0.3), CVaR(0.05), CVaR(0.25), CVaR(1.0), WorstCase(),
    MeanCVaR(0.4, 0.2), MeanCVaR(0.0, 0.1), MeanCVaR(1.0, 0.3),
    MeanUpperSemideviation(0.5), MeanUpperSemideviation(1.0), MeanUpperSemideviation(0.0),
]
IDS = [repr(m) for m in MEASURES]


def _inputs(seed=0):
    """Named test vectors y: generic, ties, N = 1, N = 8, large magnitude, big offset."""
    g = torch.Generator().manual_seed(seed)
    r = lambda n: torch.randn(n, generator=g, dtype=F64)  # noqa: E731
    return {
        "normal17": 2.0 * r(17),
        "ties12": torch.round(2.0 * r(12)) / 2.0,  # half-integer grid -> repeated entries
        "n1": torch.tensor([3.7], dtype=F64),
        "n8": r(8),
        "large": 1e6 * r(12),  # the solution is mostly at the bounds
        "offset": 1e8 + r(12),  # tau ~ 1e8 must not swallow the O(1) structure
    }


def _feasible(m, zeta, tol=1e-12):
    """True if zeta (N,) lies in d rho(0) up to tol."""
    if abs(zeta.mean().item() - 1.0) > tol * max(1.0, zeta.abs().max().item()):
        return False
    if isinstance(m, MeanUpperSemideviation):  # set = {mean 1, max - min <= c}
        return (zeta.max() - zeta.min()).item() <= m.c + tol
    return zeta.min().item() >= m.lower_bound - tol and zeta.max().item() <= m.upper_bound + tol


def _random_feasible(m, n, g):
    """A random point of d rho(0), built without the code under test."""
    if isinstance(m, MeanUpperSemideviation):
        h = m.c * torch.rand(n, generator=g, dtype=F64)
        return 1.0 + h - h.mean()
    d = torch.randn(n, generator=g, dtype=F64)
    d = d - d.mean()
    # largest step t keeping 1 + t d inside [lo, hi]
    room = torch.where(d > 0, (m.upper_bound - 1.0) / d.clamp(min=1e-300),
                       (1.0 - m.lower_bound) / (-d).clamp(min=1e-300))
    t = torch.rand((), generator=g, dtype=F64) * room.min().clamp(max=1e6)
    return 1.0 + t * d


# ------------------------------------------------------------------ reference solvers
def _slsqp_box(y, lo, hi):
    """Projection onto {lo <= z <= hi, mean z = 1} by a general solver (SLSQP)."""
    n = y.size
    y = y - y.mean()  # sum(z) is fixed, so shifting y leaves the minimiser unchanged
    s = 1.0 + np.abs(y).max()  # rescale so SLSQP's absolute ftol is meaningful
    res = minimize(lambda z: 0.5 * np.sum((z - y) ** 2) / s**2, np.ones(n),
                   jac=lambda z: (z - y) / s**2, method="SLSQP",
                   bounds=[(lo, None if math.isinf(hi) else hi)] * n,
                   constraints=[{"type": "eq", "fun": lambda z: z.sum() - n,
                                 "jac": lambda z: np.ones(n)}],
                   options={"ftol": 1e-16, "maxiter": 1000})
    return res.x


def _brentq_box(y, lo, hi):
    """Same projection from the KKT condition clip(y - tau, lo, hi), mean 1, with tau
    found by brentq to machine precision."""
    if lo == hi:
        return np.ones_like(y)
    y = y - y.mean()  # exact shift (sum z fixed); otherwise tau ~ 1e8 rounds at 1e-8
    g = lambda t: np.clip(y - t, lo, hi).sum() - y.size  # noqa: E731
    a, b = y.min() - min(hi, y.mean() + 2.0 - y.min()) - 1.0, y.max() - lo + 1.0
    tau = brentq(g, a, b, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500)
    return np.clip(y - tau, lo, hi)


def _bvls_semi(y, c):
    """Projection onto {1 + h - mean h : 0 <= h <= c} by exact bounded least squares."""
    n = y.size
    if c == 0.0:
        return np.ones(n)
    A = np.eye(n) - 1.0 / n
    y = y - y.mean()  # the set lies in {sum z = N}, so shifting y keeps the minimiser
    h = lsq_linear(A, y - 1.0, bounds=(0.0, c), method="bvls", tol=1e-15).x
    return 1.0 + A @ h


def _slsqp_semi(y, c):
    """Same projection by SLSQP over h in [0, c]^N of |1 + h - mean h - y|^2."""
    n = y.size
    w = y - y.mean()  # the set lies in {sum z = N}, so shifting y keeps the minimiser
    s = 1.0 + np.abs(w).max()
    A = np.eye(n) - 1.0 / n  # h -> h - mean h; symmetric and idempotent
    # divide by s, not s^2: h moves f by ~s*c, which must stay well above ftol
    res = minimize(lambda h: 0.5 * np.sum((A @ h - w) ** 2) / s, np.full(n, c / 2),
                   jac=lambda h: A @ (A @ h - w) / s, method="SLSQP",
                   bounds=[(0.0, c)] * n, options={"ftol": 1e-16, "maxiter": 1000})
    return 1.0 + A @ res.x


# ---------------------------------------------------------------------- projections
@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_project_matches_qp_solvers(m):
    """project(y) equals the QP minimiser from (a) SLSQP, to 1e-6 (a safe bound on
    SLSQP's accuracy at ftol 1e-16 on the rescaled problem; ~1e-11 is typical), and
    (b) an exact reference (brentq KKT root / BVLS active set), to 1e-12 times the
    spread of y (both are exact up to float64 rounding of terms of that size)."""
    for name, y in _inputs().items():
        zeta = m.project(y).numpy()
        yn = y.numpy()
        scale = 1.0 + np.abs(yn - yn.mean()).max()
        if isinstance(m, MeanUpperSemideviation):
            exact, general = _bvls_semi(yn, m.c), _slsqp_semi(yn, m.c)
        else:
            exact = _brentq_box(yn, m.lower_bound, m.upper_bound)
            general = _slsqp_box(yn, m.lower_bound, m.upper_bound)
        np.testing.assert_allclose(zeta, exact, rtol=0, atol=1e-12 * scale, err_msg=name)
        np.testing.assert_allclose(zeta, general, rtol=0, atol=1e-6, err_msg=name)


@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_project_kkt(m):
    """The projection is feasible (mean 1 to 1e-12, bounds) and satisfies the
    variational inequality (y - zeta).(z - zeta) <= 0 for feasible z (argmaxes of
    random costs, i.e. vertices, and random interior points), to 1e-10 relative to
    |y - zeta| |z - zeta| (float64 rounding of the inner product)."""
    g = torch.Generator().manual_seed(1)
    for name, y in _inputs().items():
        zeta = m.project(y)
        assert _feasible(m, zeta), name
        n = y.numel()
        zs = [m.argmax(torch.randn(n, generator=g, dtype=F64)) for _ in range(5)]
        zs += [_random_feasible(m, n, g) for _ in range(5)]
        for z in zs:
            vi = torch.dot(y - zeta, z - zeta).item()
            assert vi <= 1e-10 * (1.0 + (y - zeta).norm().item() * (z - zeta).norm().item()), name


@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_project_idempotent_and_shift_invariant(m):
    """A feasible point projects to itself (to 1e-12), and project(y + a) = project(y)
    because every zeta has the same sum."""
    g = torch.Generator().manual_seed(2)
    for n in (1, 12, 37):
        z = _random_feasible(m, n, g)
        torch.testing.assert_close(m.project(z), z, rtol=0, atol=1e-12)
        y = 3.0 * torch.randn(n, generator=g, dtype=F64)
        torch.testing.assert_close(m.project(y + 5.0), m.project(y), rtol=0, atol=1e-12)


def test_project_box_mean_edge_cases():
    """Direct use: lo == hi gives ones; hi = inf is the scaled simplex; infeasible
    bounds raise; N = 10^5 still gives mean exactly 1 (1e-12) and is fast."""
    y = torch.tensor([3.0, -1.0, 2.0], dtype=F64)
    assert torch.equal(project_box_mean(y, 1.0, 1.0), torch.ones(3, dtype=F64))
    # simplex by hand: max(y - tau, 0) sums to N = 3 at tau = 1
    torch.testing.assert_close(project_box_mean(y, 0.0, math.inf),
                               torch.tensor([2.0, 0.0, 1.0], dtype=F64), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="lo=2.0"):
        project_box_mean(y, 2.0, 3.0)
    with pytest.raises(ValueError, match="hi=0.5"):
        project_box_mean(y, 0.0, 0.5)
    big = torch.randn(100_000, generator=torch.Generator().manual_seed(3), dtype=F64)
    zeta = project_box_mean(big, 0.0, 20.0)
    assert abs(zeta.mean().item() - 1.0) < 1e-12
    assert zeta.min() >= 0.0 and zeta.max() <= 20.0


# --------------------------------------------------------------------- argmax / value
@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_argmax_attains_value_and_weak_duality(m):
    """E[argmax(Z) Z] = value(Z) (rtol 1e-12: both are float64 sums of the same
    terms), argmax(Z) is feasible, and E[zeta Z] <= value(Z) for random feasible zeta."""
    g = torch.Generator().manual_seed(4)
    cases = [torch.randn(37, generator=g, dtype=F64),
             torch.randint(0, 3, (17,), generator=g).to(F64),  # heavy ties
             torch.full((8,), 2.5, dtype=F64),  # all tied
             torch.tensor([-4.2], dtype=F64),  # N = 1
             torch.randn(12, generator=g, dtype=F64)]  # 0.05 * 12 < 1
    for z in cases:
        zeta, v = m.argmax(z), m.value(z)
        assert _feasible(m, zeta)
        atol = 1e-12 * z.abs().max().item()  # value may be ~0
        torch.testing.assert_close((zeta * z).mean(), v, rtol=1e-12, atol=atol)
        for _ in range(20):
            assert (_random_feasible(m, z.numel(), g) * z).mean().item() <= v.item() + atol


@pytest.mark.parametrize("alpha, expected", [
    (0.2, 9.5),  # mean of {10, 9}
    (0.25, (10 + 9 + 0.5 * 8) / 2.5),  # alpha N = 2.5: half weight on the boundary 8
    (1.0, 5.5),  # the mean
    (0.05, 10.0),  # alpha N = 0.5 < 1: the max
    (0.1, 10.0),  # alpha N = 1 exactly
])
def test_cvar_known_answers(alpha, expected):
    """CVaR of Z = 1..10 against hand-computed tail means (1e-12: exact arithmetic on
    small integers up to rounding)."""
    z = torch.arange(1.0, 11.0, dtype=F64)
    assert CVaR(alpha).value(z).item() == pytest.approx(expected, rel=1e-12)
    assert (CVaR(alpha).argmax(z) * z).mean().item() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("alpha", [0.01, 0.07, 0.3, 0.5, 0.999, 1.0])
def test_cvar_brute_force(alpha):
    """CVaR equals min over t in the samples of t + E[(Z - t)+]/alpha (the objective is
    convex piecewise linear with knots at the samples, so the inf is attained there)."""
    g = torch.Generator().manual_seed(5)
    for n in (1, 7, 40):
        z = torch.randn(n, generator=g, dtype=F64)
        brute = min(t + torch.relu(z - t).mean().item() / alpha for t in z.tolist())
        assert CVaR(alpha).value(z).item() == pytest.approx(brute, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_coherence_axioms(m):
    """Monotonicity, translation equivariance, positive homogeneity and subadditivity
    on random samples (tolerance 1e-12 relative to the magnitude: float64 rounding)."""
    g = torch.Generator().manual_seed(6)
    for _ in range(20):
        z, z2 = torch.randn(2, 25, generator=g, dtype=F64)
        a, t = 10.0 * torch.rand((), generator=g, dtype=F64).item() - 5.0, 3.7
        tol = 1e-12 * (1.0 + z.abs().max().item() + abs(a))
        bigger = z + torch.rand(25, generator=g, dtype=F64)
        assert m.value(z).item() <= m.value(bigger).item() + tol
        assert m.value(z + a).item() == pytest.approx(m.value(z).item() + a, abs=tol)
        assert m.value(t * z).item() == pytest.approx(t * m.value(z).item(), abs=t * tol)
        assert m.value(z + z2).item() <= m.value(z).item() + m.value(z2).item() + 2 * tol


@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_gradient_and_detach(m):
    """value keeps the graph and its gradient is argmax/N on untied samples (envelope
    theorem; 1e-12 is rounding); project and argmax return tensors without a graph."""
    z = torch.randn(13, generator=torch.Generator().manual_seed(7), dtype=F64,
                    requires_grad=True)
    m.value(z).backward()
    torch.testing.assert_close(z.grad, m.argmax(z) / 13, rtol=0, atol=1e-12)
    assert not m.argmax(z).requires_grad and not m.project(z).requires_grad


@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_float32(m):
    """float32 in gives float32 out, agreeing with float64 to 1e-5 (float32 eps ~1e-7
    times O(10) accumulated terms)."""
    z = torch.randn(37, generator=torch.Generator().manual_seed(8), dtype=F64)
    z32 = z.float()
    for f in (m.value, m.project, m.argmax):
        out = f(z32)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out.double(), f(z32.double()), rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------- validation
@pytest.mark.parametrize("m", MEASURES, ids=IDS)
def test_bad_inputs_raise(m):
    """Non-finite, non-1-D, empty and integer inputs raise ValueError for value,
    project and argmax; the message counts the non-finite entries and gives the shape."""
    bad = torch.zeros(100, dtype=F64)
    bad[[3, 50, 99]] = torch.tensor([math.nan, math.inf, -math.inf], dtype=F64)
    for f in (m.value, m.project, m.argmax):
        with pytest.raises(ValueError, match=r"3 non-finite entries in .* of shape \(100,\)"):
            f(bad)
        for x in (torch.zeros(2, 3, dtype=F64), torch.zeros(0, dtype=F64),
                  torch.zeros(4, dtype=torch.int64)):
            with pytest.raises(ValueError):
                f(x)


@pytest.mark.parametrize("ctor, msg", [
    (lambda: CVaR(1.5), r"CVaR: alpha=1\.5 is outside \(0, 1\]"),
    (lambda: CVaR(0.0), r"alpha=0\.0 is outside"),
    (lambda: CVaR(-0.1), r"alpha=-0\.1"),
    (lambda: CVaR(math.nan), r"alpha=nan"),
    (lambda: CVaR(True), r"alpha=True is not a real number"),
    (lambda: CVaR("0.1"), r"alpha='0\.1' is not a real number"),
    (lambda: MeanCVaR(1.1, 0.1), r"MeanCVaR: weight=1\.1 is outside \[0, 1\]"),
    (lambda: MeanCVaR(0.5, 2.0), r"MeanCVaR: alpha=2\.0"),
    (lambda: MeanUpperSemideviation(-0.1), r"c=-0\.1 is outside \[0, 1\]"),
    (lambda: MeanUpperSemideviation(2), r"c=2\.0"),
])
def test_bad_parameters_raise(ctor, msg):
    """Out-of-range, NaN, bool and non-numeric parameters raise ValueError naming the
    parameter, its value and the expected range."""
    with pytest.raises(ValueError, match=msg):
        ctor()


def test_registry_and_make_risk():
    """The registry maps each name to its class, make_risk builds instances from
    keyword parameters, reprs are readable, and unknown names list the known ones."""
    assert set(REGISTRY) == {"expectation", "cvar", "worst_case", "mean_cvar", "semideviation"}
    for key, cls in REGISTRY.items():
        assert cls.name == key and issubclass(cls, RiskMeasure)
    r = make_risk("mean_cvar", weight=0.5, alpha=0.05)
    assert isinstance(r, MeanCVaR) and (r.weight, r.alpha) == (0.5, 0.05)
    assert repr(make_risk("cvar", alpha=0.05)) == "CVaR(alpha=0.05)"
    assert repr(r) == "MeanCVaR(weight=0.5, alpha=0.05)"
    assert repr(make_risk("worst_case")) == "WorstCase()"
    assert make_risk("semideviation", c=0.3).upper_bound == pytest.approx(1.3)
    with pytest.raises(ValueError, match=r"'nope'.*cvar.*worst_case"):
        make_risk("nope")


@pytest.mark.parametrize("n, alpha, j", [(100, 0.05, 5), (100, 1.0, 100), (100, 1e-9, 1), (37, 0.05, 2),
                                         (20, 0.05, 1), (8, 0.5, 4), (1, 0.3, 1)])
def test_var_rank_is_the_ceiling_of_alpha_n_within_1_and_n(n, alpha, j):
    """VaR's rank j = ⌈αN⌉ in [1, N] (known answers), and the j-th largest sample is a minimiser
    of t + E[(Z − t)+]/α: the dual formula of CVaR at that t gives CVaR's closed form."""
    assert var_rank(n, alpha) == j
    z = torch.randn(n, dtype=F64, generator=torch.Generator().manual_seed(n))
    t = torch.sort(z, descending=True).values[j - 1]
    objective = lambda s: float(s + torch.relu(z - s).mean() / alpha)  # noqa: E731
    grid = torch.linspace(float(z.min()) - 1, float(z.max()) + 1, 2001, dtype=F64)
    assert objective(t) <= min(objective(s) for s in grid) + 1e-12
    if alpha < 1:
        torch.testing.assert_close(CVaR(alpha).value(z), torch.tensor(objective(t), dtype=F64))


def test_count_at_upper_counts_the_entries_at_the_dual_sets_upper_bound():
    """CVaR(α)'s maximiser puts 1/α (the upper bound) on ⌊αN⌋ paths; the worst case has no
    finite bound (0); the expectation's only density is ζ ≡ 1, at its bound everywhere."""
    z = torch.arange(20, dtype=F64)
    cvar = CVaR(0.25)
    assert int(cvar.count_at_upper(cvar.argmax(z))) == 5
    assert int(cvar.count_at_upper(torch.ones(20, dtype=F64))) == 0
    assert int(WorstCase().count_at_upper(WorstCase().argmax(z))) == 0
    assert int(Expectation().count_at_upper(torch.ones(20, dtype=F64))) == 20
