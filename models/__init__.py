"""Pure numerics: fits on numpy arrays and pandas frames (no I/O).

Shared helpers: :class:`FitError`, :func:`polyval` (per-axis polynomials in
ΔT, low order first) and :func:`jsonable` (results → JSON-safe values).
"""
from __future__ import annotations

import math

import numpy as np


class FitError(ValueError):
    """The data cannot support the requested fit; the message says what is needed."""


def polyval(coeffs, dT) -> np.ndarray:
    """Per-axis polynomials: coeffs (n_axes, k) low order first, dT (n,) → (n, n_axes)."""
    c = np.asarray(coeffs, float)
    dT = np.asarray(dT, float)
    out = np.zeros((len(dT), c.shape[0]))
    for k in range(c.shape[1] - 1, -1, -1):
        out = out * dT[:, None] + c[:, k][None, :]
    return out


def jsonable(obj):
    """Numpy scalars/arrays → Python, tuples → lists, non-finite floats → None."""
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
    return obj
