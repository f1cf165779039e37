"""models/worst_case.py: the export's worst-case passes give the numpy expressions'
numbers bit for bit (the export files state them at full precision)."""
import math

import numpy as np
import pytest

from thermocal.models.worst_case import largest_tangent, worst_affine_error
from thermocal.pipeline.exports import _directions


def _numpy_worst(D, W, norm):
    """What pipeline/exports.py's _worst_error computed before the kernel."""
    with np.errstate(invalid="ignore", over="ignore"):
        E = [D @ W[:, :, j].T for j in range(3)]
        if norm:
            return float(np.sqrt(np.max(E[0] * E[0] + E[1] * E[1] + E[2] * E[2])))
        return max(float(np.max(np.abs(e))) for e in E)


def _same(a, b):
    return (math.isnan(a) and math.isnan(b)) or a == b


@pytest.mark.parametrize("norm", [False, True])
def test_worst_affine_error_is_the_numpy_expression(norm):
    rng = np.random.default_rng(7)
    D = _directions()
    for _ in range(60):
        nT = int(rng.integers(1, 50))
        W = rng.normal(size=(nT, 4, 3)) * 10.0 ** rng.integers(-12, 4, size=(nT, 4, 3))
        got = max(worst_affine_error(D, W, norm))
        assert got == _numpy_worst(D, W, norm)


@pytest.mark.parametrize("norm", [False, True])
def test_worst_affine_error_keeps_nan_and_inf_as_numpy(norm):
    rng = np.random.default_rng(8)
    D = _directions()
    for bad in (np.nan, np.inf, -np.inf):
        for where in ((0, 0, 0), (3, 3, 1), (8, 2, 2), (5, 1, 0)):
            W = rng.normal(size=(9, 4, 3))
            W[where] = bad
            assert _same(max(worst_affine_error(D, W, norm)), _numpy_worst(D, W, norm))


def test_worst_affine_error_axes_in_order_for_python_max():
    """The three axes' maxima come back in axis order (Python's max over them, as the
    generator did, depends on where a NaN stands)."""
    D = _directions()
    W = np.zeros((3, 4, 3))
    W[:, 3] = [1.0, 2.0, 3.0]
    W[1, 0, 1] = np.nan
    axes = worst_affine_error(D, W, False)
    assert axes[0] == 1.0 and math.isnan(axes[1]) and axes[2] == 3.0
    assert max(axes) == 3.0 == _numpy_worst(D, W, False)


def _numpy_tangent(s, c):
    return float(np.max(np.abs(s) / c)) if np.all(c > 0) else None


def test_largest_tangent_is_the_numpy_expression():
    rng = np.random.default_rng(9)
    for _ in range(50):
        n = int(rng.integers(1, 5000))
        s = rng.normal(size=n) * 10.0 ** rng.integers(-6, 2)
        c = np.abs(rng.normal(size=n)) + 1e-3
        assert largest_tangent(s, c) == _numpy_tangent(s, c)
    s, c = rng.normal(size=100), np.abs(rng.normal(size=100)) + 0.1
    for i, v in ((0, 0.0), (50, -1.0), (99, np.nan)):      # an angle of 90° or more: None
        c2 = c.copy()
        c2[i] = v
        assert largest_tangent(s, c2) is None is _numpy_tangent(s, c2)
    s2 = s.copy()
    s2[40] = np.nan
    assert math.isnan(largest_tangent(s2, c)) and math.isnan(_numpy_tangent(s2, c))
    s2[40] = np.inf
    assert largest_tangent(s2, c) == math.inf == _numpy_tangent(s2, c)


@pytest.mark.parametrize("norm", [False, True])
def test_worst_affine_error_skips_temperatures_and_keeps_the_numbers(norm):
    """As in an export: W varies smoothly over the temperatures (the error grows towards
    the range's ends), so most temperatures are skipped (their bound is below the maxima
    found first); the maxima are the numpy expression's, a NaN or inf anywhere kept."""
    rng = np.random.default_rng(10)
    D = _directions()
    for k in range(40):
        u = np.linspace(-1, 1, 41)[:, None, None]
        W = sum(rng.normal(size=(1, 4, 3)) * u ** p for p in range(4)) * 10.0 ** (-k % 9)
        assert max(worst_affine_error(D, W, norm)) == _numpy_worst(D, W, norm)
        if k % 5 == 0:
            W[int(rng.integers(41)), int(rng.integers(4)), int(rng.integers(3))] = \
                (np.nan, np.inf, -np.inf)[k % 3]
            assert _same(max(worst_affine_error(D, W, norm)), _numpy_worst(D, W, norm))
    W = np.zeros((5, 4, 3))                    # all zero: 0.0, nothing to skip wrongly
    assert max(worst_affine_error(D, W, norm)) == 0.0 == _numpy_worst(D, W, norm)
