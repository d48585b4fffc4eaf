"""The certificate of a collision requirement (risk_control.evaluation.statistics): the exact
one-sided Clopper–Pearson upper bound on the collision probability, against its defining
equation, its closed form at zero hits and its coverage, and the verdict "P(collision) <= ε"
that `risk-control evaluate requirement=ε` prints and writes.
"""
import math

import numpy as np
import pytest
from scipy import stats

from risk_control.evaluation import certify, collision_upper_bound, requirement_table


@pytest.mark.parametrize("n", [1, 100, 10**6])
def test_zero_hits_give_the_closed_form(n):
    """0 hits: the bound is 1 − (1 − c)^{1/n}, at 10^6 paths ≈ −ln(0.05)/n = 2.996/n (the rule of three)."""
    assert collision_upper_bound(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
    if n == 10**6:
        assert collision_upper_bound(0, n) * n == pytest.approx(-math.log(0.05), rel=1e-5)
    assert collision_upper_bound(n, n) == 1.0


@pytest.mark.parametrize("hits,n,confidence", [(1, 10, 0.95), (7, 1000, 0.95), (123, 10**6, 0.95), (50, 100, 0.9),
                                               (3530, 10**6, 0.99)])
def test_the_bound_solves_its_defining_equation(hits, n, confidence):
    """The bound p̄ is the probability at which `hits` or fewer collisions have probability 1 − c:
    P(Bin(n, p̄) <= hits) = 1 − c (scipy's binomial CDF, not the beta quantile that computes it),
    and it lies above the rate and the two-sided interval's level-(2c − 1) upper end equals it."""
    bound = collision_upper_bound(hits, n, confidence)
    assert stats.binom.cdf(hits, n, bound) == pytest.approx(1 - confidence, rel=1e-7)
    assert bound > hits / n
    two_sided = stats.binomtest(hits, n).proportion_ci(confidence_level=2 * confidence - 1, method="exact")
    assert two_sided.high == pytest.approx(bound, rel=1e-9)


def test_the_bound_covers_the_true_probability():
    """Coverage: over 4000 binomial draws at p = 0.002, n = 2000, the bound lies at or above p
    at least 95 % of the time (the exact bound is conservative; 93 % leaves ~8 sd for sampling)."""
    rng = np.random.default_rng(7)
    p, n = 0.002, 2000
    draws = rng.binomial(n, p, size=4000)
    bounds = {h: collision_upper_bound(int(h), n) for h in np.unique(draws)}
    covered = np.mean([bounds[h] >= p for h in draws])
    assert covered >= 0.93, covered
    assert covered < 1.0  # not vacuous: a bound of 1 would cover always


def test_the_verdict_is_the_bound_against_epsilon():
    """met exactly when the bound is <= ε: 0 of 10^6 paths certifies 1e-5 but not 2e-6; 40 of
    10^6 (rate 4e-5) do not certify 4e-5 itself, only a probability above their bound."""
    zero = collision_upper_bound(0, 10**6)
    assert certify(0, 10**6, 1e-5).met and not certify(0, 10**6, 2e-6).met
    assert certify(0, 10**6, 1e-5).upper_bound == zero
    assert not certify(40, 10**6, 4e-5).met
    bound = collision_upper_bound(40, 10**6)
    assert certify(40, 10**6, bound).met and not certify(40, 10**6, bound * (1 - 1e-9)).met
    record = certify(40, 10**6, 1e-4).to_dict()
    assert record == {"probability": 1e-4, "collisions": 40, "n_paths": 10**6, "rate": 4e-5, "upper_bound": bound,
                      "confidence": 0.95, "met": True}
    line = certify(40, 10**6, 1e-4).line()
    assert line.startswith("requirement P(collision) <= 0.0001: met at 95 %") and "\n" not in line
    table = requirement_table({"a": certify(40, 10**6, 1e-4), "b": certify(40, 10**6, 1e-5)})
    assert "| a | 40 of 1,000,000 | 0.00400 % |" in table and table.rstrip().endswith("| not met |")


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.1, 1.5, float("nan"), "0.1", True])
def test_a_bad_requirement_is_refused(bad):
    with pytest.raises(ValueError, match="expected a number in \\(0, 1\\)"):
        certify(1, 10, bad)
