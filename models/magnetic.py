"""Magnetometer calibration: hard and soft iron, alignment to the accelerometer, temperature.

Model (ΔT = T − t_ref_c, clamped to the fitted temperature range)::

    b_body = A (m − h(ΔT)) / (1 + s ΔT)        h(ΔT) = h0 + h1 ΔT + …

``m`` raw magnetometer (n,3) in its own axes [µT or counts], ``b_body`` the
corrected field in the accelerometer (body) frame [same unit], scaled so that
|det A| = 1: |b_body| is then the field magnitude seen (``field_ut``, the
radius of the equal-volume sphere).  Magnitude-only fits cannot see a rotation
of A, so their A is symmetric (nearest the raw axes); the accelerometer-aided
fits recover the full A (12 parameters: matrix + offsets) from the constant
angle between field and gravity.

Methods (``method=``):

``hard_iron``      offsets + radius: linear sphere fit refined geometrically (4).
``classic``        Marchent & Foster quadric Ax²+…+Iz = 1, centre, eigen step;
                   hyperboloid solutions are refused (9).
``ellipsoid_dls``  ellipsoid-specific direct least squares (Li & Griffiths 2004,
                   constraint 4J − I² = 1); always an ellipsoid (9).
``iterative9``     Levenberg–Marquardt on offsets + symmetric matrix (9).
``iterative12``    LM on offsets + full matrix, magnitude only (rotation gauge
                   unobservable: stays at the symmetric start; reported).
``accel_dot``      LM, 12 parameters, magnitude + constant dot product with
                   gravity (Gnepf & Weilenmann), jointly (needs accel_body).
``accel_cross``    same with constant |b × g| instead of the dot product.
``accel_det``      same with constant det[b, g, b×g] (= |b × g|²).
``planar2d``       data in one plane (turned level only): 2-D hard + soft iron in
                   that plane; headings valid only with the unit in that plane.
``linearised``     the on-board fit (models/linearised.py): 12 with accel_body, else 9.
``auto``           accel_dot when accel_body is given, else the magnitude-only model
                   with the lowest BIC (hard_iron, iterative9, ellipsoid_dls).

The iterative methods also fit offsets(T) and the sensitivity s jointly when
``temp_c`` spans at least ``min_temp_span_c`` (``temp_model="auto"``; "none",
"offset", "offset+sens" force it); the offset order is 1…``max_offset_order``
chosen by BIC (``offset_order="auto"``) or fixed.  Accelerometer-aided fits use
the mean of each static run (``static_mask``), constraint residuals are angles
of b̂ weighted against the magnitude residuals by their own scatter.
``qc`` = {"pass", "reasons", "warnings", "checks"} (:func:`thermocal.models.qc_result`).
Pure numerics: no I/O.
"""
from __future__ import annotations

import functools
import itertools
import math
import time
from dataclasses import dataclass, field, asdict, replace
from typing import Any

import numpy as np

from . import FitError, jsonable as _jsonable, median as _median, polyval as _poly_eval, qc_result
from .accel import _corrected, _delta_ts, clamp_range, temperatures
from .compiled import fma, jit, pairwise_sum
from .heading import tilt_compensated_heading, wrap180
from .segmentation import run_edges, split_runs

METHODS = ("hard_iron", "classic", "ellipsoid_dls", "iterative9", "iterative12",
           "accel_dot", "accel_cross", "accel_det", "planar2d", "linearised")
ACCEL_METHODS = ("accel_dot", "accel_cross", "accel_det")
TEMP_MODELS = ("auto", "none", "offset", "offset+sens")   # the temp_model choices
FORMAT = "thermocal.mag-calibration"
VERSION = 1

DEFAULT_LIMITS = {
    "field_min_ut": 15.0, "field_max_ut": 80.0,   # Earth field 22–67 µT
    "offset_max_ut": 1000.0,
    "condition_max": 2.0,                          # cond(A)
    "sv_min": 0.5, "sv_max": 2.0,                  # singular values of A (|det A| = 1)
    "residual_max_frac": 0.02,                     # RMS |b| residual / field
    "dip_std_max_deg": 1.0,                        # over static holds / shots
    "dip_std_max_deg_moving": 4.0,                 # over quasi-static samples (hand-turned)
    "coverage_min": 0.25,                          # fraction of sphere cells seen
    "field_expected_tol_frac": 0.10,               # |found − expected| / expected (WMM)
    "dip_expected_tol_deg": 3.0,                   # |dip − expected dip|
}
NOMINAL_FIELD_UT = 50.0     # scale-unknown counts without an expected field: normalised to this


# ============================================================================ result
@dataclass
class MagCalibration:
    """Magnetometer calibration (see module docstring for the model and units)."""
    method: str
    matrix: list                      # A, 3×3, raw axes → body frame, |det| = 1
    offset_poly: list                 # 3 × (order+1): h per axis [µT], low order first in ΔT
    sens_tc_per_c: float = 0.0        # s [1/°C]
    t_ref_c: float = 25.0
    t_min_c: float | None = None      # fitted temperature range (ΔT clamped to it)
    t_max_c: float | None = None
    field_ut: float = float("nan")
    dip_deg: float | None = None      # field below horizontal, down positive
    axis_map: str | None = None       # nearest signed permutation raw → body, e.g. "+X+Y-Z"
    residual_rms_ut: float = float("nan")
    coverage: dict = field(default_factory=dict)
    qc: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ apply
    def _dT(self, temp_c, n: int) -> np.ndarray:
        return _delta_ts(temperatures(temp_c, n, "mag"), n, float(self.t_ref_c),
                         *clamp_range(self.t_min_c, self.t_max_c))

    def offsets(self, temp_c=None, n: int | None = None) -> np.ndarray:
        """Hard-iron offsets h (n,3) [µT] at ``temp_c`` (t_ref when None)."""
        n = n if n is not None else (1 if temp_c is None else np.asarray(temp_c).size)
        return _poly_eval(np.asarray(self.offset_poly, float), self._dT(temp_c, n))

    def correct(self, mag: np.ndarray, temp_c=None) -> np.ndarray:
        """Raw mag (n,3) → field (n,3) in the body frame [µT]; temp_c (n,) °C or None (= t_ref)."""
        m = np.ascontiguousarray(_as_n3(mag, "mag"))
        s = float(self.sens_tc_per_c)       # 1 + s ΔT: the polynomial [0, s] per axis
        scale = np.array([[0.0, s]] * 3) if s else np.zeros((3, 0))
        return _corrected(m, temperatures(temp_c, len(m), "mag"), float(self.t_ref_c),
                          *clamp_range(self.t_min_c, self.t_max_c),
                          np.ascontiguousarray(self.offset_poly, float),
                          np.ascontiguousarray(self.matrix, float), scale)

    def raw_from_body(self, b_body: np.ndarray, temp_c=None) -> np.ndarray:
        """Inverse of :meth:`correct`: body field (n,3) → raw readings (n,3)."""
        b = _as_n3(b_body, "b_body")
        dT = self._dT(temp_c, len(b))
        v = (b * (1.0 + self.sens_tc_per_c * dT)[:, None]) @ np.linalg.inv(
            np.asarray(self.matrix, float)).T
        return v + _poly_eval(np.asarray(self.offset_poly, float), dT)

    # ------------------------------------------------------------------ serialise
    def to_dict(self) -> dict:
        d = _jsonable(asdict(self))
        d["format"], d["version"] = FORMAT, VERSION
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MagCalibration":
        if d.get("format", FORMAT) != FORMAT:
            raise ValueError(f"mag calibration: format '{d.get('format')}' is not {FORMAT}")
        if int(d.get("version", VERSION)) > VERSION:
            raise ValueError(f"mag calibration: version {d.get('version')} is newer than "
                             f"{VERSION}; upgrade thermocal")
        keys = cls.__dataclass_fields__.keys()
        kw = {k: v for k, v in d.items() if k in keys}
        for k in ("field_ut", "residual_rms_ut"):
            if kw.get(k) is None:
                kw[k] = float("nan")
        return cls(**kw)


# ============================================================================ helpers
def _as_n3(a, name: str) -> np.ndarray:
    a = np.asarray(a, float)
    if a.ndim == 1 and a.size == 3:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an (n, 3) array, got shape {a.shape}")
    return a


def _sqrtm_sym(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh((M + M.T) / 2)
    return (V * np.sqrt(np.clip(w, 0, None))) @ V.T


def signed_permutations() -> list[np.ndarray]:
    """The 48 signed permutation matrices (24 proper, 24 improper), read-only."""
    return list(_permutation_table()[0])


@functools.cache
def _permutation_table() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The signed permutations (48, 3, 3), made once: P, per row i of each P the raw axis
    it takes (``perm``) and its sign (body axis i = sign × raw axis perm[i]), and the
    index of −P when it comes earlier (``mirror``, else −1)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            for i, (j, s) in enumerate(zip(perm, signs)):
                P[i, j] = s
            out.append(P)
    Ps = np.stack(out)
    perm = np.argmax(np.abs(Ps), axis=2)
    sign = np.ascontiguousarray(np.take_along_axis(Ps, perm[:, :, None], axis=2)[:, :, 0])
    flat = Ps.reshape(len(Ps), 9)
    mirror = np.array([next((q for q in range(p) if np.array_equal(flat[q], -flat[p])), -1)
                       for p in range(len(Ps))], np.int64)
    Ps.flags.writeable = False       # (perm, sign, mirror stay writable: the kernel's types)
    return Ps, perm, sign, mirror


def axis_map_name(P: np.ndarray) -> str:
    """Signed permutation P (body = P raw) as text: body x,y,z ← e.g. "+X-Z+Y" (raw axes)."""
    s = ""
    for i in range(3):
        j = int(np.argmax(np.abs(P[i])))
        s += ("+" if P[i, j] > 0 else "-") + "XYZ"[j]
    return s


def mag_to_body_matrix(cal: MagCalibration) -> np.ndarray:
    """Body = P · magnetometer axes, from an accelerometer-aided fit's ``axis_map``
    (identity without one).  Raw readings and magnetometer-only fits, which know no
    body frame, are compared with body-frame headings through it."""
    return axis_map_matrix(cal.axis_map) if cal.axis_map else np.eye(3)


def axis_map_matrix(name: str) -> np.ndarray:
    """Inverse of :func:`axis_map_name`: "+X-Y-Z" → the signed permutation P (body = P raw)."""
    t = str(name).upper().replace(" ", "")
    if len(t) != 6 or sorted(t[1::2]) != ["X", "Y", "Z"] or set(t[0::2]) - {"+", "-"}:
        raise ValueError(f"axis map '{name}' is not a signed permutation like +X-Y-Z")
    P = np.zeros((3, 3))
    for i in range(3):
        P[i, "XYZ".index(t[2 * i + 1])] = 1.0 if t[2 * i] == "+" else -1.0
    return P


def nearest_signed_permutation(M: np.ndarray) -> np.ndarray:
    """The signed permutation P with the largest Σ P·M (the first of equals), each sum as
    np.sum of the 3 × 3 products adds them (pairwise: 8 in pairs, then the ninth), all
    48 at once."""
    Ps = _permutation_table()[0]
    V = Ps.reshape(len(Ps), 9) * np.asarray(M, float).reshape(9)
    score = ((V[:, 0] + V[:, 1]) + (V[:, 2] + V[:, 3])) + \
        ((V[:, 4] + V[:, 5]) + (V[:, 6] + V[:, 7])) + V[:, 8]
    return Ps[int(np.argmax(score))]


# ============================================================================ data prep
@dataclass
class _Data:
    m: np.ndarray            # (k,3) raw mag points used
    dT: np.ndarray           # (k,)
    a: np.ndarray | None     # (k,3) unit up vectors (from accel) or None
    w: np.ndarray            # (k,) weights, mean 1
    n_in: int
    kind: str                # "static_means" / "samples"
    noise_ut: float | None   # per-sample mag noise from static holds (if any)
    n_spikes: int = 0        # samples dropped inside static runs before averaging
    clipped: list = field(default_factory=list)   # of all samples: see _clipped_axes


def _static_means(m, T, acc, mask, *, max_run: int, trim: int):
    """Mean of mag/temp/accel over each static run (long runs split into ≤ max_run chunks),
    the mag noise (per-sample scatter within runs), the number of spike samples left out
    and the magnetometer's column extremes over all its finite rows (:func:`_clipped_axes`).

    Samples far from their run's mean (6 robust σ over all runs) are spikes: the runs are
    averaged again without them.  The sums are numpy's (``np.add.reduceat`` order), read in
    place by :func:`_run_stats` (no copies of the samples).  The runs lie inside ``mask``;
    a masked row with a value that is not finite (mag, temperature or accel) is left out
    (the runs are then found again without such rows)."""
    m = np.ascontiguousarray(m, float)
    Tc = np.zeros(0) if T is None else np.ascontiguousarray(T, float).reshape(-1)
    ac = np.zeros((0, 3)) if acc is None else np.ascontiguousarray(acc, float)
    mask = np.ascontiguousarray(mask, bool)
    starts, lens = _static_runs(mask, max_run, trim)
    no_weights = np.zeros(0)
    # each sample's |m − its run's mean| (run after run) comes with the plain means
    extremes, finite, mm, msq, Tm, am, dev = _run_stats(m, Tc, ac, mask, no_weights, starts,
                                                        lens)
    if not finite:
        mask = mask & _row_checks(m, Tc, ac)[0]
        starts, lens = _static_runs(mask, max_run, trim)
        _, _, mm, msq, Tm, am, dev = _run_stats(m, Tc, ac, mask, no_weights, starts, lens)
    if not len(starts):
        return None
    spikes = dev > 6.0 * (1.4826 * _median(dev) + 1e-12)
    n_spikes = int(np.count_nonzero(spikes))
    if n_spikes:                 # weight 0 on the spikes (their sample positions), 1 elsewhere
        pos = np.flatnonzero(spikes)
        ends = np.cumsum(lens)                          # each run's end in ``dev``
        run = np.searchsorted(ends, pos, "right")
        wt = np.ones(len(m))
        wt[starts[run] + pos - (ends - lens)[run]] = 0.0
        _, _, mm, msq, Tm, am, _ = _run_stats(m, Tc, ac, mask, wt, starts, lens)
    var = msq - mm * mm
    noise = float(np.sqrt(_median(np.clip(var, 0, None).mean(axis=1))))
    return mm, None if T is None else Tm, None if acc is None else am, noise, n_spikes, extremes


def _static_runs(mask, max_run: int, trim: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts and lengths of the runs averaged: the runs of ``mask`` trimmed by ``trim`` at
    each end (when long enough), split into chunks of ≤ ``max_run``, each ≥ 2 samples."""
    s, e = run_edges(mask)
    cut = e - s > 2 * trim + 2                          # trimmed runs
    s, e = np.where(cut, s + trim, s), np.where(cut, e - trim, e)
    s, e = s[e - s >= 2], e[e - s >= 2]
    lo, hi = split_runs(s, e, max_run)                  # runs of <= max_run samples
    lo, hi = lo.round().astype(np.int64), hi.round().astype(np.int64)
    starts, stops = lo[hi - lo >= 2], hi[hi - lo >= 2]
    return starts, stops - starts


@jit
def _run_stats(m, T, acc, mask, wt, starts, lens):
    """One pass over the rows.  Of every row: the magnetometer's (n, 3) column extremes
    over its finite rows (as :func:`_row_checks`), and whether every masked row has every
    value finite — the magnetometer's, the temperature's (``T`` empty: none), the
    accelerometer's (``acc`` empty: none).  Per run [starts[g], starts[g] + lens[g]) (sorted,
    inside ``mask``): the weighted means of the magnetometer's columns and of their
    squares, of the temperature and of the accelerometer's columns — Σ x·w / max(Σ w,
    1e-300), ``wt`` empty: every weight 1 — and, without weights, each sample's |m − its
    run's mean| (run after run; the row norm's sum in numpy's einsum order: x² + z², then
    + y²).  The sums as ``np.add.reduceat`` sums a segment: its first value, then the rest
    in numpy's pairwise order (each run's values gathered as the rows pass)."""
    n, g_n = len(m), len(starts)
    weighted, use_t, use_a = len(wt) > 0, len(T) > 0, len(acc) > 0
    mean, meansq = np.empty((g_n, 3)), np.empty((g_n, 3))
    t_mean = np.empty(g_n if use_t else 0)
    a_mean = np.empty((g_n if use_a else 0, 3))
    total = longest = 0
    for g in range(g_n):
        total += lens[g]
        longest = max(longest, lens[g])
    dev = np.empty(0 if weighted else total)
    vals = np.empty((10, longest))       # a run's values: m, m², T, acc (weighted)
    bw = np.empty(longest)               # and their weights
    hi0 = hi1 = hi2 = -np.inf
    lo0 = lo1 = lo2 = np.inf
    nh0 = nh1 = nh2 = nl0 = nl1 = nl2 = 0
    rows = 0
    finite = True
    g, k = 0, 0
    nxt = starts[0] if g_n else n        # the current (or next) run's first row
    for i in range(n):
        x, y, z = m[i, 0], m[i, 1], m[i, 2]
        e = (x * 0.0 + y * 0.0) + z * 0.0                # NaN: a value inf or NaN
        if e == 0.0:
            rows += 1
            hi0, nh0, lo0, nl0 = _track_extremes(x, hi0, nh0, lo0, nl0)
            hi1, nh1, lo1, nl1 = _track_extremes(y, hi1, nh1, lo1, nl1)
            hi2, nh2, lo2, nl2 = _track_extremes(z, hi2, nh2, lo2, nl2)
        if not mask[i]:
            continue
        if use_t:
            e += T[i] * 0.0
        if use_a:
            e += (acc[i, 0] * 0.0 + acc[i, 1] * 0.0) + acc[i, 2] * 0.0
        if e != 0.0:
            finite = False
        if i < nxt:
            continue
        o = i - nxt                              # row i is sample o of run g
        if weighted:
            w = wt[i]
            bw[o] = w
            vals[0, o], vals[1, o], vals[2, o] = x * w, y * w, z * w
            vals[3, o], vals[4, o], vals[5, o] = (x * x) * w, (y * y) * w, (z * z) * w
            if use_t:
                vals[6, o] = T[i] * w
            if use_a:
                vals[7, o], vals[8, o], vals[9, o] = acc[i, 0] * w, acc[i, 1] * w, acc[i, 2] * w
        else:
            vals[0, o], vals[1, o], vals[2, o] = x, y, z
            vals[3, o], vals[4, o], vals[5, o] = x * x, y * y, z * z
            if use_t:
                vals[6, o] = T[i]
            if use_a:
                vals[7, o], vals[8, o], vals[9, o] = acc[i, 0], acc[i, 1], acc[i, 2]
        ln = lens[g]
        if o < ln - 1:
            continue
        cnt = max(_run_sum(bw, ln), 1e-300) if weighted else float(ln)   # the run is complete
        for j in range(3):
            mean[g, j] = _run_sum(vals[j], ln) / cnt
            meansq[g, j] = _run_sum(vals[3 + j], ln) / cnt
        if use_t:
            t_mean[g] = _run_sum(vals[6], ln) / cnt
        if use_a:
            for j in range(3):
                a_mean[g, j] = _run_sum(vals[7 + j], ln) / cnt
        if not weighted:
            m0, m1, m2 = mean[g, 0], mean[g, 1], mean[g, 2]
            for q in range(ln):
                d0, d1, d2 = vals[0, q] - m0, vals[1, q] - m1, vals[2, q] - m2
                dev[k] = np.sqrt((d0 * d0 + d2 * d2) + d1 * d1)
                k += 1
        g += 1
        nxt = starts[g] if g < g_n else n
    extremes = (rows, np.array([hi0, hi1, hi2]), np.array([lo0, lo1, lo2]),
                np.array([nh0, nh1, nh2]), np.array([nl0, nl1, nl2]))
    return extremes, finite, mean, meansq, t_mean, a_mean, dev


@jit
def _run_sum(buf, ln):
    """Σ buf[:ln] as ``np.add.reduceat`` sums a segment (the first value + the pairwise rest)."""
    return buf[0] + pairwise_sum(buf, 1, ln - 1)


def _sphere_cells(u: np.ndarray, n_bands: int = 8) -> tuple[np.ndarray, int]:
    """Equal-area cell index (equal-z bands × 2·n_bands azimuth sectors) of unit vectors."""
    nb, na = n_bands, 2 * n_bands
    zi = np.clip(((u[:, 2] + 1) / 2 * nb).astype(int), 0, nb - 1)
    ai = np.clip(((np.arctan2(u[:, 1], u[:, 0]) + np.pi) / (2 * np.pi) * na).astype(int), 0, na - 1)
    return zi * na + ai, nb * na


def _grid_bands(n: int) -> int:
    """Grid resolution the point count supports: ≈ 4 points per cell, 2…8 bands."""
    return int(np.clip(round(math.sqrt(n / 8.0)), 2, 8))


def _grid_weights(u: np.ndarray) -> tuple[np.ndarray, float]:
    cell, ncell = _sphere_cells(u, _grid_bands(len(u)))
    counts = np.bincount(cell, minlength=ncell)
    w = 1.0 / counts[cell]
    w *= len(w) / w.sum()
    return w, float(np.count_nonzero(counts) / ncell)


def _prepare(mag, temp_c, accel, static_mask, *, use_static: bool, max_points: int,
             max_run: int = 100, trim: int = 1) -> _Data:
    m = _as_n3(mag, "mag")
    n = len(m)
    T = None
    if temp_c is not None:
        T = np.asarray(temp_c, float).reshape(-1)
        if T.size != n:
            raise ValueError(f"mag fit: temp_c has {T.size} values for {n} mag samples")
    acc = None
    if accel is not None:
        acc = _as_n3(accel, "accel_body")
        if len(acc) != n:
            raise ValueError(f"mag fit: accel_body has {len(acc)} rows for {n} mag samples")
    noise, n_spikes = None, 0
    if use_static and static_mask is not None:
        mask = np.asarray(static_mask, bool).reshape(-1)
        if mask.size != n:
            raise ValueError(f"mag fit: static_mask has {mask.size} values for {n} samples")
        res = _static_means(m, T, acc, mask, max_run=max_run, trim=trim)
        if res is None:
            raise FitError("mag fit: static_mask marks no static run of ≥ 2 samples; "
                           "record holds at several attitudes")
        mm, Tm, am, noise, n_spikes, extremes = res
        kind = "static_means"
    else:
        ok, extremes = _usable_rows(m, T, acc)
        idx = np.flatnonzero(ok)
        if len(idx) > max_points:
            idx = idx[np.linspace(0, len(idx) - 1, max_points).round().astype(int)]
        mm = m[idx]
        Tm = T[idx] if T is not None else None
        am = acc[idx] if acc is not None else None
        kind = "samples"
    if len(mm) < 10:
        raise FitError(f"mag fit: only {len(mm)} usable points ({kind}); need ≥ 10 spread "
                       "over many directions")
    if am is not None:
        nrm = np.linalg.norm(am, axis=1)
        if np.any(nrm <= 0):
            raise FitError("mag fit: accel_body has zero-length rows at static points")
        am = am / nrm[:, None]
    dT = np.zeros(len(mm)) if Tm is None else Tm
    return _Data(m=mm, dT=dT, a=am, w=np.ones(len(mm)), n_in=n, kind=kind, noise_ut=noise,
                 n_spikes=n_spikes, clipped=_clipped_axes(extremes))


# ============================================================================ closed forms
def _normalise_points(m: np.ndarray):
    c = m.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((m - c) ** 2, axis=1))))
    if not s > 0:
        raise FitError("mag fit: all mag samples are identical; rotate the unit")
    return (m - c) / s, c, s


def check_planarity(m: np.ndarray, min_ratio: float = 0.08) -> dict:
    """Spread of the points along their thinnest direction (PCA). Raises nothing."""
    x = m - m.mean(axis=0)
    _, sv, vt = np.linalg.svd(x / np.sqrt(len(x)), full_matrices=False)
    ratio = float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0
    return {"thickness_ratio": ratio, "planar": ratio < min_ratio,
            "singular_values": sv.tolist(), "normal": vt[-1].tolist()}


def fit_sphere_linear(m: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Algebraic sphere fit |m|² = 2 c·m + (R² − |c|²); returns (centre, radius)."""
    x, c0, s = _normalise_points(m)
    w = np.ones(len(x)) if w is None else w
    D = np.column_stack([2 * x, np.ones(len(x))]) * np.sqrt(w)[:, None]
    y = np.sum(x * x, axis=1) * np.sqrt(w)
    sol, *_ = np.linalg.lstsq(D, y, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not r2 > 0:
        raise FitError("hard_iron: sphere fit has no real radius; data do not surround a centre")
    return c0 + s * c, float(s * np.sqrt(r2))


def fit_quadric_classic(m: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Marchent & Foster: Ax²+By²+Cz²+Dxy+Exz+Fyz+Gx+Hy+Iz = 1.

    Returns (centre (3,), T (3,3) symmetric with |T (m − c)| ≈ 1).  Raises
    FitError for a hyperboloid or degenerate solution.
    """
    x, c0, s = _normalise_points(m)
    # the "= 1" form needs the origin off the surface: shift to the centroid is inside
    X, Y, Z = x.T
    D = np.column_stack([X * X, Y * Y, Z * Z, X * Y, X * Z, Y * Z, X, Y, Z])
    w = np.ones(len(x)) if w is None else w
    sw = np.sqrt(w)
    Dw = D * sw[:, None]
    if np.linalg.matrix_rank(Dw, tol=1e-9 * np.linalg.norm(Dw)) < 9:
        raise FitError("classic: the 9 quadric terms are not all determined by the data "
                       "(too few or too coplanar directions); rotate through more attitudes")
    p, *_ = np.linalg.lstsq(Dw, sw, rcond=None)
    A, B, C, Dc, E, F, G, H, I = p
    M = np.array([[A, Dc / 2, E / 2], [Dc / 2, B, F / 2], [E / 2, F / 2, C]])
    g = np.array([G, H, I])
    ev = np.linalg.eigvalsh(M)
    if not (np.all(ev > 0) or np.all(ev < 0)):
        raise FitError(f"classic: quadric is a hyperboloid (eigenvalues {np.round(ev, 4).tolist()}), "
                       "not an ellipsoid; cover more directions or use method='ellipsoid_dls'")
    c = -0.5 * np.linalg.solve(M, g)
    k = 1.0 + c @ M @ c
    Mk = M / k
    if not np.all(np.linalg.eigvalsh(Mk) > 0):
        raise FitError("classic: quadric is an imaginary ellipsoid (no real points); "
                       "data do not describe an ellipsoid")
    # eigen step: T = R^T sqrt(G) R
    gains, R = np.linalg.eigh(Mk)
    T = (R * np.sqrt(gains)) @ R.T
    return c0 + s * c, T / s


def fit_ellipsoid_dls(m: np.ndarray, w: np.ndarray | None = None, k: float = 4.0):
    """Ellipsoid-specific direct LS (Li & Griffiths 2004), constraint kJ − I² = 1.

    Solved in the numerically stable reduced form (Halir–Flusser style): the
    4 linear terms are eliminated, leaving a 6×6 generalised eigenproblem.
    Returns (centre, T) like :func:`fit_quadric_classic`.
    """
    x, c0, s = _normalise_points(m)
    X, Y, Z = x.T
    w = np.ones(len(x)) if w is None else w
    sw = np.sqrt(w)[:, None]
    D1 = np.column_stack([X * X, Y * Y, Z * Z, 2 * Y * Z, 2 * X * Z, 2 * X * Y]) * sw
    D2 = np.column_stack([2 * X, 2 * Y, 2 * Z, np.ones(len(X))]) * sw
    S11, S12, S22 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        Tm = -np.linalg.solve(S22, S12.T)            # v2 = Tm v1
    except np.linalg.LinAlgError:
        raise FitError("ellipsoid_dls: linear terms undetermined (data degenerate)") from None
    Mred = S11 + S12 @ Tm
    C1 = np.zeros((6, 6))
    C1[:3, :3] = k / 2 - 1
    np.fill_diagonal(C1[:3, :3], -1.0)
    C1[3:, 3:] = -k / 4 * np.eye(3)
    ev, V = np.linalg.eig(np.linalg.solve(C1, Mred))
    ev, V = ev.real, V.real
    best = None
    for j in np.argsort(-ev):
        v1 = V[:, j]
        if v1 @ C1 @ v1 > 0:
            best = v1
            break
    if best is None:
        raise FitError("ellipsoid_dls: no eigenvector satisfies the ellipsoid constraint; "
                       "data degenerate")
    v1 = best
    v2 = Tm @ v1
    a, b, c, f, g, h = v1
    p, q, r, d = v2
    M = np.array([[a, h, g], [h, b, f], [g, f, c]])
    lin = np.array([p, q, r])                           # x^T M x + 2 lin·x + d = 0
    if np.trace(M) < 0:
        M, lin, d = -M, -lin, -d
    if not np.all(np.linalg.eigvalsh(M) > 0):
        raise FitError("ellipsoid_dls: solution not positive definite (data degenerate)")
    cen = -np.linalg.solve(M, lin)
    kk = cen @ M @ cen - d
    if not kk > 0:
        raise FitError("ellipsoid_dls: imaginary ellipsoid; data degenerate")
    T = _sqrtm_sym(M / kk)
    return c0 + s * cen, T / s


# ============================================================================ LM engine
@dataclass
class _Spec:
    matrix: str              # "scalar" | "sym" | "full"
    offset_order: int        # 0 → constant offsets
    sens: bool               # fit s
    constraint: str | None   # None | "dot" | "cross" | "det"
    weight_c: float = 1.0    # weight of the constraint residuals
    unit_constraint: bool = True   # constraint on b̂ (angle only) rather than on b


_SYM_IDX = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]


def _n_matrix(kind):
    return {"scalar": 1, "sym": 6, "full": 9}[kind]


def _pack(spec: _Spec, A, H, s, c):
    if spec.matrix == "scalar":
        pa = [float(np.trace(A) / 3)]
    elif spec.matrix == "sym":
        S = (A + A.T) / 2
        pa = [S[i, j] for i, j in _SYM_IDX]
    else:
        pa = A.reshape(-1).tolist()
    p = list(pa) + H[:, :spec.offset_order + 1].T.reshape(-1).tolist()
    if spec.sens:
        p.append(s)
    if spec.constraint:
        p.append(c)
    return np.array(p, float)


def _unpack(spec: _Spec, p):
    k = _n_matrix(spec.matrix)
    pa = p[:k]
    if spec.matrix == "scalar":
        A = pa[0] * np.eye(3)
    elif spec.matrix == "sym":
        A = np.zeros((3, 3))
        for v, (i, j) in zip(pa, _SYM_IDX):
            A[i, j] = A[j, i] = v
    else:
        A = pa.reshape(3, 3)
    no = 3 * (spec.offset_order + 1)
    H = p[k:k + no].reshape(spec.offset_order + 1, 3).T
    i = k + no
    s = 0.0
    if spec.sens:
        s = float(p[i])
        i += 1
    c = float(p[i]) if spec.constraint else 0.0
    return A, H, s, c


_MATRIX_CODE = {"scalar": 0, "sym": 1, "full": 2}
_CONSTRAINT_CODE = {None: 0, "dot": 1, "cross": 2, "det": 3}


def _residuals(spec: _Spec, p, d: _Data, want_jac: bool):
    """Residuals (magnitude, then constraint) and, with ``want_jac``, their Jacobian
    (column-major: each parameter's column contiguous); see :func:`_residual_kernel`."""
    A, H, s, cst = _unpack(spec, p)
    a = d.a if spec.constraint else None
    r, jt = _residual_kernel(
        np.ascontiguousarray(d.m, float), np.ascontiguousarray(d.dT, float),
        np.zeros((0, 3)) if a is None else np.ascontiguousarray(a, float),
        np.ascontiguousarray(d.w, float), np.ascontiguousarray(A, float),
        np.ascontiguousarray(H, float), float(s), float(cst), _MATRIX_CODE[spec.matrix],
        _CONSTRAINT_CODE[spec.constraint], bool(spec.sens), bool(spec.unit_constraint),
        float(spec.weight_c), bool(want_jac))
    return r, (jt.T if want_jac else None)


@jit
def _residual_kernel(m, dT, a, w, A, H, s, cst, matrix, constraint, sens, unit, weight_c,
                     want_jac):
    """The LM's residuals and Jacobian, point by point, in numpy's float order.

    Magnitude residual (|u| − 1)·√w, u = A (m − h(ΔT)) / (1 + s ΔT) (the offset polynomial
    and the matrix products summed as numpy's matmul sums them: fused multiply-adds from
    zero); constraint residual (dot: û·a, cross: |û × a|, det: |û × a|²; u instead of û
    when not ``unit``) minus the constant, · √w · ``weight_c``.  Sums of three products
    in numpy's einsum order ((x + z) + y).  ``matrix`` 0 scalar, 1 symmetric, 2 full;
    ``constraint`` 0 none, 1 dot, 2 cross, 3 det.  Returns r and the Jacobian transposed
    (parameters × residuals; (0, 0) without ``want_jac``).  The 3-vectors are scalars
    (kept in registers), the matrix's entries read once."""
    n = len(m)
    no = H.shape[1]
    km = 1 if matrix == 0 else (6 if matrix == 1 else 9)
    nb = 2 if constraint else 1
    npar = km + 3 * no + (1 if sens else 0) + (1 if constraint else 0)
    r = np.empty(n * nb)
    jt = np.empty((npar, n * nb)) if want_jac else np.empty((0, 0))
    pw = np.empty(no)
    a00, a01, a02 = A[0, 0], A[0, 1], A[0, 2]
    a10, a11, a12 = A[1, 0], A[1, 1], A[1, 2]
    a20, a21, a22 = A[2, 0], A[2, 1], A[2, 2]
    ax = ay = az = 0.0
    g0 = g1 = g2 = 0.0
    for i in range(n):
        d = dT[i]
        pw[0] = 1.0
        for k in range(1, no):
            pw[k] = pw[k - 1] * d
        h0 = h1 = h2 = 0.0                       # v = m − powers @ Hᵀ
        for k in range(no):
            h0 = fma(pw[k], H[0, k], h0)
            h1 = fma(pw[k], H[1, k], h1)
            h2 = fma(pw[k], H[2, k], h2)
        v0, v1, v2 = m[i, 0] - h0, m[i, 1] - h1, m[i, 2] - h2
        q = 1.0 / (1.0 + s * d)                  # u = q (v @ Aᵀ)
        u0 = q * fma(v2, a02, fma(v1, a01, fma(v0, a00, 0.0)))
        u1 = q * fma(v2, a12, fma(v1, a11, fma(v0, a10, 0.0)))
        u2 = q * fma(v2, a22, fma(v1, a21, fma(v0, a20, 0.0)))
        nu = np.sqrt((u0 * u0 + u2 * u2) + u1 * u1)
        uh0, uh1, uh2 = u0 / nu, u1 / nu, u2 / nu
        sw = np.sqrt(w[i])
        r[i] = (nu - 1.0) * sw
        nw = 0.0
        wv0 = wv1 = wv2 = 0.0
        if constraint:
            ax, ay, az = a[i, 0], a[i, 1], a[i, 2]
            if unit:                             # the constrained vector
                y0, y1, y2 = uh0, uh1, uh2
            else:
                y0, y1, y2 = u0, u1, u2
            if constraint == 1:
                rc = ((y0 * ax + y2 * az) + y1 * ay) - cst
            else:
                wv0 = y1 * az - y2 * ay
                wv1 = y2 * ax - y0 * az
                wv2 = y0 * ay - y1 * ax
                nw = np.sqrt((wv0 * wv0 + wv2 * wv2) + wv1 * wv1)
                rc = nw - cst if constraint == 2 else nw * nw - cst
            r[n + i] = (rc * sw) * weight_c
        if not want_jac:
            continue
        if constraint:                           # the constraint's gradient g in u (or û)
            if constraint == 1:
                g0, g1, g2 = ax, ay, az
            elif constraint == 2:
                den = max(nw, 1e-12)
                y0, y1, y2 = wv0 / den, wv1 / den, wv2 / den
                g0 = ay * y2 - az * y1
                g1 = az * y0 - ax * y2
                g2 = ax * y1 - ay * y0
            else:
                g0 = 2 * (ay * wv2 - az * wv1)
                g1 = 2 * (az * wv0 - ax * wv2)
                g2 = 2 * (ax * wv1 - ay * wv0)
            if unit:                             # chain rule through û = u / |u|
                e = (uh0 * g0 + uh2 * g2) + uh1 * g1
                g0, g1, g2 = (g0 - uh0 * e) / nu, (g1 - uh1 * e) / nu, (g2 - uh2 * e) / nu
        for bi in range(nb):
            row = bi * n + i
            if bi == 0:
                wq = (q * sw) * 1.0
                G0, G1, G2 = uh0 * wq, uh1 * wq, uh2 * wq
            else:
                wq = (q * sw) * weight_c
                G0, G1, G2 = g0 * wq, g1 * wq, g2 * wq
            if matrix == 0:
                jt[0, row] = (G0 * v0 + G2 * v2) + G1 * v1
            elif matrix == 1:
                jt[0, row] = G0 * v0
                jt[1, row] = G1 * v1
                jt[2, row] = G2 * v2
                jt[3, row] = G0 * v1 + G1 * v0
                jt[4, row] = G0 * v2 + G2 * v0
                jt[5, row] = G1 * v2 + G2 * v1
            else:
                jt[0, row], jt[1, row], jt[2, row] = G0 * v0, G0 * v1, G0 * v2
                jt[3, row], jt[4, row], jt[5, row] = G1 * v0, G1 * v1, G1 * v2
                jt[6, row], jt[7, row], jt[8, row] = G2 * v0, G2 * v1, G2 * v2
            t0 = fma(G2, a20, fma(G1, a10, fma(G0, a00, 0.0)))   # −(G @ A) × each power
            t1 = fma(G2, a21, fma(G1, a11, fma(G0, a01, 0.0)))
            t2 = fma(G2, a22, fma(G1, a12, fma(G0, a02, 0.0)))
            for k in range(no):
                jt[km + 3 * k, row] = -t0 * pw[k]
                jt[km + 3 * k + 1, row] = -t1 * pw[k]
                jt[km + 3 * k + 2, row] = -t2 * pw[k]
            j = km + 3 * no
            if sens:
                jt[j, row] = -d * ((G0 * u0 + G2 * u2) + G1 * u1)
                j += 1
            if constraint:
                jt[j, row] = 0.0 if bi == 0 else -sw * weight_c
    return r, jt


def _lm(spec: _Spec, p0, d: _Data, *, max_iter=100, ftol=1e-12, xtol=1e-10, gtol=1e-12):
    """Levenberg–Marquardt with analytic Jacobian; returns (p, info)."""
    p = np.array(p0, float)
    r, J = _residuals(spec, p, d, True)
    cost = float(r @ r)
    mu = 1e-3
    info = {"converged": False, "reason": "max_iter", "iterations": 0}
    for it in range(1, max_iter + 1):
        g = J.T @ r
        if np.max(np.abs(g)) < gtol * max(1.0, cost):
            info.update(converged=True, reason="gradient", iterations=it - 1)
            break
        JTJ = J.T @ J
        dg = np.diag(JTJ).copy()
        dg = np.maximum(dg, 1e-12 * max(dg.max(), 1e-300))
        improved = False
        for _ in range(30):
            try:
                step = np.linalg.solve(JTJ + mu * np.diag(dg), -g)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            pn = p + step
            rn = _residuals(spec, pn, d, False)[0]
            cn = float(rn @ rn)
            if np.isfinite(cn) and cn <= cost:
                improved = True
                break
            mu *= 10
        if not improved:
            info.update(converged=True, reason="no further decrease", iterations=it)
            break
        dcost = cost - cn
        p, cost = pn, cn
        mu = max(mu / 10, 1e-15)
        small_step = np.linalg.norm(step) <= xtol * (np.linalg.norm(p) + xtol)
        if dcost <= ftol * max(cost, 1e-300) or small_step:
            info.update(converged=True, reason="small step" if small_step else "cost change",
                        iterations=it)
            break
        r, J = _residuals(spec, p, d, True)      # the next iteration's (not after the last)
    info["cost"] = cost
    info["iterations"] = info["iterations"] or max_iter
    return p, info


# ============================================================================ coverage
def coverage_report(mag_centered_unit: np.ndarray, up_unit: np.ndarray | None = None,
                    mag_body_unit: np.ndarray | None = None) -> dict:
    """Fractions of direction cells seen: field in sensor axes, gravity in body axes,
    and heading (12 × 30°) × tilt (6 × 30°) cells."""
    _, frac = _grid_weights(mag_centered_unit)
    rep = {"field_direction_fraction": frac, "n_points": int(len(mag_centered_unit))}
    if up_unit is not None:
        rep["gravity_direction_fraction"] = _grid_weights(up_unit)[1]
        if mag_body_unit is not None:
            hd = tilt_compensated_heading(up_unit, mag_body_unit, switch_pitch_deg=90.0)
            tilt = np.rad2deg(np.arccos(np.clip(up_unit[:, 2], -1, 1)))
            cells = (np.clip((hd // 30).astype(int), 0, 11) * 6 +
                     np.clip((tilt // 30).astype(int), 0, 5))
            rep["heading_tilt_fraction"] = float(np.unique(cells).size / 72)
            rep["tilt_max_deg"] = float(np.max(tilt))
    return rep


# ============================================================================ main fit
@dataclass
class FitOptions:
    """The tuning settings of :func:`fit_magnetic` (its keywords, one place)."""
    t_ref_c: float = 25.0
    temp_model: str = "auto"
    offset_order: int | str = "auto"
    max_offset_order: int = 2
    min_temp_span_c: float = 10.0
    outlier_sigma: float = 4.0
    even_weighting: bool = True
    max_points: int = 6000
    dip_sign: int | None = None
    detect_axes: bool = True
    limits: dict = field(default_factory=dict)     # merged over DEFAULT_LIMITS
    constraint_form: str = "angle"
    constraint_weight: Any = "auto"
    max_iter: int = 100
    expected_field: dict | None = None             # {"field_ut", "dip_deg", "source", ...}
    raw_unit: str = "uT"                           # "uT" or "counts" (scale unknown)
    axis_map_hint: str | None = None               # e.g. "+X-Y-Z": body axes from mag axes
    selection: dict | None = None                  # how the points were chosen (reported)


@dataclass
class _Solution:
    """One solved model: spec, parameters, solver info, kept points, angle weight."""
    spec: _Spec
    p: np.ndarray
    info: dict
    keep: np.ndarray
    angle_w: float


def _subset(d: _Data, keep: np.ndarray, weights: str = "renormalised") -> _Data:
    """Points ``keep`` of ``d``; weights renormalised to mean 1, or all ones."""
    w = (d.w[keep] * keep.sum() / d.w[keep].sum() if weights == "renormalised"
         else np.ones(int(np.count_nonzero(keep))))
    return _Data(m=d.m[keep], dT=d.dT[keep], a=None if d.a is None else d.a[keep], w=w,
                 n_in=d.n_in, kind=d.kind, noise_ut=d.noise_ut if weights == "renormalised"
                 else None)


def _temp_terms(temp_model: str, d: _Data, temp_given: bool, min_span: float, offset_order: int):
    span = float(np.ptp(d.dT)) if temp_given else 0.0
    if temp_model == "none" or not temp_given:
        return 0, False, span, ("temperature not given" if not temp_given else "temp_model none")
    if temp_model == "auto":
        if span < min_span:
            return 0, False, span, (f"temperature span {span:.1f} °C < {min_span} °C: "
                                    "offsets(T) not fitted")
        return offset_order, True, span, None
    if temp_model == "offset":
        return offset_order, False, span, None
    if temp_model == "offset+sens":
        return offset_order, True, span, None
    raise ValueError(f"mag fit: temp_model '{temp_model}' unknown; use one of "
                     f"{', '.join(TEMP_MODELS)}")


def fit_magnetic(mag, temp_c=None, accel_body=None, static_mask=None, *,
                 method: str = "auto", t_ref_c: float = 25.0, temp_model: str = "auto",
                 offset_order: int | str = "auto", max_offset_order: int = 2,
                 min_temp_span_c: float = 10.0,
                 outlier_sigma: float = 4.0, even_weighting: bool = True,
                 max_points: int = 6000, dip_sign: int | None = None,
                 detect_axes: bool = True, limits: dict | None = None,
                 constraint_form: str = "angle", constraint_weight="auto",
                 max_iter: int = 100, expected_field: dict | None = None,
                 raw_unit: str = "uT", axis_map_hint: str | None = None,
                 selection: dict | None = None) -> MagCalibration:
    """Fit a magnetometer calibration.

    mag (n,3) raw [µT or counts]; temp_c (n,) °C; accel_body (n,3) calibrated
    specific force in the body frame [m/s²]; static_mask (n,) bool (accel-aided
    methods average each static run).  ``method`` one of :data:`METHODS` or
    "auto".  ``dip_sign`` (+1 north / −1 south hemisphere) resolves the
    P ↔ −P ambiguity of the axis-mapping search; None prefers a right-handed
    mapping.  ``expected_field`` ({"field_ut", "dip_deg"}: the World Magnetic
    Model's or the user's) scales the calibrated field to that magnitude and
    makes QC an absolute check; ``raw_unit="counts"`` (scale unknown) skips the
    absolute magnitude check.  ``axis_map_hint`` fixes the raw → body mapping
    of the accel-aided fits (the scan still runs and is reported).  The other
    keywords are :class:`FitOptions`.  Raises FitError
    (one-line reason) when the data cannot determine the model.

    Steps: points (:func:`_prepare`) → planarity → initial guess → temperature
    terms → axis mapping → solve (+ outlier rounds) → offset-order selection →
    calibration → diagnostics → QC (:func:`_acceptance`).
    """
    if constraint_form not in ("angle", "raw"):
        raise ValueError(f"mag fit: constraint_form '{constraint_form}' unknown; use angle or raw")
    opts = FitOptions(t_ref_c=t_ref_c, temp_model=temp_model, offset_order=offset_order,
                      max_offset_order=max_offset_order, min_temp_span_c=min_temp_span_c,
                      outlier_sigma=outlier_sigma, even_weighting=even_weighting,
                      max_points=max_points, dip_sign=dip_sign, detect_axes=detect_axes,
                      limits=dict(DEFAULT_LIMITS, **(limits or {})),
                      constraint_form=constraint_form, constraint_weight=constraint_weight,
                      max_iter=max_iter, expected_field=expected_field, raw_unit=raw_unit,
                      axis_map_hint=axis_map_hint, selection=selection)
    if raw_unit not in ("uT", "counts"):
        raise ValueError(f"mag fit: raw_unit '{raw_unit}' unknown; use uT or counts")
    method = str(method or "auto").lower()
    if method == "linearised":   # the on-board fit (twin of firmware/thermocal_fit.c)
        from .linearised import fit_linearised
        return fit_linearised(mag, accel_body, static_mask, limits=limits)
    if method == "auto":
        return _fit_auto(mag, temp_c, accel_body, static_mask, opts)
    return _fit_method(method, mag, temp_c, accel_body, static_mask, opts)


def _fit_auto(mag, temp_c, accel_body, static_mask, o: FitOptions) -> MagCalibration:
    """``auto``: accel_dot when accel_body is given (iterative9 if refused); without
    accelerometer the magnitude-only model the evidence supports (:func:`_auto_mag_only`)."""
    if accel_body is None:
        return _auto_mag_only(mag, temp_c, static_mask, o)
    try:
        return _fit_method("accel_dot", mag, temp_c, accel_body, static_mask, o)
    except FitError as exc:
        cal = _fit_method("iterative9", mag, temp_c, accel_body, static_mask, o)
        cal.qc["warnings"].insert(0, f"auto: accel_dot refused ({exc}); fell back to "
                                     "iterative9 (mag-to-accel rotation not calibrated)")
        return cal


AUTO_MAG_ONLY = ("iterative9", "ellipsoid_dls", "hard_iron")


def _auto_mag_only(mag, temp_c, static_mask, o: FitOptions) -> MagCalibration:
    """Soft + hard iron (iterative9 or the ellipsoid-specific closed form) or hard iron
    only, by BIC on the same points (unweighted magnitude residuals of every point).

    A 9-parameter model is kept only when its lower magnitude residual pays for
    its 5 extra parameters; when the data cannot determine it (coverage), hard iron."""
    cals, errors = {}, {}
    variants = [(m, m, o) for m in AUTO_MAG_ONLY]
    if o.even_weighting:           # evenly weighted directions, or every point alike
        variants.insert(1, ("iterative9 unweighted", "iterative9",
                            replace(o, even_weighting=False)))
    for label, m, oo in variants:
        try:
            cals[label] = _fit_method(m, mag, temp_c, None, static_mask, oo)
            cals[label].stats["even_weighting"] = bool(oo.even_weighting)
        except FitError as exc:
            errors[label] = str(exc)
    if not cals:
        raise FitError(next(iter(errors.values())))
    pts = _as_n3(mag, "mag")
    T = None if temp_c is None else np.asarray(temp_c, float).reshape(-1)
    ok = _usable_rows(pts, T, None)[0]
    idx = np.flatnonzero(ok)
    if len(idx) > o.max_points:
        idx = idx[np.linspace(0, len(idx) - 1, o.max_points).round().astype(int)]
    nb = {m: np.linalg.norm(c.correct(pts[idx], None if T is None else T[idx]), axis=1)
          for m, c in cals.items()}
    res = {m: b / np.mean(b) - 1.0 for m, b in nb.items()}     # relative magnitude spread
    keep = np.ones(len(idx), bool)            # every point: the spread the user will see
    n = int(keep.sum())
    bic = {m: float(n * math.log(max(float(r[keep] @ r[keep]), 1e-300) / max(n, 1)) +
                    cals[m].stats["n_params"] * math.log(max(n, 2))) for m, r in res.items()}
    best = min(bic, key=bic.get)
    cal = cals[best]
    why = (f"{best} by BIC ({', '.join(f'{m} {v:.1f}' for m, v in bic.items())})"
           if len(bic) > 1 else f"{best}: {', '.join(f'{m} refused ({e})' for m, e in errors.items())}")
    cal.stats["auto"] = {"candidates": [v[0] for v in variants], "bic": bic, "errors": errors,
                         "chosen": best, "n_points": n,
                         "residual_rms_ut": {m: c.residual_rms_ut for m, c in cals.items()}}
    cal.qc["warnings"].insert(0, f"auto (magnetometer only): chose {why}")
    return cal


def _fit_method(method: str, mag, temp_c, accel_body, static_mask,
                o: FitOptions) -> MagCalibration:
    """One named method, step by step (see :func:`fit_magnetic`)."""
    t0 = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"mag fit: method '{method}' unknown; use auto or one of "
                         f"{', '.join(METHODS)}")
    accel_m = method in ACCEL_METHODS
    if accel_m and accel_body is None:
        raise FitError(f"mag fit: method '{method}' needs accel_body (calibrated accelerometer)")
    warnings: list[str] = []
    d = _prepare(mag, temp_c, accel_body, static_mask, use_static=accel_m,
                 max_points=o.max_points)
    t_range = None
    if temp_c is not None:
        d.dT = d.dT - o.t_ref_c
        t_range = (float(np.min(d.dT) + o.t_ref_c), float(np.max(d.dT) + o.t_ref_c))
    if d.kind == "samples" and accel_m and static_mask is None and not o.selection:
        warnings.append("no static_mask: accelerometer taken as gravity on every sample")

    plan = check_planarity(d.m)
    if method == "planar2d":
        return _fit_planar2d(d, plan, o.t_ref_c, o.limits, warnings, t0)
    if plan["planar"]:
        nrm = np.round(plan["normal"], 2).tolist()
        raise FitError(f"mag fit: data lie in one plane (thickness {plan['thickness_ratio']:.3f} "
                       f"of extent, plane normal {nrm}: turned about one axis only) so a 3-D "
                       "model is undetermined; turn the unit about another axis too, or use "
                       "method='planar2d' (hard + soft iron in that plane only)")
    u0 = _weight_evenly(d, o)
    c0, T0 = _initial_guess(method, d, warnings)
    n_o, fit_s, span = _temperature_terms(method, d, temp_c is not None, o, warnings)
    T0, axis_scan = _axis_mapping(method, d, c0, T0, o, warnings)
    sol = _solve(method, d, c0, T0, n_o, fit_s, o)
    sol, order_sel = _select_offset_order(method, d, c0, T0, sol, fit_s, o, warnings)
    cal, pstd = _calibration(method, d, sol, fit_s, t_range, o)
    field_found = _scale_to_expected(cal, o)
    _diagnostics(cal, d, sol, u0, temp_c is not None, o.t_ref_c)
    cal.stats = _fit_stats(cal, d, sol, plan, span, fit_s, order_sel, axis_scan, pstd, t0)
    cal.stats.update(field_found)
    cal.stats["clipped"] = d.clipped
    if o.selection:
        cal.stats["selection"] = dict(o.selection)
    if method == "iterative12":
        warnings.append("iterative12 without accelerometer: the rotation part of the full "
                        "matrix is unobservable and stays at the symmetric start")
    cal.qc = _acceptance(cal, o.limits, warnings, sol.info, o)
    return cal


def _scale_to_expected(cal: MagCalibration, o: FitOptions) -> dict:
    """Scale the calibrated field to the expected magnitude (WMM or given); returns the
    field found before scaling, in the raw unit (µT or counts)."""
    found = {"field_found": float(cal.field_ut), "raw_unit": o.raw_unit}
    F = (o.expected_field or {}).get("field_ut")
    if o.raw_unit == "counts" and not F:
        F = NOMINAL_FIELD_UT
        found["field_scaled_to"] = "nominal"
    if F:
        k = float(F) / cal.field_ut
        cal.matrix = (np.asarray(cal.matrix) * k).tolist()
        cal.field_ut = float(F)
        found["ut_per_raw"] = k
        found.setdefault("field_scaled_to", (o.expected_field or {}).get("source", "given"))
    return found


def _weight_evenly(d: _Data, o: FitOptions) -> np.ndarray:
    """Unit directions about the sphere-fit centre; sets grid weights (≥ 100 points)."""
    c_sph, _ = fit_sphere_linear(d.m)
    u0 = (d.m - c_sph) / np.linalg.norm(d.m - c_sph, axis=1)[:, None]
    if o.even_weighting and len(d.m) >= 100:      # fewer points: hand-placed shots, keep equal
        d.w, _ = _grid_weights(u0)
    return u0


def _closed_form(method: str):
    return fit_quadric_classic if method == "classic" else fit_ellipsoid_dls


def _initial_guess(method: str, d: _Data, warnings: list) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form start (centre, T): sphere, quadric or ellipsoid-specific fit."""
    if method == "hard_iron":
        c0, T0 = fit_sphere_linear(d.m, d.w)
        return c0, np.eye(3) / T0
    if method in ("classic", "ellipsoid_dls"):
        return _closed_form(method)(d.m, d.w)
    try:
        return fit_ellipsoid_dls(d.m, d.w)
    except FitError:
        c0, T0 = fit_sphere_linear(d.m, d.w)
        warnings.append("ellipsoid_dls start failed; started from the sphere fit")
        return c0, np.eye(3) / T0


def _temperature_terms(method: str, d: _Data, temp_given: bool, o: FitOptions,
                       warnings: list) -> tuple[int, bool, float]:
    """Offset order to start with, whether s is fitted, and the temperature span."""
    auto_order = o.offset_order == "auto"
    n_o, fit_s, span, tnote = _temp_terms(o.temp_model, d, temp_given, o.min_temp_span_c,
                                          1 if auto_order else int(o.offset_order))
    if method in ("classic", "ellipsoid_dls"):
        n_o, fit_s = 0, False
        if temp_given and span >= o.min_temp_span_c:
            tnote = f"method {method} is closed-form: no temperature terms (use an iterative method)"
    if tnote and temp_given:
        warnings.append(tnote)
    return n_o, fit_s, span


def _axis_mapping(method: str, d: _Data, c0, T0, o: FitOptions, warnings: list):
    """Accel-aided methods: the signed permutation raw → body (48-candidate scan) applied to T0."""
    if method not in ACCEL_METHODS:
        return T0, None
    u_sym = (d.m - c0) @ T0.T
    P, axis_scan = _scan_axes(u_sym, d.a, d.w, o.dip_sign if o.detect_axes else None,
                              o.detect_axes)
    if o.axis_map_hint:
        Ph = axis_map_matrix(o.axis_map_hint)
        axis_scan["hint"] = o.axis_map_hint
        if o.detect_axes and axis_scan["axis_map"] != o.axis_map_hint \
                and axis_scan["separation"] >= 2.0:
            warnings.append(f"axis mapping: the hint {o.axis_map_hint} disagrees with the data "
                            f"({axis_scan['axis_map']}, {axis_scan['separation']:.1f}× better); "
                            "the hint was used: check the sensor description")
        P = Ph
    elif axis_scan.get("ambiguous"):
        warnings.append(axis_scan["ambiguous"])
    return P @ T0, axis_scan


_MATRIX_KIND = {"hard_iron": "scalar", "classic": "sym", "ellipsoid_dls": "sym",
                "iterative9": "sym", "iterative12": "full"}
_CONSTRAINT = {"accel_dot": "dot", "accel_cross": "cross", "accel_det": "det"}


def _is_iterative(method: str) -> bool:
    return method not in ("classic", "ellipsoid_dls")


def _constraint_start(spec: _Spec, d: _Data, c0, T0, o: FitOptions) -> tuple[float, float]:
    """Initial constraint value and the weight making each constraint residual an angle.

    d(sin I) = cos I dI, d(cos I) = −sin I dI, d(cos² I) = −2 sin I cos I dI at the dip seen.
    Sets ``spec.weight_c``; returns (c_init, angle_w)."""
    u = (d.m - c0) @ T0.T
    un = u / np.linalg.norm(u, axis=1)[:, None]
    dots = np.sum(un * d.a, axis=1)
    c_init = {"dot": float(np.mean(dots)),
              "cross": float(np.mean(np.sqrt(1 - dots ** 2))),
              "det": float(np.mean(1 - dots ** 2))}[spec.constraint]
    sI = min(abs(float(np.mean(dots))), 1.0)
    cI = math.sqrt(max(1.0 - sI * sI, 0.0))
    angle_w = {"dot": 1.0 / max(cI, 0.2), "cross": 1.0 / max(sI, 0.2),
               "det": 1.0 / max(2 * sI * cI, 0.2)}[spec.constraint]
    if not spec.unit_constraint:
        angle_w = 1.0
    spec.weight_c = angle_w * (1.0 if o.constraint_weight == "auto" else float(o.constraint_weight))
    return c_init, angle_w


def _balance_constraint(spec: _Spec, p, sub: _Data, angle_w: float, info: dict, o: FitOptions):
    """Variance components: weight the angle residuals by σ_magnitude / σ_angle, refit."""
    for _ in range(4):
        r = _residuals(spec, p, sub, False)[0]
        nm = len(sub.m)
        rm = float(np.sqrt(np.mean(r[:nm] ** 2)))
        ra = float(np.sqrt(np.mean(r[nm:] ** 2))) / spec.weight_c * angle_w
        lam = float(np.clip(rm / max(ra, 1e-12), 0.1, 10.0))
        if abs(angle_w * lam / spec.weight_c - 1.0) < 0.05:
            break
        spec.weight_c = angle_w * lam
        p, info = _lm(spec, p, sub, max_iter=o.max_iter)
    return p, info


def _outliers(spec: _Spec, p, d: _Data, keep: np.ndarray, o: FitOptions) -> np.ndarray | None:
    """New kept set after one outlier round on all points, or None when it is final."""
    r_all = _residuals(spec, p, _Data(m=d.m, dT=d.dT, a=d.a, w=np.ones(len(d.m)),
                                      n_in=d.n_in, kind=d.kind, noise_ut=None), False)[0]
    nres = len(d.m)
    rr = np.abs(r_all[:nres])
    if spec.constraint:
        rr = np.maximum(rr, np.abs(r_all[nres:]))
    sig = 1.4826 * np.median(rr[keep]) + 1e-12
    new_keep = rr <= o.outlier_sigma * max(sig, 1e-6)
    if o.outlier_sigma <= 0 or np.array_equal(new_keep, keep) or new_keep.sum() < 0.5 * len(keep):
        return None
    return new_keep


def _solve(method: str, d: _Data, c0, T0, n_o: int, fit_s: bool, o: FitOptions) -> _Solution:
    """Fit with offset order n_o: LM (or closed form) + up to 3 outlier rounds."""
    H0 = np.zeros((3, n_o + 1))
    H0[:, 0] = c0
    spec = _Spec(matrix=_MATRIX_KIND.get(method, "full"), offset_order=n_o, sens=fit_s,
                 constraint=_CONSTRAINT.get(method),
                 unit_constraint=(o.constraint_form == "angle"))
    c_init, angle_w = (_constraint_start(spec, d, c0, T0, o) if spec.constraint
                       else (0.0, 1.0))
    p = _pack(spec, T0, H0, 0.0, c_init)
    keep = np.ones(len(d.m), bool)
    info: dict[str, Any] = {}
    for rnd in range(3):
        sub = _subset(d, keep)
        if _is_iterative(method):
            p, info = _lm(spec, p, sub, max_iter=o.max_iter)
            if spec.constraint and o.constraint_weight == "auto":
                p, info = _balance_constraint(spec, p, sub, angle_w, info, o)
        else:
            if rnd > 0:
                c0, T0 = _closed_form(method)(sub.m, sub.w)
                H0[:, 0] = c0
                p = _pack(spec, T0, H0, 0.0, 0.0)
            info = {"converged": True, "reason": "closed form", "iterations": 0}
        if not info.get("converged", False):
            break             # residuals of an unconverged fit do not identify outliers
        new_keep = _outliers(spec, p, d, keep, o)
        if new_keep is None:
            break
        keep = new_keep
    return _Solution(spec=spec, p=p, info=info, keep=keep, angle_w=angle_w)


def _select_offset_order(method: str, d: _Data, c0, T0, sol: _Solution, fit_s: bool,
                         o: FitOptions, warnings: list) -> tuple[_Solution, dict | None]:
    """offsets(T) order 1…max_offset_order on evidence: BIC over the common kept points."""
    n_o = sol.spec.offset_order
    if not (o.offset_order == "auto" and n_o >= 1 and _is_iterative(method)):
        return sol, None
    if not sol.info.get("converged", False):
        warnings.append("offset order not chosen by BIC: the order-1 fit did not converge")
        return sol, None
    fits = {n_o: sol}
    for k in range(n_o + 1, o.max_offset_order + 1):
        fits[k] = _solve(method, d, c0, T0, k, fit_s, o)
    common = np.logical_and.reduce([f.keep for f in fits.values()])
    dall = _subset(d, common, weights="ones")
    order_sel = {}
    w_ref = sol.spec.weight_c                 # one residual scale for all orders
    for k, f in fits.items():
        r = _residuals(replace(f.spec, weight_c=w_ref), f.p, dall, False)[0]
        nr = len(r)
        order_sel[k] = float(nr * math.log(max(float(r @ r), 1e-300) / nr) +
                             len(f.p) * math.log(nr))
    best = min(order_sel, key=order_sel.get)
    return fits[best], order_sel


def _calibration(method: str, d: _Data, sol: _Solution, fit_s: bool, t_range,
                 o: FitOptions) -> tuple[MagCalibration, dict | None]:
    """The solved parameters as a calibration scaled to |det A| = 1, and their 1-σ errors."""
    pstd = (_param_uncertainty(sol.spec, sol.p, _subset(d, sol.keep), method)
            if _is_iterative(method) else None)
    A, H, s, _ = _unpack(sol.spec, sol.p)
    detA = float(np.linalg.det(A))
    if not np.isfinite(detA) or abs(detA) < 1e-300:
        raise FitError(f"mag fit ({method}): singular matrix; data cannot determine the model")
    scale = abs(detA) ** (1.0 / 3.0)
    if pstd:   # matrix entries were estimated at the fit's scale (|B| = 1): to |det A| = 1
        pstd = {k: (v / scale if k[:1] == "A" and k[1:].isdigit() and v is not None else v)
                for k, v in pstd.items()}
    temp_terms = sol.spec.offset_order > 0 or fit_s
    cal = MagCalibration(method=method, matrix=(A / scale).tolist(), offset_poly=H.tolist(),
                         sens_tc_per_c=float(s), t_ref_c=float(o.t_ref_c),
                         t_min_c=t_range[0] if (t_range and temp_terms) else None,
                         t_max_c=t_range[1] if (t_range and temp_terms) else None,
                         field_ut=float(1.0 / scale))
    return cal, pstd


def _diagnostics(cal: MagCalibration, d: _Data, sol: _Solution, u0: np.ndarray,
                 temp_given: bool, t_ref_c: float) -> None:
    """Residual, dip and its spread, axis map, coverage on the points used (sets them on cal)."""
    keep = sol.keep
    b = cal.correct(d.m, d.dT + t_ref_c if temp_given else None)
    mag_res = np.linalg.norm(b, axis=1) - cal.field_ut
    cal.residual_rms_ut = float(np.sqrt(np.mean(mag_res[keep] ** 2)))
    up = d.a
    if up is not None:
        bn = b / np.linalg.norm(b, axis=1)[:, None]
        dips = np.rad2deg(np.arcsin(np.clip(-np.sum(bn * up, axis=1), -1, 1)))
        cal.dip_deg = float(np.mean(dips[keep]))
        cal.stats["dip_std_deg"] = float(np.std(dips[keep]))
    if cal.method in ACCEL_METHODS:
        M = np.asarray(cal.matrix)
        cal.axis_map = axis_map_name(nearest_signed_permutation(M @ _sqrtm_inv_sym(M)))
    bu = b / np.linalg.norm(b, axis=1)[:, None]
    cal.coverage = coverage_report(u0, up, bu if up is not None else None)


def _heading_sigma(cal: MagCalibration, dip_std) -> float:
    """Heading 1-σ estimate [deg]: the horizontal-plane angular residual."""
    F = cal.field_ut
    if cal.dip_deg is not None:
        cosI = max(math.cos(math.radians(cal.dip_deg)), 0.05)
        return float(np.rad2deg(math.sqrt(cal.residual_rms_ut ** 2 +
                                          (dip_std * math.pi / 180 * F) ** 2) / (F * cosI)))
    return float(np.rad2deg(cal.residual_rms_ut / (F * 0.5)))


def _fit_stats(cal: MagCalibration, d: _Data, sol: _Solution, plan: dict, span: float,
               fit_s: bool, order_sel, axis_scan, pstd, t0: float) -> dict:
    spec, info = sol.spec, sol.info
    _, _, _, cst = _unpack(spec, sol.p)
    dip_std = cal.stats.get("dip_std_deg")
    return {"n_samples": int(d.n_in), "n_points": int(len(d.m)), "points": d.kind,
            "n_rejected": int((~sol.keep).sum()), "n_spike_samples": int(d.n_spikes),
            "iterations": int(info.get("iterations", 0)),
            "converged": bool(info.get("converged", False)),
            "stop_reason": info.get("reason"), "n_params": int(len(sol.p)),
            "temperature_span_c": float(span), "offset_order": int(spec.offset_order),
            "offset_order_bic": (None if order_sel is None else
                                 {str(k): v for k, v in order_sel.items()}),
            "sens_fitted": bool(fit_s), "dip_std_deg": dip_std,
            "noise_ut": d.noise_ut, "heading_sigma_est_deg": _heading_sigma(cal, dip_std),
            "planarity": plan["thickness_ratio"], "constraint": spec.constraint,
            "constraint_value": float(cst) if spec.constraint else None,
            "constraint_weight": (float(spec.weight_c / sol.angle_w) if spec.constraint
                                  else None),
            "axis_scan": axis_scan, "param_std": pstd,
            "fit_time_s": time.perf_counter() - t0}


def fit_ellipse_2d(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Algebraic ellipse fit a x² + b xy + c y² + d x + e y = 1 on (n,2) points.

    Returns (centre (2,), T (2,2) symmetric with |T (p − c)| ≈ 1); FitError for
    a hyperbola or too few directions.
    """
    x, c0, s = _normalise_points(p)
    X, Y = x.T
    D = np.column_stack([X * X, X * Y, Y * Y, X, Y])
    if np.linalg.matrix_rank(D, tol=1e-9 * np.linalg.norm(D)) < 5:
        raise FitError("planar2d: too few directions in the plane; turn the unit a full circle")
    a, b, c, dd, e = np.linalg.lstsq(D, np.ones(len(X)), rcond=None)[0]
    M = np.array([[a, b / 2], [b / 2, c]])
    if np.linalg.det(M) <= 0:
        raise FitError("planar2d: conic is a hyperbola, not an ellipse; turn the unit a full circle")
    cen = -0.5 * np.linalg.solve(M, [dd, e])
    k = 1.0 + cen @ M @ cen
    if not np.all(np.linalg.eigvalsh(M / k) > 0):
        raise FitError("planar2d: imaginary ellipse; data degenerate")
    return c0 + s * cen, _sqrtm_sym(M / k) / s


def _fit_planar2d(d: _Data, plan: dict, t_ref_c: float, lim: dict, warnings: list, t0: float):
    """2-D hard + soft iron in the plane of the data; the normal axis is only scaled.

    Headings are right only while the unit stays in (is levelled to) that plane."""
    x = d.m - d.m.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    E, nrm = vt[:2].T, vt[2]                                    # in-plane basis, normal
    c2, T2 = fit_ellipse_2d(d.m @ E)
    g = math.sqrt(np.linalg.det(T2))
    B = np.column_stack([E, nrm])
    A = B @ np.block([[T2, np.zeros((2, 1))], [np.zeros((1, 2)), np.array([[g]])]]) @ B.T
    h = E @ c2 + nrm * float(np.mean(d.m @ nrm))               # normal offset: plane height
    scale = abs(np.linalg.det(A)) ** (1 / 3)
    cal = MagCalibration(method="planar2d", matrix=(A / scale).tolist(),
                         offset_poly=h[:, None].tolist(), t_ref_c=float(t_ref_c),
                         field_ut=1.0 / scale)
    b = cal.correct(d.m)
    r = np.linalg.norm(b, axis=1) - cal.field_ut
    cal.residual_rms_ut = float(np.sqrt(np.mean(r ** 2)))
    ang = np.arctan2(d.m @ E[:, 1] - c2[1], d.m @ E[:, 0] - c2[0])
    cal.coverage = {"circle_fraction": float(np.unique((np.rad2deg(ang) + 180) // 15).size / 24),
                    "n_points": int(len(d.m))}
    cal.stats = {"n_samples": int(d.n_in), "n_points": int(len(d.m)), "points": d.kind,
                 "converged": True, "stop_reason": "closed form", "iterations": 0,
                 "plane_normal": nrm.tolist(), "planarity": plan["thickness_ratio"],
                 "fit_time_s": time.perf_counter() - t0}
    warnings = list(warnings) + ["planar2d: the field magnitude is that of the plane "
                                 "components plus the mean normal offset; headings valid only "
                                 "with the unit in the calibration plane"]
    reasons = []
    if not plan["planar"]:
        reasons.append(f"data are not planar (thickness {plan['thickness_ratio']:.2f} of "
                             "extent): the 2-D model ignores tilt; use a 3-D method")
    if cal.coverage["circle_fraction"] < 0.75:
        reasons.append(f"only {100 * cal.coverage['circle_fraction']:.0f}% of the circle "
                       "seen; turn the unit a full circle")
    cal.qc = qc_result(reasons, warnings=warnings, checks={})
    return cal


def _param_names(spec: _Spec) -> list[str]:
    names = {"scalar": ["k"], "sym": [f"A{i}{j}" for i, j in _SYM_IDX],
             "full": [f"A{i}{j}" for i in range(3) for j in range(3)]}[spec.matrix]
    names += [f"h{k}_{ax}" for k in range(spec.offset_order + 1) for ax in "xyz"]
    if spec.sens:
        names.append("sens")
    if spec.constraint:
        names.append(spec.constraint)
    return names


def _param_uncertainty(spec: _Spec, p, d: _Data, method: str) -> dict:
    """1-σ standard errors from (JᵀJ)⁻¹ σ²; FitError when a parameter is undetermined.

    For ``iterative12`` (magnitude only) the three rotation directions are
    unobservable by construction and are projected out instead of refused.
    """
    r, J = _residuals(spec, p, d, True)
    m, k = J.shape
    sig2 = float(r @ r) / max(m - k, 1)
    nrm = np.sqrt(np.sum(J * J, axis=0))
    nrm[nrm == 0] = 1.0
    Jn = J / nrm
    w, V = np.linalg.eigh(Jn.T @ Jn)
    tol = 1e-10 * w.max()
    bad = w < tol
    names = _param_names(spec)
    n_gauge = 3 if (method == "iterative12" and not spec.constraint) else 0
    if bad.sum() > n_gauge:
        j = int(np.argmax(np.abs(V[:, np.flatnonzero(bad)[n_gauge]])))
        raise FitError(f"mag fit ({method}): the data cannot determine parameter {names[j]} "
                       "(coverage of directions or temperatures too narrow); rotate through "
                       "more attitudes / temperatures or choose a simpler method")
    winv = np.where(bad, 0.0, 1.0 / np.where(bad, 1.0, w))
    cov = (V * winv) @ V.T * sig2 / np.outer(nrm, nrm)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    out = {n: float(v) for n, v in zip(names, sd)}
    out["condition"] = float(w.max() / max(w[~bad].min(), 1e-300))
    return out


def _sqrtm_inv_sym(M):
    """(MᵀM)^(-1/2): M · this = the orthogonal (polar) factor of M."""
    w, V = np.linalg.eigh(M.T @ M)
    return (V / np.sqrt(w)) @ V.T


def _scan_axes(u: np.ndarray, up: np.ndarray, w: np.ndarray, dip_sign, detect: bool):
    """Pick the signed permutation P making (P u)·up most constant (48 candidates)."""
    un = u / np.linalg.norm(u, axis=1)[:, None]
    if detect:
        Ps, perm, sign, mirror = _permutation_table()    # body axis i ← raw axis perm[i]
        cands = list(Ps)
    else:
        cands, perm, sign = [np.eye(3)], np.array([[0, 1, 2]]), np.ones((1, 3))
        mirror = np.array([-1])
    sd, mu = _axis_scores(np.ascontiguousarray(un), np.ascontiguousarray(up, float),
                          np.ascontiguousarray(w, float), perm, sign, mirror)
    scores = [(float(a), float(b), P) for a, b, P in zip(sd, mu, cands)]
    scores.sort(key=lambda t: t[0])
    best_sd = scores[0][0]
    # P and −P give the same spread with opposite dip: resolve by hemisphere or handedness
    tied = [t for t in scores if t[0] <= best_sd * 1.0001 + 1e-12]
    note = None
    if len(tied) > 1:
        if dip_sign is not None:
            pick = min(tied, key=lambda t: 0 if np.sign(-t[1]) == np.sign(dip_sign) else 1)
        else:
            pick = min(tied, key=lambda t: 0 if np.linalg.det(t[2]) > 0 else 1)
            if np.linalg.det(pick[2]) > 0 and -pick[1] < 0:
                note = ("axis mapping: chose the right-handed mapping, giving upward dip "
                        "(southern hemisphere?); set dip_sign to confirm")
    else:
        pick = scores[0]
    pick_abs = np.abs(pick[2])       # the best candidate that is not ±pick (nor pick)
    nxt = next((t for t in scores if not np.array_equal(np.abs(t[2]), pick_abs)), None)
    sep = nxt[0] / max(pick[0], 1e-12) if nxt else float("inf")
    rep = {"axis_map": axis_map_name(pick[2]), "spread": float(pick[0]),
           "next_spread": float(nxt[0]) if nxt else None, "separation": float(sep),
           "proper": bool(np.linalg.det(pick[2]) > 0)}
    if detect and sep < 2.0:
        note = (f"axis mapping {rep['axis_map']} only {sep:.1f}× better than the next "
                "candidate: tilt coverage too small to be sure")
    rep["ambiguous"] = note
    return pick[2], rep


@jit
def _axis_scores(un, up, w, perm, sign, mirror):
    """Spread and weighted mean of (P û)·up over the points for each signed permutation P
    (row p: body axis i = sign[p, i] × raw axis perm[p, i]), as np.average gives them: the
    weighted sums over the points in numpy's pairwise order, over the weights' sum.
    ``mirror[p]``: the row of −P when it comes before p (else −1): −P's values are
    P's negated, so its spread is P's and its mean P's negated (exactly: rounding is
    symmetric), not computed again."""
    k, n_p = len(un), len(perm)
    wsum = pairwise_sum(w, 0, k)
    c, buf = np.empty(k), np.empty(k)
    sd, mu = np.empty(n_p), np.empty(n_p)
    for p in range(n_p):
        if mirror[p] >= 0:
            sd[p], mu[p] = sd[mirror[p]], -mu[mirror[p]]
            continue
        for i in range(k):
            acc = 0.0
            for j in range(3):
                acc += (sign[p, j] * un[i, perm[p, j]]) * up[i, j]
            c[i] = acc
            buf[i] = acc * w[i]
        mu[p] = pairwise_sum(buf, 0, k) / wsum
        for i in range(k):
            d = c[i] - mu[p]
            buf[i] = (d * d) * w[i]
        sd[p] = np.sqrt(pairwise_sum(buf, 0, k) / wsum)
    return sd, mu


def _clipped_axes(extremes, min_frac: float = 0.03, min_count: int = 5) -> list[dict]:
    """Axes whose readings pile up at their extreme value (stuck at the part's full scale),
    over the rows with every value finite: ``extremes`` as :func:`_row_checks` finds them."""
    out = []
    n, hi, lo, n_hi, n_lo = extremes
    if n < 10:
        return out
    for j, ax in enumerate("xyz"):
        for end, v, k in (("max", hi[j], n_hi[j]), ("min", lo[j], n_lo[j])):
            if k >= max(min_count, min_frac * n) and hi[j] > lo[j]:
                out.append({"axis": ax, "end": end, "value": float(v), "count": int(k)})
    return out


def _usable_rows(m, T, acc):
    """:func:`_row_checks` of the raw magnetometer (n, 3), the temperatures (n,) and the
    accelerometer (n, 3) (either may be None)."""
    return _row_checks(np.ascontiguousarray(m, float),
                       np.zeros(0) if T is None else np.ascontiguousarray(T, float),
                       np.zeros((0, 3)) if acc is None else np.ascontiguousarray(acc, float))


@jit
def _track_extremes(v, hi, n_hi, lo, n_lo):
    """The largest and smallest value so far and how many times each came, after ``v``
    (the rarely taken branches outside: a new extreme or a tie is rare)."""
    if v >= hi:
        if v > hi:
            hi, n_hi = v, 1
        else:
            n_hi += 1
    if v <= lo:
        if v < lo:
            lo, n_lo = v, 1
        else:
            n_lo += 1
    return hi, n_hi, lo, n_lo


@jit
def _row_checks(m, T, acc):
    """One pass over the rows: which have every value finite — the magnetometer's (n, 3),
    the temperature (``T`` empty: none) and the accelerometer's (``acc`` empty: none) —
    and, over the rows whose magnetometer values are all finite, their number, each
    axis's largest and smallest value and how many rows hold each (the clipping check).
    A value is finite when value · 0 is 0 (inf and NaN give NaN): no branch per value."""
    n = len(m)
    ok = np.empty(n, np.bool_)
    use_t, use_a = len(T) > 0, len(acc) > 0
    hi0 = hi1 = hi2 = -np.inf
    lo0 = lo1 = lo2 = np.inf
    nh0 = nh1 = nh2 = nl0 = nl1 = nl2 = 0
    rows = 0
    for i in range(n):
        x, y, z = m[i, 0], m[i, 1], m[i, 2]
        if (x * 0.0 + y * 0.0) + z * 0.0 != 0.0:
            ok[i] = False
            continue
        rows += 1
        hi0, nh0, lo0, nl0 = _track_extremes(x, hi0, nh0, lo0, nl0)
        hi1, nh1, lo1, nl1 = _track_extremes(y, hi1, nh1, lo1, nl1)
        hi2, nh2, lo2, nl2 = _track_extremes(z, hi2, nh2, lo2, nl2)
        e = 0.0
        if use_t:
            e += T[i] * 0.0
        if use_a:
            e += (acc[i, 0] * 0.0 + acc[i, 1] * 0.0) + acc[i, 2] * 0.0
        ok[i] = e == 0.0
    return ok, (rows, np.array([hi0, hi1, hi2]), np.array([lo0, lo1, lo2]),
                np.array([nh0, nh1, nh2]), np.array([nl0, nl1, nl2]))


def _acceptance(cal: MagCalibration, lim: dict, warnings: list[str], info: dict,
                o: FitOptions | None = None) -> dict:
    """QC checks with reasons: field (absolute when an expected field is known), offsets,
    matrix, residual, coverage, dip spread (and dip vs expected), clipping, convergence."""
    A = np.asarray(cal.matrix)
    sv = np.linalg.svd(A, compute_uv=False)
    sv = sv / np.prod(sv) ** (1.0 / 3.0)                   # gains at |det A| = 1
    k = float(cal.stats.get("ut_per_raw", 1.0))             # raw unit → µT
    h0 = np.asarray(cal.offset_poly)[:, 0] * k
    counts = o is not None and o.raw_unit == "counts"
    expected = (o.expected_field if o is not None else None) or {}
    checks = {}
    warnings = list(warnings)

    def chk(name, value, ok, limit, why):
        checks[name] = qc_result([] if ok else [why], value=_jsonable(value),
                                 limit=_jsonable(limit))
        if not ok:
            reasons.append(why)

    reasons: list[str] = []
    F = cal.field_ut
    Ff = float(cal.stats.get("field_found", F))            # before scaling to the expected
    if counts:
        warnings.append(f"mag scale unknown (counts): the field was scaled to "
                        f"{F:.4g} µT ({cal.stats.get('field_scaled_to')}); its absolute "
                        "magnitude cannot be checked")
    else:
        chk("field_ut", Ff, lim["field_min_ut"] <= Ff <= lim["field_max_ut"],
            [lim["field_min_ut"], lim["field_max_ut"]],
            f"field {Ff:.3g} outside {lim['field_min_ut']}–{lim['field_max_ut']} µT (units not "
            "µT: give scale.mag in --sensor, or a magnetic disturbance)")
        if expected.get("field_ut"):
            Fe = float(expected["field_ut"])
            dev = abs(Ff - Fe) / Fe
            tol = lim["field_expected_tol_frac"]
            chk("field_vs_expected", dev, dev <= tol, tol,
                f"field found {Ff:.3g} µT vs expected {Fe:.3g} µT "
                f"({expected.get('source', 'given')}): {100 * dev:.0f}% off (> {100 * tol:.0f}%);"
                " move away from iron and electronics, or check scale.mag")
    hmax = float(np.max(np.abs(h0)))
    chk("offset_max_ut", hmax, hmax <= lim["offset_max_ut"], lim["offset_max_ut"],
        f"hard-iron offset {hmax:.3g} exceeds {lim['offset_max_ut']} µT")
    cond = float(sv[0] / sv[-1])
    chk("condition", cond, cond <= lim["condition_max"], lim["condition_max"],
        f"matrix condition {cond:.3g} > {lim['condition_max']} (strong soft iron or bad fit)")
    chk("singular_values", sv.tolist(), sv.min() >= lim["sv_min"] and sv.max() <= lim["sv_max"],
        [lim["sv_min"], lim["sv_max"]],
        f"matrix gains {np.round(sv, 3).tolist()} outside [{lim['sv_min']}, {lim['sv_max']}]")
    rf = cal.residual_rms_ut / F if F > 0 else float("inf")
    chk("residual_frac", rf, rf <= lim["residual_max_frac"], lim["residual_max_frac"],
        f"residual RMS {cal.residual_rms_ut:.3g} is {100 * rf:.2f}% of the field "
        f"(> {100 * lim['residual_max_frac']:.1f}%)")
    cov = cal.coverage.get("field_direction_fraction", 0.0)
    chk("coverage", cov, cov >= lim["coverage_min"], lim["coverage_min"],
        f"coverage fraction {cov:.2f}: only {100 * cov:.0f}% of field directions seen "
        f"(< {100 * lim['coverage_min']:.0f}%): turn the unit through more attitudes, about "
        "every axis")
    if cal.dip_deg is not None and cal.stats.get("dip_std_deg") is not None:
        ds = cal.stats["dip_std_deg"]
        moving = (cal.stats.get("selection") or {}).get("kind") == "quasi-static samples"
        dmax = lim["dip_std_max_deg_moving" if moving else "dip_std_max_deg"]
        chk("dip_std_deg", ds, ds <= dmax, dmax,
            f"dip varies by {ds:.2f}° (> {dmax}°) across "
            f"{'quasi-static samples' if moving else 'holds'}: misalignment, motion or "
            "accelerometer not calibrated")
        if expected.get("dip_deg") is not None:
            de = float(expected["dip_deg"])
            dd = abs(cal.dip_deg - de)
            tol = lim["dip_expected_tol_deg"]
            chk("dip_vs_expected", dd, dd <= tol, tol,
                f"dip found {cal.dip_deg:.1f}° vs expected {de:.1f}° "
                f"({expected.get('source', 'given')}): {dd:.1f}° off (> {tol:g}°); move away "
                "from iron, or check the site and the accelerometer")
    elif o is not None and cal.method != "planar2d":
        warnings.append("magnetometer only: the dip angle, the heading accuracy and the "
                        "magnetometer-to-body rotation cannot be checked without an "
                        "accelerometer")
    clipped = cal.stats.get("clipped") or []
    chk("clipped", len(clipped), not clipped, 0,
        "; ".join(f"mag axis {c['axis']} clipped: {c['count']} readings stuck at {c['value']:.6g}"
                  f" (the part's full scale); lower the gain / choose a larger range"
                  for c in clipped) or "clipped")
    chk("converged", bool(info.get("converged", False)), bool(info.get("converged", False)),
        True, f"fit did not converge ({info.get('reason')})")
    return qc_result(reasons, warnings=list(warnings), checks=checks)


# ============================================================================ comparison
COMPARE_METHODS = ("raw", "hard_iron", "classic", "ellipsoid_dls", "iterative9", "accel_dot",
                   "accel_dot+T")


def compare_methods(mag, temp_c=None, accel_body=None, static_mask=None, *,
                    methods=COMPARE_METHODS, t_ref_c: float = 25.0,
                    headings_deg=None, reference: str | MagCalibration = "best",
                    temps_c=None, **fit_kw) -> dict:
    """Fit every method on the unit's own data; heading error (deg) versus heading.

    The error curve of each method is computed on synthetic level readings at
    ``headings_deg`` (default every 5°) made raw through the *reference*
    calibration (the accelerometer-aided temperature-aware fit when possible,
    "best"): err(ψ) = heading(method.correct(raw_ref(ψ, T), T)) − ψ, at t_ref_c,
    or at each of ``temps_c`` (list, or "range" = the reference's t_min, t_ref,
    t_max; then ``error_deg`` is one row per temperature).  ``raw`` uses the
    raw readings as if calibrated.  ``raw`` and the methods without an
    accelerometer (their output is in the magnetometer's axes) are turned into
    the body frame by the reference's ``axis_map``.  Returns ``{"headings_deg": [...],
    "temps_c": [...], "methods": {name: {"error_deg": [...], "rms_deg",
    "max_deg", "qc_pass", "residual_rms_ut", "dip_std_deg" (accel-aided) | "error" (if
    refused)}}, "reference": name, "dip_deg", "dip_assumed", "field_ut", "errors"}``.

    Pass the points the compared calibration was fitted on (static shots, quasi-static
    samples or static-hold means: ``thermocal.models.calibration.mag_points``, with its
    ``selection`` in ``fit_kw``) so every method is fitted on the same points.
    """
    hd = np.arange(0.0, 360.0, 5.0) if headings_deg is None else np.asarray(headings_deg, float)
    cals: dict[str, MagCalibration | None] = {}
    errors: dict[str, str] = {}
    for name in methods:
        if name == "raw":
            continue
        base, _, tflag = name.partition("+")
        try:
            cals[name] = fit_magnetic(
                mag, temp_c if tflag else (temp_c if base in ("classic", "ellipsoid_dls") else None),
                accel_body if base in ACCEL_METHODS else None, static_mask,
                method=base, t_ref_c=t_ref_c, **fit_kw)
        except FitError as exc:
            cals[name] = None
            errors[name] = str(exc)
    if isinstance(reference, MagCalibration):
        ref, ref_name = reference, "given"
    else:
        order = [n for n in ("accel_dot+T", "accel_dot", "iterative9", "ellipsoid_dls",
                             "classic", "hard_iron") if cals.get(n) is not None]
        if not order:
            raise FitError("compare_methods: no method could be fitted; see the individual errors")
        ref_name = order[0]
        ref = cals[ref_name]
    # Methods without an accelerometer correct into the magnetometer's own axes; they are
    # scored in the body frame through the reference's axis map (the sensor mounting),
    # as 'raw' is, so a mounting such as -Y-X-Z is not counted as their heading error.
    mount = mag_to_body_matrix(ref)
    dip_assumed = ref.dip_deg is None
    dip = 60.0 if dip_assumed else ref.dip_deg          # no accelerometer: a typical dip
    F = ref.field_ut
    I = math.radians(dip)
    psi = np.deg2rad(hd)
    # level device heading psi: body = world rotated by -psi about z
    b_world = F * np.array([0.0, math.cos(I), -math.sin(I)])
    Bb = np.column_stack([-b_world[1] * np.sin(psi), b_world[1] * np.cos(psi),
                          np.full_like(psi, b_world[2])])
    up = np.tile([0.0, 0.0, 1.0], (len(psi), 1))
    if temps_c is None:
        temps = [float(t_ref_c)]
    elif isinstance(temps_c, str) and temps_c == "range":
        lo = ref.t_min_c if ref.t_min_c is not None else t_ref_c
        hi = ref.t_max_c if ref.t_max_c is not None else t_ref_c
        temps = sorted({float(lo), float(t_ref_c), float(hi)})
    else:
        temps = [float(t) for t in temps_c]
    out = {"headings_deg": hd.tolist(), "reference": ref_name, "dip_deg": dip,
           "dip_assumed": dip_assumed, "errors": errors, "temps_c": temps,
           "field_ut": F, "methods": {}}
    for name in methods:
        if name != "raw" and cals.get(name) is None:
            out["methods"][name] = {"error": errors.get(name, "not fitted"), "error_deg": None}
            continue
        per_t = []
        for T in temps:
            tt = np.full(len(psi), T)
            raw = ref.raw_from_body(Bb, tt)
            mb = raw if name == "raw" else cals[name].correct(raw, tt)
            if name == "raw" or cals[name].method not in ACCEL_METHODS:
                mb = mb @ mount.T
            per_t.append(wrap180(tilt_compensated_heading(up, mb) - hd))
        err = np.array(per_t)
        entry = {"error_deg": err.tolist() if len(temps) > 1 else err[0].tolist(),
                 "rms_deg": float(np.sqrt(np.mean(err ** 2))),
                 "max_deg": float(np.max(np.abs(err)))}
        if name != "raw":
            entry["qc_pass"] = bool(cals[name].qc.get("pass"))
            entry["residual_rms_ut"] = cals[name].residual_rms_ut
            entry["dip_std_deg"] = cals[name].stats.get("dip_std_deg")
        out["methods"][name] = entry
    return out
