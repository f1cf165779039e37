"""One unit's calibration: fit everything the samples support, apply it.

``fit_unit(samples, params)`` → :class:`Calibration`; ``apply_calibration(cal,
samples)`` → (calibrated samples, summary).  The calibration round-trips
through ``to_dict``/``from_dict`` (the versioned calibration file, see
``docs/calibration-file.md``).

Frames: after calibration every sensor is expressed in the body frame, the
frame of the calibrated accelerometer (its correction matrix symmetric), or
that frame rotated by the configured mounting.  Units: gyro rad/s, accel m/s²,
mag µT scaled so |B| equals the field magnitude seen during calibration.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from . import (FitError, qc_passed, qc_result, row_blocks, time_memo,
               unique_labels)
from .constants import AXES, SENSOR_GROUPS, SENSORS  # noqa: F401 (AXES re-exported)
from .accel import (AccelCalibration, fit_accel, fit_accel_points, gravity_spread_deg,
                    quasi_static_mask)
from .magnetic import MagCalibration, fit_magnetic
from .compiled import jit
from .heading import mounting_matrix, mounting_name
from .segmentation import StaticSegments, detect_static, runs
from .thermal import PolyModel, ThermalFit, fit_bias_vs_temperature

FORMAT = "thermocal.calibration"
VERSION = 1
UNITS = {"temperature": "degC", "gyro": "rad/s", "accel": "m/s^2", "mag": "uT",
         "time": "s", "angles": "deg"}
COLS = SENSORS
# Defaults of the ``fit`` settings section that ``fit_unit`` reads (listed with
# every other setting in ``thermocal.pipeline.config.SETTINGS``).
FIT_DEFAULTS = {"t_ref_c": 25.0, "mounting": None, "min_orientation_deg": 30.0}


@dataclass
class Calibration:
    """Everything known about one unit after a fit (JSON-safe via to_dict)."""

    unit_id: str
    t_ref_c: float
    temp_range_c: list[float] | None
    gyro: ThermalFit | None = None
    accel: AccelCalibration | None = None
    mag: MagCalibration | None = None
    static: dict[str, Any] = field(default_factory=dict)
    qc: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    mounting: str | None = None     # "down=-z,forward=+y": outputs in device axes

    @property
    def sensors(self) -> list[str]:
        return [s for s in SENSOR_GROUPS if getattr(self, s) is not None]

    def to_dict(self) -> dict:
        return {
            "format": FORMAT, "version": VERSION, "units": UNITS,
            "unit_id": self.unit_id, "t_ref_c": self.t_ref_c,
            "temp_range_c": self.temp_range_c,
            "gyro": self.gyro.to_dict() if self.gyro else None,
            "accel": self.accel.to_dict() if self.accel else None,
            "mag": self.mag.to_dict() if self.mag else None,
            "mounting": self.mounting,
            "static": self.static, "qc": self.qc, "provenance": self.provenance,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"not a thermocal calibration (format is not '{FORMAT}')")
        if int(d.get("version", 0)) > VERSION:
            raise ValueError(f"calibration version {d.get('version')} is newer than this "
                             f"software reads ({VERSION}); upgrade thermocal")
        return cls(
            unit_id=str(d["unit_id"]), t_ref_c=float(d["t_ref_c"]),
            temp_range_c=d.get("temp_range_c"),
            gyro=ThermalFit.from_dict(d["gyro"]) if d.get("gyro") else None,
            accel=AccelCalibration.from_dict(d["accel"]) if d.get("accel") else None,
            mag=MagCalibration.from_dict(d["mag"]) if d.get("mag") else None,
            static=d.get("static") or {}, qc=d.get("qc") or {},
            provenance=d.get("provenance") or {}, mounting=d.get("mounting"))

    def effective_temperature(self, time_s: np.ndarray, temp_c: np.ndarray | None):
        """Raw readings → the temperature all models expect (lag and quantum undone).

        The preparation is the one the gyro fit chose (see ``thermocal.models.thermal``);
        ``None`` stays ``None``.
        """
        if temp_c is None or self.gyro is None:
            return temp_c
        return self.gyro.effective_temperature(time_s, temp_c)


def _arr(df: pd.DataFrame, sensor: str) -> np.ndarray | None:
    cols = COLS[sensor]
    if all(c in df.columns for c in cols):
        return sensor_array(df, cols)
    return None


def sensor_array(df: pd.DataFrame, cols, copy: bool = True) -> np.ndarray | None:
    """The (n, 3) float array of ``cols`` — read-only and without a copy when the frame's
    columns are views of one such array (as ``read_samples`` builds them), else a
    C-ordered copy (``copy=False``: else None)."""
    views = [df[c].to_numpy() for c in cols]
    base = views[0].base
    while base is not None and getattr(base, "base", None) is not None and base.ndim != 2:
        base = base.base
    if (isinstance(base, np.ndarray) and base.ndim == 2 and base.shape == (len(df), len(cols))
            and base.dtype == np.float64 and base.flags.c_contiguous
            and all(v.dtype == np.float64 and v.strides == (base.strides[0],)
                    and v.__array_interface__["data"][0]
                    == base.__array_interface__["data"][0] + 8 * i
                    for i, v in enumerate(views))):
        out = base.view()
        out.flags.writeable = False       # the frame's own data: never changed in place
        return out
    if not copy:
        return None
    out = np.empty((len(df), len(cols)))      # C order, as read_samples lays it out (the
    for j, c in enumerate(cols):               # kernels read rows; a frame's to_numpy is
        out[:, j] = df[c].to_numpy(dtype=float)    # column-major)
    return out


MIN_STATIC_HOLDS = 12       # fewer holds: accel-aided mag fits use quasi-static samples
MIN_ACCEL_STATIC = 50       # fewer static samples: the accelerometer is used as read
HAND_MIN_SPREAD_DEG = 60.0  # quasi-static samples this spread in attitude: a hand-turned unit
HAND_MAX_STATIC_FRACTION = 0.5   # ... and static holds cover less than this of the recording


def fit_unit(samples: pd.DataFrame, params: dict | None = None, *,
             expected_field: dict | None = None, detected: dict | None = None) -> Calibration:
    """Fit gyro bias(T), accelerometer and magnetometer models for one unit.

    ``samples`` is one unit's samples table (several recordings concatenated
    are fine: ``time_s`` need not be monotonic across them).  ``params`` is
    the ``params.yaml`` content (sections ``fit``, ``segmentation``,
    ``thermal``, ``accel``, ``mag``).  Sensors without data are skipped; a
    sensor whose fit fails raises :class:`models.FitError`.  A magnetometer
    alone is calibrated from every sample; ``samples.attrs["thermocal.sensor"]``
    (from the sensor description) may say the rows are static shots, the mag
    scale is unknown and give an axis-map hint.  ``expected_field`` (the World
    Magnetic Model's or the user's {"field_ut", "dip_deg"}) scales the field
    and makes the magnetic QC absolute.  ``detected``: a dict that receives
    ``"static"``, the :class:`StaticSegments` the fit used, when they are what
    :func:`static_samples` finds on ``samples`` (always, except for static shots), so
    a caller validating on the same samples need not detect them again (read only).
    """
    with time_memo():             # the time series' median step and pieces: found once
        return _fit_unit(samples, params, expected_field, detected)


def _fit_unit(samples: pd.DataFrame, params: dict | None, expected_field: dict | None,
              detected: dict | None = None):
    p = params or {}
    pf = {**FIT_DEFAULTS, **(p.get("fit") or {})}
    t_ref = float(pf["t_ref_c"])
    ids = unique_labels(samples["unit_id"].to_numpy())
    if len(ids) != 1 or not isinstance(ids[0], str):
        ids = samples["unit_id"].astype(str).unique()
    if len(ids) != 1:
        raise FitError(f"samples hold {len(ids)} units ({', '.join(ids[:4])}); fit one unit at "
                       "a time")
    sensor = dict(samples.attrs.get("thermocal.sensor") or {})
    gyro, accel, mag = (_arr(samples, s) for s in SENSOR_GROUPS)
    temp = samples["temp_c"].to_numpy(float) if "temp_c" in samples.columns else None
    time_s = samples_time(samples)
    if gyro is None and accel is None and mag is None:
        raise FitError("samples have no gyro, accel or mag columns; nothing to calibrate")
    mounting = pf.get("mounting")
    mounting = mounting_name(mounting) if mounting else None
    static, qs = _holds_and_quasi_static(time_s, gyro, accel, sensor, p)
    if detected is not None and not sensor.get("shots"):
        detected["static"] = static        # = static_samples(samples, p["segmentation"])
    n_static = int(np.count_nonzero(static.mask))
    temp_range = ([float(np.min(temp)), float(np.max(temp))] if temp is not None else None)
    cal = Calibration(unit_id=str(ids[0]), t_ref_c=t_ref, temp_range_c=temp_range,
                      mounting=mounting, static={"n_static": n_static, "n_samples": int(len(samples)),
                              "n_segments": len(static.segments),
                              "threshold": static.threshold})
    warnings: list[str] = []
    tp = dict(p.get("thermal", {}))
    # turned by hand (mostly moving, or a field recording read through a sensor
    # description / outside format): the gyro bias may be unobtainable, the compass is not
    hand_turned = qs is not None and (n_static < HAND_MAX_STATIC_FRACTION * len(samples)
                                      or bool(sensor))
    if gyro is not None:
        try:
            if temp is None:
                cal.gyro = _constant_bias(gyro, static.mask, t_ref)
            else:
                cal.gyro = fit_bias_vs_temperature(temp, gyro, mask=static.mask, t_ref_c=t_ref,
                                                   unit="rad/s", time_s=time_s, **tp)
        except FitError as exc:
            if not hand_turned:
                raise
            warnings.append(f"gyro: not calibrated in a recording with "
                            f"{len(static.segments)} static holds ({exc})")
    t_eff = cal.effective_temperature(time_s, temp)
    accel_body = None
    if accel is not None:
        amask = static.mask | qs["mask"] if qs is not None else static.mask
        if sensor.get("shots") or (qs is not None and np.count_nonzero(amask) >= 10):
            # shots or hand-turned: every kept sample is a point (chunk means would mix
            # attitudes)
            cal.accel = fit_accel_points(accel[amask], t_ref_c=t_ref)
            accel_body = cal.accel.correct(accel)
        elif int(np.count_nonzero(amask)) < MIN_ACCEL_STATIC:
            accel_body = accel
            warnings.append(f"accel: {int(np.count_nonzero(amask))} static samples (< "
                            f"{MIN_ACCEL_STATIC}): not calibrated, used as read for the "
                            "magnetometer's gravity reference")
        else:
            cal.accel = fit_accel(accel, t_eff, amask, t_ref_c=t_ref, **p.get("accel", {}))
            accel_body = cal.accel.correct(accel, t_eff)
    not_calibrated: dict[str, str] = {}
    if mag is not None:
        mp = dict(p.get("mag", {}))          # no method: fit_magnetic's default
        skip = str(mp.get("method", "")).lower() == "none"
        why = None if skip else orientation_problem(
            accel_body, static.mask, float(pf["min_orientation_deg"]))
        if why:
            not_calibrated["mag"] = why
        elif not skip:
            try:
                cal.mag = _fit_mag(mag, t_eff, accel_body, static, qs, t_ref, mp,
                                   sensor, expected_field)
            except FitError as exc:
                not_calibrated["mag"] = str(exc)
    cal.qc = _combine_qc(cal, not_calibrated)
    if warnings:
        cal.qc["warnings"] = warnings
    return cal


def _static_samples(time_s, gyro, accel, sensor: dict, p: dict) -> StaticSegments:
    """Static holds; every row when the rows are static shots or there is only a
    magnetometer (each sample a point)."""
    if sensor.get("shots") or (gyro is None and accel is None):
        n = len(time_s)
        why = "static shots (sensor description / format)" if sensor.get("shots") else \
            "magnetometer only: every sample is a point"
        mask = np.ones(n, bool)
        return StaticSegments(mask=mask, segments=[(i, i + 1) for i in range(n)]
                              if sensor.get("shots") else runs(mask),
                              threshold={"method": "none", "why": why})
    return detect_static(time_s, gyro, accel, **p.get("segmentation", {}))


def _holds_and_quasi_static(time_s, gyro, accel, sensor: dict, p: dict,
                            static: StaticSegments | None = None):
    """Static holds (``static``: already detected) and, when there are few holds
    (turned by hand), the quasi-static samples (``quasi_static_mask``'s dict) or None."""
    if static is None:
        static = _static_samples(time_s, gyro, accel, sensor, p)
    few_holds = accel is not None and len(static.segments) < MIN_STATIC_HOLDS \
        and not sensor.get("shots")
    qs = quasi_static_mask(time_s, accel, gyro) if few_holds else None
    if qs is not None and (qs["n_kept"] < MIN_ACCEL_STATIC
                           or gravity_spread_deg(accel, qs["mask"])
                           < HAND_MIN_SPREAD_DEG):
        qs = None                     # not turned about: a still unit, or too short
    return static, qs


@dataclass
class MagPoints:
    """The samples the magnetometer fit uses: ``rows`` (bool, None = every sample),
    ``static_mask`` over those rows (static runs averaged into one point each; None =
    every row a point) and ``selection`` (what they are, in the fit's stats)."""
    rows: np.ndarray | None
    static_mask: np.ndarray | None
    selection: dict | None


def mag_points(static: StaticSegments, qs: dict | None, sensor: dict,
               has_accel: bool) -> MagPoints:
    """The magnetometer fit's point selection: static-hold means, static shots,
    quasi-static samples (hand-turned, few holds) or every sample (no accelerometer)."""
    if not has_accel:
        return MagPoints(None, None, None)
    if sensor.get("shots"):
        n = len(static.mask)
        return MagPoints(None, None, {"kind": "static shots", "n_kept": int(n)})
    if qs is None:
        return MagPoints(None, static.mask, None)
    info = {"kind": "quasi-static samples", "n_kept": qs["n_kept"],
            "n_samples": qs["n_samples"], "n_static_holds": len(static.segments),
            "criteria": qs["criteria"]}
    if qs["n_kept"] < 10:
        raise FitError(f"only {qs['n_kept']} quasi-static samples (|a| within "
                       f"{100 * qs['criteria']['norm_tol_frac']:.0f}% of g, turning < "
                       f"{qs['criteria']['max_turn_rad_s']:g} rad/s) and "
                       f"{len(static.segments)} static holds; turn the unit more slowly or "
                       "pause at several attitudes")
    return MagPoints(np.asarray(qs["mask"], bool), None, info)


def mag_points_of(samples: pd.DataFrame, params: dict | None = None,
                  static_mask: np.ndarray | None = None) -> MagPoints:
    """:func:`mag_points` of a samples table, found as :func:`fit_unit` finds them
    (so a comparison of methods uses the calibration's points).  ``static_mask``:
    the :func:`static_samples` mask when the caller has it (not detected again)."""
    p = params or {}
    gyro, accel = _arr(samples, "gyro"), _arr(samples, "accel")
    sensor = dict(samples.attrs.get("thermocal.sensor") or {})
    static = None
    if static_mask is not None and not sensor.get("shots"):
        mask = np.asarray(static_mask, bool)
        static = StaticSegments(mask=mask, segments=runs(mask), threshold={})
    static, qs = _holds_and_quasi_static(samples_time(samples), gyro, accel, sensor, p,
                                         static)
    return mag_points(static, qs, sensor, accel is not None)


def _fit_mag(mag, t_eff, accel_body, static, qs, t_ref, mp, sensor, expected_field):
    """The magnetometer fit on the points :func:`mag_points` selects."""
    kw = dict(t_ref_c=t_ref, **mp)
    if expected_field:
        kw["expected_field"] = expected_field
    if (sensor.get("scale") or {}).get("mag") == "unknown":
        kw["raw_unit"] = "counts"
    if sensor.get("axis_map"):
        kw["axis_map_hint"] = sensor["axis_map"]
    pts = mag_points(static, qs, sensor, accel_body is not None)
    if pts.selection:
        kw["selection"] = pts.selection
    if pts.rows is None:
        return fit_magnetic(mag, t_eff, accel_body, pts.static_mask, **kw)
    sel = pts.rows
    T = None if t_eff is None else np.asarray(t_eff)[sel]
    return fit_magnetic(mag[sel], T, accel_body[sel], pts.static_mask, **kw)


def _constant_bias(gyro: np.ndarray, mask: np.ndarray, t_ref: float) -> ThermalFit:
    """Gyro bias without a temperature channel: the median over static samples."""
    if np.count_nonzero(mask) < 20:
        raise FitError(f"gyro bias: only {int(np.count_nonzero(mask))} static samples; record "
                       "static holds of a few seconds")
    b = np.median(gyro[mask], axis=0)
    model = PolyModel(t_ref_c=t_ref, order=0, coeffs=[[float(v)] for v in b], unit="rad/s",
                      stats={"n_static": int(np.count_nonzero(mask))})
    return ThermalFit(model=model, fits={0: model},
                      selection={"method": "none: no temp_c column, constant bias"})


def samples_time(samples: pd.DataFrame) -> np.ndarray:
    """``time_s`` made monotonic across concatenated recordings (``recording`` column)."""
    t = samples["time_s"].to_numpy(float)
    if "recording" in samples.columns:
        rec = samples["recording"]
        # a categorical column: its codes label the same recordings (no strings made)
        rec = rec.cat.codes.to_numpy() if isinstance(rec.dtype, pd.CategoricalDtype) else \
            rec.to_numpy()
        t = stitch_time(t, rec)
    return t


def static_samples(samples: pd.DataFrame, segmentation: dict | None = None):
    """Static holds of a samples table, as the fit finds them (``StaticSegments``).

    ``segmentation``: the ``params.yaml`` section of the same name.  Without gyro
    and accel columns every sample counts as static.
    """
    gyro, accel = _arr(samples, "gyro"), _arr(samples, "accel")
    if gyro is None and accel is None:
        mask = np.ones(len(samples), bool)
        return StaticSegments(mask=mask, segments=runs(mask), threshold={"method": "none"})
    return detect_static(samples_time(samples), gyro, accel, **(segmentation or {}))


def stitch_time(time_s: np.ndarray, rec: np.ndarray) -> np.ndarray:
    """Make time monotonic across concatenated recordings (gap of 1 s between)."""
    labels = pd.unique(rec)
    if len(labels) == 1:              # one recording: (t − t0) + 0, without masks and copies
        t = np.asarray(time_s, float)
        return (t - t[0]) + 0.0
    out = time_s.astype(float).copy()
    offset = 0.0
    for r in labels:
        m = rec == r
        t = out[m]
        out[m] = t - t[0] + offset
        offset = out[m][-1] + 1.0
    return out


def orientation_problem(accel_body: np.ndarray | None, mask: np.ndarray,
                        min_deg: float) -> str | None:
    """Why a magnetic fit cannot be determined from the attitudes seen, or None.

    The gravity direction over static samples (body frame) must spread at least
    ``min_deg`` from its mean: a unit held in one orientation (a still chamber
    sweep) shows the magnetometer one field direction only.
    """
    if accel_body is None or min_deg <= 0:
        return None
    spread = gravity_spread_deg(accel_body, mask if np.count_nonzero(mask) >= 10 else None)
    if spread < min_deg:
        return (f"not calibrated: the unit held one orientation (gravity direction within "
                f"{spread:.1f}° of its mean, fit.min_orientation_deg = {min_deg:g}); rotate it "
                "through many orientations, or set mag.method: none to skip the magnetometer")
    return None


def _combine_qc(cal: Calibration, not_calibrated: dict[str, str] | None = None) -> dict:
    """Every sensor's failed checks, plus sensors whose data could not be calibrated."""
    reasons: list[str] = []
    for name, why in (not_calibrated or {}).items():
        reasons.append(f"{name}: {why if why.startswith('not calibrated') else 'not calibrated: ' + why}")
    for name in cal.sensors:
        q = getattr(getattr(cal, name), "qc", None) or {}
        if not qc_passed(q):
            reasons += [f"{name}: {r}" for r in q.get("reasons", [])] or [f"{name}: failed"]
    out = qc_result(reasons)
    if not_calibrated:
        out["not_calibrated"] = dict(not_calibrated)
    return out


def apply_calibration(cal: Calibration, samples: pd.DataFrame) -> tuple[pd.DataFrame, dict]:
    """Compensate and calibrate samples; same schema plus ``temp_extrapolated``.

    Temperatures outside the calibration's validity range are clamped to it
    and flagged.  Sensors the calibration does not cover pass through
    unchanged and are listed in ``summary['passed_through']``.
    """
    out = samples.copy(deep=False)    # columns are replaced, never written into: no full copy
    plan = _apply_plan(cal, samples)
    if plan["extrap"] is not None:
        out["temp_extrapolated"] = plan["extrap"]
    for sensor, raw in plan["raw"].items():
        corrected = _calibrated(cal, sensor, raw, plan["t_eff"], plan["rot"])
        for i, c in enumerate(COLS[sensor]):   # one new column each (samples untouched)
            out[c] = corrected[:, i].copy()
        del corrected
    return out, plan["summary"]


APPLY_CHUNK_ROWS = 1024 * 1024     # rows calibrated at a time by apply_calibration_chunks


def apply_calibration_chunks(cal: Calibration, samples: pd.DataFrame,
                             rows: int = APPLY_CHUNK_ROWS):
    """``(summary, chunks)``: :func:`apply_calibration`'s result as an iterator of frames
    of about ``rows`` rows, each calibrated when it is asked for, so that a writer can
    write each as it comes and the calibrated copy is never whole in memory.  The
    chunks, concatenated, equal ``apply_calibration(cal, samples)[0]`` (every step works
    row by row; the effective temperature, which needs the whole series, is made once)."""
    plan = _apply_plan(cal, samples)
    n = len(samples)
    cols = list(samples.columns)
    values = {c: samples[c].to_numpy() for c in cols}
    if plan["extrap"] is not None:
        cols.append("temp_extrapolated")
        values["temp_extrapolated"] = plan["extrap"]

    def chunks():
        for a, b in row_blocks(n, rows):   # no one-row chunk (see row_blocks)
            part = {c: values[c][a:b] for c in cols}
            t_eff = None if plan["t_eff"] is None else plan["t_eff"][a:b]
            for sensor, raw in plan["raw"].items():
                corrected = _calibrated(cal, sensor, raw[a:b], t_eff, plan["rot"])
                # contiguous columns (as apply_calibration makes them): Arrow takes them
                # without another copy
                part.update({c: corrected[:, i].copy() for i, c in enumerate(COLS[sensor])})
                del corrected
            yield pd.DataFrame(part, index=samples.index[a:b], columns=cols, copy=False)

    return plan["summary"], chunks()


def _apply_plan(cal: Calibration, samples: pd.DataFrame) -> dict:
    """What applying ``cal`` to ``samples`` takes: the summary, the effective temperature,
    the out-of-range flags, the mounting rotation and the raw (n, 3) array of each sensor
    the calibration covers."""
    summary: dict[str, Any] = {"unit_id": cal.unit_id, "n_samples": int(len(samples)),
                               "calibrated": [], "passed_through": []}
    temp = samples["temp_c"].to_numpy(float) if "temp_c" in samples.columns else None
    time_s = samples["time_s"].to_numpy(float)
    extrap = None
    if temp is not None and cal.temp_range_c:
        lo, hi = cal.temp_range_c
        extrap = (temp < lo) | (temp > hi)
        summary["n_extrapolated"] = int(extrap.sum())
        summary["validity_range_c"] = [lo, hi]
    t_eff = cal.effective_temperature(time_s, temp)
    raw = {}
    for sensor in ("gyro", "accel", "mag"):
        r = _arr(samples, sensor)
        if r is None:
            continue
        if getattr(cal, sensor) is None:
            summary["passed_through"].append(sensor)
            continue
        raw[sensor] = r
        summary["calibrated"].append(sensor)
    return {"summary": summary, "t_eff": t_eff, "extrap": extrap, "raw": raw,
            "rot": mounting_matrix(cal.mounting) if cal.mounting else None}


def _calibrated(cal: Calibration, sensor: str, raw: np.ndarray, t_eff, rot) -> np.ndarray:
    """One sensor's calibrated (n, 3) values (body frame, or device axes with a mounting)."""
    if sensor == "gyro":          # raw − model.evaluate(t, clamp=True)
        corrected = _gyro_rows(cal.gyro.model, raw, t_eff if t_eff is not None else
                               np.full(len(raw), float(cal.t_ref_c)), None)
    else:
        corrected = getattr(cal, sensor).correct(raw, t_eff)
    if rot is not None:            # body → device axes (right, forward, up)
        corrected = corrected @ rot
    return corrected


def _gyro_rows(model: PolyModel, raw: np.ndarray, temp: np.ndarray, rows) -> np.ndarray:
    """``raw[rows] − model.evaluate(temp[rows], clamp=True)`` (:func:`_gyro_corrected`)."""
    raw = np.ascontiguousarray(raw, float)
    temp = np.ascontiguousarray(temp, float)
    c = np.ascontiguousarray(np.atleast_2d(np.asarray(model.coeffs, float)))
    rows = np.arange(len(raw), dtype=np.int64) if rows is None else \
        np.ascontiguousarray(rows, np.int64)
    if raw.ndim != 2 or c.shape[0] != raw.shape[1] or c.shape[1] < 1 or \
            len(temp) != len(raw) or (len(rows) and not 0 <= rows.min() <= rows.max() < len(raw)):
        raise ValueError(f"gyro model: {c.shape} coefficients, raw {raw.shape}, "
                         f"temperature {temp.shape}, rows in [0, {len(raw)}) expected")
    return _gyro_corrected(raw, rows, temp, c, float(model.t_min_c), float(model.t_max_c),
                           float(model.t_ref_c))


@jit
def _gyro_corrected(raw, rows, temp, coeffs, t_min, t_max, t_ref):
    """``raw[rows] − PolyModel.evaluate(temp[rows], clamp=True)`` row by row, in numpy's
    float order: the temperature clipped as ``np.clip`` does (max then min, each keeping
    a NaN operand: (a > b) ? a : b), ΔT = T − t_ref, the polynomial of each axis by
    Horner's rule from zero as :func:`thermocal.models.polyval` (0·ΔT, + c_k, × ΔT, …,
    + c_0), then the difference."""
    n, na, kc = rows.shape[0], coeffs.shape[0], coeffs.shape[1]
    out = np.empty((n, na))
    for i in range(n):
        r = rows[i]
        T = temp[r]
        if not np.isnan(T):
            T = T if T > t_min else t_min
        if not np.isnan(T):
            T = T if T < t_max else t_max
        d = T - t_ref
        for j in range(na):
            acc = 0.0 * d
            for k in range(kc - 1, 0, -1):
                acc = (acc + coeffs[j, k]) * d
            out[i, j] = raw[r, j] - (acc + coeffs[j, 0])
    return out
