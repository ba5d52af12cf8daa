"""The powder rows' rounding: on average exactly the metal, whatever fraction of a row
the recoat plane leaves (the root of the thermal plant's layer-to-layer pattern)."""

import numpy as np
import pytest

from lpbf_env.sph.powder import whole_rows

FRACTIONS = np.linspace(0.0, 0.9, 10)


def _error_moments(rounding, n=200_000, seed=0):
    """Mean and variance (rows, rows^2) of the rounding error of 3 + f for each f."""
    rng = np.random.default_rng(seed)
    out = []
    for f in FRACTIONS:
        err = rounding(rng, np.full(n, 3.0 + f)) - (3.0 + f)
        out.append((err.mean(), err.var()))
    return np.array(out)


def test_dithered_rounding_error_does_not_depend_on_the_fraction():
    m = _error_moments(whole_rows)
    # sampling error of the mean ~ 0.5 / sqrt(n) = 1.1e-3, of the variance ~ 1e-3
    assert np.all(np.abs(m[:, 0]) < 6e-3)
    assert np.all(np.abs(m[:, 1] - 0.25) < 8e-3)


def test_plain_rounding_fails_the_same_check():
    """The check can fail: rounding to the nearest row has an error that follows the
    fraction (mean -f or 1 - f, no spread)."""
    def plain(rng, rows):
        return np.rint(rows).astype(np.int64)

    m = _error_moments(plain)
    assert np.max(np.abs(m[:, 0])) > 0.3
    assert np.max(np.abs(m[:, 1] - 0.25)) > 0.2


def test_whole_rows_are_whole_non_negative_and_seeded():
    rows = np.array([0.0, 0.05, 0.4, 2.5, 7.9])
    a = whole_rows(np.random.default_rng(3), rows)
    b = whole_rows(np.random.default_rng(3), rows)
    assert a.dtype == np.int64 and np.all(a >= 0)
    np.testing.assert_array_equal(a, b)
    # at most one row from the metal on either side of the nearest row
    assert np.all(np.abs(a - rows) <= 1.5)


@pytest.mark.parametrize("value", [0.0, 0.2])
def test_no_negative_rows_near_zero(value):
    a = whole_rows(np.random.default_rng(0), np.full(10_000, value))
    assert a.min() == 0
