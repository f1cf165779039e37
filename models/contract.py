"""Compiled passes for the samples contract's checks (``acquisition.samples.validate_samples``).

Every recording read is checked; the accelerometer must be in m/s², not g: numpy built
|a| column by column and counted the rows at or below 5 and at or above 20 m/s² in
eight full-array passes and temporaries (1.7 ms for 150,000 rows), one pass here
(0.3 ms) with the same float operations, so the decision is the one numpy made.
(The other checks stay numpy: its SIMD min, max and sums are faster than a loop.)
:func:`interleave` lays a sensor's three decoded columns out as the (n, 3) array the
contract's reader gives the fit.
Kept in ``models/``, the only place compiled loops live (:mod:`thermocal.models.compiled`);
``validate_samples`` imports this module when it runs, so importing the samples
contract does not load numba.
"""
from __future__ import annotations

import numpy as np

from .compiled import jit


def norm_counts(a: np.ndarray, lo: float, hi: float) -> tuple[int, int]:
    """Rows of an (n, 3) array whose norm ``sqrt(x*x + y*y + z*z)`` (summed in that order,
    as ``norm += x * x`` column by column did) is ``<= lo``, and ``>= hi``."""
    below, above = _norm_counts(np.ascontiguousarray(a, np.float64), float(lo), float(hi))
    return int(below), int(above)


@jit
def _norm_counts(a, lo, hi):
    below, above = 0, 0
    for i in range(a.shape[0]):
        s = a[i, 0] * a[i, 0]
        s = s + a[i, 1] * a[i, 1]
        s = s + a[i, 2] * a[i, 2]
        r = np.sqrt(s)
        if r <= lo:
            below += 1
        if r >= hi:
            above += 1
    return below, above


def interleave(x: np.ndarray, y: np.ndarray, z: np.ndarray, out: np.ndarray, start: int) -> None:
    """``out[start:start + n] = column_stack(x, y, z)``: a sensor's three decoded columns
    into its (n, 3) array in one pass (numpy's three strided column copies wrote every
    cache line three times: 1.0 -> 0.5 ms per sensor of 150,000 rows)."""
    _interleave(x, y, z, out, int(start))


@jit
def _interleave(x, y, z, out, start):
    for i in range(x.shape[0]):
        out[start + i, 0] = x[i]
        out[start + i, 1] = y[i]
        out[start + i, 2] = z[i]
