"""Worst cases of an error that is affine in the reading, over fixed test points.

The export states how far each autopilot parameter file strays from the full
model (``pipeline/exports.py``: ``_worst_error``, ``_heading_error``).  At a fixed
temperature the error is an affine map of the reading, so over ``n`` test points
and ``nT`` temperatures it is a matrix product; these compiled passes take the
largest value of it without storing the (n, nT) products and their squares (the
numpy expressions cost five to seven full passes over ≈ 82,000 or 132,000 values).

The same numbers as the numpy expressions they replace, bit for bit: numpy's
matrix product sums from zero in fused multiply-adds (:func:`~.compiled.fma`), the
squares are added left to right as the elementwise expression did, and every
maximum propagates NaN as ``np.max`` does (tests/test_worst_case.py).  The
temperatures are taken largest bound first (:func:`_affine_bounds`: no point can
give more there) and one whose bound is below the maxima found is skipped — a
maximum is the same value whichever values below it are not computed; most of the
41 temperatures are (the error grows towards the ends of the range).
"""
from __future__ import annotations

import math

import numpy as np

from .compiled import fma, jit


def worst_affine_error(points: np.ndarray, W: np.ndarray, norm: bool) -> tuple[float, ...]:
    """The largest error over ``points`` (n, 4: a reading in units of the scale, then 1)
    and the temperatures of ``W`` (nT, 4, 3: the error = ``points @ W[t]``).

    ``norm``: ``(max |e|,)`` over every point and temperature, the Euclidean norm of the
    3 components — ``np.sqrt(np.max(E0*E0 + E1*E1 + E2*E2))`` with ``Ej = points @
    W[:, :, j].T``; else the 3 axes' ``np.max(np.abs(Ej))``."""
    out = _worst_affine_kernel(np.ascontiguousarray(points, dtype=np.float64),
                               np.ascontiguousarray(W, dtype=np.float64), bool(norm))
    return (math.sqrt(out[0]),) if norm else (float(out[0]), float(out[1]), float(out[2]))


@jit
def _nan_max(best, v):
    """max(best, v) as np.max keeps it: a NaN, once seen, is the result."""
    if not v <= best and (v != v or best == best):
        return v
    return best


@jit
def _worst_affine_kernel(P, W, norm):
    n, nT = P.shape[0], W.shape[0]
    bound, key = _affine_bounds(P, W, norm)
    b0 = b1 = b2 = -np.inf
    for t in _descending(key):           # the largest bounds first
        if bound[t, 0] < b0 and (norm or (bound[t, 1] < b1 and bound[t, 2] < b2)):
            continue                     # no point raises a maximum at t (NaN: never skipped)
        for d in range(n):
            p0, p1, p2, p3 = P[d, 0], P[d, 1], P[d, 2], P[d, 3]
            e0 = fma(p3, W[t, 3, 0], fma(p2, W[t, 2, 0], fma(p1, W[t, 1, 0],
                                                              fma(p0, W[t, 0, 0], 0.0))))
            e1 = fma(p3, W[t, 3, 1], fma(p2, W[t, 2, 1], fma(p1, W[t, 1, 1],
                                                              fma(p0, W[t, 0, 1], 0.0))))
            e2 = fma(p3, W[t, 3, 2], fma(p2, W[t, 2, 2], fma(p1, W[t, 1, 2],
                                                              fma(p0, W[t, 0, 2], 0.0))))
            if norm:
                b0 = _nan_max(b0, e0 * e0 + e1 * e1 + e2 * e2)
            else:
                b0 = _nan_max(b0, abs(e0))
                b1 = _nan_max(b1, abs(e1))
                b2 = _nan_max(b2, abs(e2))
    return b0, b1, b2


BOUND_MARGIN = 1e-9      # relative: far above the few roundings of an error or of a bound
BOUND_FLOOR = 1e-300     # absolute: below it, underflow


@jit
def _affine_bounds(P, W, norm):
    """(nT, 3) and (nT,): per temperature t, more than the kernel can compute there at any
    point — for |e_j| (Cauchy–Schwarz: r |W[t, :3, j]| + q |W[t, 3, j]|, r and q the
    largest |p[:3]| and |p[3]|), or with ``norm`` for e0² + e1² + e2² in all three
    ((r σ + q |W[t, 3]|)², σ ≤ √(the largest row sum of |AᵀA|) the largest singular value
    of A = W[t, :3]); and the largest of the three, to order by.  Widened by BOUND_MARGIN
    and BOUND_FLOOR; +inf where P or W[t] is not finite (never below a maximum)."""
    r = q = 0.0
    for d in range(P.shape[0]):
        r = max(r, math.sqrt(P[d, 0] * P[d, 0] + P[d, 1] * P[d, 1] + P[d, 2] * P[d, 2]))
        q = max(q, abs(P[d, 3]))
    finite = _finite(P)
    nT = W.shape[0]
    out, key = np.empty((nT, 3)), np.empty(nT)
    grow = 1.0 + BOUND_MARGIN
    for t in range(nT):
        if not (finite and _finite(W[t])):
            out[t, :] = key[t] = np.inf
            continue
        if norm:
            lam = 0.0
            for j in range(3):
                row = 0.0
                for m in range(3):
                    row += abs(W[t, 0, j] * W[t, 0, m] + W[t, 1, j] * W[t, 1, m]
                               + W[t, 2, j] * W[t, 2, m])
                lam = max(lam, row)
            off = math.sqrt(W[t, 3, 0] ** 2 + W[t, 3, 1] ** 2 + W[t, 3, 2] ** 2)
            b = (r * math.sqrt(lam) + q * off) * grow + BOUND_FLOOR
            out[t, :] = key[t] = b * b * grow + BOUND_FLOOR
        else:
            for j in range(3):
                out[t, j] = (r * math.sqrt(W[t, 0, j] ** 2 + W[t, 1, j] ** 2
                                           + W[t, 2, j] ** 2)
                             + q * abs(W[t, 3, j])) * grow + BOUND_FLOOR
            key[t] = max(out[t, 0], out[t, 1], out[t, 2])
    return out, key


@jit
def _finite(a):
    """Every value of the 2-D ``a`` finite (plain loops: no library code to link)."""
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not a[i, j] - a[i, j] == 0.0:
                return False
    return True


@jit
def _descending(v):
    """The indices of ``v`` (no NaN) from its largest value down: an insertion sort —
    the tens of temperatures of an export.  Not ``np.argsort``: numba's sort is generated
    code whose cached machine code, loaded in one process with another kernel's cached
    sort, can be linked to the other's (same symbol name: a segmentation fault)."""
    n = v.shape[0]
    order = np.empty(n, np.int64)
    for i in range(n):
        j = i
        while j > 0 and v[order[j - 1]] < v[i]:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    return order


def largest_tangent(sin_e: np.ndarray, cos_e: np.ndarray) -> float | None:
    """``np.max(np.abs(sin_e) / cos_e)`` when every ``cos_e > 0`` (the angles all under
    90°: the largest tangent is the largest angle), else None (the caller takes the
    angles themselves)."""
    ok, m = _largest_tangent_kernel(np.ascontiguousarray(sin_e, dtype=np.float64).ravel(),
                                    np.ascontiguousarray(cos_e, dtype=np.float64).ravel())
    return float(m) if ok else None


@jit
def _largest_tangent_kernel(s, c):
    best = -np.inf
    for i in range(s.shape[0]):
        if not c[i] > 0:
            return False, 0.0
        best = _nan_max(best, abs(s[i]) / c[i])
    return True, best
