"""Accelerometer calibration from multi-orientation static samples.

Correction model (ΔT = T − t_ref_c, °C):

    f = diag(1 / (1 + s(ΔT))) · C0 · (a − b(ΔT))

a raw specific force (m/s²), f corrected specific force in the body frame,
C0 a symmetric 3×3 matrix (the body frame is, by definition, the frame in
which the correction is symmetric), b(ΔT) per-axis bias polynomial (m/s²),
s(ΔT) per-axis scale-factor change (polynomial without constant term).
Parameters are found from the gravity-magnitude constraint |f| = g over
static points (median of each hold chunk and temperature bin), every
temperature bin weighted equally, with a soft-L1 robust loss.

Methods (``method="auto"`` picks from the orientation coverage):
  symmetric     ≥ 9 distinct orientations spanning all axes: the full model;
  six_position  the ±x/±y/±z poses only: the classic six-position solution
                (bias = mean of opposite poses, matrix columns from their
                difference, made symmetric by polar decomposition);
  drift         fewer orientations: C0 = I, bias(T) = the drift of the static
                reading from its value at t_ref (one-orientation sweeps).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import polar

from . import FitError, ROW_BLOCK, qc_result
from .compiled import fma, jit, pairwise_sum
from .constants import GRAVITY
from .segmentation import run_edges, segment_medians, split_runs
from . import jsonable as _jsonable, median as _median, polyval, row_norm



@dataclass
class AccelCalibration:
    """Accelerometer correction; see module docstring for the model."""
    t_ref_c: float
    matrix: list[list[float]]                  # C0, symmetric
    bias_coeffs: list[list[float]]             # per axis, low order first (m/s²)
    scale_coeffs: list[list[float]]            # per axis, orders 1.. (1/°C, 1/°C², …)
    t_min_c: float | None = None
    t_max_c: float | None = None
    method: str = "symmetric"
    gravity: float = GRAVITY
    stats: dict[str, Any] = field(default_factory=dict)
    qc: dict[str, Any] = field(default_factory=dict)

    def correct(self, accel, temp_c=None) -> np.ndarray:
        """Raw accel (n,3) m/s² (+ temp_c (n,) °C, or one value) → body-frame specific force
        (n,3) m/s² (row by row: :func:`_corrected`)."""
        a = np.ascontiguousarray(np.atleast_2d(np.asarray(accel, float)))
        sc = np.asarray(self.scale_coeffs, float)      # s(ΔT) has no constant term
        sc = np.concatenate([np.zeros((3, 1)), sc], axis=1) if sc.size else np.zeros((3, 0))
        return _corrected(a, temperatures(temp_c, len(a), "accel"), float(self.t_ref_c),
                          *clamp_range(self.t_min_c, self.t_max_c),
                          np.ascontiguousarray(self.bias_coeffs, float),
                          np.ascontiguousarray(self.matrix, float), sc)

    def _dT(self, temp_c, n):
        if temp_c is None:
            return np.zeros(n)
        T = np.asarray(temp_c, float)
        return _delta_ts(np.ascontiguousarray(T.reshape(-1)), T.size, float(self.t_ref_c),
                         *clamp_range(self.t_min_c, self.t_max_c)).reshape(T.shape)

    def bias(self, temp_c) -> np.ndarray:
        """Bias b(T) (n,3) m/s² at the (clamped) temperatures."""
        return polyval(np.asarray(self.bias_coeffs, float), self._dT(temp_c, len(np.atleast_1d(temp_c))))

    def to_dict(self) -> dict:
        return _jsonable({"t_ref_c": float(self.t_ref_c), "matrix": self.matrix,
                          "bias_coeffs": self.bias_coeffs, "scale_coeffs": self.scale_coeffs,
                          "t_min_c": self.t_min_c, "t_max_c": self.t_max_c,
                          "method": self.method, "gravity": float(self.gravity),
                          "stats": self.stats, "qc": self.qc})

    @classmethod
    def from_dict(cls, d: dict) -> "AccelCalibration":
        return cls(t_ref_c=float(d["t_ref_c"]),
                   matrix=[[float(v) for v in r] for r in d["matrix"]],
                   bias_coeffs=[[float(v) for v in r] for r in d["bias_coeffs"]],
                   scale_coeffs=[[float(v) for v in r] for r in d["scale_coeffs"]],
                   t_min_c=None if d.get("t_min_c") is None else float(d["t_min_c"]),
                   t_max_c=None if d.get("t_max_c") is None else float(d["t_max_c"]),
                   method=str(d.get("method", "symmetric")),
                   gravity=float(d.get("gravity", GRAVITY)), stats=dict(d.get("stats", {})),
                   qc=dict(d.get("qc", {})))


def temperatures(temp_c, n: int, what: str) -> np.ndarray:
    """The (n,) temperatures [°C] a correction of n rows uses: ``temp_c`` (n values, or one
    for every row), empty for None (every row at t_ref)."""
    if temp_c is None:
        return np.zeros(0)
    T = np.asarray(temp_c, float).reshape(-1)
    if T.size == 1 and n != 1:
        T = np.full(n, float(T[0]))
    if T.size != n:
        raise ValueError(f"{what} correct: temp_c has {T.size} values for {n} samples")
    return np.ascontiguousarray(T)


def clamp_range(t_min_c, t_max_c) -> tuple[float, float]:
    """The temperatures a calibration is clamped to (None: unbounded)."""
    return (-np.inf if t_min_c is None else float(t_min_c),
            np.inf if t_max_c is None else float(t_max_c))


@jit
def _delta_t(t, t_ref, lo, hi):
    """ΔT of one temperature: t (t_ref when not finite) clamped to [lo, hi], minus t_ref
    (np.clip's comparisons: (t > lo) ? t : lo, then (t < hi) ? t : hi)."""
    if not np.isfinite(t):
        t = t_ref
    t = t if t > lo else lo
    t = t if t < hi else hi
    return t - t_ref


@jit
def _delta_ts(T, n, t_ref, lo, hi):
    """:func:`_delta_t` of each of the n temperatures T (T empty: n zeros, t_ref)."""
    out = np.zeros(n)
    if len(T):
        for i in range(n):
            out[i] = _delta_t(T[i], t_ref, lo, hi)
    return out


@jit
def _corrected(a, T, t_ref, lo, hi, bias, C, scale):
    """f = C (a − b(ΔT)) / (1 + s(ΔT)) row by row (the accelerometer's and the
    magnetometer's correction), ΔT = :func:`_delta_t` of each row's temperature T (T
    empty: 0), in numpy's float order: the polynomials by Horner's rule from zero (as
    :func:`thermocal.models.polyval`), the matrix product as numpy's matmul sums it (fused
    multiply-adds from zero; numpy's one-row product took another order, so a row's value
    no longer depends on how many rows come with it).  ``scale`` (3, k) per output axis
    with its zero constant term, or (3, 0): no scale change.  The matrix's entries are
    read once, each row's values kept in registers."""
    n = len(a)
    out = np.empty((n, 3))
    kb, ks = bias.shape[1], scale.shape[1]
    use_t = len(T) > 0
    c00, c01, c02 = C[0, 0], C[0, 1], C[0, 2]
    c10, c11, c12 = C[1, 0], C[1, 1], C[1, 2]
    c20, c21, c22 = C[2, 0], C[2, 1], C[2, 2]
    for i in range(n):
        d = _delta_t(T[i], t_ref, lo, hi) if use_t else 0.0
        b0 = b1 = b2 = 0.0
        for k in range(kb - 1, -1, -1):
            b0 = b0 * d + bias[0, k]
            b1 = b1 * d + bias[1, k]
            b2 = b2 * d + bias[2, k]
        x0, x1, x2 = a[i, 0] - b0, a[i, 1] - b1, a[i, 2] - b2
        f0 = fma(x2, c02, fma(x1, c01, fma(x0, c00, 0.0)))
        f1 = fma(x2, c12, fma(x1, c11, fma(x0, c10, 0.0)))
        f2 = fma(x2, c22, fma(x1, c21, fma(x0, c20, 0.0)))
        if ks:
            s0 = s1 = s2 = 0.0
            for k in range(ks - 1, -1, -1):
                s0 = s0 * d + scale[0, k]
                s1 = s1 * d + scale[1, k]
                s2 = s2 * d + scale[2, k]
            f0 /= s0 + 1.0
            f1 /= s1 + 1.0
            f2 /= s2 + 1.0
        out[i, 0], out[i, 1], out[i, 2] = f0, f1, f2
    return out


@jit
def _gravity_residuals(pts, Vb, Vs, sw, X, g, bo, so, prior, prior_w):
    """(|C (p − b(ΔT)) / (1 + s(ΔT))| − g) · √w over the points p for each parameter vector
    (row of X: C's six entries, b's and s's coefficients per axis), then the scale-change
    prior terms x / prior · prior_w; numpy's float order (matmul's fused multiply-adds
    from zero, einsum's (x² + z²) + y²).  ``Vb``, ``Vs``: the powers of ΔT (``np.vander``).
    Each vector's matrix entries read once, each point's values kept in registers."""
    n_p, m = X.shape[0], len(pts)
    nb = 3 * (bo + 1)
    out = np.empty((n_p, m + 3 * so))
    for p in range(n_p):
        c00, c11, c22 = X[p, 0], X[p, 1], X[p, 2]
        c01, c02, c12 = X[p, 3], X[p, 4], X[p, 5]
        for i in range(m):
            b0 = b1 = b2 = 0.0
            for k in range(bo + 1):
                v = Vb[i, k]
                b0 = fma(v, X[p, 6 + k], b0)
                b1 = fma(v, X[p, 6 + (bo + 1) + k], b1)
                b2 = fma(v, X[p, 6 + 2 * (bo + 1) + k], b2)
            x0, x1, x2 = pts[i, 0] - b0, pts[i, 1] - b1, pts[i, 2] - b2
            f0 = fma(x2, c02, fma(x1, c01, fma(x0, c00, 0.0)))    # C symmetric
            f1 = fma(x2, c12, fma(x1, c11, fma(x0, c01, 0.0)))
            f2 = fma(x2, c22, fma(x1, c12, fma(x0, c02, 0.0)))
            if so:
                s0 = s1 = s2 = 0.0
                for k in range(so):
                    v = Vs[i, k]
                    s0 = fma(v, X[p, 6 + nb + k], s0)
                    s1 = fma(v, X[p, 6 + nb + so + k], s1)
                    s2 = fma(v, X[p, 6 + nb + 2 * so + k], s2)
                f0 = f0 / (1 + s0)
                f1 = f1 / (1 + s1)
                f2 = f2 / (1 + s2)
            out[p, i] = (np.sqrt((f0 * f0 + f2 * f2) + f1 * f1) - g) * sw[i]
        for t in range(3 * so):
            out[p, m + t] = X[p, 6 + nb + t] / prior * prior_w
    return out


def static_points(accel, temp_c, mask, *, bin_c: float = 1.0, max_chunk: int = 500,
                  min_count: int = 5):
    """Median accel (m, 3), median temperature (m,) and sample count per hold chunk.

    A chunk is at most ``max_chunk`` samples of one static run (``bin_c`` kept
    for interface compatibility).
    """
    a = np.asarray(accel, float)
    T = None if temp_c is None else np.asarray(temp_c, float)
    lo, hi = split_runs(*run_edges(mask), max_chunk)     # chunks of <= max_chunk samples
    c0, c1 = lo.astype(int), hi.astype(int)
    keep = c1 - c0 >= min_count
    c0, c1 = c0[keep], c1[keep]
    pts = segment_medians(a, c0, c1)
    tp = np.full(len(c0), np.nan) if T is None else segment_medians(T, c0, c1)
    return pts.reshape(-1, 3), tp, c1 - c0


def _orientations(points: np.ndarray, tol_deg: float = 10.0):
    """Greedy clustering of point directions; returns cluster centres (unit vectors), labels.

    In order: each point joins the first earlier centre within ``tol_deg``, else starts
    a new one (:func:`_greedy_clusters`)."""
    u = np.ascontiguousarray(points / row_norm(points)[:, None])
    lab, first = _greedy_clusters(u, float(np.cos(np.deg2rad(tol_deg))))
    return np.take(u, first, axis=0).reshape(-1, 3), lab


@jit
def _greedy_clusters(u, ct):
    """Labels of the unit vectors u (n, 3) and each cluster's first member: a centre takes
    every still free vector whose cosine to it exceeds ``ct``, then the next free vector
    starts a centre.  The cosines as numpy's ``u[free] @ centre`` summed them (the
    matrix-vector product's order; one row: the dot product's)."""
    n = len(u)
    lab = np.full(n, -1, np.int64)
    first = np.empty(n, np.int64)
    free = np.arange(n)
    n_free, j = n, 0
    while n_free:
        k = free[0]
        first[j] = k
        lab[k] = j
        c0, c1, c2 = u[k, 0], u[k, 1], u[k, 2]
        kept = 0
        for q in range(1, n_free):
            i = free[q]
            if n_free - 1 == 1:
                c = fma(u[i, 2], c2, fma(u[i, 1], c1, u[i, 0] * c0))
            else:
                c = fma(u[i, 2], c2, fma(u[i, 0], c0, u[i, 1] * c1))
            if c > ct:
                lab[i] = j
            else:
                free[kept] = i
                kept += 1
        n_free = kept
        j += 1
    return lab, first[:j]


def _is_six_position(centres: np.ndarray) -> bool:
    if len(centres) < 6:
        return False
    for k in range(3):
        for sgn in (1, -1):
            if not np.any(sgn * centres[:, k] > np.cos(np.deg2rad(20))):
                return False
    return True


def _sym_from6(p):
    return np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])


def fit_accel(accel, temp_c=None, static_mask=None, *, t_ref_c: float = 25.0,
              bias_order: int = 2, scale_order: int = 1, method: str = "auto",
              bin_c: float = 1.0, min_span_c: float = 5.0, gravity: float = GRAVITY,
              scale_tc_prior: float = 3e-4, prior_gain: float = 0.2,
              min_points: int = 12, limits: dict | None = None) -> AccelCalibration:
    """Fit the accelerometer correction from static samples.

    accel (n,3) m/s²; temp_c (n,) °C or None (no temperature terms); static_mask
    (n,) bool (all samples when None); bias_order / scale_order: temperature
    orders (reduced when the span < min_span_c × order); scale_tc_prior: 1-σ
    prior on scale-change coefficients (1/°C), used only where data are silent;
    prior_gain: its weight, 1 = as strong as the whole point set off by one noise σ;
    limits: see :func:`check_accel_limits` (result in ``qc``).
    """
    a = np.asarray(accel, float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise FitError("accel fit: accel must be (n, 3) m/s² (accel_x/y/z columns)")
    n = len(a)
    a = np.ascontiguousarray(a)
    T = None if temp_c is None else np.ascontiguousarray(temp_c, float)
    sel = np.zeros(0, bool) if static_mask is None else np.ascontiguousarray(static_mask, bool)
    mask, norms, n_low, hi, lo, first, t_seen = _static_rows(
        a, np.zeros(0) if T is None else T, sel, MIN_STATIC_NORM)
    if T is not None and not t_seen:            # no finite temperature: fitted without
        T = None
        mask, norms, n_low, hi, lo, first, _ = _static_rows(a, np.zeros(0), sel,
                                                            MIN_STATIC_NORM)
    if len(norms) < 50:
        raise FitError(f"accel fit: only {len(norms)} static samples; need at least 50 "
                       "(record static holds)")
    for k, name in enumerate("xyz"):           # static values, one axis at a time
        if hi[k] == lo[k]:
            raise FitError(f"accel fit: axis {name} is stuck at {first[k]:.6g} m/s² "
                           "(constant output); check the sensor")
    h = len(norms) // 2          # the median is below the limit when more than h norms
    if n_low > h or (n_low == h and len(norms) % 2 == 0):   # are (equal h, even: maybe)
        med = _median(norms)
        if med < MIN_STATIC_NORM:
            raise FitError(f"accel fit: static |accel| is {med:.3g}; expected about 9.81 "
                           "m/s² (is the accelerometer in g? convert to m/s²)")
    del norms
    pts, tp, cnt = static_points(a, T, mask, bin_c=bin_c)
    if len(pts) < 1:
        raise FitError("accel fit: no static chunk of at least 5 samples; record static holds")
    span = 0.0 if T is None else float(np.ptp(tp))
    bo = 0 if T is None else int(min(bias_order, span // min_span_c))
    so = 0 if T is None else int(min(scale_order, span // min_span_c))
    centres, lab = _orientations(pts)
    ev = np.linalg.eigvalsh(centres.T @ centres / max(len(centres), 1))
    spread = float(ev[0] / max(ev[-1], 1e-12))
    if method == "auto":
        if len(centres) >= 9 and spread > 0.05 and len(pts) >= min_points:
            method = "symmetric"
        elif _is_six_position(centres):
            method = "six_position"
        else:
            method = "drift"
    t_min = None if T is None else float(np.min(tp))
    t_max = None if T is None else float(np.max(tp))
    dT = np.zeros(len(pts)) if T is None else tp - t_ref_c
    # even weighting over temperature: each 1-°C bin carries the same total weight
    if T is None:
        w = np.ones(len(pts))
    else:
        bi = np.floor(tp / max(bin_c, 1e-9)).astype(int)
        _, inv, counts = np.unique(bi, return_inverse=True, return_counts=True)
        w = 1.0 / counts[inv]
        w = w / w.mean()
    info: dict[str, Any] = {"n_points": int(len(pts)), "n_orientations": int(len(centres)),
                            "orientation_spread": spread, "bias_order": bo, "scale_order": so,
                            "span_c": span}
    if method == "symmetric":
        cal = _fit_symmetric(pts, dT, w, bo, so, t_ref_c, gravity, scale_tc_prior, prior_gain)
    elif method == "six_position":
        cal = _fit_six(pts, lab, centres, gravity, t_ref_c)
        so = 0
    elif method == "drift":
        cal = _fit_drift(pts, dT, w, bo, t_ref_c, gravity)
        info["note"] = ("too few orientations for scale/cross-axis (needs >= 9 spanning all "
                        "axes or the six poses); bias drift only")
    else:
        raise FitError(f"accel fit: method '{method}' unknown; use auto, symmetric, "
                       "six_position or drift")
    cal.t_min_c, cal.t_max_c = t_min, t_max
    cal.method = method
    cal.gravity = gravity
    f = cal.correct(pts, None if T is None else tp)
    res = row_norm(f) - gravity
    bias_tc = [row[1] if len(row) > 1 else 0.0 for row in cal.bias_coeffs]
    info.update({"gravity_residual_rms": float(np.sqrt(np.mean(res ** 2))),
                 "gravity_residual_max": float(np.max(np.abs(res))),
                 "bias_tempco_mg_per_c": (np.array(bias_tc) * 1000 / GRAVITY).tolist(),
                 "scale_tempco_ppm_per_c": [1e6 * (r[0] if r else 0.0) for r in cal.scale_coeffs]})
    cal.stats = _jsonable({**info, **cal.stats})
    cal.qc = _jsonable(check_accel_limits(cal, limits or {}))
    return cal


MIN_STATIC_NORM = 3.0    # m/s²: a median static |a| below it is an accelerometer in g


@jit
def _static_rows(a, T, sel, low):
    """The rows the accelerometer fit uses — in ``sel`` (empty: every row), every value
    finite, the temperature too (``T`` empty: none) — and of those: |a| ((x² + y²) + z², as
    row_norm), how many are below ``low``, each axis's largest, smallest and first value;
    and whether any temperature (of every row) is finite.  A value is finite when
    value · 0 is 0 (inf and NaN give NaN): no branch per value."""
    n = len(a)
    keep = np.empty(n, np.bool_)
    norms = np.empty(n)
    use_sel, use_t = len(sel) > 0, len(T) > 0
    hi0 = hi1 = hi2 = -np.inf
    lo0 = lo1 = lo2 = np.inf
    first = np.zeros(3)
    k = n_low = t_finite = 0
    for i in range(n):
        x, y, z = a[i, 0], a[i, 1], a[i, 2]
        e = (x * 0.0 + y * 0.0) + z * 0.0
        if use_t:
            et = T[i] * 0.0
            t_finite += et == 0.0
            e += et
        ok = e == 0.0 and (not use_sel or sel[i])
        keep[i] = ok
        if not ok:
            continue
        if k == 0:
            first[0], first[1], first[2] = x, y, z
        hi0, hi1, hi2 = max(hi0, x), max(hi1, y), max(hi2, z)
        lo0, lo1, lo2 = min(lo0, x), min(lo1, y), min(lo2, z)
        v = np.sqrt((x * x + y * y) + z * z)
        norms[k] = v
        n_low += v < low
        k += 1
    return (keep, norms[:k], n_low, np.array([hi0, hi1, hi2]), np.array([lo0, lo1, lo2]),
            first, t_finite > 0)


def check_accel_limits(cal: AccelCalibration, limits: dict) -> dict:
    """Pass/fail against limits with written reasons.

    Keys (optional): gravity_residual_rms, gravity_residual_max (m/s²),
    bias_tempco_mg_per_c (per axis, |value|), scale_tempco_ppm_per_c (per axis).
    """
    st = cal.stats
    reasons = []
    for key in ("gravity_residual_rms", "gravity_residual_max"):
        lim = limits.get(key)
        if lim is not None and st.get(key) is not None and st[key] > float(lim):
            reasons.append(f"{key.replace('_', ' ')} {st[key]:.3g} m/s² exceeds limit "
                           f"{float(lim):.3g}")
    for key, unit in (("bias_tempco_mg_per_c", "mg/°C"), ("scale_tempco_ppm_per_c", "ppm/°C")):
        lim = limits.get(key)
        if lim is None:
            continue
        for ax, v in zip("xyz", st.get(key, [])):
            if abs(v) > float(lim):
                reasons.append(f"axis {ax}: {key.split('_per')[0].replace('_', ' ')} "
                               f"{abs(v):.3g} {unit} exceeds limit {float(lim):.3g}")
    return qc_result(reasons, limits=dict(limits), method=cal.method)


def _fit_symmetric(pts, dT, w, bo, so, t_ref_c, g, prior, prior_gain):
    nb, ns = 3 * (bo + 1), 3 * so
    scale0 = g / np.median(row_norm(pts))
    x0 = np.concatenate([[scale0] * 3, [0.0] * 3, np.zeros(nb), np.zeros(ns)])
    sw = np.sqrt(w)
    # the robust loss scale is set from a first pass; the scale-change prior then counts
    # like prior_gain × the whole point set deviating by one noise sigma per prior sigma
    noise = 0.01
    prior_w = [1e6]

    def unpack(x):
        C = _sym_from6(x[:6])
        b = x[6:6 + nb].reshape(3, bo + 1)
        s = x[6 + nb:].reshape(3, so) if so else np.zeros((3, 0))
        return C, b, s

    Vb = np.vander(dT, bo + 1, increasing=True)                        # (m, bo+1)
    Vs = np.ascontiguousarray(np.vander(dT, so + 1, increasing=True)[:, 1:])   # (m, so)
    pts_c = np.ascontiguousarray(pts, float)

    def resid_many(X):
        """The residuals of each parameter vector (row of X) at once: (P, n_residuals)."""
        return _gravity_residuals(pts_c, Vb, Vs, sw, np.ascontiguousarray(X, float), g, bo,
                                  so, prior, prior_w[0])

    x, fun, _ = _robust_lm(resid_many, x0, f_scale=3 * noise, n_data=len(pts), max_iter=15)
    r0 = fun[:len(pts)]
    noise = max(1e-4, 1.4826 * float(np.median(np.abs(r0 - np.median(r0)))))
    prior_w[0] = noise * np.sqrt(len(pts)) * prior_gain
    x, fun, jac = _robust_lm(resid_many, x, f_scale=3 * noise, n_data=len(pts))
    C, b, s = unpack(x)
    stats = {}
    try:
        J = jac
        dof = max(1, len(pts) - len(x))
        s2 = float(np.sum(fun[:len(pts)] ** 2) / dof)
        cov = s2 * np.linalg.pinv(J.T @ J)
        se = np.sqrt(np.clip(np.diag(cov), 0, None))
        stats["bias_coeff_se"] = se[6:6 + nb].reshape(3, bo + 1).tolist()
        stats["matrix_se"] = _sym_from6(se[:6]).tolist()
        if so:
            stats["scale_coeff_se"] = se[6 + nb:].reshape(3, so).tolist()
    except Exception:  # noqa: BLE001 - statistics are optional
        pass
    return AccelCalibration(t_ref_c=float(t_ref_c), matrix=C.tolist(), bias_coeffs=b.tolist(),
                            scale_coeffs=s.tolist(), stats=stats)


def _robust_lm(fun_many, x0, *, f_scale: float, n_data: int, max_iter: int = 40,
               tol: float = 1e-9):
    """Levenberg–Marquardt with soft-L1 IRLS weights on the first ``n_data`` residuals.

    ``fun_many(X)``: the residuals of each row of X (parameter vectors), so the
    forward-difference Jacobian's perturbed vectors are one evaluation.  Returns x, the
    residuals at x and the (unweighted) forward-difference Jacobian.
    """
    x = np.asarray(x0, float).copy()
    lam = 1e-3

    def fun(x):
        return fun_many(x[None])[0]

    def cost_w(r):
        return _soft_l1_cost(r, n_data, f_scale, 2 * f_scale ** 2)

    r = fun(x)
    cost, sw = cost_w(r)
    J = None
    for _ in range(max_iter):
        h = 1e-7 * np.maximum(1.0, np.abs(x))
        X = np.tile(x, (len(x), 1))
        X[np.arange(len(x)), np.arange(len(x))] += h
        J, d, H, gr = _lm_system(fun_many(X), r, h, sw)
        improved = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(H + lam * np.eye(len(x)), gr) / d
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            xn = x + step
            rn = fun(xn)
            cn, swn = cost_w(rn)
            if cn < cost:
                improved = True
                x, r, sw = xn, rn, swn
                rel = (cost - cn) / max(cost, 1e-300)
                cost = cn
                lam = max(lam / 10, 1e-12)
                break
            lam *= 10
        if not improved or rel < tol:
            break
    return x, r, J


@jit
def _soft_l1_cost(r, n_data, f_scale, c2):
    """Soft-L1 cost Σ c2 (√(1 + z) − 1), z = (r / f_scale)², over the first ``n_data``
    residuals plus Σ r² over the rest (``c2`` = 2 f_scale²), and the IRLS weights
    (1 + z)^(-1/4); the sums in numpy's pairwise order."""
    rho = np.empty(n_data)
    sw = np.empty(n_data)
    for i in range(n_data):
        q = r[i] / f_scale
        z = q * q
        rho[i] = c2 * (np.sqrt(1 + z) - 1)
        sw[i] = 1.0 / np.sqrt(np.sqrt(1 + z))
    rest = np.empty(len(r) - n_data)
    for i in range(len(rest)):
        rest[i] = r[n_data + i] * r[n_data + i]
    return pairwise_sum(rho, 0, n_data) + pairwise_sum(rest, 0, len(rest)), sw


@jit
def _lm_system(F, r, h, sw):
    """One LM iteration's linear system from the perturbed residuals F (parameters ×
    residuals): the forward-difference Jacobian J[i, p] = (F[p, i] − r[i]) / h[p] (C
    order), the rows weighted by ``sw`` (1 past it: the prior terms), the columns scaled
    to unit length, d = |weighted column| + 1e-300, and the normal equations H = Jsᵀ Js,
    g = Jsᵀ (r · weight).  Sums over the residuals in order, as numpy's axis-0 sum and
    einsum add them."""
    k, m = F.shape
    J, Js = np.empty((m, k)), np.empty((m, k))
    rw = np.empty(m)
    d = np.zeros(k)
    for i in range(m):
        wi = sw[i] if i < len(sw) else 1.0
        rw[i] = r[i] * wi
        for p in range(k):
            J[i, p] = (F[p, i] - r[i]) / h[p]
            Js[i, p] = J[i, p] * wi
            d[p] += Js[i, p] * Js[i, p]
    for p in range(k):
        d[p] = np.sqrt(d[p]) + 1e-300
    H, g = np.zeros((k, k)), np.zeros(k)
    for i in range(m):
        for p in range(k):
            Js[i, p] /= d[p]
        for p in range(k):
            g[p] += Js[i, p] * rw[i]
            for q in range(p, k):
                H[p, q] += Js[i, p] * Js[i, q]
    for p in range(k):
        for q in range(p):
            H[p, q] = H[q, p]
    return J, d, H, g


def _fit_six(pts, lab, centres, g, t_ref_c):
    """Six-position: opposite poses give bias and the raw→true matrix; symmetric via polar."""
    means = np.array([np.median(pts[lab == j], axis=0) for j in range(len(centres))])
    M = np.zeros((3, 3))
    b = np.zeros(3)
    for k in range(3):
        jp = int(np.argmax(centres[:, k]))
        ja = int(np.argmin(centres[:, k]))
        M[:, k] = (means[jp] - means[ja]) / (2 * g)
        b += (means[jp] + means[ja]) / 2 / 3
    # raw = M f + b; M = U P (polar, P symmetric) -> body frame correction P^-1
    _, P = polar(M, side="left")  # M = P U with P symmetric positive
    C = np.linalg.inv(P)
    C = (C + C.T) / 2
    return AccelCalibration(t_ref_c=float(t_ref_c), matrix=C.tolist(),
                            bias_coeffs=[[float(v)] for v in b], scale_coeffs=[[], [], []],
                            stats={"raw_matrix": M.tolist()})


def _fit_drift(pts, dT, w, bo, t_ref_c, g):
    """One orientation: bias(T) = reading drift, absolute bias along the reading's direction."""
    X = np.vander(dT, bo + 1, increasing=True)
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(X * sw[:, None], pts * sw[:, None], rcond=None)   # (p, 3)
    a_ref = coef[0]
    f0 = g * a_ref / np.linalg.norm(a_ref)
    coef[0] = a_ref - f0
    return AccelCalibration(t_ref_c=float(t_ref_c), matrix=np.eye(3).tolist(),
                            bias_coeffs=coef.T.tolist(), scale_coeffs=[[], [], []])


# ============================================================================ quasi-static
QUASI_STATIC = {"norm_tol_frac": 0.03, "max_turn_rad_s": 3.0, "max_gyro_rad_s": 3.0}


def quasi_static_mask(time_s, accel, gyro=None, *, gravity: float | None = None,
                      norm_tol_frac: float = QUASI_STATIC["norm_tol_frac"],
                      max_turn_rad_s: float = QUASI_STATIC["max_turn_rad_s"],
                      max_gyro_rad_s: float = QUASI_STATIC["max_gyro_rad_s"]) -> dict:
    """Samples where a hand-turned unit's accelerometer reads gravity.

    Kept: |a| within ``norm_tol_frac`` of gravity (the median |a| when ``gravity``
    is None: the accelerometer may not be calibrated yet), the gravity direction
    turning slower than ``max_turn_rad_s`` between neighbouring samples and,
    with a gyro, |ω| below ``max_gyro_rad_s``.  Returns {"mask", "n_kept",
    "criteria"}.
    """
    a = np.ascontiguousarray(accel, float)
    t = np.ascontiguousarray(time_s, float)
    n = len(a)
    nrm, ok_norms, cos, dt = _neighbour_cosines(a, t)
    g = _median(ok_norms) if gravity is None and len(ok_norms) else \
        float(gravity or GRAVITY)           # (models.median: np.median's value, faster)
    ang = np.arccos(np.clip(cos, -1, 1)) / dt    # numpy's arccos (its SIMD one, not libm's)
    w = np.zeros((0, 3)) if gyro is None else np.ascontiguousarray(gyro, float)
    keep = _quasi_static_keep(nrm, ang, g, norm_tol_frac * g, max_turn_rad_s, w,
                              max_gyro_rad_s)
    crit = {"gravity": g, "norm_tol_frac": norm_tol_frac, "max_turn_rad_s": max_turn_rad_s}
    if gyro is not None:
        crit["max_gyro_rad_s"] = max_gyro_rad_s
    return {"mask": keep, "n_kept": int(np.count_nonzero(keep)), "n_samples": int(n),
            "criteria": crit}


@jit
def _neighbour_cosines(a, t):
    """|a| of every row (the norm's sum (x² + y²) + z²), the norms that are finite and > 0,
    the cosine between neighbouring rows' directions ((x + y) + z of the products; NaN
    next to a row without a direction) and the time steps (at least 1e-9 s; NaN stays)."""
    n = len(a)
    nrm, ok_norms = np.empty(n), np.empty(n)
    cos, dt = np.empty(max(n - 1, 0)), np.empty(max(n - 1, 0))
    k = 0
    p0 = p1 = p2 = 0.0
    for i in range(n):
        x, y, z = a[i, 0], a[i, 1], a[i, 2]
        v = np.sqrt((x * x + y * y) + z * z)
        nrm[i] = v
        if np.isfinite(v) and v > 0:
            ok_norms[k] = v
            k += 1
            u0, u1, u2 = x / v, y / v, z / v
        else:
            u0 = u1 = u2 = np.nan
        if i:
            cos[i - 1] = (u0 * p0 + u1 * p1) + u2 * p2
            d = t[i] - t[i - 1]
            dt[i - 1] = d if (d > 1e-9 or np.isnan(d)) else 1e-9
        p0, p1, p2 = u0, u1, u2
    return nrm, ok_norms[:k], cos, dt


@jit
def _quasi_static_keep(nrm, ang, g, tol, max_turn, gyro, max_gyro):
    """The quasi-static rows: |a| finite, > 0 and within ``tol`` of g; the faster of the
    turn rates ``ang`` to and from the neighbours (non-finite: inf) at most ``max_turn``;
    |ω| (``gyro`` rows; none: not checked) finite and at most ``max_gyro``."""
    n = len(nrm)
    keep = np.empty(n, np.bool_)
    for i in range(n):
        v = nrm[i]
        ok = np.isfinite(v) and v > 0 and abs(v - g) <= tol
        turn = np.inf
        if n > 1:
            before = ang[i - 1] if i else -np.inf
            after = ang[i] if i < n - 1 else -np.inf
            if i and not np.isfinite(before):
                before = np.inf
            if i < n - 1 and not np.isfinite(after):
                after = np.inf
            turn = max(before, after)
        ok = ok and turn <= max_turn
        if len(gyro):
            x, y, z = gyro[i, 0], gyro[i, 1], gyro[i, 2]
            w = np.sqrt((x * x + y * y) + z * z)
            ok = ok and np.isfinite(w) and w <= max_gyro
        keep[i] = ok
    return keep


def gravity_spread_deg(accel, mask=None) -> float:
    """Largest angle (°) of the accelerometer directions from their mean direction, over
    the rows with every value finite (``mask``: of those, only its rows); 0 without any.
    Used for the hand-turned check, the attitude spread of shots and the orientation
    check before a magnetometer fit."""
    a = np.ascontiguousarray(accel, float)
    sel = np.zeros(0, bool) if mask is None else np.ascontiguousarray(mask, bool)
    cmin = _smallest_cosine_to_mean(a, sel)
    return 0.0 if np.isnan(cmin) else float(np.degrees(np.arccos(np.clip(cmin, -1, 1))))


@jit
def _row_direction(a, i):
    """Whether row ``i`` is finite, and its direction a / max(|a|, 1e-300)."""
    x, y, z = a[i, 0], a[i, 1], a[i, 2]
    if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
        return False, 0.0, 0.0, 0.0
    den = max(np.sqrt((x * x + y * y) + z * z), 1e-300)
    return True, x / den, y / den, z / den


@jit
def _smallest_cosine_to_mean(a, mask):
    """The smallest cosine between a row's direction and the rows' mean direction (the
    largest angle: arccos decreases), over the finite rows (and ``mask``, unless empty);
    NaN without rows.  numpy's order: the directions a / max(|a|, 1e-300) summed row
    after row, the mean over its norm (a dot product's fused multiply-adds) at least
    1e-12, the cosines as the matrix-vector product sums them (y, then x, then z).
    The directions of the first ``ROW_BLOCK`` rows used are kept for the cosines, those
    of later rows made again from the rows (the same operations, so the same values):
    no (3, n) array of them for a long recording (120 MB at 5 M rows)."""
    use_mask = len(mask) > 0
    u = np.empty((3, min(len(a), ROW_BLOCK)))   # the first rows' directions, by column
    s0 = s1 = s2 = 0.0
    count = 0
    rest = len(a)                     # the row after the last direction kept
    for i in range(len(a)):
        if use_mask and not mask[i]:
            continue
        ok, u0, u1, u2 = _row_direction(a, i)
        if not ok:
            continue
        if count < ROW_BLOCK:
            u[0, count], u[1, count], u[2, count] = u0, u1, u2
            if count == ROW_BLOCK - 1:
                rest = i + 1
        s0 += u0
        s1 += u1
        s2 += u2
        count += 1
    if count == 0:
        return np.nan
    m0, m1, m2 = s0 / count, s1 / count, s2 / count
    nm = max(np.sqrt(fma(m2, m2, fma(m1, m1, m0 * m0))), 1e-12)
    m0, m1, m2 = m0 / nm, m1 / nm, m2 / nm
    cmin = np.inf
    for i in range(min(count, ROW_BLOCK)):
        c = fma(u[2, i], m2, fma(u[0, i], m0, u[1, i] * m1))
        if c < cmin:
            cmin = c
    for i in range(rest, len(a)):
        if use_mask and not mask[i]:
            continue
        ok, u0, u1, u2 = _row_direction(a, i)
        if not ok:
            continue
        c = fma(u2, m2, fma(u0, m0, u1 * m1))
        if c < cmin:
            cmin = c
    return cmin


def fit_accel_points(accel, *, t_ref_c: float = 25.0, gravity: float = GRAVITY,
                     max_residual_frac: float = 0.04,
                     min_spread_deg: float = 60.0) -> AccelCalibration:
    """Accelerometer from a few static points (shots): ellipsoid-specific fit, |a| = g.

    For recordings whose rows are averaged static shots or quasi-static samples
    of a hand-turned unit (too few holds for :func:`fit_accel`): offsets +
    symmetric matrix, no temperature terms.  The residual limit allows for the
    hand's linear acceleration."""
    from .magnetic import fit_ellipsoid_dls

    a = np.asarray(accel, float)
    a = a[np.all(np.isfinite(a), axis=1)]
    if len(a) < 10:
        raise FitError(f"accel fit: only {len(a)} static shots; need at least 10 in many "
                       "attitudes")
    spread = gravity_spread_deg(a)
    if spread < min_spread_deg:
        raise FitError(f"accel fit: the gravity direction stays within {spread:.1f}° of its "
                       f"mean over {len(a)} points; turn the unit through many attitudes")
    c, T = fit_ellipsoid_dls(a)
    M = T * gravity
    f = np.linalg.norm((a - c) @ M.T, axis=1)
    rf = float(np.sqrt(np.mean((f - gravity) ** 2)) / gravity)
    qc = {"pass": rf <= max_residual_frac, "reasons": [] if rf <= max_residual_frac else
          [f"gravity residual {100 * rf:.2f}% of g over the points (> {100 * max_residual_frac:g}%):"
           " turn the unit more smoothly, or pause at several attitudes"]}
    return AccelCalibration(t_ref_c=float(t_ref_c), matrix=M.tolist(),
                            bias_coeffs=[[float(v)] for v in c], scale_coeffs=[[], [], []],
                            method="ellipsoid_points", gravity=gravity,
                            stats={"n_points": int(len(a)), "gravity_residual_frac": rf}, qc=qc)
