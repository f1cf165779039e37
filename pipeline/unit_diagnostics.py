"""Everything the unit report shows, computed ONCE from a calibration and its recordings.

``unit_report_data(cal, samples, params=None, truth=None)`` returns the JSON-safe
dict (format ``thermocal.report.unit``) that :mod:`thermocal.reports.unit_report`
draws. It bins and subsamples the recordings, refits the thermal curves at the
other orders for comparison, fits the three magnetic methods and compares them
(``compare_methods``, or against simulator truth), and runs the mounting test.

The validate stage calls it for each unit whose report will be rendered and
saves the dict as ``out/report-data/<run>.json`` (:func:`save_unit_report_data`);
the report stage only reads that file and renders (no fitting there). The
standalone ``thermocal report unit CAL SAMPLES`` goes through this same function.

Unit report dict (``thermocal.report.unit``, version 1)::

    unit_id, created_utc, software_version, calibration_file
    summary:  pass, reasons [str], t_ref_c, validity_range_c [lo, hi], sensors [str],
              recordings [str], models [{sensor, model, evidence}],
              checks [{sensor, check, value, limit, pass}]
    thermal_notes [str]: why a sensor's temperature section is missing
    thermal:  {sensor: {unit, axes [str], note, per_axis: {axis: {
                 heating|cooling|steady: {temp_c [..], value [..]}   binned medians
                 fits: {linear|parabolic|cubic|model: {temp_c [..], value [..]}}
                 chosen: fit name drawn as the model
                 residual: {heating|cooling|steady: {temp_c, value}}  after compensation
                 residual_rms, residual_max, tempco (unit/°C at T_ref)
                 hysteresis: {temp_c, value} (heating − cooling), hysteresis_max}}}}
    magnetic: unit, method, field_ut, dip_deg, residual_rms_ut, n_samples, n_shown,
              samples {raw|calibrated: [[x, y, z], ...]},
              ellipse {raw|calibrated: {xy|xz|yz: [[u...], [v...]]}}, ellipse_temp_c,
              coverage {az_edges_deg, sin_el_edges, counts [[..]], fraction, what, note},
              heading {reference, note, methods {name: {heading_deg, error_deg,
                       curve_heading_deg, curve_error_deg, rms_deg, max_deg}}},
              orientation {reference, rows [{mounting, rms_deg, max_deg}], worst,
                           mean_rms_deg} or {note}
    acquisition: n_samples, duration_s, rate_hz, dropped_frames, gaps, largest_gap_s,
              temp_span_c [lo, hi], static_fraction,
              recordings [{name, n_samples, duration_s, rate_hz, dropped_frames,
                           temp_min_c, temp_max_c}],
              series {time_s, temp_c, chamber_c, temp_rate_c_per_min, sample_rate_hz,
                      recording_starts_s}
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from thermocal.acquisition.samples import write_text_atomic
from thermocal.models import (ROW_BLOCK, FitError, qc_passed, row_blocks,
                              unique_labels)
from thermocal.models.constants import AXES, GRAVITY, MG_PER_MS2, RAD2DEG
from thermocal.models import heading as mheading
from thermocal.models import magnetic as mmag
from thermocal.models import thermal as mthermal
from thermocal.models.calibration import (COLS, Calibration, mag_points_of, sensor_array,
                                          static_samples, stitch_time)
from thermocal.models import jsonable as _clean  # JSON-safe: numpy → Python, NaN → None

from .config import software_version
from .report_data import UNIT_FORMAT, _now, _r

DISPLAY = {"gyro": (RAD2DEG, "°/s"), "accel": (MG_PER_MS2, "mg"),
           "mag": (1.0, "µT")}
HEADING_METHODS = (("hard iron", "hard_iron"), ("9-parameter", "iterative9"),
                   ("12-parameter", "accel_dot"))
FIT_NAMES = {1: "linear", 2: "parabolic", 3: "cubic"}
MAX_POINTS = 1500        # samples drawn per scatter
REPORT_BLOCK = ROW_BLOCK  # rows calibrated at a time for the coverage; longer binned singly
OBSERVED_CHUNK = 65_536  # rows per chunk of the observed bias (memory, not results)
SERIES_POINTS = 1200     # points per time series


def _arr(df: pd.DataFrame, sensor: str) -> np.ndarray | None:
    """A sensor's (n, 3) readings: the frame's own array (read-only) when it holds one."""
    cols = COLS[sensor]
    return sensor_array(df, cols) if all(c in df.columns for c in cols) else None


def recording_labels(df: pd.DataFrame) -> np.ndarray:
    """Recording of each row: the ``recording`` column, else one per time reset."""
    if "recording" in df.columns:
        rec = df["recording"].to_numpy()
        if len(rec) and isinstance(rec[0], str) and len(unique_labels(rec)) == 1:
            return rec                      # text already, one recording: no string per row
        return df["recording"].astype(str).to_numpy()
    t = df["time_s"].to_numpy(float)
    k = np.concatenate([[0], np.cumsum(np.diff(t) <= 0)])
    if k[-1]:          # one shared string per recording (not one per row)
        return np.array([f"recording {i + 1}" for i in range(int(k[-1]) + 1)], object)[k]
    out = np.empty(len(t), dtype=object)
    out.fill("samples")    # the same object in every row: np.full made 5 M strings (0.36 GB)
    return out


def stitched_time(df: pd.DataFrame, labels: np.ndarray | None = None) -> np.ndarray:
    """Time axis running on across concatenated recordings (as the fit sees it);
    ``labels``: :func:`recording_labels` of ``df`` when the caller has them."""
    return stitch_time(df["time_s"].to_numpy(float),
                       recording_labels(df) if labels is None else labels)


def _on_rows(mask: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n, k) array holding ``values`` at the rows of ``mask`` and NaN elsewhere (the
    per-sample figures of the report use the static samples only: nothing else is
    computed)."""
    out = np.full((len(mask), values.shape[1]), np.nan)
    out[mask] = values
    return out


def _branches(t: np.ndarray, T: np.ndarray) -> np.ndarray:
    """0 steady, 1 heating, 2 cooling: the thermal model's own branch split."""
    fn = getattr(mthermal, "branches", None) or getattr(mthermal, "_branches")
    return np.asarray(fn(t, T), np.int8)      # 0, 1, 2: a byte a sample (held all along)


# ----------------------------------------------------------------------------- thermal
def _binned(Ts, Vs, brs, bin_c, factor) -> list[dict]:
    """Binned medians per branch of each (k, m) array of ``Vs`` (one binning: the same bins
    and the same medians as one array at a time); ``Ts``, ``Vs``, ``brs``: the static
    samples only."""
    if len(Ts) > REPORT_BLOCK:     # long: one array at a time, no (n, 6) copy (same bins)
        bs = [mthermal.bin_by_temperature(Ts, v, bin_c, groups=brs, mad=False) for v in Vs]
        b = {"t": bs[0]["t"], "group": bs[0]["group"],
             "v": np.concatenate([x["v"] for x in bs], axis=1)}
        del bs
    else:
        b = mthermal.bin_by_temperature(Ts, np.concatenate(Vs, axis=1), bin_c, groups=brs,
                                        mad=False)
    outs: list[dict] = [{} for _ in Vs]
    for g, name in ((1, "heating"), (2, "cooling"), (0, "steady")):
        sel = b["group"] == g
        if sel.any():
            order = np.argsort(b["t"][sel])
            temp = _r(b["t"][sel][order])
            vals = b["v"][sel][order]
            j = 0
            for out, v in zip(outs, Vs):
                out[name] = {"temp_c": temp, "value": [_r(factor * vals[:, j + k])
                                                       for k in range(v.shape[1])]}
                j += v.shape[1]
    return outs


def _per_axis(binned: dict, k: int) -> dict:
    return {name: {"temp_c": d["temp_c"], "value": d["value"][k]} for name, d in binned.items()}


def _curve(model, grid, k, factor) -> dict:
    return {"temp_c": _r(grid), "value": _r(factor * model.evaluate(grid, clamp=False)[:, k])}


def _default_bin(T: np.ndarray) -> float:
    return float(np.clip(np.ptp(T) / 60.0, 0.25, 2.0))


def _observed_bias(model, raw: np.ndarray, T: np.ndarray | None, magnitude: float,
                   bias: np.ndarray) -> np.ndarray:
    """Per-sample bias seen through a magnitude-constrained correction.

    ``model.correct(x, T)`` is affine in x at fixed T: f = correct(x) = L (x − b), b =
    ``bias`` the model's bias at each sample's T.  The observed bias is the raw reading
    minus L⁻¹ of the corrected reading scaled to the known magnitude (gravity, or the
    field): b_obs = x − L⁻¹ (|·| f / |f|) = b + (1 − |·| / |f|) (x − b), without L.
    It equals the model bias plus the magnitude misfit along the sensed
    direction (the only component a magnitude constraint can see).
    """
    out = np.empty((len(raw), 3))
    for a in range(0, len(raw), OBSERVED_CHUNK):       # a few (chunk, 3) temporaries
        s = slice(a, min(len(raw), a + OBSERVED_CHUNK))
        f = model.correct(raw[s], None if T is None else T[s])
        scale = 1.0 - magnitude / np.linalg.norm(f, axis=1, keepdims=True)
        out[s] = bias[s] + scale * (raw[s] - bias[s])
    return out


def _thermal_section(sensor: str, t, T, V_static, mask, *, fits: dict, chosen: str,
                     model_curve, residual_static, stats: dict, hyst: dict, bin_c: float,
                     note: str, chosen_label: str | None = None, br=None) -> dict:
    """``V_static``, ``residual_static``: the values and the model residual of the static
    samples (``mask``) only (no (n, 3) arrays of the whole recording)."""
    factor, unit = DISPLAY[sensor]
    br = _branches(t, T) if br is None else br
    Ts = T[mask]
    lo, hi = float(np.min(Ts)), float(np.max(Ts))
    grid = np.linspace(lo, hi, 80)
    binned, res_b = _binned(Ts, (V_static, residual_static), br[mask], bin_c, factor)
    per_axis = {}
    for k, a in enumerate(AXES):
        f = {name: _curve(m, grid, k, factor) for name, m in fits.items()}
        if model_curve is not None:
            f["model"] = {"temp_c": _r(grid), "value": _r(factor * model_curve(grid)[:, k])}
        d = {**_per_axis(binned, k), "fits": f, "chosen": chosen,
             "chosen_label": chosen_label or chosen,
             "residual": _per_axis(res_b, k),
             "residual_rms": factor * stats["residual_rms"][k],
             "residual_max": factor * stats["residual_max"][k],
             "tempco": factor * stats["tempco"][k]}
        if not hyst.get("available"):
            d["hysteresis_note"] = hyst.get("reason") or "not available"
        if hyst.get("available"):
            hg = np.linspace(*hyst["overlap_c"], 40)
            dT = hg - hyst["t_ref_c"]
            diff = (mthermal.polyval(np.asarray(hyst["heating_coeffs"]), dT) -
                    mthermal.polyval(np.asarray(hyst["cooling_coeffs"]), dT))[:, k]
            d["hysteresis"] = {"temp_c": _r(hg), "value": _r(factor * diff)}
            d["hysteresis_max"] = factor * hyst["diff_max"][k]
        per_axis[a] = d
    return {"unit": unit, "axes": list(AXES), "per_axis": per_axis, "note": note,
            "bin_c": bin_c}


def _residual_stats(Rs: np.ndarray, Ts: np.ndarray, bin_c: float) -> dict:
    """RMS and max of the binned residual ``Rs`` (the static samples only, at ``Ts``)."""
    b = mthermal.bin_by_temperature(Ts, Rs, bin_c, mad=False)
    return {"residual_rms": np.sqrt(np.mean(b["v"] ** 2, axis=0)).tolist(),
            "residual_max": np.max(np.abs(b["v"]), axis=0).tolist()}


def _hysteresis(t, T, V, mask, t_ref, bin_c, order=2, br=None) -> dict:
    """``br``: the branches of ``T`` (:func:`_branches`) when the caller has them."""
    h = mthermal.branch_difference(t, T, V, mask, t_ref_c=t_ref, bin_c=bin_c, order=order,
                                   branches=br)
    if h.get("available"):
        h["t_ref_c"] = t_ref
    return h


def gyro_section(cal: Calibration, t, T, gyro, mask, br=None) -> dict:
    """``br``: the branches of T (:func:`_branches`) when the caller has them."""
    g = cal.gyro
    Te = g.effective_temperature(t, T) if any(g.temperature.values()) else T
    br = br if Te is T else None
    bin_c = float(g.bins.get("bin_c") or _default_bin(Te[mask]))
    fits = {FIT_NAMES.get(o, f"order {o}"): m for o, m in sorted(g.fits.items())}
    st = g.model.stats
    stats = {"residual_rms": st["residual_rms"], "residual_max": st["residual_max"],
             "tempco": g.model.derivative([cal.t_ref_c])[0].tolist()}
    hyst = dict(g.hysteresis or {})          # the fit's own (after its lag compensation)
    if hyst.get("available"):
        hyst["t_ref_c"] = cal.t_ref_c
    else:
        hyst = _hysteresis(t, Te, gyro, mask, cal.t_ref_c, bin_c, min(2, g.model.order)) \
            if not hyst.get("reason") else hyst
    gyro_s = np.compress(mask, gyro, axis=0)
    resid = gyro_s - g.model.evaluate(Te[mask])        # the static samples only
    lag = g.temperature.get("lag_tau_s") or 0.0
    note = (f"Static samples binned by {bin_c:.2g} °C (median per bin). Fits from the "
            f"calibration file; order {g.model.order} chosen by "
            f"{g.selection.get('method', '?')} ({g.selection.get('rule', '')})."
            + (f" Temperature lag-compensated with tau = {lag:.0f} s." if lag else ""))
    return _thermal_section("gyro", t, Te, gyro_s, mask, fits=fits,
                            chosen=FIT_NAMES.get(g.model.order, f"order {g.model.order}"),
                            model_curve=None, residual_static=resid, stats=stats, hyst=hyst,
                            bin_c=bin_c, note=note, br=br)


def _magnitude_sensor_section(sensor: str, cal_model, t, T, raw, mask, t_ref, magnitude,
                              bias_fn, label: str, short: str, br=None) -> dict:
    # everything below uses the static samples only
    Ts = T[mask]
    bias_s = bias_fn(Ts)
    obs_s = _observed_bias(cal_model, np.compress(mask, raw, axis=0), Ts, magnitude, bias_s)
    long = len(Ts) > REPORT_BLOCK
    if long:                      # made again below: one (n, 3) array less during the fits
        del bias_s
    bin_c = _default_bin(Ts)
    unit_si = "m/s^2" if sensor == "accel" else "uT"
    fit = mthermal.fit_bias_vs_temperature(Ts, obs_s, None, t_ref_c=t_ref, unit=unit_si,
                                           orders=(1, 2), lag=None, bin_c=bin_c)
    fits = {FIT_NAMES[o]: m for o, m in sorted(fit.fits.items())}
    hyst = _hysteresis(t, T, _on_rows(mask, obs_s), mask, t_ref, bin_c, 2, br)
    if long:
        bias_s = bias_fn(Ts)
    resid = np.subtract(obs_s, bias_s, out=bias_s)     # bias_s not needed any more
    del bias_s
    rs = _residual_stats(resid, Ts, bin_c)
    eps = 0.5
    tempco = ((bias_fn(np.array([t_ref + eps])) - bias_fn(np.array([t_ref - eps])))[0]
              / (2 * eps)).tolist()
    stats = {**rs, "tempco": tempco}
    note = (f"Observed bias = raw − (correction)⁻¹ of the corrected reading scaled to "
            f"|{'g' if sensor == 'accel' else 'B'}| = {magnitude:.4g} "
            f"{'m/s²' if sensor == 'accel' else 'µT'} (static samples, {bin_c:.2g} °C bins); "
            f"linear and parabolic fits of it for comparison; 'model' is the calibration's "
            f"{label}.")
    return _thermal_section(sensor, t, T, obs_s, mask, fits=fits, chosen="model",
                            model_curve=bias_fn, residual_static=resid, stats=stats, hyst=hyst,
                            bin_c=bin_c, note=note, chosen_label=short, br=br)


# ----------------------------------------------------------------------------- magnetic
def _subsample(n: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, k)).astype(int))


def _outline(center: np.ndarray, M: np.ndarray, i: int, j: int, npts: int = 120) -> list:
    """Outline of the projection of {center + M u : |u| = 1} on the (i, j) plane."""
    P = M[[i, j], :]
    C = P @ P.T
    w, V = np.linalg.eigh(C)
    L = V * np.sqrt(np.clip(w, 0, None))
    th = np.linspace(0, 2 * np.pi, npts)
    pts = center[[i, j], None] + L @ np.vstack([np.cos(th), np.sin(th)])
    return [_r(pts[0], 5), _r(pts[1], 5)]


def _coverage(mc, mag: np.ndarray, T, n_bands: int = 8) -> dict:
    """Field directions of the calibrated samples (``mc.correct(mag, T)``), calibrated a
    block of ``REPORT_BLOCK`` rows at a time (counts added: the same histogram)."""
    na = 2 * n_bands
    counts = None
    for a, b in row_blocks(len(mag), REPORT_BLOCK) or [(0, len(mag))]:
        body = mc.correct(mag[a:b], None if T is None else T[a:b])
        u = body / np.linalg.norm(body, axis=1, keepdims=True)
        az = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
        c, ae, ze = np.histogram2d(az, u[:, 2], bins=[na, n_bands],
                                   range=[[-180, 180], [-1, 1]])
        counts = c if counts is None else counts + c
    return {"az_edges_deg": _r(ae), "sin_el_edges": _r(ze), "counts": counts.tolist(),
            "fraction": float(np.count_nonzero(counts) / counts.size),
            "what": "calibrated samples"}


def _hold_medians(mask: np.ndarray, *arrays, max_hold: int = 500):
    from thermocal.models.segmentation import runs

    out = [[] for _ in arrays]
    idx = []
    for a, b in runs(mask):
        if b - a < 5:
            continue
        for c0 in range(a, b, max_hold):
            c1 = min(b, c0 + max_hold)
            if c1 - c0 < 5:
                continue
            idx.append((c0 + c1) // 2)
            for o, arr in zip(out, arrays):
                o.append(np.median(arr[c0:c1], axis=0))
    return np.array(idx, int), [np.asarray(o) for o in out]


def _curve_by_heading(hd, err, width=20.0):
    """Circular binned median of error vs heading (for the line in the figure)."""
    centers = np.arange(0.0, 360.0, width) + width / 2
    out_h, out_e = [], []
    for c in centers:
        d = np.abs(mheading.wrap180(hd - c))
        sel = d <= width / 2
        if sel.sum() >= 2:
            out_h.append(c)
            out_e.append(float(np.median(err[sel])))
    return out_h, out_e


def _fit_points(df, T, mag, acc, mask, params: dict):
    """The points the unit's magnetometer calibration used (``mag_points_of``; ``mask``:
    the static mask found for the report), for the method fits: (T, mag, acc,
    static_mask, selection)."""
    pts = mag_points_of(df, params, mask)
    r = pts.rows
    if r is None:
        return T, mag, acc, pts.static_mask, pts.selection
    return None if T is None else T[r], mag[r], acc[r], pts.static_mask, pts.selection


def _method_cals(mag, T, acc, mask, t_ref, mp: dict, selection=None) -> tuple[dict, dict]:
    cals, errors = {}, {}
    kw = {k: v for k, v in mp.items() if k not in ("method",)}
    if selection:
        kw["selection"] = selection
    for label, method in HEADING_METHODS:
        try:
            cals[label] = mmag.fit_magnetic(mag, None, acc if method in mmag.ACCEL_METHODS
                                            else None, mask, method=method, t_ref_c=t_ref, **kw)
        except (FitError, ValueError, TypeError) as exc:
            errors[label] = str(exc)
    return cals, errors


def _truth_rotations(df: pd.DataFrame, truth: dict | None):
    """Body→world rotation matrices (n,3,3) per sample from simulator truth, or None."""
    if not truth:
        return None
    from .truth import true_state

    recs = df["recording"].to_numpy() if "recording" in df.columns else None
    if recs is None and isinstance(truth, dict) and "errors" not in truth and len(truth) == 1:
        recs = np.full(len(df), next(iter(truth)))       # one recording, one truth
    names = list(unique_labels(recs)) if recs is not None else [None]
    R = np.full((len(df), 3, 3), np.nan)
    for name in names:
        tr = truth.get(name) if isinstance(truth, dict) and "errors" not in truth else truth
        if tr is None:
            return None
        sel = (recs == name) if recs is not None else np.ones(len(df), bool)
        st = true_state(tr)
        # samples ↔ truth by time (dropped frames leave holes, never shift the rest)
        i = np.round(df["time_s"].to_numpy(float)[sel] * float(tr["config"]["rate_hz"]))
        if i.min() < 0 or i.max() >= len(st["die_c"]):
            return None
        R[sel] = st["rot"].as_matrix()[i.astype(int)]
    return R


def _one_truth(truth) -> dict | None:
    if not truth:
        return None
    if "errors" in truth:
        return truth
    vals = [v for v in truth.values() if v]
    return vals[0] if vals else None


def heading_by_model(cal: Calibration, df, T, mag, acc, mask, params: dict) -> dict | None:
    """Without truth: the magnetic model's own comparison (``compare_methods``).

    Each method is fitted on the points the unit's calibration used (static-hold
    means, static shots or quasi-static samples: ``mag_points_of``) and evaluated on
    level readings every 5° of heading, made raw through the unit's calibration at T_ref.
    """
    mp = {k: v for k, v in ((params or {}).get("mag") or {}).items() if k != "method"}
    names = [("raw", "raw")] + [(label, m) for label, m in HEADING_METHODS]
    try:
        T, mag, acc, mask, sel = _fit_points(df, T, mag, acc, mask, params)
        if sel:
            mp["selection"] = sel
        res = mmag.compare_methods(mag, T, acc, mask, methods=[m for _, m in names],
                                   t_ref_c=cal.t_ref_c, reference=cal.mag, **mp)
    except (FitError, TypeError) as exc:
        return {"note": f"no model comparison: {exc}"}
    hd = res["headings_deg"]
    out = {"reference": f"this unit's calibration ({cal.mag.method}), level, at "
                        f"{cal.t_ref_c:g} °C",
           "points": (f"{sel['kind']}: {len(mag)}" if sel else
                      f"static-hold means of {int(np.count_nonzero(mask))} static samples"),
           "note": "No truth for these recordings: each method is fitted on the unit's own data "
                   "and scored on level readings every 5° of heading synthesised through the "
                   "unit's calibration (thermocal.models.magnetic.compare_methods).",
           "methods": {}}
    for label, m in names:
        e = res["methods"].get(m) or {}
        if e.get("error_deg") is None:
            out["methods"][label] = {"error": e.get("error", "not fitted"), "heading_deg": [],
                                     "error_deg": []}
            continue
        out["methods"][label] = {"heading_deg": _r(hd, 5), "error_deg": _r(e["error_deg"], 5),
                                 "curve_heading_deg": _r(hd, 5),
                                 "curve_error_deg": _r(e["error_deg"], 5),
                                 "rms_deg": e["rms_deg"], "max_deg": e["max_deg"]}
        if e.get("dip_std_deg") is not None:
            out["methods"][label]["dip_std_deg"] = e["dip_std_deg"]
    return out


def heading_section(cal: Calibration, df, T, mag, acc, mask, params: dict, truth) -> dict:
    R = _truth_rotations(df, truth)
    if R is None:
        return heading_by_model(cal, df, T, mag, acc, mask, params)
    mp = dict((params or {}).get("mag") or {})
    try:
        fT, fmag, facc, fmask, sel = _fit_points(df, T, mag, acc, mask, params)
    except FitError as exc:
        return {"note": f"no method comparison: {exc}"}
    cals, errors = _method_cals(fmag, fT, facc, fmask, cal.t_ref_c, mp, sel)
    chosen_label = f"calibration ({cal.mag.method})"
    idx, (acc_h, mag_h, T_h) = _hold_medians(mask, acc, mag, T if T is not None else
                                             np.zeros(len(mag)))
    if len(idx) < 4:
        return {"note": "too few static holds for a heading comparison"}
    out: dict[str, Any] = {"methods": {}}
    ref = mheading.true_heading_from_rotation(R[idx])
    out["reference"] = "simulator truth"
    out["note"] = ("Each point is one static hold (median): tilt-compensated heading "
                   "from the calibrated accelerometer and each magnetic calibration, minus "
                   "the true heading. Lines: median over 20° of heading.")
    items = [("raw", None)] + [(k, cals.get(k)) for k, _ in HEADING_METHODS]
    items.append((chosen_label, cal.mag))
    mount = mmag.mag_to_body_matrix(cal.mag)    # raw and mag-only fits are in the mag's axes
    for name, mc in items:
        if mc is None and name != "raw":
            out["methods"][name] = {"error": errors.get(name, "not fitted"), "heading_deg": [],
                                    "error_deg": []}
            continue
        mb = mag_h if mc is None else mc.correct(mag_h, T_h if mc is cal.mag else None)
        if mc is None or mc.method not in mmag.ACCEL_METHODS:
            mb = mb @ mount.T
        est = mheading.tilt_compensated_heading(acc_h, mb)
        err = mheading.wrap180(est - ref)
        ch, ce = _curve_by_heading(ref, err)
        out["methods"][name] = {"heading_deg": _r(ref, 5), "error_deg": _r(err, 5),
                                "curve_heading_deg": ch, "curve_error_deg": ce,
                                "rms_deg": float(np.sqrt(np.mean(err ** 2))),
                                "max_deg": float(np.max(np.abs(err)))}
    return out


def orientation_section(cal: Calibration, df, T, mask, truth) -> dict:
    """Calibrate in one mounting, evaluate heading in all 24 (needs the simulator's truth)."""
    tr = _one_truth(truth)
    R = _truth_rotations(df, truth)
    if tr is None or R is None:
        return {"note": "The orientation-independence test needs a reference for the sensor "
                        "errors (simulated units: the truth file beside the recording). Not "
                        "available for these recordings."}
    from .truth import poly_eval

    idx, _ = _hold_medians(mask, np.zeros((len(df), 1)))
    idx = idx[:: max(1, len(idx) // 60)]
    e = tr["errors"]["mag"]
    F, dip = tr["config"]["field"]["total_ut"], math.radians(tr["config"]["field"]["dip_deg"])
    b_world = F * np.array([0.0, math.cos(dip), -math.sin(dip)])
    W = np.asarray(e["matrix"], float)
    t_ref = tr["config"]["t_ref_c"]
    Th = T[idx] if T is not None else np.full(len(idx), t_ref)

    def measure(Rb):
        bb = np.einsum("nji,j->ni", Rb, b_world)                # world → body
        dT = Th - t_ref
        raw = (bb @ W.T) * (1 + e["sens_tc_per_c"] * dT)[:, None] + \
            poly_eval(e["hard_poly_ut"], dT)
        acc = Rb[:, 2, :] * GRAVITY
        return acc, raw, Th

    res = mheading.evaluate_mountings(lambda raw, temp: cal.mag.correct(raw, temp), measure,
                                      R[idx])
    return {"reference": "simulator truth (true attitudes of the static holds, true "
                         "magnetometer errors)",
            "rows": res["per_mounting"], "worst": res["worst"],
            "mean_rms_deg": res["mean_rms_deg"], "n_attitudes": int(len(idx))}


def field_calibration_notes(cal: Calibration) -> dict:
    """Which points the magnetic fit used, how ``auto`` chose, the expected field and
    what the recording cannot check (all read from the calibration)."""
    st = cal.mag.stats or {}
    sel = st.get("selection") or {}
    auto = st.get("auto") or {}
    ef = (cal.provenance or {}).get("expected_field") or {}
    rows = [("points used", f"{sel.get('kind', st.get('points'))}: {sel.get('n_kept', st.get('n_points'))}"
             + (f" of {sel['n_samples']} samples" if sel.get("n_samples") else "")),
            ("auto chose", auto.get("chosen")),
            ("raw magnetometer unit", st.get("raw_unit")),
            ("field found (raw unit)", st.get("field_found")),
            ("expected field (µT)", ef.get("field_ut")),
            ("expected dip (°)", ef.get("dip_deg")),
            ("expected field from", ef.get("source"))]
    if ef.get("site"):
        s = ef["site"]
        rows.append(("site", f"{s['lat_deg']:.4f}, {s['lon_deg']:.4f}, {s['alt_m']:g} m on "
                             f"{ef.get('date_year')} ({ef.get('date_source')})"))
    warn = (cal.mag.qc or {}).get("warnings") or []
    return {"rows": [(k, v) for k, v in rows if v is not None],
            "cannot_check": [w for w in warn if "cannot be checked" in w]}


def magnetic_section(cal: Calibration, df, t, T, mag, acc_body, mask, params, truth) -> dict:
    mc = cal.mag
    n = len(mag)
    sub = _subsample(n, MAX_POINTS)
    Tm = float(np.median(T)) if T is not None else cal.t_ref_c
    body = mc.correct(mag[sub], None if T is None else T[sub])    # the samples shown
    F = float(mc.field_ut)
    # ellipsoid of the raw readings at the median temperature: raw = h + M u, |u| = 1
    z = mc.raw_from_body(np.zeros((1, 3)), np.array([Tm]))[0]
    M = np.column_stack([mc.raw_from_body(F * np.eye(3)[[i]], np.array([Tm]))[0] - z
                         for i in range(3)])
    planes = (("xy", 0, 1), ("xz", 0, 2), ("yz", 1, 2))
    ell = {"raw": {p: _outline(z, M, i, j) for p, i, j in planes},
           "calibrated": {p: _outline(np.zeros(3), F * np.eye(3), i, j) for p, i, j in planes}}
    cov = _coverage(mc, mag, T)
    mcov = mc.coverage or {}
    cov["note"] = ("Field direction in the body frame, equal-area cells (8 bands of "
                   "sin(elevation) × 16 azimuth sectors). The acceptance check uses the "
                   "fit's own coverage: "
                   f"{100 * float(mcov.get('field_direction_fraction', 0)):.0f} % "
                   "of field directions"
                   + (f", {100 * float(mcov['heading_tilt_fraction']):.0f} % of heading × tilt "
                      "cells" if mcov.get("heading_tilt_fraction") is not None else "") + ".")
    out = {"unit": "µT", "method": mc.method, "field_ut": F, "dip_deg": mc.dip_deg,
           "axis_map": mc.axis_map, "residual_rms_ut": mc.residual_rms_ut,
           "n_samples": int(n), "n_shown": int(len(sub)),
           "samples": {"raw": np.round(mag[sub], 3).tolist(),
                       "calibrated": np.round(body, 3).tolist()},
           "ellipse": ell, "ellipse_temp_c": Tm, "coverage": cov,
           "field": field_calibration_notes(cal)}
    if acc_body is not None:
        out["heading"] = heading_section(cal, df, T, mag, acc_body, mask, params, truth)
        out["orientation"] = orientation_section(cal, df, T, mask, truth)
    else:
        out["heading"] = {"note": "no accelerometer: heading needs tilt"}
    return out


# ----------------------------------------------------------------------------- acquisition
def acquisition_section(df: pd.DataFrame, t_st: np.ndarray, mask: np.ndarray | None,
                        labels: np.ndarray | None = None) -> dict:
    recs = recording_labels(df) if labels is None else labels
    per, dropped_total, gaps_total, largest = [], 0, 0, 0.0
    starts = []
    rate_t, rate_v = [], []
    names = unique_labels(recs)
    for name in names:
        sel = slice(None) if len(names) == 1 else recs == name    # one recording: all rows
        t = df["time_s"].to_numpy(float)[sel]
        starts.append(float(t_st[sel][0]))
        dt = np.diff(t)
        med = float(np.median(dt)) if len(dt) else float("nan")
        gap = dt > 1.5 * med
        dropped = int(np.sum(np.round(dt[gap] / med) - 1)) if gap.any() else 0
        dropped_total += dropped
        gaps_total += int(gap.sum())
        largest = max(largest, float(dt.max()) if len(dt) else 0.0)
        Tn = df["temp_c"].to_numpy(float)[sel] if "temp_c" in df.columns else None
        per.append({"name": str(name), "n_samples": int(len(t)),
                    "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
                    "rate_hz": 1.0 / med if med > 0 else None, "dropped_frames": dropped,
                    "temp_min_c": float(np.nanmin(Tn)) if Tn is not None else None,
                    "temp_max_c": float(np.nanmax(Tn)) if Tn is not None else None})
        # sample rate over chunks of consecutive samples: a dropped frame lengthens its
        # chunk's time span, so the rate dips
        ts = t_st[sel]
        if len(ts) > 2:
            k = int(max(2, min(len(ts) - 1, round(2.0 / med) if med > 0 else 50)))
            i0 = np.arange(0, len(ts) - k, k)
            span = ts[i0 + k] - ts[i0]
            rate_t.append((ts[i0] + ts[i0 + k]) / 2)
            rate_v.append(k / np.where(span > 0, span, np.nan))
    sub = _subsample(len(df), SERIES_POINTS)
    series: dict[str, Any] = {"time_s": _r(t_st[sub]), "recording_starts_s": starts}
    out: dict[str, Any] = {"n_samples": int(len(df)), "recordings": per,
                           "dropped_frames": int(dropped_total), "gaps": int(gaps_total),
                           "largest_gap_s": largest,
                           "duration_s": float(sum(p["duration_s"] for p in per)),
                           "rate_hz": float(np.median([p["rate_hz"] for p in per
                                                       if p["rate_hz"]]))}
    if "temp_c" in df.columns:
        T = df["temp_c"].to_numpy(float)
        series["temp_c"] = _r(T[sub], 5)
        # smoothed rate of change per recording, °C/min
        rate = np.zeros(len(sub))                      # at the samples shown only
        names = unique_labels(recs)
        for name in names:
            sel = slice(None) if len(names) == 1 else recs == name
            tt, TT = t_st[sel], T[sel]
            if len(tt) > 3:
                g = mthermal.temperature_rate(tt, TT, 30.0)        # °C/s, 30 s smoothing
                g *= 60.0
                if isinstance(sel, slice):
                    rate = g[sub]
                else:       # the shown samples of this recording, at their place in it
                    here = sel[sub]
                    rate[here] = g[np.cumsum(sel)[sub[here]] - 1]
                del g
        series["temp_rate_c_per_min"] = _r(rate, 4)
        out["temp_span_c"] = [float(np.nanmin(T)), float(np.nanmax(T))]
    if "chamber_c" in df.columns:
        series["chamber_c"] = _r(df["chamber_c"].to_numpy(float)[sub], 5)
    if rate_t:
        rt, rv = np.concatenate(rate_t), np.concatenate(rate_v)
        k = _subsample(len(rt), SERIES_POINTS)
        series["sample_rate_time_s"] = _r(rt[k])
        series["sample_rate_hz"] = _r(rv[k], 5)
    if mask is not None:
        out["static_fraction"] = float(np.mean(mask))
    out["series"] = series
    return out


# ----------------------------------------------------------------------------- summary
def _models_and_checks(cal: Calibration) -> tuple[list, list]:
    models, checks = [], []
    if cal.gyro is not None:
        g = cal.gyro
        sc = g.selection.get("scores") or {}
        ev = ", ".join(f"order {o}: CV RMS {np.degrees(s.get('cv_total', float('nan'))):.3g} °/s"
                       for o, s in sorted(sc.items()))
        lag = g.temperature.get("lag_tau_s") or 0
        models.append({"sensor": "gyro",
                       "model": f"bias(T): {FIT_NAMES.get(g.model.order, g.model.order)} "
                                f"(order {g.model.order}) in T − {cal.t_ref_c:g} °C"
                                + (f", lag tau {lag:.0f} s" if lag else ""),
                       "evidence": f"{g.selection.get('rule', '')}; {ev}"})
        for reason in (g.qc or {}).get("reasons", []):
            checks.append({"sensor": "gyro", "check": reason, "value": None, "limit": None,
                           "pass": False})
    if cal.accel is not None:
        a = cal.accel
        st = a.stats or {}
        g_mg = 1000 * float(st.get("gravity_residual_rms", float("nan"))) / GRAVITY
        models.append({"sensor": "accel",
                       "model": f"{a.method}: symmetric matrix, bias order "
                                f"{st.get('bias_order', '?')}, scale order "
                                f"{st.get('scale_order', '?')}",
                       "evidence": f"{st.get('n_orientations', '?')} orientations, "
                                   f"{st.get('n_points', '?')} static points, |g| residual RMS "
                                   f"{g_mg:.3g} mg"})
    if cal.mag is not None:
        m = cal.mag
        st = m.stats or {}
        hs = float(st.get("heading_sigma_est_deg") or float("nan"))
        models.append({"sensor": "mag",
                       "model": f"{m.method}" + (f", axis map {m.axis_map}" if m.axis_map else "")
                                + (f", offsets(T) order {st.get('offset_order')}"
                                   if st.get("offset_order") else "")
                                + (", sensitivity(T)" if st.get("sens_fitted") else ""),
                       "evidence": f"|B| residual RMS {m.residual_rms_ut:.3g} µT, "
                                   f"{st.get('iterations', '?')} iterations, converged "
                                   f"{st.get('converged')}, est. heading σ "
                                   f"{hs:.2g}°"})
        for name, c in ((m.qc or {}).get("checks") or {}).items():
            val = c.get("value")
            lim = c.get("limit")
            checks.append({"sensor": "mag", "check": name,
                           "value": val if isinstance(val, (int, float)) else
                           (", ".join(f"{v:.3g}" for v in val) if isinstance(val, list) else val),
                           "limit": (" … ".join(f"{v:g}" for v in lim) if isinstance(lim, list)
                                     else (f"{lim:g}" if isinstance(lim, (int, float))
                                           and not isinstance(lim, bool) else str(lim))),
                           "pass": qc_passed(c)})
    return models, checks


def unit_report_data(cal: Calibration, samples: pd.DataFrame, params: dict | None = None,
                     truth: dict | None = None, calibration_file: str | None = None,
                     static: np.ndarray | None = None) -> dict:
    """Gather the per-unit report dict from a calibration and the recordings it came from.

    ``samples``: the unit's recordings concatenated (``thermocal.pipeline.commands.read_recordings``;
    column ``recording`` optional); ``params``: the params used for the fit (static
    detection is repeated with them); ``truth``: simulator truth, one dict or
    {recording name: truth dict}, enabling truth-referenced heading and the
    orientation-independence test; ``static``: the static mask when the caller has it
    (``static_samples(samples, params['segmentation']).mask``), else detected here.
    """
    params = params or {}
    # the distinct ids (not a new string per row: 5 M of them stayed resident, ~0.45 GB)
    ids = [str(i) for i in unique_labels(samples["unit_id"].to_numpy())]
    if cal.unit_id not in ids:
        raise ValueError(f"samples are of unit {', '.join(ids[:3])} but the calibration is of "
                         f"{cal.unit_id}; pass the recordings the calibration was fitted on")
    labels = recording_labels(samples)           # once: the time axis, names and acquisition
    t = stitched_time(samples, labels)
    gyro, accel, mag = (_arr(samples, s) for s in ("gyro", "accel", "mag"))
    T = samples["temp_c"].to_numpy(float) if "temp_c" in samples.columns else None
    mask = None
    if gyro is not None or accel is not None:
        mask = static if static is not None else \
            static_samples(samples, params.get("segmentation")).mask
    models, checks = _models_and_checks(cal)
    prov = cal.provenance or {}
    recs = [str(r) for r in unique_labels(labels)]
    long = len(samples) > REPORT_BLOCK
    if long:              # made again for the acquisition section: not held meanwhile
        labels = None
    data: dict[str, Any] = {
        "format": UNIT_FORMAT, "version": 1, "unit_id": cal.unit_id,
        "created_utc": _now(), "software_version": software_version(),
        "calibration_file": calibration_file,
        "calibration_created_utc": prov.get("created_utc"),
        "summary": {"pass": qc_passed(cal.qc), "reasons": list(cal.qc.get("reasons",
                                                                                       [])),
                    "t_ref_c": cal.t_ref_c, "validity_range_c": cal.temp_range_c,
                    "sensors": cal.sensors, "recordings": recs, "models": models,
                    "checks": checks},
        "thermal": {}, "thermal_notes": []}
    notes = data["thermal_notes"]
    if T is None:
        notes.append("no temperature column: no temperature models")
    elif mask is None or mask.sum() <= 50:
        notes.append(f"only {0 if mask is None else int(mask.sum())} static samples: too few to "
                     "show bias versus temperature")
    else:
        br = _branches(t, T)                      # heating/cooling of T: one split for all
        if cal.gyro is not None and gyro is not None:
            data["thermal"]["gyro"] = gyro_section(cal, t, T, gyro, mask, br)
        if cal.accel is not None and accel is not None:
            a = cal.accel
            try:
                data["thermal"]["accel"] = _magnitude_sensor_section(
                    "accel", a, t, T, accel, mask, cal.t_ref_c, float(a.gravity), a.bias,
                    f"bias(T) ({a.method}, fitted jointly with scale and cross-axis)",
                    f"bias(T) order {len(a.bias_coeffs[0]) - 1}, joint fit", br)
            except FitError as exc:
                notes.append(f"accelerometer bias versus temperature not shown: {exc}")
        if cal.mag is not None and mag is not None:
            mc = cal.mag
            try:
                data["thermal"]["mag"] = _magnitude_sensor_section(
                    "mag", mc, t, T, mag, mask, cal.t_ref_c, float(mc.field_ut),
                    lambda TT: mc.offsets(TT), "hard-iron offsets(T)",
                    f"offsets(T) order {len(mc.offset_poly[0]) - 1}", br)
            except FitError as exc:
                notes.append(f"magnetometer offsets versus temperature not shown: {exc}")
    if cal.mag is not None and mag is not None:
        acc_body = cal.accel.correct(accel, T) if (cal.accel is not None and accel is not None) \
            else None
        data["magnetic"] = magnetic_section(cal, samples, t, T, mag, acc_body,
                                            mask if mask is not None else np.ones(len(mag), bool),
                                            params, truth)
    data["acquisition"] = acquisition_section(samples, t, mask, labels)
    return _clean(data)


def save_unit_report_data(path: str | Path, data: dict) -> None:
    """Write the unit report dict (written to a temporary file, then renamed), compact:
    only the report stage reads it (indented: 20 ms a unit, compact: 6 ms)."""
    write_text_atomic(path, json.dumps(data, separators=(",", ":"), allow_nan=False) + "\n")
