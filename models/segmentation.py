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
from scipy.ndimage import median_filter, uniform_filter1d

from . import ROW_BLOCK, FitError, median as _median, median_dt, quantile as _quantile, row_blocks
from .constants import GRAVITY
from . import jsonable as _jsonable

DEFAULT_MULTIPLES = (1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0)
KEEP_MEANS_MAX = 1 << 19    # longer recordings: window means recomputed, not kept (memory)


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
    segment.  Segments are grouped by length (within a factor 2, same parity) and
    each group padded to its longest with equal numbers of −inf and +inf, which
    leaves the middle order statistics, so one partition covers the group.
    """
    x = np.asarray(x, float)
    starts = np.asarray(starts, np.int64)
    lengths = np.asarray(stops, np.int64) - starts
    out = np.empty((len(starts),) + x.shape[1:], float)
    if len(starts) == 0:
        return out
    if x.ndim > 1 and x.shape[0] > ROW_BLOCK:    # long: one column at a time (less memory)
        for j in range(x.shape[1]):
            out[:, j] = segment_medians(x[:, j], starts, starts + lengths)
        return out
    if np.isnan(x).any():                   # np.median's NaN rule: one median per segment
        for i in range(len(starts)):
            out[i] = np.median(x[starts[i]:starts[i] + lengths[i]], axis=0)
        return out
    # rows (k, n + 2): the samples, then −inf and +inf for the padding
    xt = np.empty((x.shape[1] if x.ndim > 1 else 1, len(x) + 2))
    xt[:, :-2] = x.T if x.ndim > 1 else x
    xt[:, -2], xt[:, -1] = -np.inf, np.inf
    long = np.flatnonzero(lengths > 256)    # long segments: one partition each is as fast
    for i in long:
        med = row_medians(xt[:, starts[i]:starts[i] + lengths[i]])
        out[i] = med if x.ndim > 1 else med[0]
    group = np.ceil(np.log2(np.maximum(lengths, 1))).astype(np.int64) * 2 + lengths % 2
    group[long] = -1
    for gval in np.unique(group[group >= 0]):
        sel = np.flatnonzero(group == gval)
        L = lengths[sel][:, None]
        Lmax = int(L.max())
        j = np.arange(Lmax)[None, :]
        idx = starts[sel, None] + j
        if Lmax != L.min():
            half = (Lmax - L) // 2
            idx = np.where(j < L, idx, np.where(j < L + half, len(x), len(x) + 1))
        med = row_medians(xt[:, idx], overwrite=True)      # (k, m)
        out[sel] = med.T if x.ndim > 1 else med[0]
    return out


def row_medians(v: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Median along the last axis, equal to np.median(v, axis=-1) for finite v.

    Works on a copy unless ``overwrite`` (then v, C-contiguous float, is reordered).
    """
    if not (overwrite and v.flags.c_contiguous and v.dtype == float):
        v = np.array(v, dtype=float, order="C", copy=True)
    L = v.shape[-1]
    h = L // 2
    v.partition(h, axis=-1)     # one index: numpy's two-index partition is ~4x slower
    if L % 2:
        return v[..., h].copy()
    return (v[..., :h].max(axis=-1) + v[..., h]) / 2.0


def _block_running_median(x: np.ndarray, block: int, n_blocks_window: int) -> np.ndarray:
    """Fast long running median: medians of blocks, running median of those, interpolated."""
    n = len(x)
    nb = max(1, n // block)
    if nb < 3:
        return np.broadcast_to(np.median(x, axis=0), x.shape).copy()
    xb = row_medians(x[: nb * block].T.reshape(x.shape[1], nb, block)).T
    half = max(1, n_blocks_window // 2)
    # running median over 2h+1 blocks, edges held (odd window: an order statistic)
    med = np.stack([median_filter(xb[:, k], size=2 * half + 1, mode="nearest")
                    for k in range(xb.shape[1])], axis=1)     # 1-D filters: scipy's fast path
    centres = (np.arange(nb) + 0.5) * block
    out = np.empty_like(x, dtype=float)
    grid = np.arange(n, dtype=float)
    for k in range(x.shape[1]):
        out[:, k] = np.interp(grid, centres, med[:, k])
    return out


class _Columns:
    """An (n, k) array handed out column by column, each made when it is asked for
    (``cols[:, j]``), so the whole array is never in memory."""

    def __init__(self, like: np.ndarray, column):
        self.shape = like.shape
        self._column = column

    def __getitem__(self, key):
        rows, j = key
        if rows != slice(None) or not isinstance(j, (int, np.integer)):
            raise IndexError("_Columns gives whole columns only: [:, j]")
        return self._column(int(j))


def _minus_baseline(g: np.ndarray, j: int, block: int, n_blocks_window: int) -> np.ndarray:
    """Column j of g − _block_running_median(g) (the same values: every step is per axis)."""
    c = _block_running_median(g[:, j:j + 1], block, n_blocks_window)[:, 0]
    return np.subtract(g[:, j], c, out=c)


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

    stats: dict[str, np.ndarray] = {}
    quiet: dict[str, float] = {}
    arrays: dict[str, np.ndarray] = {}
    means: dict[str, np.ndarray] = {}        # window means of arrays (reused by the scoring)
    if accel is not None:
        a = np.asarray(accel, float)
        if not np.isfinite(a).all():
            a = np.where(np.isfinite(a), a, np.nanmedian(a, axis=0))
        # per axis (the same line filters and sums as on the (n, 3) array, column by
        # column): moving variance E[x²] − E[x]², clipped at 0, summed over the axes
        keep = len(a) <= KEEP_MEANS_MAX   # longer: window means recomputed per axis later
        m1 = [] if keep else None         # one contiguous window mean per axis
        total = None
        for j in range(a.shape[1]):
            x = a[:, j]
            mj = uniform_filter1d(x, w, mode="nearest")
            vj = np.multiply(x, x)
            vj = uniform_filter1d(vj, w, mode="nearest", output=vj)
            vj -= mj * mj
            np.clip(vj, 0, None, out=vj)
            total = vj if total is None else np.add(total, vj, out=total)
            if keep:
                m1.append(mj)
            del mj
        stats["accel"] = total
        arrays["accel"] = a
        if keep:
            means["accel"] = _Columns(a, m1.__getitem__)
        del m1, total
    if gyro is not None:
        g = np.asarray(gyro, float)
        if not np.isfinite(g).all():
            g = np.where(np.isfinite(g), g, np.nanmedian(g, axis=0))
        blk = max(w, int(round(1.0 / dt)))
        nbw = max(3, int(baseline_s / (blk * dt)))
        if len(g) <= KEEP_MEANS_MAX:   # g − baseline, one contiguous array per axis
            cols = [_minus_baseline(g, j, blk, nbw) for j in range(g.shape[1])]
            arrays["gyro"] = _Columns(g, cols.__getitem__)
        else:   # long: g − baseline made one axis at a time, whenever it is needed
            arrays["gyro"] = _Columns(g, lambda j, g=g: _minus_baseline(g, j, blk, nbw))
        total = None                               # moving mean of (g − baseline)², axis sum
        for j in range(g.shape[1]):
            d = arrays["gyro"][:, j]
            sq = np.multiply(d, d)
            del d
            sq = uniform_filter1d(sq, w, mode="nearest", output=sq)
            total = sq if total is None else np.add(total, sq, out=total)
        stats["gyro"] = total
        del sq, total
    for k, s in stats.items():
        q = _quantile(s, quiet_quantile)
        if q <= 0:
            q = float(np.max(s)) * 1e-12 + 1e-30
        quiet[k] = q
    ratio = None                           # the larger of the two ratios, sample by sample
    for k in stats:
        r = stats[k] / quiet[k]
        ratio = r if ratio is None else np.maximum(ratio, r, out=ratio)

    cands = [float(threshold)] if threshold is not None else sorted(float(m) for m in multiples)
    chunk = max(4 * w, int(round(10.0 / dt)))
    masks, same = [], []
    for k in cands:
        mask = _clean(ratio < k, min_hold)
        same.append(bool(masks) and np.array_equal(mask, masks[-1]))
        masks.append(masks[-1] if same[-1] else mask)  # same holds as the previous multiple
    # the quiet samples' typical level (for the slack below), then the statistics are freed
    below = ratio < cands[-1]
    typical = {k: _median(stats[k][below]) / quiet[k] for k in stats}
    del below, ratio, stats
    distinct = [i for i, s in enumerate(same) if not s]
    found = _residuals([masks[i] for i in distinct], arrays, quiet, w, means, chunk)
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
    mask = masks[pick]
    evidence = {
        "method": "multiple of quiet level, loosest within tolerance of least residual",
        "window_s": w * dt, "min_hold_s": min_hold * dt, "rate_hz": 1.0 / dt,
        "quiet_level": quiet, "multiple": cands[pick], "tolerance": tolerance,
        "candidates": [{"multiple": c, "static_fraction": float(m.mean()), **s}
                       for c, m, s in zip(cands, masks, scores)],
    }
    for k in quiet:
        evidence[f"{k}_threshold"] = quiet[k] * cands[pick]
    return StaticSegments(mask=mask, segments=runs(mask), threshold=_jsonable(evidence))


def _clean(mask: np.ndarray, min_hold: int) -> np.ndarray:
    """``mask`` with its True runs shorter than ``min_hold`` samples removed."""
    m = np.asarray(mask, bool)
    starts, stops = run_edges(m)
    long = stops - starts >= min_hold
    return runs_mask(starts[long], stops[long], len(m))


def _hold_chunks(mask: np.ndarray, chunk: int):
    """Holds (starts, stops) of a mask and their chunks of <= ``chunk`` samples (>= 3)."""
    a_s, b_s = run_edges(mask)
    nch = (b_s - a_s + chunk - 1) // chunk
    first = np.repeat(np.cumsum(nch) - nch, nch)
    starts = np.repeat(a_s, nch) + (np.arange(int(nch.sum())) - first) * chunk
    stops = np.minimum(starts + chunk, np.repeat(b_s, nch))
    keep = stops - starts >= 3
    return a_s, b_s, starts[keep], stops[keep]


def _residuals(masks, arrays, quiet, w, means, chunk) -> list[dict]:
    """Evidence for each candidate mask: drift-free within-hold scatter and gravity misfit.

    scatter: residual variance about a straight line over chunks of <= ``chunk``
    samples of each hold, relative to the quiet level (about 1.3 when quiet);
    gravity_residual_ms2: RMS misfit of an axis-aligned ellipsoid through the hold means.
    The samples are winsorised about the window mean (±5 σ); the chunk sums come
    from running sums of x, x² and i·x, made one at a time (one buffer of
    (n + 1), one axis at a time) and read at every candidate's chunk edges, so memory
    stays a few columns whatever the number of candidates.
    """
    bounds = [_hold_chunks(m, chunk) for m in masks]
    out = [{"n_holds": int(len(b[0]))} for b in bounds]
    live = [j for j, b in enumerate(bounds) if len(b[0])]
    n_all = next(iter(arrays.values())).shape[0]
    buf = np.zeros(n_all + 1)                   # the running sums (buf[0] stays 0) and a
    tmp = np.empty(n_all)                       # product, reused for every axis and sum
    ramp = np.arange(n_all, dtype=float) if n_all <= ROW_BLOCK else None   # i (short only)
    for name, x in arrays.items():
        m_all = (means or {}).get(name)
        lim = 5.0 * np.sqrt(quiet[name] / x.shape[1])
        k, n = x.shape[1], x.shape[0]
        sums = {}                               # per candidate and sum: rows of (k, m)
        pts_rows = {j: [] for j in live}        # accel hold means, one axis at a time
        for r in range(k):                      # one axis at a time: buffers of n, not k × n
            # the window mean of one column is the same line filter as on all columns
            col = x[:, r]
            m = m_all[:, r] if m_all is not None else uniform_filter1d(col, w, mode="nearest")
            xw = np.subtract(col, m)            # m + clip(x − m, ±lim), in place
            del col
            np.clip(xw, -lim, lim, out=xw)
            xw += m
            del m
            for q in ("S1", "S2", "SI"):
                if q == "S1":
                    np.cumsum(xw, out=buf[1:])
                elif q == "S2":
                    np.multiply(xw, xw, out=tmp)
                    np.cumsum(tmp, out=buf[1:])
                elif ramp is not None:          # i · x
                    np.multiply(ramp, xw, out=tmp)
                    np.cumsum(tmp, out=buf[1:])
                else:                           # i · x, block by block (no ramp array)
                    for i, j in row_blocks(n):
                        np.multiply(np.arange(i, j, dtype=float), xw[i:j], out=tmp[i:j])
                    np.cumsum(tmp, out=buf[1:])
                for j in live:
                    a_s, b_s, c0, c1 = bounds[j]
                    sums.setdefault((j, q), []).append(buf[c1] - buf[c0])
                    if q == "S1" and name == "accel":
                        pts_rows[j].append((buf[b_s] - buf[a_s]) / (b_s - a_s))
            del xw
        edge = {key: np.stack(rows, axis=1) for key, rows in sums.items()}
        if name == "accel":
            for j in live:
                out[j]["gravity_residual_ms2"] = _axis_ellipsoid_residual(
                    np.stack(pts_rows[j], axis=1))
        for j in live:
            _, _, c0, c1 = bounds[j]
            nn = (c1 - c0).astype(float)[:, None]
            sy, syy = edge[j, "S1"], edge[j, "S2"]
            ctr = (c0 + c1 - 1)[:, None] / 2.0
            suy = edge[j, "SI"] - ctr * sy
            suu = nn * (nn * nn - 1) / 12.0
            rss = syy - sy * sy / nn - suy * suy / np.maximum(suu, 1e-12)
            out[j][f"{name}_scatter"] = float(np.sum(rss) / np.sum(nn - 2) / quiet[name])
    # key order as before: n_holds, <sensor>_scatter..., gravity_residual_ms2
    order = [f"{nm}_scatter" for nm in arrays] + ["gravity_residual_ms2"]
    return [{"n_holds": o["n_holds"], **{c: o[c] for c in order if c in o}} for o in out]
