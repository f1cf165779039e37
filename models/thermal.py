"""Sensor error versus temperature: binned robust polynomial fits.

All polynomials are in ΔT = T − t_ref_c (°C), coefficients low order first,
one list per axis; values in the sensor's unit (rad/s, m/s², µT).

Method (``fit_bias_vs_temperature``):

1. optional temperature preparation from the time series: de-quantisation of
   coarse readings (``dequantise``) and lag compensation (``lag_filter``), the
   lag chosen as the time constant that makes heating and cooling coincide;
2. samples are binned by temperature; each bin gives the median temperature
   and the per-axis median value (robust to spikes); every populated bin has
   the same weight, so the bunched cold end of a cool-down counts no more than
   the rest of the range;
3. orders 1 and 2 (and 3 when asked) are fitted by weighted least squares with
   a Huber re-weighting over bins; the order is chosen by leave-one-block-out
   cross-validation over contiguous temperature blocks (BIC also recorded);
4. residual RMS/max, tempco, coefficient standard errors, hysteresis and
   pass/fail against limits are stored in ``ThermalFit``.

Production calibration from 2 or 3 soaks uses a fleet prior
(``fleet_prior``, ``fit_with_prior``); ``few_point_study`` measures the
accuracy lost against the full sweep.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from . import (FitError, jsonable as _jsonable, median_dt, memoised, polyval, qc_result,
               quantile as _quantile, time_memo, ROW_BLOCK)
from .compiled import jit, pairwise_sum
from .constants import AXES, MG_PER_MS2, RAD2DEG
from .segmentation import row_medians

# display conversion for tempco reports: unit -> (factor, label)
DISPLAY = {"rad/s": (RAD2DEG, "deg/s"), "m/s^2": (MG_PER_MS2, "mg"),
           "m/s²": (MG_PER_MS2, "mg"), "uT": (1.0, "uT"), "µT": (1.0, "uT")}


# ----------------------------------------------------------------------------- compiled loops
# One pass each where numpy needed several; every value comes from the same float
# operations in the same order as the numpy code it replaced (sums in the order
# np.bincount adds).  Medians and quantiles stay numpy's partition (its vectorised
# selection is 2-4x faster than a compiled quickselect); the kernels lay the values
# out so that one partition call covers many of them.
@jit
def _count_labels(key, max_span, inverse):
    """np.unique(key, return_inverse=True, return_counts=True) of int64 keys by counting,
    when max − min < ``max_span`` (else ``ok`` False and empty arrays); the inverse left
    empty unless ``inverse``."""
    n = len(key)
    if n == 0:
        return False, key[:0].copy(), key[:0].copy(), key[:0].copy()
    lo, hi = key[0], key[0]
    for x in key:
        if x < lo:
            lo = x
        elif x > hi:
            hi = x
    if float(hi) - float(lo) >= max_span:        # (as floats: no int64 overflow)
        return False, key[:0].copy(), key[:0].copy(), key[:0].copy()
    full = np.zeros(hi - lo + 1, np.int64)
    for x in key:
        full[x - lo] += 1
    label = np.empty(len(full), np.int64)
    nb = 0
    for i in range(len(full)):
        label[i] = nb
        if full[i]:
            nb += 1
    uk = np.empty(nb, np.int64)
    cnt = np.empty(nb, np.int64)
    for i in range(len(full)):
        if full[i]:
            uk[label[i]] = i + lo
            cnt[label[i]] = full[i]
    inv = np.empty(n if inverse else 0, np.int64)
    if inverse:
        for i in range(n):
            inv[i] = label[key[i] - lo]
    return True, uk, inv, cnt


@jit
def _label_means(inv, cnt, x, V):
    """Per label the mean of ``x`` (n,) and of each column of ``V`` (n, k):
    np.bincount(inv, weights) / cnt, the sums in the same order."""
    nb, k = len(cnt), V.shape[1]
    sx = np.zeros(nb)
    sv = np.zeros((nb, k))
    for i in range(len(inv)):
        b = inv[i]
        sx[b] += x[i]
        for j in range(k):
            sv[b, j] += V[i, j]
    for b in range(nb):
        sx[b] /= cnt[b]
        for j in range(k):
            sv[b, j] /= cnt[b]
    return sx, sv


@jit
def _bin_blocks(inv, cnt, X, axes_rows, T, j0, j1, rows):
    """The samples bin by bin (a counting sort by label, in sample order): bin b's values
    of columns j0 … j1 − 1 (column k = X's column count means T) as one C-ordered
    (j1 − j0, cnt[b]) block of the returned flat buffer, at offset (j1 − j0) · start[b];
    start (nb + 1,); and (nb, j1 − j0) whether a block row holds a NaN (np.median's rule:
    its median is NaN).  X holds the values as (k, n) when ``axes_rows`` else (n, k);
    ``rows`` (n,) bool: only those samples are binned (``inv`` labels them in order), or
    empty: all."""
    nb, n = len(cnt), len(inv)
    k = X.shape[0] if axes_rows else X.shape[1]
    r = j1 - j0
    start = np.empty(nb + 1, np.int64)
    start[0] = 0
    for b in range(nb):
        start[b + 1] = start[b] + cnt[b]
    row0 = np.empty(nb, np.int64)              # where each bin's block starts, then fills
    for b in range(nb):
        row0[b] = r * start[b]
    out = np.empty(r * n)
    nan = np.zeros((nb, r), np.bool_)
    every = len(rows) == 0
    s = 0
    if r == 4 and k == 3 and j0 == 0 and not axes_rows:     # the fit's (n, 3) values and T
        for i in range(len(T)):
            if not every and not rows[i]:
                continue
            b = inv[s]
            s += 1
            o = row0[b]
            c = cnt[b]
            x0, x1, x2, x3 = X[i, 0], X[i, 1], X[i, 2], T[i]
            out[o] = x0
            out[o + c] = x1
            out[o + 2 * c] = x2
            out[o + 3 * c] = x3
            if np.isnan(x0 + x1 + x2 + x3):
                nan[b, 0] |= np.isnan(x0)
                nan[b, 1] |= np.isnan(x1)
                nan[b, 2] |= np.isnan(x2)
                nan[b, 3] |= np.isnan(x3)
            row0[b] = o + 1
        return out, start, nan
    for i in range(len(T)):
        if not every and not rows[i]:
            continue
        b = inv[s]
        s += 1
        o = row0[b]
        c = cnt[b]
        for jj in range(r):
            j = j0 + jj
            if j == k:
                x = T[i]
            elif axes_rows:
                x = X[j, i]
            else:
                x = X[i, j]
            out[o + jj * c] = x
            if np.isnan(x):
                nan[b, jj] = True
        row0[b] = o + 1
    return out, start, nan


@jit
def _block_medians(buf, start, r):
    """Per bin, the medians of the first ``r`` rows of its (rows, cnt) block of
    :func:`_bin_blocks`, each row partitioned at cnt // 2 (numpy's ``partition``): the
    middle value, or the mean of it and the largest value before it (np.median's)."""
    nb = len(start) - 1
    rows = len(buf) // start[-1] if start[-1] else 0
    out = np.empty((nb, r))
    for b in range(nb):
        a0, c = start[b], start[b + 1] - start[b]
        h = c // 2
        for j in range(r):
            o = rows * a0 + j * c
            if c % 2:
                out[b, j] = buf[o + h]
            else:
                lower = buf[o]
                for q in range(1, h):
                    if buf[o + q] > lower:
                        lower = buf[o + q]
                out[b, j] = (lower + buf[o + h]) / 2.0
    return out


@jit
def _abs_deviations(buf, start, r, med):
    """In place, bin by bin, each of the first ``r`` rows of a (rows, cnt) block of
    :func:`_bin_blocks` → |value − that bin's median| (med (nb, ≥ r))."""
    rows = len(buf) // start[-1] if start[-1] else 0
    for b in range(len(start) - 1):
        a0, c = start[b], start[b + 1] - start[b]
        for j in range(r):
            o = rows * a0 + j * c
            mj = med[b, j]
            for q in range(c):
                buf[o + q] = np.abs(buf[o + q] - mj)


@jit
def _chunk_blocks(V, starts, L):
    """(k, m, L): V[s:s + L, j] for each chunk start s (V (n, k)), one row per chunk."""
    k = V.shape[1]
    out = np.empty((k, len(starts), L))
    for i in range(len(starts)):
        s = starts[i]
        if k == 3:                             # (the usual three axes: twice as fast)
            for q in range(L):
                out[0, i, q] = V[s + q, 0]
                out[1, i, q] = V[s + q, 1]
                out[2, i, q] = V[s + q, 2]
        else:
            for q in range(L):
                for j in range(k):
                    out[j, i, q] = V[s + q, j]
    return out


@jit
def _block_means(x, a, n, D):
    """x[a:a + n].reshape(-1, D).mean(axis=1): each block's numpy pairwise sum / D."""
    out = np.empty(n // D)
    for r in range(n // D):
        out[r] = pairwise_sum(x, a + r * D, D) / D
    return out


@jit
def _masked_range(x, m):
    """(min, max, count) of x where m: np.min / np.max of x[m] (NaN when one is NaN;
    NaN, NaN, 0 when none)."""
    lo, hi = np.inf, -np.inf
    n = 0
    nan = False
    for i in range(len(x)):
        if m[i]:
            v = x[i]
            n += 1
            if np.isnan(v):
                nan = True
            else:
                if v < lo:
                    lo = v
                if v > hi:
                    hi = v
    if nan or n == 0:
        return np.nan, np.nan, n
    return lo, hi, n


@jit
def _heats_and_cools(codes, m):
    """Whether the rows where m hold both a heating (1) and a cooling (2) code."""
    heat = cool = False
    for i in range(len(codes)):
        if m[i]:
            heat |= codes[i] == 1
            cool |= codes[i] == 2
            if heat and cool:
                return True
    return False


@jit
def _held_out_errors(dT, y, w, held, hoff, C):
    """The CV's held-out errors: for fold f (rows held[hoff[f]:hoff[f + 1]], coefficients
    C[f] (k, p)) e = Σ w (y − polyval)² and Σ w per axis (numpy's axis-0 sums: row by
    row), summed over the folds; returns (sqrt(Σ e / Σ w) per axis, mean(e / Σ w) per
    fold: numpy's pairwise mean)."""
    F, k, p = C.shape
    err = np.zeros(k)
    wsum = np.zeros(k)
    per_block = np.empty(F)
    e = np.empty(k)
    ws = np.empty(k)
    ratio = np.empty(k)
    for f in range(F):
        e[:] = 0.0
        ws[:] = 0.0
        for ii in range(hoff[f], hoff[f + 1]):
            i = held[ii]
            d = dT[i]
            for j in range(k):
                acc = 0.0
                for q in range(p - 1, -1, -1):
                    acc = acc * d
                    acc = acc + C[f, j, q]
                r = y[i, j] - acc
                e[j] += w[i, j] * (r * r)
                ws[j] += w[i, j]
        for j in range(k):
            err[j] += e[j]
            wsum[j] += ws[j]
            ratio[j] = e[j] / ws[j]
        per_block[f] = pairwise_sum(ratio, 0, k) / k
    out = np.empty(k)
    for j in range(k):
        out[j] = np.sqrt(err[j] / wsum[j])
    return out, per_block


@jit
def _bin_key(x, bin_c):
    """floor(x / bin_c) · 4 as numpy computes it for an int64 array: the float → int64
    cast (INT64_MIN for a NaN or an out-of-range value), the product wrapping.  The
    fit's and the lag search's bins both key by it (:func:`_bin_keys`,
    :func:`_bin_means_kernel`)."""
    q = np.floor(x / bin_c)
    kq = (np.int64(q) if -9.223372036854775808e18 <= q < 9.223372036854775808e18
          else np.int64(-9223372036854775808))
    return kq * np.int64(4)


@jit
def _bin_keys(T, bin_c, rows):
    """np.floor(T[rows] / bin_c).astype(np.int64) * 4 in one pass (``rows`` (n,) bool, or
    empty: all): numpy's int64 cast (INT64_MIN for NaN or out of range), the product
    wrapping as numpy's does."""
    every = len(rows) == 0
    n = len(T) if every else 0
    if not every:
        for i in range(len(T)):
            n += rows[i]
    key = np.empty(n, np.int64)
    s = 0
    for i in range(len(T)):
        if every or rows[i]:
            key[s] = _bin_key(T[i], bin_c)
            s += 1
    return key


@jit
def _running_mean(T, w):
    """scipy's uniform_filter1d(T, w, mode="nearest"): its running sum over the line with
    ``w // 2`` copies of the first value before it and the rest of the window's copies of
    the last after it (the same additions and divisions, in its order)."""
    n = len(T)
    s1 = w // 2
    ext = np.empty(n + w - 1)
    for i in range(s1):
        ext[i] = T[0]
    for i in range(n):
        ext[s1 + i] = T[i]
    for i in range(s1 + n, n + w - 1):
        ext[i] = T[n - 1]
    out = np.empty(n)
    tmp = 0.0
    for i in range(w):
        tmp += ext[i]
    out[0] = tmp / w
    for i in range(1, n):
        tmp += ext[i + w - 1] - ext[i - 1]
        out[i] = tmp / w
    return out


@jit
def _slope(t, f):
    """np.gradient(f, t) of 1-D float series (n ≥ 2): numpy's formulas (its constant-spacing
    case when every step equals the first), first-order edges."""
    n = len(f)
    d = np.empty(n)
    dx0 = t[1] - t[0]
    dxn = t[n - 1] - t[n - 2]
    uniform = True
    for i in range(1, n - 1):
        if t[i + 1] - t[i] != dx0:
            uniform = False
            break
    if uniform:
        dxn = dx0
        for i in range(1, n - 1):
            d[i] = (f[i + 1] - f[i - 1]) / (2. * dx0)
    else:
        for i in range(1, n - 1):
            dx1 = t[i] - t[i - 1]
            dx2 = t[i + 1] - t[i]
            a = -(dx2) / (dx1 * (dx1 + dx2))
            b = (dx2 - dx1) / (dx1 * dx2)
            c = dx1 / (dx2 * (dx1 + dx2))
            d[i] = a * f[i - 1] + b * f[i] + c * f[i + 1]
    d[0] = (f[1] - f[0]) / dx0
    d[n - 1] = (f[n - 1] - f[n - 2]) / dxn
    return d


@jit
def _first_order_lag(T, a):
    """scipy's lfilter([1 − a], [1, −a], T, zi=[a T[0]]) (direct form II transposed: the
    same products and sums)."""
    b0, a1 = 1 - a, -a
    y = np.empty(len(T))
    z = a * T[0]
    for i in range(len(T)):
        x = T[i]
        yi = z + b0 * x
        z = x * 0.0 - yi * a1
        y[i] = yi
    return y


@jit
def _sign_codes(d, thr):
    """1 where d > thr, 2 where d < −thr, else 0 (int64)."""
    out = np.zeros(len(d), np.int64)
    for i in range(len(d)):
        if d[i] > thr:
            out[i] = 1
        elif d[i] < -thr:
            out[i] = 2
    return out


@jit
def _time_cuts(t, max_step):
    """Where a new recording starts: i + 1 for each step t[i + 1] − t[i] that is not
    positive or exceeds ``max_step``; and the number of steps that are not positive."""
    cut = np.empty(len(t), np.int64)
    nc = 0
    n_back = 0
    for i in range(len(t) - 1):
        d = t[i + 1] - t[i]
        back = d <= 0
        n_back += back
        if back or d > max_step:
            cut[nc] = i + 1
            nc += 1
    return cut[:nc].copy(), n_back


@jit
def _midpoint_interpolation(t, T):
    """np.interp(t, tm, vm) with tm, vm the midpoints (0.5 (a + b)) of the times and the
    readings either side of every change of T (T itself when it never changes): numpy's
    slopes, its rule at a midpoint hit exactly, its NaN retry; the ends held.  t rising
    (one recording)."""
    n = len(T)
    tm = np.empty(max(n - 1, 0))
    vm = np.empty(max(n - 1, 0))
    m = 0
    for i in range(n - 1):
        if T[i + 1] - T[i] != 0:
            tm[m] = 0.5 * (t[i] + t[i + 1])
            vm[m] = 0.5 * (T[i] + T[i + 1])
            m += 1
    out = np.empty(n)
    if m == 0:
        for i in range(n):
            out[i] = T[i]
        return out
    slopes = np.empty(max(m - 1, 0))
    for p in range(m - 1):
        slopes[p] = (vm[p + 1] - vm[p]) / (tm[p + 1] - tm[p])
    j = 0
    for i in range(n):
        x = t[i]
        if np.isnan(x):
            out[i] = vm[0] if m == 1 else x      # (numpy's one-point case compares only)
            continue
        if x < tm[0]:
            out[i] = vm[0]
            continue
        if x >= tm[m - 1]:
            out[i] = vm[m - 1]             # at the last midpoint, or beyond it
            continue
        if x < tm[j]:
            j = 0
        while tm[j + 1] <= x:              # tm[j] <= x < tm[j + 1]
            j += 1
        if tm[j] == x:
            out[i] = vm[j]
            continue
        sl = slopes[j]
        y = sl * (x - tm[j]) + vm[j]
        if np.isnan(y):
            y = sl * (x - tm[j + 1]) + vm[j + 1]
            if np.isnan(y) and vm[j] == vm[j + 1]:
                y = vm[j]
        out[i] = y
    return out


@jit
def _usable_rows(T, V, m):
    """``m &= isfinite(T) & all(isfinite(V), axis=1)`` in place; returns the number of
    finite temperatures and of rows left in ``m``, the first of those rows (−1: none) and
    per column whether all its values there are equal (a stuck axis)."""
    k = V.shape[1]
    n_t = 0
    n_used = 0
    first = -1
    if k == 3:                                  # the usual three axes: unrolled, 2x faster
        lo0 = lo1 = lo2 = np.inf
        hi0 = hi1 = hi2 = -np.inf
        for i in range(len(T)):
            x0, x1, x2 = V[i, 0], V[i, 1], V[i, 2]
            tf = np.isfinite(T[i])
            n_t += tf
            if not (tf and (np.isfinite(x0 + x1 + x2) or (
                    np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)))):
                m[i] = False
            elif m[i]:
                if first < 0:
                    first = i
                n_used += 1
                lo0, hi0 = min(lo0, x0), max(hi0, x0)
                lo1, hi1 = min(lo1, x1), max(hi1, x1)
                lo2, hi2 = min(lo2, x2), max(hi2, x2)
        stuck = np.zeros(3, np.bool_)
        if n_used:
            stuck[0], stuck[1], stuck[2] = lo0 == hi0, lo1 == hi1, lo2 == hi2
        return n_t, n_used, first, stuck
    lo = np.zeros(k)
    hi = np.zeros(k)
    for i in range(len(T)):
        ok = np.isfinite(T[i])
        if ok:
            n_t += 1
            for j in range(k):
                if not np.isfinite(V[i, j]):
                    ok = False
                    break
        if not ok:
            m[i] = False
        elif m[i]:
            if n_used == 0:
                first = i
                for j in range(k):
                    lo[j] = V[i, j]
                    hi[j] = V[i, j]
            else:
                for j in range(k):
                    x = V[i, j]
                    if x < lo[j]:
                        lo[j] = x
                    elif x > hi[j]:
                        hi[j] = x
            n_used += 1
    stuck = np.zeros(k, np.bool_)
    if n_used:
        for j in range(k):
            stuck[j] = lo[j] == hi[j]
    return n_t, n_used, first, stuck


@jit
def _grid_levels(T, use, min_quantum_c):
    """detect_quantum's passes over the finite readings where ``use``: the smallest step
    above 1e-9 (q; 0 when under ``min_quantum_c`` or none: the scan stops at the first
    step under it, and the count n is then of the readings seen), whether every reading lies
    within 1 % of q of the grid k·q, and the levels k as int64 (empty when |k| ≥ 2⁵²:
    then np.unique of the rounded readings counts them)."""
    n = 0
    q = np.inf
    prev = 0.0
    empty = np.zeros(0, np.int64)
    for i in range(len(T)):
        if use[i] and np.isfinite(T[i]):
            if n:
                s = np.abs(T[i] - prev)
                if s > 1e-9 and s < q:
                    q = s
                    if q < min_quantum_c:      # finer than any quantum: no grid (q only falls)
                        return n, 0.0, False, empty
            prev = T[i]
            n += 1
    if n < 10 or q == np.inf or q < min_quantum_c:
        return n, 0.0, False, empty
    levels = np.empty(n, np.int64)
    j = 0
    big = False
    for i in range(len(T)):
        if use[i] and np.isfinite(T[i]):
            r = T[i] / q
            k = np.rint(r)
            if np.abs(r - k) > 0.01:
                return n, q, False, empty
            if np.abs(k) >= 2.0 ** 52:
                big = True
            elif not big:
                levels[j] = np.int64(k)
                j += 1
    return n, q, True, empty if big else levels


@jit
def _unit_grid_interp(x, fp):
    """np.interp(x, np.arange(len(fp)), fp) of one value (len(fp) ≥ 2): numpy's rules
    (NaN stays NaN, the ends held, a grid point exactly hit gives its value, its NaN
    retry); its slope (fp[j + 1] − fp[j]) / 1.0 is the difference itself."""
    m = len(fp)
    if np.isnan(x):
        return x
    if x > m - 1:
        return fp[m - 1]
    if x < 0:
        return fp[0]
    j = int(np.floor(x))
    if j == m - 1 or float(j) == x:
        return fp[j]
    slope = fp[j + 1] - fp[j]
    y = slope * (x - j) + fp[j]
    if np.isnan(y):
        y = slope * (x - (j + 1)) + fp[j + 1]
        if np.isnan(y) and fp[j] == fp[j + 1]:
            y = fp[j]
    return y


@jit
def _chunk_temps(kind, par, win, base, td, Td, pc, part_pc, qoff, pos, idx):
    """The chunk temperatures for each candidate time constant i (:class:`_ChunkTemperature`):
    ``base`` (the chunks of short recordings), then per ~1 Hz recording p (pieces
    part_pc[p] … part_pc[p + 1] − 1 of ``td``/``Td``, rows pc[q]:pc[q + 1]) the reading
    lag-filtered piece by piece (:func:`lag_filter`'s steps: kind[i] 0 none, 1 first-order
    lag with a = par[i, q], 2 lead by |tau| = par[i, q] over a win[i, q]-sample mean; a
    piece of fewer than 3 samples as it is) and interpolated at its chunks' positions
    pos[j] (np.interp on the sample index) into out[i, idx[j]], j in qoff[p] … qoff[p + 1] − 1."""
    m, nc = len(kind), len(base)
    out = np.empty((m, nc))
    Te = np.empty(len(Td))
    for i in range(m):
        for c in range(nc):
            out[i, c] = base[c]
        for p in range(len(part_pc) - 1):
            p0 = pc[part_pc[p]]
            for q in range(part_pc[p], part_pc[p + 1]):
                a, b = pc[q], pc[q + 1]
                if kind[i] == 0 or b - a < 3:
                    for r in range(a, b):
                        Te[r] = Td[r]
                elif kind[i] == 1:
                    y = _first_order_lag(Td[a:b].copy(), par[i, q])
                    for r in range(a, b):
                        Te[r] = y[r - a]
                else:
                    w = win[i, q]
                    Ts = _running_mean(Td[a:b].copy(), w)
                    d = _slope(td[a:b].copy(), Ts)
                    h = w // 2
                    n = b - a
                    if n > 2 * h + 2:
                        for r in range(h):
                            d[r] = d[h]
                        for r in range(n - h, n):
                            d[r] = d[n - h - 1]
                    tau = par[i, q]
                    for r in range(n):
                        Te[a + r] = Ts[r] + tau * d[r]
            fp = Te[p0:pc[part_pc[p + 1]]]
            for j in range(qoff[p], qoff[p + 1]):
                out[i, idx[j]] = _unit_grid_interp(pos[j], fp)
    return out


@jit
def _bin_means_kernel(Tc, Vc, bin_c, groups):
    """:func:`_bin_means`: the keys floor(Tc / bin_c) · 4 + group (numpy's int64 cast:
    INT64_MIN for a NaN or out-of-range value, the product wrapping), labelled as
    np.unique labels them (by counting, or sorted when they span too far), the means in
    np.bincount's order (:func:`_label_means`).  Returns (t, v, count, key)."""
    n = len(Tc)
    key = np.empty(n, np.int64)
    for i in range(n):
        key[i] = _bin_key(Tc[i], bin_c) + groups[i]
    ok, uk, inv, cnt = _count_labels(key, 4 * n + 1024, True)
    if not ok:
        uk = np.unique(key)
        inv = np.searchsorted(uk, key)
        cnt = np.zeros(len(uk), np.int64)
        for i in range(n):
            cnt[inv[i]] += 1
    tb, vb = _label_means(inv, cnt, Tc, Vc)
    return tb, vb, cnt, uk


@jit
def _lag_bins(Tcs, Vc, groups, bin_c, t_ref_c, min_bins):
    """For each candidate's chunk temperatures Tcs[i] the branch bins' means
    (:func:`_bin_means_kernel`) of at least 2 chunks, when there are ``min_bins`` of them:
    stacked as problem rows D (ΔT = t − t_ref_c), Y (values), problem b = rows
    off[b]:off[b + 1], of candidate which[b]."""
    m, k = Tcs.shape[0], Vc.shape[1]
    D = np.empty(m * Tcs.shape[1])
    Y = np.empty((m * Tcs.shape[1], k))
    off = np.zeros(m + 1, np.int64)
    which = np.empty(m, np.int64)
    B, N = 0, 0
    for i in range(m):
        tb, vb, cnt, _ = _bin_means_kernel(Tcs[i], Vc, bin_c, groups)
        nok = 0
        for b in range(len(cnt)):
            nok += cnt[b] >= 2
        if nok < min_bins:
            continue
        for b in range(len(cnt)):
            if cnt[b] >= 2:
                D[N] = tb[b] - t_ref_c
                for j in range(k):
                    Y[N, j] = vb[b, j]
                N += 1
        which[B] = i
        B += 1
        off[B] = N
    return D[:N].copy(), Y[:N].copy(), off[:B + 1].copy(), which[:B].copy()


@jit
def _rms_misfits(D, Y, off, C):
    """Per problem b (rows off[b]:off[b + 1]) sqrt(mean((Y − polyval(C[b], D))²)) over all
    its values: polyval's Horner steps from zero, the mean numpy's pairwise sum of the
    squares in row order."""
    B, k, p = C.shape
    out = np.empty(B)
    for b in range(B):
        a, n = off[b], off[b + 1] - off[b]
        sq = np.empty(n * k)
        for i in range(n):
            d = D[a + i]
            for j in range(k):
                acc = 0.0
                for q in range(p - 1, -1, -1):
                    acc = acc * d
                    acc = acc + C[b, j, q]
                r = Y[a + i, j] - acc
                sq[i * k + j] = r * r
        out[b] = np.sqrt(pairwise_sum(sq, 0, n * k) / (n * k))
    return out


# ----------------------------------------------------------------------------- model
@dataclass
class PolyModel:
    """Per-axis polynomial in ΔT = T − t_ref_c, valid on [t_min_c, t_max_c] (°C)."""
    t_ref_c: float
    order: int
    coeffs: list[list[float]]
    unit: str = "rad/s"
    t_min_c: float = -np.inf
    t_max_c: float = np.inf
    axes: list[str] = field(default_factory=lambda: list(AXES))
    stats: dict[str, Any] = field(default_factory=dict)

    def evaluate(self, temp_c, clamp: bool = True) -> np.ndarray:
        """Model values (n, n_axes) in ``unit``; temperature clamped to the validity range."""
        T = np.atleast_1d(np.asarray(temp_c, float))
        if clamp:
            T = np.clip(T, self.t_min_c, self.t_max_c)
        return polyval(np.asarray(self.coeffs, float), T - self.t_ref_c)

    def outside(self, temp_c) -> np.ndarray:
        """(n,) bool: temperature outside [t_min_c, t_max_c] (extrapolation)."""
        T = np.asarray(temp_c, float)
        return (T < self.t_min_c) | (T > self.t_max_c)

    def derivative(self, temp_c) -> np.ndarray:
        """d value / dT (n, n_axes) in unit/°C (no clamping)."""
        c = np.asarray(self.coeffs, float)
        if c.shape[1] < 2:
            return np.zeros((len(np.atleast_1d(temp_c)), c.shape[0]))
        dc = c[:, 1:] * np.arange(1, c.shape[1])[None, :]
        return polyval(dc, np.atleast_1d(np.asarray(temp_c, float)) - self.t_ref_c)

    def to_dict(self) -> dict:
        return _jsonable({"t_ref_c": float(self.t_ref_c), "order": int(self.order),
                          "coeffs": [[float(v) for v in row] for row in self.coeffs],
                          "unit": self.unit, "t_min_c": float(self.t_min_c),
                          "t_max_c": float(self.t_max_c), "axes": list(self.axes),
                          "stats": self.stats})

    @classmethod
    def from_dict(cls, d: dict) -> "PolyModel":
        tmin = d.get("t_min_c")
        tmax = d.get("t_max_c")
        return cls(t_ref_c=float(d["t_ref_c"]), order=int(d["order"]),
                   coeffs=[[float(v) for v in row] for row in d["coeffs"]],
                   unit=str(d.get("unit", "rad/s")),
                   t_min_c=-np.inf if tmin is None else float(tmin),
                   t_max_c=np.inf if tmax is None else float(tmax),
                   axes=list(d.get("axes", AXES)), stats=dict(d.get("stats", {})))


@dataclass
class ThermalFit:
    """Result of :func:`fit_bias_vs_temperature`.

    model: chosen PolyModel; fits: {order: PolyModel} (1 and 2 always);
    selection: method, scores per order and the choice; temperature: the
    preparation to apply to raw readings (quantum_c, lag_tau_s) before
    ``model.evaluate``; hysteresis, bins (the binned data), qc (pass/fail).
    """
    model: PolyModel
    fits: dict[int, PolyModel]
    selection: dict[str, Any]
    temperature: dict[str, Any] = field(default_factory=lambda: {"quantum_c": 0.0,
                                                                  "lag_tau_s": 0.0})
    hysteresis: dict[str, Any] = field(default_factory=dict)
    bins: dict[str, Any] = field(default_factory=dict)
    qc: dict[str, Any] = field(default_factory=dict)

    def effective_temperature(self, time_s, temp_c) -> np.ndarray:
        """Raw temperature readings (°C) → the temperature the model expects."""
        return prepare_temperature(time_s, temp_c, **self.temperature)

    def evaluate(self, temp_c, time_s=None, clamp: bool = True) -> np.ndarray:
        """Model values at raw readings; prepared with ``temperature`` when time_s is given."""
        if time_s is not None:
            temp_c = self.effective_temperature(time_s, temp_c)
        return self.model.evaluate(temp_c, clamp=clamp)

    def to_dict(self) -> dict:
        return _jsonable({"model": self.model.to_dict(),
                          "fits": {str(k): m.to_dict() for k, m in self.fits.items()},
                          "selection": self.selection, "temperature": self.temperature,
                          "hysteresis": self.hysteresis, "bins": self.bins, "qc": self.qc})

    @classmethod
    def from_dict(cls, d: dict) -> "ThermalFit":
        return cls(model=PolyModel.from_dict(d["model"]),
                   fits={int(k): PolyModel.from_dict(v) for k, v in d["fits"].items()},
                   selection=dict(d.get("selection", {})),
                   temperature=dict(d.get("temperature", {"quantum_c": 0.0, "lag_tau_s": 0.0})),
                   hysteresis=dict(d.get("hysteresis", {})), bins=dict(d.get("bins", {})),
                   qc=dict(d.get("qc", {})))


# ----------------------------------------------------------------------------- temperature
SELECTIONS = ("cv", "bic")      # order selection: blocked CV over temperature, or BIC


def _pieces(t: np.ndarray, gap_factor: float = 5.0) -> list[tuple[int, int]]:
    """Contiguous recordings: split where time jumps back or by > gap_factor × median dt
    (once per array inside ``models.time_memo``)."""
    if gap_factor != 5.0:
        return list(_find_pieces(t, gap_factor))
    return list(memoised("pieces", t, _find_pieces))


def _find_pieces(t: np.ndarray, gap_factor: float = 5.0) -> tuple[tuple[int, int], ...]:
    if len(t) < 3:
        return ((0, len(t)),)
    t = np.ascontiguousarray(t, float)
    cut, n_back = _time_cuts(t, gap_factor * median_dt(t))
    if n_back:            # steps back: the median step of the forward ones
        d = np.diff(t)
        pos = d > 0
        dt = float(np.median(d[pos])) if pos.any() else 1.0
        cut, _ = _time_cuts(t, gap_factor * dt)
    edges = [0] + cut.tolist() + [len(t)]
    return tuple(zip(edges[:-1], edges[1:]))


def _piecewise(fn):
    """Apply a time-series temperature function to each contiguous recording separately."""
    def wrapper(time_s, temp_c, *args, **kw):
        t = np.asarray(time_s, float)
        T = np.asarray(temp_c, float)
        pieces = _pieces(t)
        if len(pieces) == 1:
            return fn(t, T, *args, **kw)
        out = np.empty_like(T)
        for a, b in pieces:
            out[a:b] = fn(t[a:b], T[a:b], *args, **kw) if b - a > 2 else T[a:b]
        return out
    wrapper.__doc__ = fn.__doc__
    wrapper.__name__ = fn.__name__
    return wrapper


def detect_quantum(temp_c, min_quantum_c: float = 0.05, mask=None) -> float:
    """Reading resolution (°C) when the readings sit on a coarse grid, else 0.

    The finite readings (those where ``mask``, when given: ``detect_quantum(T[mask])``
    without the copy) are looked at in compiled passes (:func:`_grid_levels`): the
    smallest step above 1e-9, whether every reading is within 1 % of that step of the
    grid, and how many levels are used (no more than a fifth of the readings)."""
    T = np.ascontiguousarray(temp_c, float).reshape(-1)
    use = np.ones(len(T), bool) if mask is None else np.ascontiguousarray(mask, bool)
    n, q, on_grid, levels = _grid_levels(T, use, float(min_quantum_c))
    if not on_grid:
        return 0.0
    if len(levels) == n:
        n_levels = len(_unique_counts(levels, inverse=False)[0])
    else:                                     # levels beyond 2⁵²: np.unique of the floats
        n_levels = np.unique(np.rint(T[use & np.isfinite(T)] / q)).size
    if n_levels > n / 5:
        return 0.0
    return round(q, 6)


def _unique_counts(key, inverse: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(key, return_inverse=True, return_counts=True)`` of int64 keys (the same
    sorted keys, labels and counts), by counting (:func:`_count_labels`) when they span
    fewer than 4 n + 1024 values (temperature bins, levels).  ``inverse=False``: the
    labels are not needed (returned empty when counted)."""
    key = np.ascontiguousarray(key, np.int64).reshape(-1)
    ok, uk, inv, cnt = _count_labels(key, 4 * len(key) + 1024, inverse)
    if ok:
        return uk, inv, cnt
    return np.unique(key, return_inverse=True, return_counts=True)


@_piecewise
def dequantise(time_s, temp_c, quantum_c: float) -> np.ndarray:
    """Smooth temperature (°C) from readings on a ``quantum_c`` grid.

    The reading changes level when the true temperature crosses the midpoint
    between levels; the midpoint is placed at each change time and the
    temperature is linearly interpolated between them (ends held), which
    removes the staircase.  Each contiguous recording (split at time gaps) is
    handled separately, as in :func:`lag_filter`.
    """
    t = np.ascontiguousarray(time_s, float)
    T = np.ascontiguousarray(temp_c, float)
    if not quantum_c:
        return T.copy()
    # dithering: several changes around one crossing -> average them in time
    return _midpoint_interpolation(t, T)


@_piecewise
def lag_filter(time_s, temp_c, tau_s: float, smooth_s: float | None = None) -> np.ndarray:
    """Temperature (°C) seen by the sensor when it lags (tau_s > 0) or leads (tau_s < 0)
    the reading by a first-order time constant |tau_s| (s).

    tau_s > 0: first-order low-pass of the reading; tau_s < 0: inverse of a
    first-order lag, T + |tau| dT/dt with dT/dt from a centred moving average
    over ``smooth_s`` (default max(|tau|, 5 s)).
    """
    t = np.asarray(time_s, float)
    T = np.asarray(temp_c, float)
    if not tau_s or len(T) < 3:
        return T.copy()
    dt = median_dt(t)
    T = np.ascontiguousarray(T)
    if tau_s > 0:
        return _first_order_lag(T, float(np.exp(-dt / tau_s)))
    tau = -float(tau_s)
    sm = max(tau, 5.0) if smooth_s is None else float(smooth_s)
    w = max(3, int(round(sm / dt)) | 1)
    Ts = _running_mean(T, w)
    dT = _slope(np.ascontiguousarray(t), Ts)
    # the moving average's edge effects: hold the derivative at the edges
    h = w // 2
    if len(T) > 2 * h + 2:
        dT[:h] = dT[h]
        dT[-h:] = dT[-h - 1]
    return Ts + tau * dT


def prepare_temperature(time_s, temp_c, quantum_c: float = 0.0, lag_tau_s: float = 0.0,
                        **_ignored) -> np.ndarray:
    """Apply the stored temperature preparation: de-quantise then lag filter (°C)."""
    T = np.asarray(temp_c, float)
    if time_s is None:
        return T.copy()
    if quantum_c:
        T = dequantise(time_s, T, quantum_c)
    if lag_tau_s:
        T = lag_filter(time_s, T, lag_tau_s)
    return T


# ----------------------------------------------------------------------------- binning
def bin_by_temperature(temp_c, values, bin_c: float, min_count: int = 5,
                       groups: np.ndarray | None = None, *, mad: bool = True,
                       rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Robust bins: median temperature and per-axis median value per bin (and group).

    Returns t (nb,), v (nb, k), count (nb,), mad (nb, k) (scaled MAD of values; NaN
    with ``mad=False``, which skips computing it), group (nb,) (the group label, 0 when
    not grouped).  Bins of fewer than ``min_count`` samples are left out.  ``rows`` (n,)
    bool: only those samples are binned (``groups`` then holds their labels only),
    without copying them out first.  The samples
    are laid out bin by bin (:func:`_bin_blocks`, a counting sort), so each bin's medians
    of all columns are one partition.
    """
    T = np.ascontiguousarray(temp_c, float).reshape(-1)
    V = np.asarray(values, float)
    k = V.shape[1]
    sel = np.zeros(0, bool) if rows is None else np.ascontiguousarray(rows, bool).reshape(-1)
    if rows is not None and len(sel) != len(T):
        raise IndexError(f"rows has {len(sel)} values for {len(T)} temperatures")
    key = _bin_keys(T, float(bin_c), sel)        # the binned temperatures' bins, × 4
    if len(key) == 0:
        return {"t": np.zeros(0), "v": np.zeros((0, k)), "count": np.zeros(0),
                "mad": np.zeros((0, k)), "group": np.zeros(0, int)}
    if groups is not None:
        key += np.asarray(groups, np.int64)
    uk, inv, cnt = _unique_counts(key)
    del key
    axes_rows = V.T.flags.c_contiguous        # a (k, n) array seen as (n, k): read as it is
    X = V.T if axes_rows else np.ascontiguousarray(V)
    keep = cnt >= min_count
    nb = len(cnt)
    counts, kept = cnt.tolist(), np.flatnonzero(keep).tolist()   # (Python ints: the loops)
    med = np.empty((nb, k + 1))                # the values' medians, then the temperature's
    mads = np.full((nb, k), np.nan)
    # all k + 1 columns in one buffer (one partition per bin); long inputs one column at
    # a time (buffers of n, not (k + 1) × n: the same values)
    for j0, j1 in ([(0, k + 1)] if len(inv) <= ROW_BLOCK else [(j, j + 1) for j in range(k + 1)]):
        buf, start, nan = _bin_blocks(inv, cnt, X, axes_rows, T, j0, j1, sel)
        r = j1 - j0
        blocks = [(r * a, r * b, c // 2) for a, b, c in zip(start[:-1].tolist(),
                                                           start[1:].tolist(), counts)]
        for a, b, h in blocks:                 # numpy's partition: its vectorised select
            buf[a:b].reshape(r, -1).partition(h, axis=-1)
        med[:, j0:j1] = _block_medians(buf, start, r)
        med[:, j0:j1][nan] = np.nan
        if mad and j0 < k:                     # |v − bin median| (the partitioned rows)
            rv = min(j1, k) - j0
            _abs_deviations(buf, start, rv, np.ascontiguousarray(med[:, j0:j0 + rv]))
            for a, b, h in (blocks[i] for i in kept):
                buf[a:b].reshape(r, -1)[:rv].partition(h, axis=-1)
            mads[keep, j0:j0 + rv] = _block_medians(buf, start, rv)[keep]
        del buf
    return {"t": med[keep, k], "v": med[keep, :k], "count": cnt[keep].astype(float),
            "mad": 1.4826 * mads[keep], "group": (uk[keep] % 4).astype(int)}


def _bin_weights(count: np.ndarray, mad: np.ndarray) -> np.ndarray:
    """Equal weight per bin, reduced only for bins whose median is noisier than typical."""
    se2 = (1.2533 * mad) ** 2 / count[:, None]          # variance of a median
    ref = np.median(se2, axis=0, keepdims=True)
    return 1.0 / (1.0 + se2 / (4.0 * ref + 1e-300))


# ----------------------------------------------------------------------------- WLS
# The small Huber fits (the three orders, the CV folds, the lag candidates, the two
# hysteresis branches) in compiled code: each problem's design scaled to |x| <= 1, a
# Householder QR per axis and Huber pass, the residual median, the covariance from the
# QR of the final weights.  The same method as numpy's/LAPACK's batched QR before, in a
# different floating-point order (the coefficients agree to rounding, ~1e-14 relative:
# docs/performance.md, "Sixth session: gyro fit").
@jit
def _qr_solve(A, z, p, col_norm):
    """Least squares A[:, :p] c ≈ z by Householder reflections, A and z overwritten (R in
    A's upper triangle); returns (c (p,), False when a diagonal of R is at most
    1e-12 × the largest column norm ``col_norm``: rank-deficient)."""
    n = A.shape[0]
    c = np.zeros(p)
    for q in range(p):
        s = 0.0
        for i in range(q, n):
            s += A[i, q] * A[i, q]
        nrm = np.sqrt(s)
        if not nrm > 1e-12 * col_norm:
            return c, False
        alpha = -nrm if A[q, q] >= 0 else nrm
        v0 = A[q, q] - alpha
        den = -alpha * v0                       # vᵀv / 2 = nrm (nrm + |x0|) > 0
        for j in range(q + 1, p):
            d = v0 * A[q, j]
            for i in range(q + 1, n):
                d += A[i, q] * A[i, j]
            f = d / den
            A[q, j] -= f * v0
            for i in range(q + 1, n):
                A[i, j] -= f * A[i, q]
        d = v0 * z[q]
        for i in range(q + 1, n):
            d += A[i, q] * z[i]
        f = d / den
        z[q] -= f * v0
        for i in range(q + 1, n):
            z[i] -= f * A[i, q]
        A[q, q] = alpha
    for q in range(p - 1, -1, -1):
        s = z[q]
        for j in range(q + 1, p):
            s -= A[q, j] * c[j]
        c[q] = s / A[q, q]
    return c, True


@jit
def _huber_fits(D, Y, W, off, orders, iters, want_cov, huber):
    """Huber-reweighted weighted polynomial least squares of many small problems, every
    axis apart: problem b is rows off[b]:off[b + 1] of D (N,) (ΔT), Y, W (N, k), of order
    orders[b] with iters[b] Huber passes (the residual scale 1.4826 × the median absolute
    residual; weight 1 up to ``huber`` scales, then scale/|r|).

    Returns the coefficients (B, k, P) low order first (P = the largest order + 1, zero
    beyond a problem's order), and where want_cov[b] the covariance (B, k, P, P) and the
    residual variance (B, k) (Σ w r² / (n − p) with the last pass's weights), and per
    problem ``bad``: rank-deficient design or too few rows (solved elsewhere).  A
    residual that is not finite leaves that axis's numbers NaN."""
    B, k = len(off) - 1, Y.shape[1]
    P = 1
    for b in range(B):
        P = max(P, orders[b] + 1)
    C = np.zeros((B, k, P))
    COV = np.full((B, k, P, P), np.nan)
    S2 = np.full((B, k), np.nan)
    bad = np.zeros(B, np.bool_)
    for b in range(B):
        a0, n, p = off[b], off[b + 1] - off[b], orders[b] + 1
        if n < p:
            bad[b] = True
            continue
        sc = 0.0
        for i in range(n):
            sc = max(sc, np.abs(D[a0 + i]))
        sc = max(sc, 1e-300)
        pw = np.empty(p)                        # scale^q: the scaled coefficients' divisors
        pw[0] = 1.0
        for q in range(1, p):
            pw[q] = pw[q - 1] * sc
        X = np.empty((n, p))                    # the design in x = ΔT / scale
        for i in range(n):
            x = D[a0 + i] / sc
            X[i, 0] = 1.0
            for q in range(1, p):
                X[i, q] = X[i, q - 1] * x
        A = np.empty((n, p))
        z = np.empty(n)
        ar = np.empty(n)
        rw = np.empty(n)
        cn = np.empty(p)
        c = np.zeros(p)
        for j in range(k):
            rw[:] = 1.0
            finite = True
            for _ in range(iters[b]):
                for q in range(p):
                    cn[q] = 0.0
                for i in range(n):
                    s = np.sqrt(W[a0 + i, j] * rw[i])
                    for q in range(p):
                        A[i, q] = X[i, q] * s
                        cn[q] += A[i, q] * A[i, q]
                    z[i] = Y[a0 + i, j] * s
                cs, ok = _qr_solve(A, z, p, np.sqrt(cn.max()))
                if not ok:
                    bad[b] = True
                    break
                for q in range(p):
                    c[q] = cs[q] / pw[q]
                for i in range(n):              # residuals (Horner in ΔT)
                    d = D[a0 + i]
                    acc = 0.0
                    for q in range(p - 1, -1, -1):
                        acc = acc * d + c[q]
                    ar[i] = Y[a0 + i, j] - acc
                    if not np.isfinite(ar[i]):
                        finite = False
                if not finite:
                    break
                med = np.median(np.abs(ar))
                s = 1.4826 * med + 1e-300
                for i in range(n):
                    u = np.abs(ar[i]) / (huber * s)
                    rw[i] = 1.0 if u <= 1 else 1.0 / max(u, 1e-12)
            if bad[b]:
                break
            if not finite:
                C[b, j, :] = np.nan
                continue
            C[b, j, :p] = c
            if not want_cov[b]:
                continue
            s2 = 0.0                            # the covariance: R of the final weights
            for q in range(p):
                cn[q] = 0.0
            for i in range(n):
                ww = W[a0 + i, j] * rw[i]
                s2 += ww * ar[i] * ar[i]
                s = np.sqrt(ww)
                for q in range(p):
                    A[i, q] = X[i, q] * s
                    cn[q] += A[i, q] * A[i, q]
                z[i] = 0.0
            _, ok = _qr_solve(A, z, p, np.sqrt(cn.max()))
            if not ok:
                bad[b] = True
                break
            Ri = np.zeros((p, p))               # R⁻¹ (upper), then R⁻¹ R⁻ᵀ = (Xᵀ W X)⁻¹
            for q in range(p - 1, -1, -1):
                Ri[q, q] = 1.0 / A[q, q]
                for m in range(q + 1, p):
                    s = 0.0
                    for l in range(q + 1, m + 1):
                        s += A[q, l] * Ri[l, m]
                    Ri[q, m] = -s / A[q, q]
            S2[b, j] = s2 / max(1, n - p)
            for q in range(p):
                for m in range(p):
                    s = 0.0
                    for l in range(max(q, m), p):
                        s += Ri[q, l] * Ri[m, l]
                    COV[b, j, q, m] = S2[b, j] * s / (pw[q] * pw[m])
    return C, COV, S2, bad


def _design(dT: np.ndarray, order: int) -> np.ndarray:
    return np.vander(dT, order + 1, increasing=True)


def _wls_stack(D, Y, W, off, orders, iters, want_cov, huber: float = 2.5):
    """:func:`_huber_fits` of a stack of problems (arrays as it takes them); a problem it
    cannot solve (rank-deficient design) is solved by :func:`_wls_loop` (per-axis
    minimum-norm least squares).  Returns C (B, k, P), COV (B, k, P, P), S2 (B, k)."""
    D = np.ascontiguousarray(D, float)
    Y = np.ascontiguousarray(Y, float)
    W = np.ascontiguousarray(W, float)
    off = np.ascontiguousarray(off, np.int64)
    orders = np.ascontiguousarray(orders, np.int64)
    C, COV, S2, bad = _huber_fits(D, Y, W, off, orders, np.ascontiguousarray(iters, np.int64),
                                  np.ascontiguousarray(want_cov, np.bool_), float(huber))
    for i in np.flatnonzero(bad):
        a, b, o = off[i], off[i + 1], int(orders[i])
        c, cov, s2 = _wls_loop(_design(D[a:b], o), Y[a:b], W[a:b], o, huber, int(iters[i]))
        C[i] = 0.0
        C[i, :, :o + 1] = c
        COV[i] = np.nan
        COV[i, :, :o + 1, :o + 1] = cov
        S2[i] = s2
    return C, COV, S2


def _wls(dT, y, w, order, huber: float = 2.5, iters: int = 3, cov: bool = True):
    """Weighted LS per axis with Huber re-weighting. y, w (nb, k). Returns coeffs (k, p), cov
    (k, p, p) and the residual variances (k,) (None, None with ``cov=False``).

    Compiled (:func:`_huber_fits`); a rank-deficient design falls back to per-axis least
    squares (minimum-norm solution)."""
    dT = np.asarray(dT, float)
    C, COV, S2 = _wls_stack(dT, y, w, [0, len(dT)], [order], [iters], [cov], huber)
    return (C[0], COV[0], S2[0]) if cov else (C[0], None, None)


def _wls_many(problems, order, huber: float = 2.5, iters: int = 2):
    """The lag search's Huber fits (:func:`estimate_lag`): :func:`_wls` (``cov=False``) of
    many small problems at once: ``problems`` a list of (dT (n_i,), y (n_i, k), w (n_i, k));
    returns a list of coeffs (k, p).

    Kept in numpy, bit for bit as before the compiled fits: the lag's time constant is
    the vertex of a parabola through three of these fits' misfits and becomes every later
    fit's temperature (the effective temperature), and the accelerometer's robust fit
    turns a change of one unit in the 16th digit of the time constant into ~5e-9
    relative in its coefficients (docs/performance.md, "Sixth session: gyro fit").

    The problems are padded with zero-weight rows to one stack and each Huber pass
    solves the normal equations of all of them at once (the design scaled to
    |dT| <= 1, so they stay well conditioned: the coefficients agree with
    :func:`_wls`'s QR to rounding, ~1e-13 relative); the residual median of
    each problem is taken over its own rows.  A problem whose design is rank-deficient is solved by
    :func:`_wls` on its own (its least-squares fallback); when a residual is not finite,
    every problem is.
    """
    B = len(problems)
    if B == 0:
        return []
    k = problems[0][1].shape[1]
    n = np.array([len(d) for d, _, _ in problems])
    nmax = int(n.max())
    D = np.zeros((B, nmax))
    Y = np.zeros((B, k, nmax))
    W = np.zeros((B, k, nmax))
    for i, (d, y, w) in enumerate(problems):
        D[i, :n[i]] = d
        Y[i, :, :n[i]] = np.asarray(y, float).T
        W[i, :, :n[i]] = np.asarray(w, float).T
    return _wls_padded(D, Y, W, n, order, huber, iters)


def _padded(D, Y, W, off):
    """Stacked problems (rows off[i]:off[i + 1] of D (N,), Y, W (N, k)) as
    :func:`_wls_padded` takes them: (B, nmax), (B, k, nmax) zero-padded, and n (B,)."""
    n = np.diff(off)
    B, nmax, k = len(n), int(n.max()), Y.shape[1]
    rows = np.repeat(np.arange(B), n)
    cols = np.arange(len(D)) - np.repeat(off[:-1], n)
    Dp, Yp, Wp = np.zeros((B, nmax)), np.zeros((B, k, nmax)), np.zeros((B, k, nmax))
    Dp[rows, cols] = D
    Yp[rows, :, cols] = Y
    Wp[rows, :, cols] = W
    return Dp, Yp, Wp, n


def _wls_padded(D, Y, W, n, order, huber, iters):
    """:func:`_wls_many` of its padded stack: D (B, nmax), Y, W (B, k, nmax), problem i
    in the first n[i] columns (zeros after)."""
    B, p = len(n), order + 1
    nmax = D.shape[1]

    def problem(i):
        return D[i, :n[i]], Y[i, :, :n[i]].T, W[i, :, :n[i]].T
    X = np.empty((B, nmax, p))                      # :func:`_design` of every problem
    X[..., 0] = 1.0
    for j in range(1, p):
        np.multiply(X[..., j - 1], D, out=X[..., j])
    valid = np.arange(nmax)[None, None, :] < n[:, None, None]           # (B, 1, nmax)
    # normal equations of the design scaled to |dT| <= 1 (condition number squared stays
    # small: the coefficients agree with the QR solution to rounding)
    scale = np.maximum(np.abs(X[:, :, 1]).max(axis=1), 1e-300)           # (B,)
    pw = scale[:, None] ** np.arange(p)[None, :]                        # (B, p)
    Xs = X / pw[:, None, :]
    XsT = Xs.transpose(0, 2, 1)                                        # (B, p, nmax)
    XT = X.transpose(0, 2, 1)
    lo, hi = (n - 1) // 2, n // 2                                       # median positions
    rw = np.ones_like(W)
    bad = np.zeros(B, bool)
    eye = np.eye(p)
    for _ in range(iters):
        ww = W * rw
        G = XsT[:, None] @ (Xs[:, None] * ww[..., None])                # (B, k, p, p)
        d = np.sqrt(np.abs(np.diagonal(G, axis1=2, axis2=3)))
        try:
            L = np.linalg.cholesky(G + (bad[:, None, None, None] * eye))
            ld = np.abs(np.diagonal(L, axis1=2, axis2=3))
            bad |= np.any(ld <= 1e-12 * d.max(axis=2, keepdims=True), axis=(1, 2))
        except np.linalg.LinAlgError:
            ev = np.linalg.eigvalsh(G)
            bad |= np.any(ev[..., 0] <= 1e-24 * ev[..., -1], axis=1)
        G[bad] = eye                                                    # solved separately below
        rhs = (ww * Y) @ Xs                                             # (B, k, p)
        c = np.linalg.solve(G, rhs[..., None])[..., 0] / pw[:, None, :]   # (B, k, p)
        r = Y - c @ XT                                                  # (B, k, nmax)
        ar = np.where(valid, np.abs(r), np.inf)
        srt = np.sort(ar, axis=2)
        med = (np.take_along_axis(srt, lo[:, None, None], 2) +
               np.take_along_axis(srt, hi[:, None, None], 2)) / 2.0     # (B, k, 1)
        if not np.all(np.isfinite(med)):      # non-finite residuals: one fit at a time
            return [_wls(*problem(i), order, huber=huber, iters=iters, cov=False)[0]
                    for i in range(B)]
        s = 1.4826 * med + 1e-300
        u = np.where(valid, np.abs(r), 0.0) / (huber * s)
        rw = np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-12))
    out = list(c)
    for i in np.flatnonzero(bad):
        out[i] = _wls(*problem(i), order, huber=huber, iters=iters, cov=False)[0]
    return out


def _wls_loop(X, y, w, order, huber, iters):
    k = y.shape[1]
    coeffs = np.zeros((k, order + 1))
    covs = np.zeros((k, order + 1, order + 1))
    s2s = np.zeros(k)
    for j in range(k):
        wj = w[:, j].copy()
        rw = np.ones_like(wj)
        for _ in range(iters):
            ww = wj * rw
            sw = np.sqrt(ww)
            c, *_ = np.linalg.lstsq(X * sw[:, None], y[:, j] * sw, rcond=None)
            r = y[:, j] - X @ c
            s = 1.4826 * np.median(np.abs(r)) + 1e-300
            u = np.abs(r) / (huber * s)
            rw = np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-12))
        ww = wj * rw
        dof = max(1, len(y) - (order + 1))
        s2 = float(np.sum(ww * r ** 2) / dof)
        try:
            cov = s2 * np.linalg.inv((X * ww[:, None]).T @ X)
        except np.linalg.LinAlgError:
            cov = np.full((order + 1, order + 1), np.nan)
        coeffs[j], covs[j], s2s[j] = c, cov, s2
    return coeffs, covs, s2s


def _cv_blocks(t: np.ndarray, n_blocks: int) -> np.ndarray:
    """Block label per bin: contiguous temperature blocks of equal bin count."""
    order = np.argsort(t)
    lab = np.empty(len(t), int)
    lab[order] = np.minimum(np.arange(len(t)) * n_blocks // len(t), n_blocks - 1)
    return lab


def _order_fits(dT, y, w, orders):
    """Each order's Huber fit over all bins (3 passes, with covariance), all orders in one
    compiled call (:func:`_wls_stack`): {order: (coeffs (k, p), cov (k, p, p))}."""
    n, B = len(dT), len(orders)
    C, COV, _ = _wls_stack(np.tile(dT, B), np.tile(y, (B, 1)), np.tile(w, (B, 1)),
                           n * np.arange(B + 1), orders, [3] * B, [True] * B)
    return {o: (C[i, :, :o + 1], COV[i, :, :o + 1, :o + 1]) for i, o in enumerate(orders)}


def _cv_folds(blocks):
    """The leave-one-block-out folds of the block labels: (the training rows of every
    fold in turn, their offsets, the held-out rows of every fold in turn, their offsets),
    rows in order, folds in label order."""
    labels = np.unique(blocks)
    train = [np.flatnonzero(blocks != lab) for lab in labels]
    held = [np.flatnonzero(blocks == lab) for lab in labels]
    toff, hoff = (np.zeros(len(labels) + 1, np.int64) for _ in range(2))
    np.cumsum([len(x) for x in train], out=toff[1:])
    np.cumsum([len(x) for x in held], out=hoff[1:])
    return np.concatenate(train), toff, np.concatenate(held), hoff


def _cv_score(dT, y, w, order, folds):
    """Leave-one-block-out prediction error: per-axis weighted RMS, per-block MSE (axes mean).
    ``folds``: :func:`_cv_folds`.  The folds' fits are solved together (:func:`_wls_padded`,
    numpy's normal equations: these scores choose the order, and they stay bit for bit
    what they were — a cubic's folds on a narrow sweep far from t_ref are ill-conditioned
    enough that another solver moves them by up to ~2e-7 relative); the held-out errors
    in one compiled pass (:func:`_held_out_errors`)."""
    train, toff, held, hoff = folds
    if np.diff(toff).min() < order + 2:
        return np.full(y.shape[1], np.inf), np.full(len(toff) - 1, np.inf)
    cs = _wls_padded(*_padded(dT[train], y[train], w[train], toff), order, 2.5, 2)
    return _held_out_errors(dT, np.ascontiguousarray(y, float), np.ascontiguousarray(w, float),
                            held, hoff, np.ascontiguousarray(cs, float))


# ----------------------------------------------------------------------------- main fit
def _check_inputs(temp_c, values, mask, what: str):
    """(T, V (n, k) C-ordered, mask of the rows with a finite temperature and finite values
    where ``mask``, (the number of those rows, the first of them, per column whether it
    is constant on them)); one compiled pass (:func:`_usable_rows`)."""
    if temp_c is None:
        raise FitError(f"{what}: temperature missing; the samples need a temp_c column (°C)")
    T = np.ascontiguousarray(temp_c, float).reshape(-1)
    V = np.asarray(values, float)
    if V.ndim == 1:
        V = V[:, None]
    if len(T) != len(V):
        raise FitError(f"{what}: temp_c has {len(T)} samples but values have {len(V)}")
    m = np.ones(len(T), bool) if mask is None else np.array(mask, bool, order="C")
    if m.shape != T.shape:
        raise FitError(f"{what}: mask has {m.size} samples, expected {T.size}")
    V = np.ascontiguousarray(V)
    n_finite_t, n_used, first, stuck = _usable_rows(T, V, m)
    if n_finite_t == 0:
        raise FitError(f"{what}: temperature missing (temp_c is all NaN); record the unit's "
                       "temperature sensor")
    return T, V, m, (n_used, first, stuck)


def required_span_c(order: int, span_per_order_c: float = 5.0) -> float:
    """Temperature span (°C) needed to fit a polynomial of ``order``."""
    return span_per_order_c * max(order, 1)


def fit_bias_vs_temperature(temp_c, values, mask=None, *, t_ref_c: float = 25.0,
                            unit: str = "rad/s", orders: Sequence[int] = (1, 2, 3),
                            time_s=None, bin_c: float | None = None,
                            selection: str = "cv", n_blocks: int = 5,
                            min_samples: int = 200, span_per_order_c: float = 5.0,
                            lag: str | float | None = "auto",
                            lag_grid_s: Sequence[float] | None = None,
                            quantum_c: float | None = None,
                            limits: dict | None = None,
                            axes: Sequence[str] | None = None) -> ThermalFit:
    """Fit per-axis error(T) polynomials to (static) samples.

    temp_c (n,) °C readings; values (n, k) in ``unit``; mask (n,) bool (static);
    time_s (n,) s enables de-quantisation and lag estimation (``lag="auto"``,
    a number = fixed tau_s, None/0 = off); bin_c: bin width °C (default span/60
    clipped to [0.25, 2]); selection "cv" (blocked cross-validation) or "bic";
    limits: see :func:`check_limits` (in ``unit``).
    """
    with time_memo():             # the time series' median step and pieces: found once
        return _fit_bias(temp_c, values, mask, t_ref_c=t_ref_c, unit=unit, orders=orders,
                         time_s=time_s, bin_c=bin_c, selection=selection, n_blocks=n_blocks,
                         min_samples=min_samples, span_per_order_c=span_per_order_c,
                         lag=lag, lag_grid_s=lag_grid_s, quantum_c=quantum_c, limits=limits,
                         axes=axes)


def _fit_bias(temp_c, values, mask, *, t_ref_c, unit, orders, time_s, bin_c, selection,
              n_blocks, min_samples, span_per_order_c, lag, lag_grid_s, quantum_c, limits,
              axes) -> ThermalFit:
    what = "thermal fit"
    T, V, m, axes = _checked_samples(temp_c, values, mask, axes, unit, min_samples, what)
    t = None if time_s is None else np.asarray(time_s, float)
    Tm, temperature = _dequantised(t, T, quantum_c)
    lo, hi, _ = _masked_range(Tm, m)                 # of the static temperatures
    span = float(hi - lo)
    orders, skipped = _usable_orders(span, orders, span_per_order_c, Tm, m, what)
    if bin_c is None:
        bin_c = _default_bin_width(span, T, m, temperature["quantum_c"])
    chunks = _static_chunks(t, m, V) if t is not None else None     # shared by lag and hysteresis
    Tl, lag_info = _lag_compensated(t, Tm, V, m, lag, temperature, t_ref_c=t_ref_c,
                                    bin_c=bin_c, order=max(orders), grid_s=lag_grid_s,
                                    chunks=chunks)
    if Tl is not Tm:
        Tm = Tl
        lo, hi, _ = _masked_range(Tm, m)
    b, w = _temperature_bins(Tm, V, m, bin_c, max(orders), what)
    fits, scores, nbk = _fit_orders(b, w, orders, t_ref_c, unit, axes, n_blocks,
                                    t_min=float(lo), t_max=float(hi))
    chosen, sel = _select_order(scores, orders, selection, nbk, skipped, what)
    hyst = branch_difference(t, Tm, V, m, t_ref_c=t_ref_c, bin_c=bin_c, order=min(2, chosen),
                             chunks=chunks) if t is not None else {}
    hyst["lag"] = lag_info
    bins = {"bin_c": bin_c, "t": b["t"].tolist(), "v": b["v"].tolist(),
            "count": b["count"].astype(int).tolist(), "weight": w.tolist()}
    fit = ThermalFit(model=fits[chosen], fits=fits, selection=sel, temperature=temperature,
                     hysteresis=hyst, bins=bins)
    fit.qc = check_limits(fit, limits or {})
    return _jsonable_fit(fit)


def _checked_samples(temp_c, values, mask, axes, unit, min_samples, what):
    """Step 1: finite inputs, enough static samples, no stuck axis → (T, V, mask, axes)."""
    T, V, m, (n_used, first, stuck) = _check_inputs(temp_c, values, mask, what)
    k = V.shape[1]
    axes = list(axes) if axes is not None else (list(AXES[:k]) if k <= 3 else
                                                [str(i) for i in range(k)])
    if n_used < min_samples:
        raise FitError(f"{what}: only {n_used} static samples with finite values; need at "
                       f"least {min_samples} (record longer static holds)")
    if stuck.any():
        j = int(np.flatnonzero(stuck)[0])
        raise FitError(f"{what}: axis {axes[j]} is stuck at {V[first, j]:.6g} {unit} (constant "
                       "output); check the sensor or its wiring")
    return T, V, m, axes


def _dequantised(t, T, quantum_c):
    """Step 2: temperature readings on a coarse grid → a smooth temperature (and the
    preparation record ``{"quantum_c", "lag_tau_s"}``)."""
    temperature = {"quantum_c": 0.0, "lag_tau_s": 0.0}
    q = 0.0
    if t is not None:
        q = detect_quantum(T) if quantum_c is None else float(quantum_c)   # (finite ones)
    if not q:
        return T.copy(), temperature
    finite = np.isfinite(T)
    temperature["quantum_c"] = q
    return dequantise(t, T if finite.all() else np.where(finite, T, np.nanmedian(T)), q), \
        temperature


def _usable_orders(span, orders, span_per_order_c, Tm, m, what):
    """Step 3: the orders the temperature span (of the static temperatures ``Tm[m]``)
    supports (1 and 2 required) and the skipped."""
    if span < 1e-6:
        raise FitError(f"{what}: temperature is constant ({np.median(Tm[m]):.2f} °C); sweep the "
                       "temperature (at least "
                       f"{required_span_c(2, span_per_order_c):.0f} °C for a parabolic fit)")
    for o in (1, 2):
        need = required_span_c(o, span_per_order_c)
        if span < need:
            raise FitError(f"{what}: temperature span {span:.1f} °C is too small for order {o}; "
                           f"need at least {need:.0f} °C (sweep wider)")
    orders = sorted(set(int(o) for o in orders) | {1, 2})
    skipped = {}
    for o in list(orders):
        if span < required_span_c(o, span_per_order_c):
            skipped[str(o)] = (f"span {span:.1f} °C < {required_span_c(o, span_per_order_c):.0f}"
                               " °C needed")
            orders.remove(o)
    return orders, skipped


def _default_bin_width(span, T, m, quantum_c) -> float:
    """Step 4: bin width span/60 clipped to [0.25, 2] °C, at least the reading resolution."""
    bin_c = float(np.clip(span / 60.0, 0.25, 2.0))
    if quantum_c == 0.0:
        bin_c = max(bin_c, detect_quantum(T, mask=m))
    return bin_c


def _lag_compensated(t, Tm, V, m, lag, temperature, *, t_ref_c, bin_c, order, grid_s,
                     chunks):
    """Step 5: the time constant that makes heating and cooling coincide, applied
    (``Tm`` itself when none is)."""
    lag_info: dict[str, Any] = {"method": "off"}
    if t is not None and lag not in (None, 0, 0.0, "off"):
        if isinstance(lag, str):
            tau, lag_info = estimate_lag(t, Tm, V, m, t_ref_c=t_ref_c, bin_c=bin_c,
                                         order=order, grid_s=grid_s, chunks=chunks)
        else:
            tau = float(lag)
            lag_info = {"method": "fixed", "tau_s": tau}
        if tau:
            Tm = lag_filter(t, Tm, tau)
            temperature["lag_tau_s"] = float(tau)
    return Tm, lag_info


def _temperature_bins(T, V, m, bin_c, max_order, what):
    """Step 6: robust temperature bins of the static samples (``m``) and their weights."""
    b = bin_by_temperature(T, V, bin_c, rows=m)
    nb = len(b["t"])
    if nb < max_order + 3:
        raise FitError(f"{what}: only {nb} populated {bin_c:.2f} °C temperature bins; need at least "
                       f"{max_order + 3} (record more static samples across the range)")
    return b, _bin_weights(b["count"], b["mad"])


def _fit_orders(b, w, orders, t_ref_c, unit, axes, n_blocks, *, t_min, t_max):
    """Step 7: each order fitted (Huber WLS over bins) with its blocked-CV and BIC scores."""
    nb = len(b["t"])
    dT = b["t"] - t_ref_c
    nbk = int(max(3, min(n_blocks, nb // (max(orders) + 2))))
    folds = _cv_folds(_cv_blocks(b["t"], nbk))
    fits: dict[int, PolyModel] = {}
    scores = {}
    fitted = _order_fits(dT, b["v"], w, orders)
    wn = w / w.sum(axis=0, keepdims=True)               # the same for every order
    grid = np.linspace(t_min, t_max, 101)               # the models' statistics' grid:
    g_val = np.clip(grid, t_min, t_max) - float(t_ref_c)    # PolyModel.evaluate's ΔT
    g_der = grid - float(t_ref_c)                           # PolyModel.derivative's
    for o in orders:
        c, cov = fitted[o]
        r = b["v"] - polyval(c, dT)
        cv, cv_blocks = _cv_score(dT, b["v"], w, o, folds)
        wr2 = np.sum(wn * r ** 2, axis=0)
        rss = wr2 * nb
        bic = nb * np.log(rss / nb + 1e-300) + (o + 1) * np.log(nb)
        pm = PolyModel(t_ref_c=float(t_ref_c), order=o, coeffs=c.tolist(), unit=unit,
                       t_min_c=t_min, t_max_c=t_max, axes=axes)
        deriv = polyval(c[:, 1:] * np.arange(1, o + 1)[None, :], g_der)
        pm.stats = _model_stats(pm, b, r, cov, unit, wr2, polyval(c, g_val), deriv)
        fits[o] = pm
        scores[o] = {"cv_rms": cv.tolist(), "cv_total": float(np.sqrt(np.mean(cv ** 2))),
                     "cv_block_mse": cv_blocks.tolist(),
                     "bic": bic.tolist(), "bic_total": float(np.sum(bic))}
    return fits, scores, nbk


def _select_order(scores, orders, selection, nbk, skipped, what):
    """Step 8: the order chosen (CV one-standard-error rule, or least BIC) and the record."""
    if selection == "bic":
        chosen = min(orders, key=lambda o: scores[o]["bic_total"])
    elif selection == "cv":
        best_o = min(orders, key=lambda o: scores[o]["cv_total"])
        best = scores[best_o]["cv_total"]
        # lowest order not worse than the best: within 2 %, or its paired per-block
        # excess error not above one standard error (one-standard-error rule)
        bb = np.asarray(scores[best_o]["cv_block_mse"])

        def not_worse(o):
            d = np.asarray(scores[o]["cv_block_mse"]) - bb
            se = np.std(d, ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0
            scores[o]["cv_excess_mean"], scores[o]["cv_excess_se"] = float(d.mean()), float(se)
            return scores[o]["cv_total"] <= 1.02 * best or (np.all(np.isfinite(d)) and
                                                            d.mean() <= se)
        chosen = min(o for o in orders if o == best_o or not_worse(o))
    else:
        raise FitError(f"{what}: selection '{selection}' unknown; use "
                       f"{' or '.join(SELECTIONS)}")
    sel = {"method": selection, "chosen_order": chosen, "n_blocks": nbk,
           "scores": {str(o): s for o, s in scores.items()}, "skipped": skipped,
           "rule": "lowest order whose blocked-CV error is within 2 % of the least, or whose "
                   "paired per-block excess is within one standard error" if selection == "cv"
           else "least BIC over bins"}
    return chosen, sel


def _jsonable_fit(fit: ThermalFit) -> ThermalFit:
    fit.selection = _jsonable(fit.selection)
    fit.hysteresis = _jsonable(fit.hysteresis)
    fit.qc = _jsonable(fit.qc)
    for m in fit.fits.values():
        m.stats = _jsonable(m.stats)
    return fit


def _model_stats(pm: PolyModel, b, r, cov, unit, wr2, vals, deriv) -> dict:
    """Per-axis residual RMS/max (over bins), tempco and coefficient standard errors.
    ``wr2``: Σ of the normalised weights × r² per axis; ``vals``, ``deriv``: the model
    and its derivative on 101 temperatures over [t_min_c, t_max_c] (``pm.evaluate``,
    ``pm.derivative`` of ``np.linspace``)."""
    fac, lab = DISPLAY.get(unit, (1.0, unit))
    rms = np.sqrt(wr2)
    span = max(pm.t_max_c - pm.t_min_c, 1e-9)
    out = {"residual_rms": rms.tolist(),
           "residual_max": np.max(np.abs(r), axis=0).tolist(),
           "tempco_mean": ((vals[-1] - vals[0]) / span).tolist(),
           "tempco_max": np.max(np.abs(deriv), axis=0).tolist(),
           "swing": np.ptp(vals, axis=0).tolist(),
           "coeff_se": np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None)).tolist(),
           "unit": unit, "tempco_unit": f"{unit}/degC",
           "display": {"unit": lab, "factor": fac,
                       "tempco_mean": (fac * (vals[-1] - vals[0]) / span).tolist(),
                       "residual_rms": (fac * rms).tolist()},
           "n_bins": int(len(b["t"]))}
    return out


# ----------------------------------------------------------------------------- hysteresis / lag
def _branches(t, T, smooth_s: float = 30.0) -> np.ndarray:
    """0 = steady, 1 = heating, 2 = cooling (sign of the smoothed dT/dt); inside
    ``models.time_memo`` found once per (time, temperature) pair of arrays and
    ``smooth_s`` (the lag search and the hysteresis of the same temperature share them:
    read only)."""
    return memoised(("branches", float(smooth_s)), (t, T),
                    lambda tT: _branch_codes(*tT, smooth_s).astype(np.int64, copy=False))


@_piecewise
def _branch_codes(t, T, smooth_s: float = 30.0) -> np.ndarray:
    """The codes of one recording (int64; several recordings: :func:`_piecewise`'s float
    array of them)."""
    if len(T) < 2:
        return np.zeros(len(T), np.int64)
    d = temperature_rate(t, T, smooth_s)
    thr = max(1e-4, 0.05 * _quantile(np.abs(d), 0.9, overwrite=True))
    return _sign_codes(d, thr)


def temperature_rate(time_s, temp_c, smooth_s: float = 30.0) -> np.ndarray:
    """dT/dt (°C/s) of one recording (≥ 2 samples): the temperature smoothed by a centred
    moving mean over ``smooth_s`` (an odd number of samples, at least 3; scipy's
    uniform_filter1d, mode "nearest"), differentiated by np.gradient's formulas: the
    same values, in two compiled passes (:func:`_running_mean`, :func:`_slope`)."""
    t = np.ascontiguousarray(time_s, float)
    w = max(3, int(round(smooth_s / median_dt(t))) | 1)
    return _slope(t, _running_mean(np.ascontiguousarray(temp_c, float), w))


def _static_chunks(t, m, V, chunk_s: float = 2.0):
    """Equal-length chunks of static runs: (start indices, length, per-chunk median values)."""
    from .segmentation import run_edges
    dt = median_dt(t)
    L = max(5, int(round(chunk_s / dt)))
    a, b = run_edges(m)
    k = (b - a) // L                           # whole chunks per run: arange(a, b - L + 1, L)
    first = np.repeat(np.cumsum(k) - k, k)
    starts = (np.repeat(a, k) + L * (np.arange(int(k.sum())) - first)).astype(np.int64)
    if len(starts) == 0:
        return starts, L, np.zeros((0, V.shape[1]))
    blocks = _chunk_blocks(np.ascontiguousarray(V, float), starts, L)       # (k, m, L)
    return starts, L, row_medians(blocks, overwrite=True).T.copy()


def _chunk_temperatures(t, T, starts, L) -> "_ChunkTemperature":
    """:class:`_ChunkTemperature` of these chunks of ``T``, inside ``models.time_memo``
    made once (the lag search and the hysteresis of the same temperature share it)."""
    return memoised(("chunk temperature", L), (t, T, starts),
                    lambda a: _ChunkTemperature(t, T, starts, L))


class _ChunkTemperature:
    """Mean (lag-filtered) temperature of each chunk, for any tau (``self(tau)``; several
    at once: ``self.many(taus)``, in compiled passes: :func:`_chunk_temps`): the filter
    runs on a ~1 Hz series, each contiguous recording separately, made once."""

    def __init__(self, t, T, starts, L, decimate_s: float = 1.0):
        t, T = np.ascontiguousarray(t, float), np.ascontiguousarray(T, float)
        dt = median_dt(t)
        D = max(1, int(round(decimate_s / dt)))
        centre = starts + 0.5 * (L - 1)
        self.base = np.zeros(len(starts))    # chunks of recordings too short to decimate
        tds, Tds, pos, idx = [], [], [], []
        pc, part_pc, qoff = [0], [0], [0]     # :func:`_chunk_temps`'s bounds
        self.dts = []          # lag_filter's median step per piece (None: under 3 samples)
        for a, b in _pieces(t):
            sel = (centre >= a) & (centre < b)
            if not sel.any():
                continue
            n = (b - a) // D * D
            if n < 2 * D:
                self.base[sel] = np.interp(centre[sel], np.arange(a, b), T[a:b])
                continue
            Td = _block_means(T, a, n, D)     # T[a:a + n].reshape(-1, D).mean(axis=1)
            td = _block_means(t, a, n, D)
            pieces = _pieces(td)              # lag_filter's own split (one, as a rule)
            p0 = pc[-1]
            for pa, pb in pieces:
                pc.append(p0 + pb)
                self.dts.append(None if pb - pa < 3 else
                                median_dt(td if len(pieces) == 1 else td[pa:pb]))
            part_pc.append(len(pc) - 1)
            tds.append(td)
            Tds.append(Td)
            pos.append((centre[sel] - a - 0.5 * (D - 1)) / D)
            idx.append(np.flatnonzero(sel))
            qoff.append(qoff[-1] + len(idx[-1]))
        cat = (lambda xs, dtype: np.ascontiguousarray(np.concatenate(xs), dtype) if xs
               else np.zeros(0, dtype))
        self.td, self.Td, self.pos = cat(tds, float), cat(Tds, float), cat(pos, float)
        self.idx = cat(idx, np.int64)
        self.pc, self.part_pc, self.qoff = (np.array(x, np.int64) for x in (pc, part_pc, qoff))

    def __call__(self, tau: float = 0.0) -> np.ndarray:
        return self.many([tau])[0]

    def many(self, taus) -> np.ndarray:
        """(len(taus), chunks): :func:`lag_filter`'s settings of each tau per piece (a =
        exp(−dt/tau) when lagging; when leading |tau| and the window), then one pass."""
        m, npc = len(taus), len(self.dts)
        kind = np.zeros(m, np.int64)
        par = np.zeros((m, npc))
        win = np.zeros((m, npc), np.int64)
        for i, tau in enumerate(taus):
            if not tau:
                continue
            kind[i] = 1 if tau > 0 else 2
            for q, dt in enumerate(self.dts):
                if dt is None:
                    continue
                if tau > 0:
                    par[i, q] = float(np.exp(-dt / tau))
                else:
                    par[i, q] = -float(tau)
                    win[i, q] = max(3, int(round(max(-float(tau), 5.0) / dt)) | 1)
        return _chunk_temps(kind, par, win, self.base, self.td, self.Td, self.pc,
                            self.part_pc, self.qoff, self.pos, self.idx)


def _bin_means(Tc, Vc, bin_c, groups):
    """Mean chunk temperature and values per (temperature bin, branch): (t, v, count,
    branch) in the order of the bin keys (one compiled pass, :func:`_bin_means_kernel`)."""
    tb, vb, cnt, uk = _bin_means_kernel(np.ascontiguousarray(Tc, float),
                                        np.ascontiguousarray(Vc, float), float(bin_c),
                                        np.ascontiguousarray(groups, np.int64))
    return tb, vb, cnt, (uk % 4).astype(int)


def branch_difference(t, T, V, m, *, t_ref_c=25.0, bin_c=1.0, order=2, chunk_s=2.0,
                      chunks=None, branches=None) -> dict:
    """Heating and cooling branches fitted separately; their difference over the overlap.

    Uses chunk medians of the static samples (spike-robust) averaged per
    temperature bin and branch (equal weight per bin).  Values in V's unit.
    ``chunks``: :func:`_static_chunks` of (t, m, V), ``branches``: the heating/cooling codes
    of T (:func:`_branches`), when the caller has them.
    """
    if t is None:
        return {}
    t = np.asarray(t, float)
    starts, L, Vc = _static_chunks(t, m, V, chunk_s) if chunks is None else chunks
    if len(starts) < 2 * (order + 3):
        return {"available": False, "reason": "too few static chunks"}
    br = (_branches(t, T) if branches is None else branches)[starts + L // 2]
    Tc = _chunk_temperatures(t, T, starts, L)(0.0)
    tb, vb, cnt, gb = _bin_means(Tc, Vc, bin_c, br)
    sel = [(gb == g) & (cnt >= 2) for g in (1, 2)]          # heating, cooling
    if min(s.sum() for s in sel) < order + 3:
        return {"available": False, "reason": "needs both heating and cooling samples"}
    rows = np.concatenate([np.flatnonzero(s) for s in sel])
    C, _, _ = _wls_stack(tb[rows] - t_ref_c, vb[rows], np.ones((len(rows), vb.shape[1])),
                         [0, sel[0].sum(), len(rows)], [order] * 2, [3] * 2, [False] * 2)
    (ch, lh, hh), (cc, lc, hc) = [(c, float(tb[s].min()), float(tb[s].max()))
                                  for c, s in zip(C, sel)]
    lo, hi = max(lh, lc), min(hh, hc)
    if hi - lo < 2 * bin_c:
        return {"available": False, "reason": "heating and cooling ranges do not overlap"}
    grid = np.linspace(lo, hi, 50) - t_ref_c
    d = polyval(ch, grid) - polyval(cc, grid)
    return {"available": True, "overlap_c": [lo, hi], "order": order,
            "heating_coeffs": ch.tolist(), "cooling_coeffs": cc.tolist(),
            "diff_rms": np.sqrt(np.mean(d ** 2, axis=0)).tolist(),
            "diff_max": np.max(np.abs(d), axis=0).tolist()}


DEFAULT_LAG_GRID = (-240, -180, -120, -90, -60, -45, -30, -20, -10, -5, 0,
                    5, 10, 20, 30, 45, 60, 90, 120, 180, 240)


def estimate_lag(t, T, V, m, *, t_ref_c=25.0, bin_c=1.0, order=3, grid_s=None,
                 min_gain: float = 0.1, chunk_s: float = 2.0,
                 chunks=None) -> tuple[float, dict]:
    """Lag time constant (s) that makes heating and cooling branches coincide.

    For each candidate tau the temperature is lag-filtered and the samples are
    binned per branch (heating / cooling / steady); the score is the weighted
    RMS misfit of one polynomial through all branch bins.  tau is refined by
    a parabola through the best three; it is used only when it lowers the
    score by more than ``min_gain`` (relative) against tau = 0.  ``chunks``:
    :func:`_static_chunks` of (t, m, V), when the caller has them.
    """
    t = np.asarray(t, float)
    grid = np.array(DEFAULT_LAG_GRID if grid_s is None else grid_s, float)
    br = _branches(t, T)
    if not _heats_and_cools(br, np.ascontiguousarray(m, bool)):
        return 0.0, {"method": "auto", "tau_s": 0.0,
                     "reason": "needs both heating and cooling to estimate the lag"}
    # equal-length chunks of static runs: median value per chunk (spike-robust), once
    starts, L, Vc = _static_chunks(t, m, V, chunk_s) if chunks is None else chunks
    if len(starts) < 4 * (order + 3):
        return 0.0, {"method": "auto", "tau_s": 0.0, "reason": "too few static chunks"}
    bc = br[starts + L // 2]
    chunk_temp = _chunk_temperatures(t, T, starts, L)
    Vc, bc = np.ascontiguousarray(Vc, float), np.ascontiguousarray(bc, np.int64)

    def scores(taus):
        """The branch misfit of each tau: the candidates' branch bins in compiled passes
        (:func:`_lag_bins`), their fits solved together (:func:`_wls_padded`)."""
        out = np.full(len(taus), np.inf)
        D, Y, off, which = _lag_bins(chunk_temp.many(taus), Vc, bc, float(bin_c),
                                     float(t_ref_c), order + 3)
        if len(which):
            cs = _wls_padded(*_padded(D, Y, 1.0, off), order, 2.5, 2)
            out[which] = _rms_misfits(D, Y, off, np.ascontiguousarray(cs, float))
        return out

    def score(tau):
        return float(scores([tau])[0])

    sc = scores(grid)
    i = int(np.argmin(sc))
    tau, s_best = float(grid[i]), float(sc[i])
    if 0 < i < len(grid) - 1 and np.all(np.isfinite(sc[i - 1:i + 2])):
        x0, x1, x2 = grid[i - 1:i + 2]
        y0, y1, y2 = sc[i - 1:i + 2]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        A = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        B = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2)) / den
        if A > 0:
            cand = float(np.clip(-B / (2 * A), x0, x2))
            s_c = score(cand)
            if s_c < s_best:
                tau, s_best = cand, s_c
    s0 = float(sc[grid == 0][0]) if (grid == 0).any() else score(0.0)
    use = bool(s_best < (1 - min_gain) * s0)
    info = {"method": "auto", "grid_s": grid.tolist(), "scores": sc.tolist(),
            "tau_best_s": tau, "score_at_0": s0, "score_best": s_best, "used": use,
            "tau_s": tau if use else 0.0,
            "rule": f"compensate when the branch misfit drops by more than {min_gain:.0%}"}
    return (tau if use else 0.0), info


# ----------------------------------------------------------------------------- limits
def check_limits(fit: ThermalFit, limits: dict) -> dict:
    """Pass/fail per axis against limits (in the fit's unit) with written reasons.

    Keys (all optional): residual_rms, residual_max (unit), tempco (unit/°C,
    against tempco_max), hysteresis (unit, against the branch diff_max),
    min_span_c (°C).
    """
    st = fit.model.stats
    reasons = []
    axes = fit.model.axes
    unit = fit.model.unit
    checks = [("residual_rms", "residual RMS", st.get("residual_rms"), unit),
              ("residual_max", "residual max", st.get("residual_max"), unit),
              ("tempco", "tempco", st.get("tempco_max"), f"{unit}/°C")]
    if fit.hysteresis.get("available"):
        checks.append(("hysteresis", "heating/cooling difference",
                       fit.hysteresis.get("diff_max"), unit))
    per_axis = {a: True for a in axes}
    for key, label, vals, u in checks:
        lim = limits.get(key)
        if lim is None or vals is None:
            continue
        for a, v in zip(axes, vals):
            if v is not None and abs(v) > float(lim):
                per_axis[a] = False
                reasons.append(f"axis {a}: {label} {abs(v):.3g} {u} exceeds limit {float(lim):.3g}")
    span_lim = limits.get("min_span_c")
    if span_lim is not None and fit.model.t_max_c - fit.model.t_min_c < float(span_lim):
        reasons.append(f"temperature span {fit.model.t_max_c - fit.model.t_min_c:.1f} °C below "
                       f"the required {float(span_lim):.1f} °C")
        per_axis = {a: False for a in axes}
    return qc_result(reasons, per_axis=per_axis, limits=dict(limits))


# ----------------------------------------------------------------------------- production
@dataclass
class FleetPrior:
    """Population of temperature coefficients from fully swept units.

    mean (n_axes, order): mean of c1..c_order per axis (slope, curvature, …) in
    unit/°C^j; cov (n_axes, order, order): their covariance; the offset c0 is
    never taken from the prior.  Polynomials in ΔT = T − t_ref_c.
    """
    t_ref_c: float
    order: int
    mean: list[list[float]]
    cov: list[list[list[float]]]
    n_units: int
    unit: str = "rad/s"
    axes: list[str] = field(default_factory=lambda: list(AXES))
    t_min_c: float = -np.inf
    t_max_c: float = np.inf

    @property
    def std(self) -> np.ndarray:
        """(n_axes, order) population spread of c1..c_order."""
        return np.sqrt(np.stack([np.diag(np.asarray(c)) for c in self.cov]))

    def to_dict(self) -> dict:
        return _jsonable({"t_ref_c": float(self.t_ref_c), "order": int(self.order),
                          "mean": self.mean, "cov": self.cov, "n_units": int(self.n_units),
                          "unit": self.unit, "axes": list(self.axes),
                          "std": self.std.tolist(),
                          "t_min_c": float(self.t_min_c), "t_max_c": float(self.t_max_c)})

    @classmethod
    def from_dict(cls, d: dict) -> "FleetPrior":
        return cls(t_ref_c=float(d["t_ref_c"]), order=int(d["order"]),
                   mean=[[float(v) for v in r] for r in d["mean"]],
                   cov=[[[float(v) for v in r] for r in c] for c in d["cov"]],
                   n_units=int(d["n_units"]), unit=str(d.get("unit", "rad/s")),
                   axes=list(d.get("axes", AXES)),
                   t_min_c=-np.inf if d.get("t_min_c") is None else float(d["t_min_c"]),
                   t_max_c=np.inf if d.get("t_max_c") is None else float(d["t_max_c"]))


def _coeffs_at(model: PolyModel, order: int, t_ref_c: float) -> np.ndarray:
    """A model's coefficients re-expanded about t_ref_c, padded/truncated to ``order``."""
    c = np.asarray(model.coeffs, float)
    if model.t_ref_c != t_ref_c:
        # exact re-expansion: sample and refit (polynomials of the same order)
        g = np.linspace(-1, 1, c.shape[1] + 3) * 20.0 + t_ref_c
        X = np.vander(g - t_ref_c, c.shape[1], increasing=True)
        c = np.linalg.lstsq(X, model.evaluate(g, clamp=False), rcond=None)[0].T
    out = np.zeros((c.shape[0], order + 1))
    k = min(order + 1, c.shape[1])
    out[:, :k] = c[:, :k]
    return out


def fleet_prior(models: Sequence, *, order: int = 2, t_ref_c: float | None = None,
                min_units: int = 3) -> FleetPrior:
    """Fleet prior from fully swept units (PolyModel or ThermalFit, one per unit).

    Uses each unit's fit of ``order`` when available (ThermalFit.fits), else its
    chosen model padded/truncated.  Needs at least ``min_units`` units.
    """
    ms = []
    for m in models:
        if isinstance(m, ThermalFit):
            m = m.fits.get(order, m.model)
        ms.append(m)
    if len(ms) < min_units:
        raise FitError(f"fleet prior: {len(ms)} swept units; need at least {min_units} fully "
                       "swept units for a population mean and spread")
    t_ref = float(ms[0].t_ref_c if t_ref_c is None else t_ref_c)
    C = np.stack([_coeffs_at(m, order, t_ref) for m in ms])      # (u, axes, order+1)
    hi = C[:, :, 1:]
    mean = hi.mean(axis=0)
    cov = np.stack([np.atleast_2d(np.cov(hi[:, j, :], rowvar=False)) for j in range(hi.shape[1])])
    # never a zero spread: floor at 1 % of the mean magnitude; a small ridge keeps the
    # covariance invertible when there are few units (rank deficient)
    for j in range(cov.shape[0]):
        fl = (0.01 * np.abs(mean[j])) ** 2 + 1e-30
        cov[j] = cov[j] + np.diag(np.maximum(fl - np.diag(cov[j]), 0))
        cov[j] = cov[j] + np.diag(1e-3 * np.diag(cov[j]))
    return FleetPrior(t_ref_c=t_ref, order=order, mean=mean.tolist(), cov=cov.tolist(),
                      n_units=len(ms), unit=ms[0].unit, axes=list(ms[0].axes),
                      t_min_c=float(np.median([m.t_min_c for m in ms])),
                      t_max_c=float(np.median([m.t_max_c for m in ms])))


def fit_with_prior(temp_c, values, prior: FleetPrior, *, noise=None,
                   t_min_c: float | None = None, t_max_c: float | None = None) -> PolyModel:
    """Production fit from a few soak points (k ≥ 1) and a fleet prior (MAP estimate).

    temp_c (k,) °C soak temperatures; values (k, n_axes) soak means in the
    prior's unit; noise: 1-σ of each soak mean (scalar, (k,) or (k, n_axes));
    default 1e-3 × the prior's slope spread × 10 °C (points nearly exact).  The
    offset is free; slope, curvature, … are drawn to the prior where the
    points do not determine them.  Validity range: the prior's (the
    characterisation sweep's) unless given.
    """
    T = np.atleast_1d(np.asarray(temp_c, float))
    V = np.asarray(values, float).reshape(len(T), -1)
    if len(T) < 1 or not np.all(np.isfinite(T)):
        raise FitError("production fit: need at least one soak with a finite temperature")
    o = prior.order
    mean = np.asarray(prior.mean, float)
    cov = np.asarray(prior.cov, float)
    if V.shape[1] != mean.shape[0]:
        raise FitError(f"production fit: values have {V.shape[1]} axes, the prior "
                       f"{mean.shape[0]}")
    if noise is None:
        noise = 1e-3 * 10.0 * np.sqrt(cov[:, 0, 0])[None, :] + 1e-30
    sig = np.broadcast_to(np.asarray(noise, float).reshape(
        (-1, 1) if np.ndim(noise) == 1 else np.shape(noise) or (1, 1)), V.shape)
    X = np.vander(T - prior.t_ref_c, o + 1, increasing=True)
    coeffs = np.zeros((V.shape[1], o + 1))
    ses = []
    for j in range(V.shape[1]):
        w = 1.0 / np.maximum(sig[:, j], 1e-30) ** 2
        P = np.zeros((o + 1, o + 1))
        P[1:, 1:] = np.linalg.pinv(cov[j], rcond=1e-12, hermitian=True)
        mu = np.concatenate([[0.0], mean[j]])
        A = (X * w[:, None]).T @ X + P
        A[0, 0] += 1e-30 + 1e-12 * A[0, 0]
        rhs = (X * w[:, None]).T @ V[:, j] + P @ mu
        cj = np.linalg.solve(A, rhs)
        coeffs[j] = cj
        ses.append(np.sqrt(np.clip(np.diag(np.linalg.inv(A)), 0, None)).tolist())
    lo = prior.t_min_c if t_min_c is None else t_min_c
    hi = prior.t_max_c if t_max_c is None else t_max_c
    return PolyModel(t_ref_c=prior.t_ref_c, order=o, coeffs=coeffs.tolist(), unit=prior.unit,
                     t_min_c=float(lo), t_max_c=float(hi), axes=list(prior.axes),
                     stats=_jsonable({"method": f"{len(T)}-point with fleet prior",
                                      "soaks_c": T.tolist(), "coeff_se": ses,
                                      "prior_units": prior.n_units}))


def soak_points(temp_c, values, mask=None, soaks_c: Sequence[float] = (0.0, 25.0, 50.0),
                width_c: float = 1.0, min_count: int = 50):
    """Soak points from a swept unit: median of static samples within ±width_c of each soak.

    Returns (T (k,), V (k, n_axes), se (k, n_axes)); soaks without ``min_count``
    samples are dropped.
    """
    T, V, m, _ = _check_inputs(temp_c, values, mask, "soak points")
    out_t, out_v, out_se = [], [], []
    for s in soaks_c:
        sel = m & (np.abs(T - s) <= width_c)
        if sel.sum() < min_count:
            continue
        v = V[sel]
        med = np.median(v, axis=0)
        out_t.append(float(np.median(T[sel])))
        out_v.append(med)
        out_se.append(1.2533 * 1.4826 * np.median(np.abs(v - med), axis=0) / np.sqrt(sel.sum()))
    return np.array(out_t), np.array(out_v).reshape(-1, V.shape[1]), \
        np.array(out_se).reshape(-1, V.shape[1])


def few_point_study(fits: Sequence[ThermalFit], *, soaks_2: Sequence[float] = (0.0, 50.0),
                    soaks_3: Sequence[float] = (0.0, 25.0, 50.0), truths: Sequence | None = None,
                    prior_order: int = 3, grid_n: int = 61) -> dict:
    """Accuracy lost by 2-point, 3-point and full-sweep calibration (leave one unit out).

    fits: one full-sweep ThermalFit per unit (its ``bins`` hold the binned data).
    For each unit the prior comes from the other units; the soak points are
    the unit's own bins nearest each soak temperature (held out of nothing
    else).  Error reference: ``truths`` ((n_axes, k) true coefficients per unit
    in ΔT about the fits' t_ref, e.g. from the simulator) evaluated over the
    unit's range, else the unit's own bin medians (noise included).
    Methods: full, 3pt+prior, 2pt+prior, 3pt (parabola through points), 2pt (line
    through points), none.  Returns {"rows": [...], "summary": {method: {...}}}.
    """
    if len(fits) < 4:
        raise FitError(f"few-point study: {len(fits)} swept units; need at least 4 (3 for the "
                       "prior plus one held out)")
    rows = []
    for i, f in enumerate(fits):
        others = [g for k, g in enumerate(fits) if k != i]
        prior = fleet_prior(others, order=prior_order, t_ref_c=f.model.t_ref_c)
        tb = np.asarray(f.bins["t"], float)
        vb = np.asarray(f.bins["v"], float)
        if truths is not None:
            ref_t = np.linspace(f.model.t_min_c, f.model.t_max_c, grid_n)
            ref_v = polyval(np.asarray(truths[i], float), ref_t - f.model.t_ref_c)
        else:
            ref_t, ref_v = tb, vb
        models = {"full": f.model}
        for name, soaks in (("3pt+prior", soaks_3), ("2pt+prior", soaks_2)):
            pt, pv = _nearest_bins(tb, vb, soaks)
            models[name] = fit_with_prior(pt, pv, prior, t_min_c=f.model.t_min_c,
                                          t_max_c=f.model.t_max_c)
        for name, soaks, o in (("3pt", soaks_3, 2), ("2pt", soaks_2, 1)):
            pt, pv = _nearest_bins(tb, vb, soaks)
            c = np.linalg.solve(np.vander(pt - f.model.t_ref_c, o + 1, increasing=True), pv).T
            models[name] = PolyModel(t_ref_c=f.model.t_ref_c, order=o, coeffs=c.tolist(),
                                     unit=f.model.unit, t_min_c=f.model.t_min_c,
                                     t_max_c=f.model.t_max_c, axes=f.model.axes)
        models["none"] = PolyModel(t_ref_c=f.model.t_ref_c, order=0,
                                   coeffs=[[0.0]] * vb.shape[1], unit=f.model.unit,
                                   axes=f.model.axes)
        for name, m in models.items():
            err = ref_v - m.evaluate(ref_t)
            for j, ax in enumerate(f.model.axes):
                rows.append({"unit": i, "method": name, "axis": ax,
                             "rms": float(np.sqrt(np.mean(err[:, j] ** 2))),
                             "max": float(np.max(np.abs(err[:, j])))})
    summary = {}
    for name in ("full", "3pt+prior", "2pt+prior", "3pt", "2pt", "none"):
        r = [x for x in rows if x["method"] == name]
        rms = np.array([x["rms"] for x in r])
        mx = np.array([x["max"] for x in r])
        summary[name] = {"rms": float(np.sqrt(np.mean(rms ** 2))), "max": float(mx.max()),
                         "p95_max": float(np.quantile(mx, 0.95))}
    base = summary["full"]["rms"]
    for name in summary:
        summary[name]["x_full"] = summary[name]["rms"] / base if base > 0 else None
    return {"rows": rows, "summary": summary,
            "soaks_2": list(soaks_2), "soaks_3": list(soaks_3), "prior_order": prior_order,
            "reference": "truth" if truths is not None else "bin medians"}


def _nearest_bins(tb, vb, soaks):
    idx = [int(np.argmin(np.abs(tb - s))) for s in soaks]
    if len(set(idx)) < len(idx):
        raise FitError(f"few-point study: soak temperatures {list(soaks)} fall in the same "
                       "bin; choose soaks further apart within the swept range")
    return tb[idx], vb[idx]
