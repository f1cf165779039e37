"""Compiled passes for the samples contract's checks (``acquisition.samples.validate_samples``).

Every recording read is checked; the accelerometer must be in m/s², not g: numpy built
|a| column by column and counted the rows at or below 5 and at or above 20 m/s² in
eight full-array passes and temporaries (1.7 ms for 150,000 rows), one pass here
(0.3 ms) with the same float operations, so the decision is the one numpy made.
:func:`interleave` lays a sensor's three decoded columns out as the (n, 3) array the
contract's reader gives the fit, and notes on the way whether every value is finite and
the largest ``|value|`` (the finiteness and deg/s checks then read nothing again).
(The other checks stay numpy: its SIMD min, max and sums are faster than a loop.)
Kept in ``models/``, the only place compiled loops live (:mod:`thermocal.models.compiled`);
``validate_samples`` imports this module when it runs, so importing the samples
contract does not load numba.
"""
from __future__ import annotations

import numpy as np

from .compiled import jit


def norm_counts(a, lo: float, hi: float) -> tuple[int, int]:
    """Rows whose norm ``sqrt(x*x + y*y + z*z)`` (summed in that order, as ``norm += x * x``
    column by column did) is ``<= lo``, and ``>= hi``.  ``a``: an (n, 3) C-contiguous float
    array, or its three columns (x, y, z) as 1-D float arrays (a frame whose columns are
    not one such array: counted column by column, no (n, 3) copy)."""
    if isinstance(a, np.ndarray) and a.ndim == 2 and a.shape[1] == 3 and a.flags.c_contiguous \
            and a.dtype == np.float64:
        flat = a.reshape(-1)                # rows of 3: x at 3i, y at 3i + 1, z at 3i + 2
        cols, step, n = (flat, flat[1:], flat[2:]), 3, a.shape[0]
    else:
        cols = tuple(np.ascontiguousarray(c, np.float64) for c in
                     ((a[:, 0], a[:, 1], a[:, 2]) if isinstance(a, np.ndarray) else a))
        step, n = 1, len(cols[0])
    below, above = _norm_counts(*map(_readonly, cols), step, n, float(lo), float(hi))
    return int(below), int(above)


def _readonly(x: np.ndarray) -> np.ndarray:
    """A read-only view (the kernel compiles once, whoever owns the array)."""
    v = x.view()
    v.flags.writeable = False
    return v


@jit
def _norm_counts(x, y, z, step, n, lo, hi):
    below, above = 0, 0
    for i in range(n):
        j = i * step
        s = x[j] * x[j]
        s = s + y[j] * y[j]
        s = s + z[j] * z[j]
        r = np.sqrt(s)
        if r <= lo:
            below += 1
        if r >= hi:
            above += 1
    return below, above


def interleave(x: np.ndarray, y: np.ndarray, z: np.ndarray, out: np.ndarray,
               start: int) -> tuple[bool, float]:
    """``out[start:start + n] = column_stack(x, y, z)``: a sensor's three decoded columns
    into its (n, 3) array in one pass (numpy's three strided column copies wrote every
    cache line three times: 1.0 -> 0.5 ms per sensor of 150,000 rows).  Returns what the
    contract's checks ask of the values while they pass (so those checks need not read
    the array again): whether every value is finite, and the largest ``|value|``
    (meaningful when all are finite: ``max(x.max(), -x.min())`` over the three)."""
    finite, peak = _interleave(x, y, z, out, int(start))
    return bool(finite), float(peak)


@jit
def _interleave(x, y, z, out, start):
    bad = 0.0                               # v - v: 0 for a finite v, NaN for NaN and ±inf
    peak = 0.0
    for i in range(x.shape[0]):
        a, b, c = x[i], y[i], z[i]
        out[start + i, 0] = a
        out[start + i, 1] = b
        out[start + i, 2] = c
        bad += (a - a) + (b - b) + (c - c)
        peak = max(peak, abs(a), abs(b), abs(c))
    return bad == 0.0, peak
