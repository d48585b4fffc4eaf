"""The shared argument predicates: integers and finite reals, never booleans; the count of non-finite entries."""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from risk_control.checks import is_int, is_real, non_finite


@pytest.mark.parametrize("value, expected", [(3, True), (0, True), (-2, True), (np.int64(7), True),
                                             (True, False), (False, False), (3.0, False), ("3", False),
                                             (None, False), (np.float32(1.0), False)])
def test_is_int(value, expected):
    assert is_int(value) is expected


@pytest.mark.parametrize("value, expected", [(3, True), (0.5, True), (-1e300, True), (np.float32(2.5), True),
                                             (Fraction(1, 3), True), (True, False), (math.nan, False),
                                             (math.inf, False), (-math.inf, False), ("1.0", False), (None, False)])
def test_is_real(value, expected):
    assert is_real(value) is expected


def test_non_finite_counts_nan_and_both_infinities():
    """The count is exact for each kind of non-finite entry, 0 for a finite tensor, of any shape."""
    x = torch.tensor([[0.0, float("nan"), 1.0], [float("inf"), -float("inf"), 2.0]])
    assert non_finite(x) == 3
    assert non_finite(torch.zeros(4)) == 0
    assert non_finite(torch.tensor([1e308, -1e308], dtype=torch.float64)) == 0  # large is not infinite
    assert non_finite(torch.tensor(float("nan"))) == 1
