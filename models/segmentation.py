"""Static / motion segmentation of IMU recordings.

``detect_static(time_s, gyro, accel)`` marks the samples that belong to static
holds.  Per sample it computes, over a centred window of ``window_s``:

* accel: the summed per-axis moving variance (m²/s⁴) — insensitive to slow
  thermal drift because the window's own mean is removed;
* gyro: the summed moving mean of ``(gyro − baseline)²`` (rad²/s²), where the
  baseline is a long running median of the gyro (the slowly drifting bias), so
  a steady rotation counts as motion even though its variance is small.

Each statistic is divided by its quiet-period level (a low quantile of the
statistic itself), and the threshold is chosen from the data: several
multiples of the quiet level are tried and the loosest one whose calibration
residual stays within ``tolerance`` of the best is kept.  The residual is the
gravity-magnitude misfit of an axis-aligned ellipsoid fitted to the hold
medians (accel) and the within-hold scatter relative to the quiet level.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import FitError, median_dt, quantile as _quantile
from .compiled import jit
from .constants import GRAVITY
from . import jsonable as _jsonable

DEFAULT_MULTIPLES = (1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0)


@dataclass
class StaticSegments:
    """Result of :func:`detect_static`.

    mask: (n,) bool, True inside static holds; segments: [(start, stop)] sample
    ranges (stop exclusive); threshold: chosen thresholds and their evidence.
    """
    mask: np.ndarray
    segments: list[tuple[int, int]]
    threshold: dict[str, Any] = field(default_factory=dict)

    @property
    def n_static(self) -> int:
        return int(self.mask.sum())

    def to_dict(self) -> dict:
        return {"n": int(len(self.mask)),
                "segments": [[int(a), int(b)] for a, b in self.segments],
                "threshold": _jsonable(self.threshold)}

    @classmethod
    def from_dict(cls, d: dict) -> "StaticSegments":
        mask = np.zeros(int(d["n"]), bool)
        segs = [(int(a), int(b)) for a, b in d["segments"]]
        for a, b in segs:
            mask[a:b] = True
        return cls(mask=mask, segments=segs, threshold=dict(d.get("threshold", {})))


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a bool array as [(start, stop)] (stop exclusive)."""
    starts, stops = run_edges(mask)
    return list(zip(starts.tolist(), stops.tolist()))


def run_edges(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, stops) int64 arrays of the True runs of a 1-D bool array (stop exclusive),
    from the positions where the value changes (one comparison pass, no int copy)."""
    m = np.asarray(mask, bool).reshape(-1)
    if m.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ch = np.flatnonzero(m[1:] != m[:-1]) + 1
    if m[0] or m[-1]:
        ch = np.concatenate([[0] if m[0] else [], ch, [len(m)] if m[-1] else []])
    ch = ch.astype(np.int64)
    return ch[0::2], ch[1::2]


def runs_mask(starts, stops, n: int) -> np.ndarray:
    """(n,) bool, True on the given sorted disjoint runs [start, stop) (np.repeat of the
    alternating gaps and runs)."""
    b = np.empty(2 * len(starts) + 2, np.int64)
    b[0], b[-1] = 0, n
    b[1:-1:2], b[2:-1:2] = starts, stops
    vals = np.zeros(len(b) - 1, bool)
    vals[1::2] = True
    return np.repeat(vals, np.diff(b))


def split_runs(starts, stops, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Every run [s, e) cut into k = ceil((e − s) / max_len) near-equal pieces: the (start,
    stop) edges of ``np.linspace(s, e, k + 1)`` for all runs at once (the same floats,
    not rounded; no Python loop over the runs)."""
    s = np.asarray(starts, np.int64).reshape(-1)
    e = np.asarray(stops, np.int64).reshape(-1)
    k = np.maximum(1, np.ceil((e - s) / max_len).astype(np.int64))
    ends = np.cumsum(k)
    i = (np.arange(int(ends[-1]) if len(k) else 0) - np.repeat(ends - k, k)).astype(float)
    step = np.repeat((e - s).astype(float) / k, k)     # linspace: i * step + start
    start = np.repeat(s.astype(float), k)
    lo = i * step + start
    hi = (i + 1.0) * step + start
    hi[ends - 1] = e                                    # and the stop exactly
    return lo, hi


def segment_medians(x: np.ndarray, starts, stops) -> np.ndarray:
    """Median of ``x[a:b]`` along axis 0 for each (a, b) in zip(starts, stops) (b > a).

    x (n,) or (n, k); returns (m,) or (m, k), the same values as one np.median per
    segment (NaN in a segment: NaN, numpy's rule), found by :func:`_segment_medians`.
    """
    x = np.asarray(x, float)
    starts = np.ascontiguousarray(starts, np.int64)
    stops = np.ascontiguousarray(stops, np.int64)
    out = _segment_medians(np.ascontiguousarray(x.reshape(len(x), -1)), starts, stops)
    return out if x.ndim > 1 else out[:, 0]


@jit
def _segment_medians(x, starts, stops):
    """Each column's median over each segment [starts[g], stops[g]) of x (n, k): an order
    statistic (the middle value, or the mean of the two middle values as np.median
    takes it), so any exact selection gives numpy's value.  Per segment and column, the
    values within 0.15 standard deviations of their mean are gathered while those below
    are counted; when the middle ranks fall among the gathered (nearly always: the
    median of a hold's noise lies near its mean) only they are selected from, else all
    values are (:func:`_select`)."""
    k_n = x.shape[1]
    g_n = len(starts)
    out = np.empty((g_n, k_n))
    longest = 0
    for g in range(g_n):
        longest = max(longest, stops[g] - starts[g])
    every, near = np.empty(longest), np.empty(longest)
    for g in range(g_n):
        s, ln = starts[g], stops[g] - starts[g]
        for j in range(k_n):
            out[g, j] = _median_of(x, s, ln, j, every, near)
    return out


@jit
def _median_of(x, s, ln, j, every, near):
    """np.median of x[s : s + ln, j] (``every``, ``near``: work buffers of ≥ ln values)."""
    h = ln // 2
    s0 = s1 = s2 = s3 = q0 = q1 = q2 = q3 = 0.0       # a rough mean and spread
    i = 0
    while i + 4 <= ln:
        v0, v1, v2, v3 = x[s + i, j], x[s + i + 1, j], x[s + i + 2, j], x[s + i + 3, j]
        s0, s1, s2, s3 = s0 + v0, s1 + v1, s2 + v2, s3 + v3
        q0, q1, q2, q3 = q0 + v0 * v0, q1 + v1 * v1, q2 + v2 * v2, q3 + v3 * v3
        i += 4
    while i < ln:
        v = x[s + i, j]
        s0, q0 = s0 + v, q0 + v * v
        i += 1
    mu = ((s0 + s1) + (s2 + s3)) / ln
    half = 0.15 * np.sqrt(max(((q0 + q1) + (q2 + q3)) / ln - mu * mu, 0.0))
    lo, hi = mu - half, mu + half
    below = n_near = n_nan = 0
    for i in range(ln):
        v = x[s + i, j]
        every[i] = v
        near[n_near] = v
        below += v < lo
        n_near += (v >= lo) & (v <= hi)
        n_nan += v != v
    if n_nan:
        return np.nan
    first = h if ln % 2 else h - 1                  # the lower middle rank
    if below <= first and below + n_near > h:       # both middle ranks among the near ones
        return _middle(near, n_near, h - below, ln % 2 == 1)
    return _middle(every, ln, h, ln % 2 == 1)


@jit
def _middle(b, n, k, odd):
    """The k-th smallest of b[:n] (``odd``), else its mean with the (k − 1)-th (b reordered)."""
    _select(b, n, k)
    if odd:
        return b[k]
    below = b[0]                     # the largest of the k smaller values left of b[k]
    for i in range(1, k):
        if b[i] > below:
            below = b[i]
    return (below + b[k]) / 2.0


@jit
def _select(b, n, k):
    """Reorder b[:n] so that b[k] is its k-th smallest value, the smaller ones left of it
    and the larger ones right (quickselect: Hoare partitions about a median of three)."""
    lo, hi = 0, n - 1
    while hi > lo:
        a0, a1, a2 = b[lo], b[(lo + hi) >> 1], b[hi]
        if a1 < a0:
            a0, a1 = a1, a0
        if a2 < a1:
            a1 = a2
            if a1 < a0:
                a1 = a0
        i, j = lo, hi
        while i <= j:
            while b[i] < a1:
                i += 1
            while b[j] > a1:
                j -= 1
            if i <= j:
                b[i], b[j] = b[j], b[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return


def row_medians(v: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Median along the last axis, equal to np.median(v, axis=-1) for finite v.

    Works on a copy unless ``overwrite`` (then v, C-contiguous float, is reordered).
    Rows of up to ``SORT_ROW_MAX`` values are sorted (numpy's vectorised sort of short
    rows is faster than its partition, which is called row by row); longer rows are
    partitioned.  Either way the middle order statistics are exact, so the median is
    np.median's: the middle value, or (the lower + the upper middle value) / 2.
    """
    if not (overwrite and v.flags.c_contiguous and v.dtype == float):
        v = np.array(v, dtype=float, order="C", copy=True)
    L = v.shape[-1]
    h = L // 2
    if L <= SORT_ROW_MAX:
        v.sort(axis=-1)
        if L % 2:
            return v[..., h].copy()
        return (v[..., h - 1] + v[..., h]) / 2.0
    v.partition(h, axis=-1)     # one index: numpy's two-index partition is ~4x slower
    if L % 2:
        return v[..., h].copy()
    return (v[..., :h].max(axis=-1) + v[..., h]) / 2.0


SORT_ROW_MAX = 256      # row_medians: rows up to this long are sorted, longer partitioned


# ------------------------------------------------------------------ compiled per-sample passes
# Each kernel does in one pass what numpy did in several, with the same float operations in
# the same order, so the numbers are the ones numpy and scipy gave (bit for bit):
# scipy 1.17's uniform_filter1d (mode "nearest": a running sum that adds the entering and
# drops the leaving sample, ``sum += new − old``, each output ``sum / size``), np.interp
# (numpy's slopes), np.clip / np.maximum, np.cumsum (sequential additions).

@jit
def _plus_sample(s1, s2, u):
    """The sums of c and c² with the sample u added."""
    return s1 + u, s2 + u * u


@jit
def _moved_sum(s1, new, old):
    """The window sum of c as the window moves on: scipy's running update
    ``sum += new − old``."""
    return s1 + (new - old)


@jit
def _moved_square_sum(s2, new, old):
    """The window sum of c² as the window moves on: ``sum += new² − old²``."""
    return s2 + (new * new - old * old)


@jit
def _moving_variance(s1, s2, w, centred):
    """The moving mean of c² from the window's sums of c and c² (``centred``: minus the
    squared moving mean, negative values set to 0: the moving variance)."""
    v = s2 / w
    if centred:
        m = s1 / w
        v = v - m * m
        if v < 0.0:
            v = 0.0
    return v


@jit
def _winsorised(c, s1, w, lim):
    """c clipped to ±lim about the moving mean m = s1 / w: m + clip(c − m, −lim, lim)."""
    m = s1 / w
    d = c - m
    if d < -lim:
        d = -lim
    if d > lim:
        d = lim
    return d + m


@jit
def _baseline(xq, centres, levels, slopes, p):
    """(c0, c1, c2, p): np.interp(xq, centres, levels[j]) of the three columns, numpy's
    formula (the level at a centre hit exactly, else slope · (xq − centre) + level; the
    end levels held; no centres: 0), p the interval found (searched on from p: the
    samples come in order)."""
    nb = len(centres)
    if nb == 0:
        return 0.0, 0.0, 0.0, p
    if xq < centres[0]:
        return levels[0, 0], levels[1, 0], levels[2, 0], p
    if xq >= centres[nb - 1]:
        return levels[0, nb - 1], levels[1, nb - 1], levels[2, nb - 1], p
    while centres[p + 1] <= xq:
        p += 1
    if centres[p] == xq:
        return levels[0, p], levels[1, p], levels[2, p], p
    d = xq - centres[p]
    return (slopes[0, p] * d + levels[0, p], slopes[1, p] * d + levels[1, p],
            slopes[2, p] * d + levels[2, p], p)


@jit
def _sensor_pass(x, centres, levels, slopes, x2, centres2, levels2, slopes2, two, w, hold,
                 centred, centred2, lim, lim2, flag, stat, out, out2, rank):
    """One pass over one 3-axis sensor's samples (``two``: over two sensors' side by
    side, the second's arguments suffixed 2: one loop does both, the same operations on
    each, so the numbers do not depend on ``two``), c = each column minus its baseline
    (np.interp(i, centres, levels[j]) at sample i, numpy's formula: the level at a
    centre hit exactly, else slope · (i − centre) + level; no centres: none), with the
    moving sums s1, s2 of c and c² over w samples as scipy's uniform_filter1d
    (mode="nearest") keeps them (``sum += new − old`` as the window moves; the ends
    held) and the moving mean s1 / w.  The last w + 1 rows of c are kept in a ring, so
    memory does not grow with the recording; the three axes are worked on side by side.

    ``hold`` False: stat[0] (stat[1]: the second sensor's) = the three axes' moving mean
    of c² (``centred``: their moving variance), added in axis order.
    ``hold`` True (one sensor: two sensors' running sums side by side outgrow the
    registers and run slower than two passes): the running sums of y, y² and i·y per
    axis, y = c winsorised to ±lim about its moving mean, read at the sample positions i
    where flag[i]: out[0|1|2, e, axis] = the sum over the samples before i (np.cumsum's
    sequential additions), e = rank[i] = 0, 1, … in order of i."""
    n = x.shape[0]
    half = w // 2
    two = two and not hold
    size = 1
    while size <= w + 1:
        size *= 2
    mask = size - 1
    ring = np.empty((size, 3))
    ring2 = np.empty((size if two else 1, 3))
    a0 = a1 = a2 = 0.0                          # the window sums of c
    b0 = b1 = b2 = 0.0                          # … and of c²
    g0 = g1 = g2 = h0 = h1 = h2 = 0.0           # the second sensor's
    y0 = y1 = y2 = -0.0                         # the running sums of y, y², i·y: −0.0 + y
    q0 = q1 = q2 = -0.0                         # is y, so the first sum is y[0]
    r0 = r1 = r2 = -0.0
    e = 0
    if hold and flag[0]:
        out[:, 0, :] = 0.0
        rank[0] = 0
        e = 1
    p = p2 = 0
    for q in range(n + half):                   # q: the sample entering the window
        if q < n:                               # c(q) into the ring
            xq = float(q)
            r = q & mask
            c0, c1, c2, p = _baseline(xq, centres, levels, slopes, p)
            ring[r, 0] = x[q, 0] - c0
            ring[r, 1] = x[q, 1] - c1
            ring[r, 2] = x[q, 2] - c2
            if two:
                c0, c1, c2, p2 = _baseline(xq, centres2, levels2, slopes2, p2)
                ring2[r, 0] = x2[q, 0] - c0
                ring2[r, 1] = x2[q, 1] - c1
                ring2[r, 2] = x2[q, 2] - c2
        i = q - half                            # the sample whose window is complete
        if i < 0:
            continue
        if i == 0:                              # the first window: c(0) held before
            for t in range(w):
                s = min(max(t - half, 0), n - 1) & mask
                a0, b0 = _plus_sample(a0, b0, ring[s, 0])
                a1, b1 = _plus_sample(a1, b1, ring[s, 1])
                a2, b2 = _plus_sample(a2, b2, ring[s, 2])
                if two:
                    g0, h0 = _plus_sample(g0, h0, ring2[s, 0])
                    g1, h1 = _plus_sample(g1, h1, ring2[s, 1])
                    g2, h2 = _plus_sample(g2, h2, ring2[s, 2])
        else:                                   # the sums a result reads, moved on
            s = min(q, n - 1) & mask
            o = max(i - 1 - half, 0) & mask
            if hold or centred:                 # c's: the moving mean
                a0 = _moved_sum(a0, ring[s, 0], ring[o, 0])
                a1 = _moved_sum(a1, ring[s, 1], ring[o, 1])
                a2 = _moved_sum(a2, ring[s, 2], ring[o, 2])
            if not hold:                        # c²'s: the moving mean square
                b0 = _moved_square_sum(b0, ring[s, 0], ring[o, 0])
                b1 = _moved_square_sum(b1, ring[s, 1], ring[o, 1])
                b2 = _moved_square_sum(b2, ring[s, 2], ring[o, 2])
            if two:
                if centred2:
                    g0 = _moved_sum(g0, ring2[s, 0], ring2[o, 0])
                    g1 = _moved_sum(g1, ring2[s, 1], ring2[o, 1])
                    g2 = _moved_sum(g2, ring2[s, 2], ring2[o, 2])
                h0 = _moved_square_sum(h0, ring2[s, 0], ring2[o, 0])
                h1 = _moved_square_sum(h1, ring2[s, 1], ring2[o, 1])
                h2 = _moved_square_sum(h2, ring2[s, 2], ring2[o, 2])
        if not hold:
            stat[0, i] = ((_moving_variance(a0, b0, w, centred)
                           + _moving_variance(a1, b1, w, centred))
                          + _moving_variance(a2, b2, w, centred))
            if two:
                stat[1, i] = ((_moving_variance(g0, h0, w, centred2)
                               + _moving_variance(g1, h1, w, centred2))
                              + _moving_variance(g2, h2, w, centred2))
            continue
        s = i & mask
        fi = float(i)
        u0 = _winsorised(ring[s, 0], a0, w, lim)
        u1 = _winsorised(ring[s, 1], a1, w, lim)
        u2 = _winsorised(ring[s, 2], a2, w, lim)
        y0, q0 = _plus_sample(y0, q0, u0)
        y1, q1 = _plus_sample(y1, q1, u1)
        y2, q2 = _plus_sample(y2, q2, u2)
        r0 += fi * u0
        r1 += fi * u1
        r2 += fi * u2
        if flag[i + 1]:
            out[0, e, 0], out[0, e, 1], out[0, e, 2] = y0, y1, y2
            out[1, e, 0], out[1, e, 1], out[1, e, 2] = q0, q1, q2
            out[2, e, 0], out[2, e, 1], out[2, e, 2] = r0, r1, r2
            rank[i + 1] = e
            e += 1


@jit
def _candidate_runs(stats, quiet, multiples, min_hold, starts, stops, counts, below):
    """The ratio r = max over the sensors of stats[s] / quiet[s] (np.maximum: NaN wins),
    and for each multiple c (ascending) the runs of ``r < c`` at least ``min_hold``
    samples long as starts[c, :counts[c]], stops[c, :counts[c]] (stop exclusive).
    below[:, :returned count] = the stats of the samples with r below the last multiple,
    in order.

    A sample's level is the first multiple r is below (len(multiples) if none, NaN
    included); runs open and close only where the level changes."""
    ns, n = stats.shape
    nc = len(multiples)
    begin = np.full(nc, -1, np.int64)
    nbelow = 0
    level = nc                                  # before the first sample: no run open
    for i in range(n + 1):
        if i < n:
            r = stats[0, i] / quiet[0]
            for s in range(1, ns):
                r2 = stats[s, i] / quiet[s]
                if not (r >= r2 or np.isnan(r)):
                    r = r2
            now = level
            if not ((now == nc or r < multiples[now])
                    and (now == 0 or not r < multiples[now - 1])):
                now = 0                         # the level moved: find it
                while now < nc and not r < multiples[now]:
                    now += 1
            if now < nc:
                for s in range(ns):
                    below[s, nbelow] = stats[s, i]
                nbelow += 1
        else:
            now = nc                            # the end closes every open run
        if now != level:
            for c in range(min(now, level), max(now, level)):
                if c >= now:                    # r < multiples[c] from here on: opens
                    begin[c] = i
                else:                           # no longer below multiples[c]: closes
                    if i - begin[c] >= min_hold:
                        starts[c, counts[c]] = begin[c]
                        stops[c, counts[c]] = i
                        counts[c] += 1
                    begin[c] = -1
            level = now
    return nbelow


_NO_FLAGS, _NO_STATS = np.zeros(0, bool), np.zeros((0, 0))  # the arguments a pass does
_NO_SUMS, _NO_RANKS = np.zeros((3, 0, 0)), np.zeros(0, np.int64)   # not use


def _readonly(x: np.ndarray) -> np.ndarray:
    """A read-only C-contiguous float view of x (a copy only when x is not such an
    array): the kernels read their inputs through one array type, so they compile once
    whether the caller's array is writeable or not."""
    v = np.ascontiguousarray(x, dtype=float).view()
    v.flags.writeable = False
    return v


@dataclass
class _Sensor:
    """One sensor's samples as the passes read them: x (n, k) read-only, minus the
    baseline np.interp(i, centres, levels[j]) per column (no centres: none); slopes:
    numpy's interpolation slopes between the centres."""
    x: np.ndarray
    centres: np.ndarray
    levels: np.ndarray

    def __post_init__(self):
        self.slopes = (np.diff(self.levels, axis=1) / np.diff(self.centres)
                       if self.levels.shape[1] > 1 else np.zeros((len(self.levels), 0)))

    @classmethod
    def raw(cls, x: np.ndarray) -> "_Sensor":
        return cls(x, np.zeros(0), np.zeros((x.shape[1], 0)))

    def window_statistic(self, w: int, centred: bool, stat) -> None:
        """stat = the summed moving (centred: variance) mean square (:func:`_sensor_pass`)."""
        _window_statistics([self], w, [centred], stat.reshape(1, -1))

    def hold_sums(self, w: int, lim: float, flag, out, rank) -> None:
        """out, rank = the winsorised running sums at the flagged edges (:func:`_sensor_pass`)."""
        _sensor_pass(*_pair([self]), w, True, False, False, lim, lim, flag, _NO_STATS,
                     out, out, rank)


def _pair(sensors: list) -> tuple:
    """:func:`_sensor_pass`'s sensor arguments for one or two sensors (one: the second
    slot repeats the first, unread)."""
    if not 1 <= len(sensors) <= 2:
        raise ValueError(f"a pass reads one or two sensors, not {len(sensors)}")
    first = sensors[0]
    second = sensors[1] if len(sensors) > 1 else first
    return (first.x, first.centres, first.levels, first.slopes,
            second.x, second.centres, second.levels, second.slopes, len(sensors) > 1)


def _window_statistics(sensors: list, w: int, centred: list, stats) -> None:
    """stats[k] = sensor k's summed moving (centred[k]: variance) mean square, one or two
    sensors of the same samples in one pass (:func:`_sensor_pass`)."""
    _sensor_pass(*_pair(sensors), w, False, centred[0], centred[-1], 0.0, 0.0, _NO_FLAGS,
                 stats, _NO_SUMS, _NO_SUMS, _NO_RANKS)


@jit
def _column_blocks(x, out):
    """out[j] = x[:out.shape[1], j] (the columns' first samples, each contiguous)."""
    for i in range(out.shape[1]):
        for j in range(x.shape[1]):
            out[j, i] = x[i, j]


@jit
def _running_median(x, half, out):
    """out[i] = median of x[i − half : i + half + 1], the ends held (scipy's
    median_filter(x, 2·half + 1, mode="nearest"): the middle order statistic), from a
    sorted copy of the window updated one value out, one value in."""
    n = len(x)
    size = 2 * half + 1
    win = np.empty(size)
    for t in range(size):
        win[t] = x[min(max(t - half, 0), n - 1)]
    win.sort()
    for i in range(n):
        if i:
            old = x[max(i - half - 1, 0)]
            new = x[min(i + half, n - 1)]
            at = np.searchsorted(win, old)      # remove old, insert new: shift between
            if new >= old:
                while at + 1 < size and win[at + 1] < new:
                    win[at] = win[at + 1]
                    at += 1
            else:
                while at > 0 and win[at - 1] > new:
                    win[at] = win[at - 1]
                    at -= 1
            win[at] = new
        out[i] = win[half]


def _running_median_baseline(x: np.ndarray, block: int, n_blocks_window: int) -> _Sensor:
    """x minus a long running median: medians of blocks of ``block`` samples, a running
    median over ``n_blocks_window`` of those (odd: an order statistic; edges held), read
    at sample i by linear interpolation between the block centres."""
    nb = len(x) // block
    if nb < 3:
        level = np.ascontiguousarray(np.median(x, axis=0).reshape(-1, 1))
        return _Sensor(x, np.zeros(1), level)
    xb = np.empty((x.shape[1], nb * block))
    _column_blocks(x, xb)
    xb = row_medians(xb.reshape(x.shape[1], nb, block), overwrite=True)
    half = max(1, n_blocks_window // 2)
    levels = np.empty_like(xb)
    for j in range(len(xb)):
        _running_median(xb[j], half, levels[j])
    return _Sensor(x, (np.arange(nb) + 0.5) * block, levels)


def _axis_ellipsoid_residual(points: np.ndarray) -> float:
    """RMS gravity-magnitude misfit (m/s²) of an axis-aligned ellipsoid through points."""
    if len(points) < 7:
        mags = np.linalg.norm(points, axis=1)
        return float(np.sqrt(np.mean((mags - np.median(mags)) ** 2)))
    A = np.column_stack([points ** 2, points])
    sol, *_ = np.linalg.lstsq(A, np.ones(len(points)), rcond=None)
    q = A @ sol
    q = np.clip(q, 1e-9, None)
    return float(GRAVITY * np.sqrt(np.mean((np.sqrt(q) - 1.0) ** 2)))


def detect_static(time_s, gyro=None, accel=None, *, window_s: float | None = None,
                  min_hold_s: float | None = None, multiples=DEFAULT_MULTIPLES,
                  threshold: float | None = None, tolerance: float = 0.15,
                  quiet_quantile: float = 0.1, baseline_s: float = 60.0) -> StaticSegments:
    """Find static holds.

    time_s (n,) s; gyro (n,3) rad/s and/or accel (n,3) m/s².
    window_s: analysis window (default 0.5 s, at least 9 samples);
    min_hold_s: shortest hold kept (default 2 × window);
    multiples: candidate thresholds as multiples of the quiet level, or
    ``threshold`` to force one multiple; tolerance: relative residual slack for
    preferring a looser threshold; baseline_s: running-median span for the gyro
    bias baseline (s).
    """
    t = np.asarray(time_s, float)
    n = len(t)
    if gyro is None and accel is None:
        raise FitError("detect_static: give gyro (rad/s) or accel (m/s²) samples")
    if n < 20:
        raise FitError(f"only {n} samples: finding the still periods needs at least 20 "
                       "(record longer; a flight log's sensor topics may hold only a few rows)")
    dt = median_dt(t)
    if not np.isfinite(dt) or dt <= 0:
        raise FitError("detect_static: time_s must increase (check the time_s column)")
    window_s = 0.5 if window_s is None else float(window_s)
    w = max(9, int(round(window_s / dt)))
    if w % 2 == 0:
        w += 1
    min_hold = max(w, int(round((2 * window_s if min_hold_s is None else min_hold_s) / dt)))

    sensors: dict[str, _Sensor] = {}
    if accel is not None:
        sensors["accel"] = _Sensor.raw(_samples(accel, "accel", n))
    if gyro is not None:        # minus the slowly drifting bias
        blk = max(w, int(round(1.0 / dt)))
        sensors["gyro"] = _running_median_baseline(
            _samples(gyro, "gyro", n), blk, max(3, int(baseline_s / (blk * dt))))
    # accel: the summed per-axis moving variance; gyro: the summed moving mean of
    # (g − baseline)², so a steady rotation counts as motion
    stats = np.empty((len(sensors), n))
    _window_statistics(list(sensors.values()), w, [k == "accel" for k in sensors], stats)
    quiet: dict[str, float] = {}
    for k, row in zip(sensors, stats):
        q = _quantile(row, quiet_quantile)
        if q <= 0:
            q = float(np.max(row)) * 1e-12 + 1e-30
        quiet[k] = q

    cands = [float(threshold)] if threshold is not None else sorted(float(m) for m in multiples)
    chunk = max(4 * w, int(round(10.0 / dt)))
    holds, below = _candidate_holds(stats, np.array(list(quiet.values())), cands, min_hold)
    del stats
    same = [i > 0 and _same_runs(holds[i], holds[i - 1]) for i in range(len(holds))]
    for i in range(1, len(holds)):
        if same[i]:
            holds[i] = holds[i - 1]            # same holds as the previous multiple
    # the quiet samples' typical level (for the slack below); ``below`` is this call's
    # own buffer, its rows finite (a NaN or inf ratio is below no multiple): reordered
    # in place, np.median's value (models.median's partition, without its copy)
    typical = {k: (float(row_medians(row[None, :], overwrite=True)[0]) if len(row)
                   else float("nan")) / quiet[k] for k, row in zip(sensors, below)}
    del below
    distinct = [i for i, s in enumerate(same) if not s]
    found = _residuals([holds[i] for i in distinct], sensors, quiet, w, chunk)
    scores = []
    for i, s in enumerate(same):
        scores.append(dict(scores[-1]) if s else found[distinct.index(i)])
    finite = [i for i, s in enumerate(scores) if s["n_holds"] > 0]
    if not finite:
        raise FitError(f"detect_static: no static hold of at least {min_hold * dt:.1f} s found; "
                       "record still periods (or lower min_hold_s)")
    comps = [c for c in scores[finite[0]] if c.endswith(("_scatter", "_residual_ms2"))]
    best = {c: min(scores[i][c] for i in finite) for c in comps}
    # slack: relative tolerance, plus an absolute floor (scatter is ~1 when quiet; the
    # gravity misfit cannot beat the noise of a window mean)
    floor = {c: (typical[c[:-len("_scatter")]] if c.endswith("_scatter") else
                 3.0 * np.sqrt(quiet.get("accel", 0.0) / w)) for c in comps}
    ok = [i for i in finite if all(scores[i][c] <= max(best[c], floor[c]) * (1 + tolerance)
                                   for c in comps)]
    pick = max(ok) if ok else finite[0]
    starts, stops = holds[pick]
    evidence = {
        "method": "multiple of quiet level, loosest within tolerance of least residual",
        "window_s": w * dt, "min_hold_s": min_hold * dt, "rate_hz": 1.0 / dt,
        "quiet_level": quiet, "multiple": cands[pick], "tolerance": tolerance,
        "candidates": [{"multiple": c, "static_fraction": float(np.sum(e - s)) / n, **sc}
                       for c, (s, e), sc in zip(cands, holds, scores)],
    }
    for k in quiet:
        evidence[f"{k}_threshold"] = quiet[k] * cands[pick]
    return StaticSegments(mask=runs_mask(starts, stops, n),
                          segments=list(zip(starts.tolist(), stops.tolist())),
                          threshold=_jsonable(evidence))


def _samples(x, name: str, n: int) -> np.ndarray:
    """A sensor's (n, 3) samples as the passes read them (:func:`_readonly`), a
    non-finite value replaced by its column's median (np.nanmedian)."""
    x = np.asarray(x, float)
    if x.shape != (n, 3):
        raise FitError(f"detect_static: {name} must be an (n, 3) array of the {n} samples' "
                       f"three axes, not of shape {x.shape}")
    if not np.isfinite(np.sum(x)):           # a sum is finite only if every value is
        x = np.where(np.isfinite(x), x, np.nanmedian(x, axis=0))
    return _readonly(x)


def _candidate_holds(stats: np.ndarray, quiet: np.ndarray, multiples, min_hold: int):
    """For each multiple c, the holds (starts, stops) int64: the runs of ``ratio < c`` at
    least ``min_hold`` samples long (ratio: the larger of the sensors' stats / quiet, sample
    by sample); and the stats of the samples with ratio below the last multiple."""
    m = np.asarray(multiples, float)
    n = stats.shape[1]
    cap = n // min_hold + 1
    starts = np.empty((len(m), cap), np.int64)
    stops = np.empty((len(m), cap), np.int64)
    counts = np.zeros(len(m), np.int64)
    below = np.empty_like(stats)
    nbelow = _candidate_runs(stats, quiet, m, min_hold, starts, stops, counts, below)
    holds = [(starts[c, :counts[c]].copy(), stops[c, :counts[c]].copy()) for c in range(len(m))]
    return holds, below[:, :nbelow]


def _same_runs(a: tuple, b: tuple) -> bool:
    return np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def _hold_chunks(a_s: np.ndarray, b_s: np.ndarray, chunk: int):
    """Chunks (starts, stops) of <= ``chunk`` samples (>= 3) of the holds [a_s, b_s), in
    order, and for each chunk the index of its hold."""
    nch = (b_s - a_s + chunk - 1) // chunk
    first = np.repeat(np.cumsum(nch) - nch, nch)
    hold = np.repeat(np.arange(len(a_s)), nch)
    starts = np.repeat(a_s, nch) + (np.arange(int(nch.sum())) - first) * chunk
    stops = np.minimum(starts + chunk, np.repeat(b_s, nch))
    keep = stops - starts >= 3
    return starts[keep], stops[keep], hold[keep]


def _residuals(holds, sensors: dict, quiet, w, chunk) -> list[dict]:
    """Evidence for each candidate's holds: drift-free within-hold scatter and gravity misfit.

    scatter: residual variance about a straight line over chunks of <= ``chunk``
    samples of each hold, relative to the quiet level (about 1.3 when quiet);
    gravity_residual_ms2: RMS misfit of an axis-aligned ellipsoid through the hold means.
    The samples are winsorised about the window mean (±5 σ); the chunk sums are
    differences of running sums of x, x² and i·x (one pass per sensor, read at every
    candidate's hold and chunk edges).  All candidates' holds and chunks are worked on
    together, each candidate's rows a contiguous block.
    """
    out = [{"n_holds": int(len(s))} for s, _ in holds]
    live = [j for j, (s, _) in enumerate(holds) if len(s)]
    if live:
        a_s = np.concatenate([holds[j][0] for j in live])
        b_s = np.concatenate([holds[j][1] for j in live])
        c0, c1, of_hold = _hold_chunks(a_s, b_s, chunk)
        hold_end = np.cumsum([len(holds[j][0]) for j in live])
        chunk_end = np.searchsorted(of_hold, hold_end)   # each candidate's chunks end
        n = next(iter(sensors.values())).x.shape[0]
        flag = np.zeros(n + 1, bool)           # every edge, once
        for v in (a_s, b_s, c0, c1):
            flag[v] = True
        rank = np.empty(n + 1, np.int64)
        nn = (c1 - c0).astype(float)[:, None]
        ctr = (c0 + c1 - 1)[:, None] / 2.0
        suu = nn * (nn * nn - 1) / 12.0
        dof = nn - 2
        length = (b_s - a_s)[:, None]
        edges = int(np.count_nonzero(flag))
    for name, s in (sensors.items() if live else ()):
        k = s.x.shape[1]
        lim = float(5.0 * np.sqrt(quiet[name] / k))
        sums = np.empty((3, edges, k))                 # S1, S2, SI at the edges
        s.hold_sums(w, lim, flag, sums, rank)
        S1, S2, SI = sums
        if name == next(iter(sensors)):                # the edges' ranks: the same for both
            i0, i1 = np.take(rank, c0), np.take(rank, c1)
        sy, syy = S1[i1] - S1[i0], S2[i1] - S2[i0]
        suy = (SI[i1] - SI[i0]) - ctr * sy
        rss = syy - sy * sy / nn - suy * suy / np.maximum(suu, 1e-12)
        if name == "accel":
            pts = (S1[np.take(rank, b_s)] - S1[np.take(rank, a_s)]) / length
        for j, h0, h1, r0, r1 in zip(live, np.r_[0, hold_end[:-1]], hold_end,
                                     np.r_[0, chunk_end[:-1]], chunk_end):
            if name == "accel":
                out[j]["gravity_residual_ms2"] = _axis_ellipsoid_residual(pts[h0:h1])
            out[j][f"{name}_scatter"] = float(np.sum(rss[r0:r1]) / np.sum(dof[r0:r1])
                                              / quiet[name])
    # key order as before: n_holds, <sensor>_scatter..., gravity_residual_ms2
    order = [f"{nm}_scatter" for nm in sensors] + ["gravity_residual_ms2"]
    return [{"n_holds": o["n_holds"], **{c: o[c] for c in order if c in o}} for o in out]
