"""Static holds of a recording as labels, and one pass over its static rows that keeps
what validation scores.

Validation scores a calibration on the means of its static holds (noise averaged
out) and, for a compass, on the heading, dip and field of its level static samples.
Each static row is labelled with its hold (:func:`hold_labels`); :func:`static_holds_pass`
then calibrates the static rows a few hundred at a time, as
:func:`~thermocal.models.calibration.apply_calibration` calibrates them (no calibrated
copy of the recording is made), sums them per hold (row after row, as
``np.bincount`` with weights summed them, a block of ``ROW_BLOCK`` rows at a time) and
keeps the heading terms of the level ones — one compiled pass
(:func:`_static_holds_kernel`), each calibrated row used while it is in the cache.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from . import ROW_BLOCK, row_blocks
from .accel import _corrected
from .calibration import _apply_plan, _gyro_corrected
from .compiled import fma, jit
from .heading import (_asin_deg, _compass_rest, _compass_up, _heading_deg, below_pitch,
                      level_bounds, mounting_axes)
from .segmentation import run_edges


def hold_labels(static: np.ndarray, min_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Each static row's hold (in row order): its number among the holds of at least
    ``min_len`` rows, or that count for a shorter hold; and those holds' lengths."""
    starts, stops = run_edges(static)
    lengths = stops - starts
    scored = lengths >= min_len
    n = int(np.count_nonzero(scored))
    label = np.full(len(lengths), n, np.int64)
    label[scored] = np.arange(n)
    return np.repeat(label, lengths), lengths[scored]


SENSORS3 = ("gyro", "accel", "mag")
CHUNK_ROWS = 256        # rows calibrated at a time inside the pass (they stay in the cache)
_NONE2 = np.zeros((0, 3))


def static_holds_pass(cal, samples, static: np.ndarray, min_len: int, *, compass: bool = False,
                      keep: np.ndarray | None = None, max_pitch_deg: float = 60.0,
                      switch_pitch_deg: float = 70.0) -> dict[str, Any]:
    """Calibrate the static rows of ``samples`` (``static`` (n,) bool) and keep what
    validation scores, in one pass: ``summary`` (:func:`apply_calibration`'s),
    ``n_static``, ``means`` per calibrated sensor (each static hold of at least ``min_len``
    rows, (n_holds, 3)) and, with ``compass`` (accel and mag calibrated), ``points``: the
    static rows with |pitch| < ``max_pitch_deg`` (and ``keep`` (n,) bool), in row order:
    ``rows`` (their positions in ``samples``), ``heading_deg``, ``dip_deg``, ``field``
    (as :func:`~thermocal.models.heading.compass_points` gives them, default mounting);
    None without.  Every value is the one the calibrated copy of ``samples`` gives."""
    st = np.asarray(static, bool)
    if st.shape != (len(samples),):     # the kernel reads rows unchecked: one mask row per sample
        raise ValueError(f"static mask: {st.shape} rows for {len(samples)} samples")
    rows = np.ascontiguousarray(np.flatnonzero(st), np.int64)
    labels, lengths = hold_labels(st, min_len)
    nh = len(lengths)
    plan = _apply_plan(cal, samples)
    have = plan["summary"]["calibrated"]
    compass = bool(compass) and "accel" in have and "mag" in have
    n = len(samples)
    t_eff = plan["t_eff"]
    temp = np.ascontiguousarray(t_eff, float) if t_eff is not None else \
        np.full(n, float(cal.t_ref_c))       # the gyro's; accel and mag: ΔT = 0
    arr = {s: np.ascontiguousarray(plan["raw"][s], float) if s in have else _NONE2
           for s in SENSORS3}
    g = cal.gyro.model if "gyro" in have else None
    g_coef = np.ascontiguousarray(np.atleast_2d(np.asarray(g.coeffs, float))) if g else \
        np.zeros((3, 1))
    if g_coef.shape[0] != 3 or g_coef.shape[1] < 1:
        raise ValueError(f"gyro model: {g_coef.shape} coefficients, (3, k >= 1) expected")
    g_lim = np.array([g.t_min_c, g.t_max_c, g.t_ref_c], float) if g else np.zeros(3)
    lin = {s: _linear_terms(getattr(cal, s), s) if s in have and s != "gyro" else
           _linear_terms(None, s) for s in ("accel", "mag")}
    rot = np.ascontiguousarray(plan["rot"], float) if plan["rot"] is not None else \
        np.zeros((0, 0))
    _, f, u_dev = mounting_axes(None)
    lo, hi = level_bounds(float(max_pitch_deg)) if compass else (0.0, 0.0)
    kp = np.zeros(0, np.bool_) if keep is None else \
        np.ascontiguousarray(np.asarray(keep, bool)[rows])
    edges = np.array([0] + [b for _, b in row_blocks(len(rows), ROW_BLOCK)], np.int64)
    sums = np.zeros((3, nh + 1, 3))          # the last row of each: the short holds
    pos, s_p, y, x, c, fld = _static_holds_kernel(
        rows, labels, edges, temp, t_eff is not None, arr["gyro"], g_coef, g_lim,
        arr["accel"], *lin["accel"], arr["mag"], *lin["mag"], rot, compass, kp,
        np.ascontiguousarray(f, float), np.ascontiguousarray(u_dev, float),
        float(np.sin(np.deg2rad(min(float(switch_pitch_deg), 90.0)))), lo, hi, sums)
    means = {s: sums[k, :nh] / lengths[:, None] for k, s in enumerate(SENSORS3) if s in have}
    points = None
    if compass:
        near = np.flatnonzero(~(np.abs(s_p) < lo))      # within the margin (or NaN)
        if len(near):
            out = near[~below_pitch(s_p[near], float(max_pitch_deg))]
            if len(out):
                ok = np.ones(len(pos), bool)
                ok[out] = False
                pos, y, x, c, fld = pos[ok], y[ok], x[ok], c[ok], fld[ok]
        points = {"rows": rows[pos], "heading_deg": _heading_deg(y, x),
                  "dip_deg": _asin_deg(-c), "field": fld}
    return {"summary": plan["summary"], "n_static": int(len(rows)), "means": means,
            "points": points}


def _linear_terms(c, sensor: str):
    """(ΔT limits [t_ref, lo, hi], bias or offset polynomial (3, k), matrix (3, 3), scale
    polynomial (3, k) with its zero constant term or (3, 0)) of an accel or mag calibration:
    what its ``correct`` hands :func:`~thermocal.models.accel._corrected`."""
    if c is None:
        return np.zeros(3), np.zeros((3, 0)), np.zeros((3, 3)), np.zeros((3, 0))
    lim = np.array([c.t_ref_c, -np.inf if c.t_min_c is None else c.t_min_c,
                    np.inf if c.t_max_c is None else c.t_max_c], float)
    if sensor == "accel":
        sc = np.asarray(c.scale_coeffs, float)
        sc = np.concatenate([np.zeros((3, 1)), sc], axis=1) if sc.size else np.zeros((3, 0))
        bias = c.bias_coeffs
    else:
        k = float(c.sens_tc_per_c)
        sc = np.array([[0.0, k]] * 3) if k else np.zeros((3, 0))
        bias = c.offset_poly
    return (lim, np.ascontiguousarray(bias, float), np.ascontiguousarray(c.matrix, float),
            np.ascontiguousarray(sc, float))


@jit
def _rotated(v, rot):
    """``v @ rot`` in place, row by row, as numpy's matrix product sums it (fused
    multiply-adds from zero); ``rot`` (0, 0): no mounting."""
    if rot.shape[0] == 0:
        return
    for i in range(v.shape[0]):
        x0, x1, x2 = v[i, 0], v[i, 1], v[i, 2]
        for j in range(3):
            v[i, j] = fma(x2, rot[2, j], fma(x1, rot[1, j], fma(x0, rot[0, j], 0.0)))


@jit
def _chunk(raw, rows, a, b, temp, has_t, lin_lim, bias, mat, scale):
    """The accel or mag rows ``rows[a:b]`` calibrated (:func:`_corrected`, which takes
    each row's ΔT from its temperature: ``lin_lim`` = t_ref, lo, hi), (b − a, 3)."""
    m = b - a
    buf = np.empty((m, 3))
    tb = np.empty(m if has_t else 0)
    for i in range(m):
        r = rows[a + i]
        buf[i, 0], buf[i, 1], buf[i, 2] = raw[r, 0], raw[r, 1], raw[r, 2]
        if has_t:
            tb[i] = temp[r]
    return _corrected(buf, tb, lin_lim[0], lin_lim[1], lin_lim[2], bias, mat, scale)


@jit
def _static_holds_kernel(rows, labels, edges, temp, has_t, g_raw, g_coef, g_lim,
                         a_raw, a_lim, a_bias, a_mat, a_scale,
                         m_raw, m_lim, m_bias, m_mat, m_scale,
                         rot, compass, keep, f, u_dev, sin_switch, lo, hi, sums):
    """The static pass: the rows ``rows`` calibrated :data:`CHUNK_ROWS` at a time (gyro:
    :func:`~thermocal.models.calibration._gyro_corrected`; accel, mag:
    :func:`_corrected`; then the mounting), summed per hold into ``sums`` (3 sensors,
    n_labels, 3) — within each block ``edges[k]:edges[k + 1]`` the sums start at zero
    and add the rows in order, a run of one label in registers, then go into ``sums`` —
    and, with ``compass``, each row's heading terms (:func:`_compass_up`, then — for
    the rows kept, |sin p| <= ``hi`` (and ``keep``) — :func:`_compass_rest`): (positions
    in ``rows``, sin p, h·east, h·north, cos(accel, field), |field|)."""
    n = rows.shape[0]
    n_lab = sums.shape[1]
    use_g, use_a, use_m = g_raw.shape[0] > 0, a_raw.shape[0] > 0, m_raw.shape[0] > 0
    use_k = keep.shape[0] > 0
    cap = n if compass else 0
    pos = np.empty(cap, np.int64)
    s_p = np.empty(cap)
    y = np.empty(cap)
    x = np.empty(cap)
    c = np.empty(cap)
    fld = np.empty(cap)
    k_out = 0
    block = np.zeros(sums.shape)
    zero = np.zeros((0, 3))
    for e in range(edges.shape[0] - 1):
        block[:] = 0.0
        j = -1
        g0 = g1 = g2 = a0 = a1 = a2 = b0 = b1 = b2 = 0.0
        for a in range(edges[e], edges[e + 1], CHUNK_ROWS):
            b = min(a + CHUNK_ROWS, edges[e + 1])
            G = _gyro_corrected(g_raw, rows[a:b], temp, g_coef, g_lim[0], g_lim[1],
                                g_lim[2]) if use_g else zero
            A = _chunk(a_raw, rows, a, b, temp, has_t, a_lim, a_bias, a_mat, a_scale) \
                if use_a else zero
            M = _chunk(m_raw, rows, a, b, temp, has_t, m_lim, m_bias, m_mat, m_scale) \
                if use_m else zero
            _rotated(G, rot)
            _rotated(A, rot)
            _rotated(M, rot)
            for i in range(b - a):
                lab = labels[a + i]
                if lab != j:
                    if lab < 0 or lab >= n_lab:
                        raise ValueError("static pass: a hold label out of range")
                    if j >= 0:
                        block[0, j, 0], block[0, j, 1], block[0, j, 2] = g0, g1, g2
                        block[1, j, 0], block[1, j, 1], block[1, j, 2] = a0, a1, a2
                        block[2, j, 0], block[2, j, 1], block[2, j, 2] = b0, b1, b2
                    j = lab
                    g0, g1, g2 = block[0, j, 0], block[0, j, 1], block[0, j, 2]
                    a0, a1, a2 = block[1, j, 0], block[1, j, 1], block[1, j, 2]
                    b0, b1, b2 = block[2, j, 0], block[2, j, 1], block[2, j, 2]
                if use_g:
                    g0 += G[i, 0]
                    g1 += G[i, 1]
                    g2 += G[i, 2]
                if use_a:
                    a0 += A[i, 0]
                    a1 += A[i, 1]
                    a2 += A[i, 2]
                if use_m:
                    b0 += M[i, 0]
                    b1 += M[i, 1]
                    b2 += M[i, 2]
                if compass and (not use_k or keep[a + i]):
                    p0, p1, p2 = A[i, 0], A[i, 1], A[i, 2]
                    na, u0, u1, u2, sp = _compass_up(p0, p1, p2, f)
                    if not np.abs(sp) > hi:         # steeper: the rest is not needed
                        hy, hx, _, ca, fm = _compass_rest(p0, p1, p2, M[i, 0], M[i, 1],
                                                          M[i, 2], na, u0, u1, u2, sp, f,
                                                          u_dev, sin_switch)
                        pos[k_out], s_p[k_out], y[k_out], x[k_out] = a + i, sp, hy, hx
                        c[k_out], fld[k_out] = ca, fm
                        k_out += 1
        if j >= 0:
            block[0, j, 0], block[0, j, 1], block[0, j, 2] = g0, g1, g2
            block[1, j, 0], block[1, j, 1], block[1, j, 2] = a0, a1, a2
            block[2, j, 0], block[2, j, 1], block[2, j, 2] = b0, b1, b2
        for k in range(3):
            for jj in range(n_lab):
                for q in range(3):
                    sums[k, jj, q] += block[k, jj, q]
    return pos[:k_out], s_p[:k_out], y[:k_out], x[:k_out], c[:k_out], fld[:k_out]
