"""Refactoring leaves the numbers alone: the arrays of ``tests/bitwise_arrays.py`` (rollouts, the
three engines' gradients, the risk measures' duals, an evaluation, three short training runs) equal
the stored ones bit for bit on the machine that stored them, and to rounding elsewhere
(1e-9 relative in float64, 1e-4 in float32)."""
from __future__ import annotations

import numpy as np
import pytest

from bitwise_arrays import FILE, compute, signature


@pytest.fixture(scope="module")
def arrays():
    return compute()


def test_same_arrays_as_stored(arrays):
    stored = np.load(FILE)
    same_machine = str(stored["__signature__"]) == signature()
    names = sorted(k for k in stored.files if k != "__signature__")
    assert names == sorted(arrays), "the set of arrays changed: regenerate with python tests/bitwise_arrays.py --save"
    assert len(names) >= 48
    for name in names:
        want, got = stored[name], arrays[name]
        assert got.shape == want.shape and got.dtype == want.dtype, name
        if same_machine:
            assert np.array_equal(got, want, equal_nan=True), f"{name}: max |Δ| {np.max(np.abs(got - want))}"
        else:
            rtol = 1e-9 if want.dtype == np.float64 else 1e-4  # float32: the training runs' own precision
            np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-12, err_msg=name)
