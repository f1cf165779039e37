"""Pure numerics: fits on numpy arrays and pandas frames (no I/O).

Shared helpers: :class:`FitError`, :func:`polyval` (per-axis polynomials in
ΔT, low order first), :func:`jsonable` (results → JSON-safe values: the one
converter), the QC result (:func:`qc_result`, :func:`qc_passed`) and the
fast exact 1-D :func:`median` / :func:`quantile` / :func:`median_dt` (the same
values as numpy's, without its general-axis overhead on long arrays) and
:func:`unique_labels` (``pd.unique`` of a one-unit label column in one pass).
"""
from __future__ import annotations

import contextlib
import math
import os
import threading

import numpy as np


class FitError(ValueError):
    """The data cannot support the requested fit; the message says what is needed."""


POLYVAL_COLUMNS_MIN = 2048    # from this many values on, polyval works one axis at a time
POLYVAL_BLOCK = 1 << 15       # ... on blocks of this many values (they stay in the cache)


def polyval(coeffs, dT) -> np.ndarray:
    """Per-axis polynomials: coeffs (n_axes, k) low order first, dT (n,) → (n, n_axes).

    Horner's rule from zero, in place.  Long inputs are evaluated block by block and
    one axis at a time on a contiguous buffer, the last term added straight into the
    output column (the same operations on every value: numpy's loops over a row of 3
    are slow, and a block's passes stay in the cache)."""
    c = np.asarray(coeffs, float)
    dT = np.asarray(dT, float)
    if len(dT) >= POLYVAL_COLUMNS_MIN and dT.ndim == 1:
        n = len(dT)
        out = np.empty((n, c.shape[0]))
        buf = np.empty(min(n, POLYVAL_BLOCK))
        for a in range(0, n, POLYVAL_BLOCK):
            d = dT[a:a + POLYVAL_BLOCK]
            acc = buf[:len(d)]
            for j in range(c.shape[0]):
                np.multiply(d, 0.0, out=acc)             # 0 · dT, the first step from zero
                for k in range(c.shape[1] - 1, 0, -1):
                    acc += c[j, k]
                    acc *= d
                np.add(acc, c[j, 0], out=out[a:a + len(d), j])
        return out
    out = np.zeros((len(dT), c.shape[0]))
    d = dT[:, None]
    for k in range(c.shape[1] - 1, -1, -1):        # Horner, in place
        out *= d
        out += c[:, k][None, :]
    return out


def row_norm(x) -> np.ndarray:
    """Euclidean norm of each row of an (n, 3) array: np.linalg.norm(x, axis=1), the same
    additions in the same order, about 3x faster."""
    x = np.asarray(x, float)
    if x.ndim != 2 or x.shape[1] != 3:
        return np.linalg.norm(x, axis=1)
    return np.sqrt(x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1] + x[:, 2] * x[:, 2])


def unique_labels(values) -> np.ndarray:
    """``pd.unique`` of a label column (the same values, in order of appearance), in one
    comparison pass when every row holds the same text (one unit's recording)."""
    a = np.asarray(values)
    if len(a) and a.dtype == object and isinstance(a[0], str):
        # a reader gives every row the same string object: its pointers compared at once
        # (the array's own references, read, not taken); else list.count compares with ==,
        # as the element-wise test would, after an identity check: 3x faster than a == a[0]
        if a.ndim == 1 and a.flags.c_contiguous:
            ptrs = np.frombuffer(a, np.uintp)
            if not np.count_nonzero(ptrs != ptrs[0]):
                return a[:1].copy()
        if a.tolist().count(a[0]) == len(a):
            return a[:1].copy()
    import pandas as pd
    return pd.unique(a)


ROW_BLOCK = 1 << 18       # rows per block for row-by-row work on long recordings


def row_blocks(n: int, rows: int = ROW_BLOCK) -> list[tuple[int, int]]:
    """[(start, stop)] blocks of about ``rows`` rows covering ``n`` rows, none of one row
    (a matrix product of a single row takes another BLAS path, whose last bits differ)."""
    edges = list(range(0, n, max(2, int(rows)))) + [n]
    if len(edges) > 2 and edges[-1] - edges[-2] < 2:
        del edges[-2]
    return list(zip(edges[:-1], edges[1:]))


def median(x) -> float:
    """np.median of a 1-D array (same value), faster on long arrays of distinct values.

    One single-index partition and a max over its lower part (numpy's two-index
    partition, which np.median uses, is several times slower on such data).  NaN
    gives NaN.
    """
    x = np.asarray(x, float).ravel()
    n = x.size
    if n == 0 or np.isnan(x).any():
        return float(np.median(x))
    h = n // 2
    p = np.partition(x, h)
    if n % 2:
        return float(p[h])
    return float((p[:h].max() + p[h]) / 2.0)


def quantile(x, q: float, overwrite: bool = False) -> float:
    """np.quantile(x, q) (default linear method, same value) of a 1-D array, faster.
    ``overwrite``: a C-contiguous float ``x`` is reordered in place instead of copied."""
    x = np.asarray(x, float).ravel()
    n = x.size
    if n == 0 or np.isnan(x).any():
        return float(np.quantile(x, q))
    vi = (n - 1) * float(q)
    lo = int(np.floor(vi))
    if overwrite and x.flags.c_contiguous and x.flags.writeable:
        x.partition(lo)
        p = x
    else:
        p = np.partition(x, lo)
    a = p[lo]
    b = p[lo + 1:].min() if lo + 1 < n else a
    g = vi - lo
    d = b - a
    return float(b - d * (1 - g) if g >= 0.5 else a + d * g)


def median_dt(time_s) -> float:
    """Median sample interval (s) of a time series, np.median(np.diff(time_s)).

    The intervals are mostly equal, which numpy's single-index partition handles
    slowly, so this keeps np.median.  Inside :func:`time_memo` computed once per array."""
    return memoised("median_dt", time_s,
                    lambda t: float(np.median(np.diff(np.asarray(t, float)))))


_MEMO = threading.local()


@contextlib.contextmanager
def time_memo():
    """Within the block, values derived from one time array (:func:`median_dt`, the
    recording pieces of ``thermal``) are computed once per array object instead of at
    every step that needs them.  The arrays must not be changed inside the block (the
    fit only reads them); nested blocks share the outer memo."""
    outer = getattr(_MEMO, "d", None)
    if outer is None:
        _MEMO.d = {}
    try:
        yield
    finally:
        if outer is None:
            _MEMO.d = None


def memoised(kind, arr, fn):
    """``fn(arr)``, remembered for this array object inside :func:`time_memo`; ``arr`` may
    be a tuple of arrays (remembered for those very objects together)."""
    d = getattr(_MEMO, "d", None)
    arrs = arr if isinstance(arr, tuple) else (arr,)
    if d is None or not all(isinstance(a, np.ndarray) for a in arrs):
        return fn(arr)
    key = (kind, tuple(id(a) for a in arrs))
    hit = d.get(key)
    if hit is not None and all(h is a for h, a in zip(hit[0], arrs)):   # the very objects
        return hit[1]
    value = fn(arr)
    d[key] = (arrs, value)                     # references kept: no id is reused meanwhile
    return value


def jsonable(obj):
    """The one JSON-safe converter: numpy scalars/arrays → Python, tuples → lists,
    non-finite floats → None, paths → str; anything else JSON cannot hold → str."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        if obj and all(type(v) is float for v in obj) and math.isfinite(sum(obj)):
            return list(obj)           # finite Python floats (``.tolist()``): as they are
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return str(obj)


# ----------------------------------------------------------------------------- QC result
# One shape for every acceptance verdict (each model's ``qc``, the calibration's
# ``qc``, the validate stage's metrics): {"pass": bool, "reasons": [one line per
# failed check], ...details}.  Files written before used "passed" or "ok" too;
# :func:`qc_passed` still reads them.
QC_PASS = "pass"
_QC_LEGACY = ("passed", "ok")


def qc_result(reasons, **details) -> dict:
    """A QC result: passed when there are no reasons; ``details`` (checks, limits, …) kept."""
    reasons = list(reasons)
    return {QC_PASS: not reasons, "reasons": reasons, **details}


def qc_passed(qc: dict | None, default: bool = True) -> bool:
    """Whether a QC result passed (``default`` when it holds no verdict)."""
    if not qc:
        return default
    for key in (QC_PASS, *_QC_LEGACY):
        if key in qc:
            return bool(qc[key])
    return default
