"""Pure numerics: fits on numpy arrays and pandas frames (no I/O).

Shared helpers: :class:`FitError`, :func:`polyval` (per-axis polynomials in
ΔT, low order first), :func:`jsonable` (results → JSON-safe values: the one
converter), the QC result (:func:`qc_result`, :func:`qc_passed`) and the
fast exact 1-D :func:`median` / :func:`quantile` / :func:`median_dt` (the same
values as numpy's, without its general-axis overhead on long arrays) and
:func:`unique_labels` (``pd.unique`` of a one-unit label column in one pass).
"""
from __future__ import annotations

import math
import os

import numpy as np


class FitError(ValueError):
    """The data cannot support the requested fit; the message says what is needed."""


def polyval(coeffs, dT) -> np.ndarray:
    """Per-axis polynomials: coeffs (n_axes, k) low order first, dT (n,) → (n, n_axes)."""
    c = np.asarray(coeffs, float)
    dT = np.asarray(dT, float)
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
    if len(a) and a.dtype == object and isinstance(a[0], str) and bool((a == a[0]).all()):
        return a[:1].copy()
    import pandas as pd
    return pd.unique(a)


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


def quantile(x, q: float) -> float:
    """np.quantile(x, q) (default linear method, same value) of a 1-D array, faster."""
    x = np.asarray(x, float).ravel()
    n = x.size
    if n == 0 or np.isnan(x).any():
        return float(np.quantile(x, q))
    vi = (n - 1) * float(q)
    lo = int(np.floor(vi))
    p = np.partition(x, lo)
    a = p[lo]
    b = p[lo + 1:].min() if lo + 1 < n else a
    g = vi - lo
    d = b - a
    return float(b - d * (1 - g) if g >= 0.5 else a + d * g)


def median_dt(time_s) -> float:
    """Median sample interval (s) of a time series, np.median(np.diff(time_s)).

    The intervals are mostly equal, which numpy's single-index partition handles
    slowly, so this keeps np.median."""
    return float(np.median(np.diff(np.asarray(time_s, float))))


def jsonable(obj):
    """The one JSON-safe converter: numpy scalars/arrays → Python, tuples → lists,
    non-finite floats → None, paths → str; anything else JSON cannot hold → str."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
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
