"""Validation metrics of one unit's calibration (the ``validate`` stage's numbers).

Self-consistency on static holds (``residual_metrics``), heading error against
a reference (``heading_curve``: simulator truth through :mod:`.truth`), bias
versus temperature for ``dvc plots`` (``bias_curve``) and the pass/fail verdict
with its reasons (``acceptance``: each model's QC plus the ``acceptance``
settings).  Pure computation on calibrations and samples tables; the stage in
:mod:`.stages` reads the files and writes the results.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from thermocal.models import qc_passed
from thermocal.models.constants import ACCEL, GRAVITY, MAG, RAD2DEG

from .config import DEFAULT_PARAMS
from .filetext import float_csv

log = logging.getLogger("thermocal")


def static_mask(df: pd.DataFrame, params: dict) -> np.ndarray:
    from thermocal.models.calibration import static_samples

    return static_samples(df, params.get("segmentation")).mask


@dataclass
class StaticPass:
    """What validation takes from one pass over a recording's static rows, calibrated a
    few hundred at a time (a calibrated copy of the recording is never made).

    ``summary``: :func:`~thermocal.models.calibration.apply_calibration`'s summary;
    ``n_static``; ``means``: per calibrated sensor the mean of each static hold of at
    least ``MIN_HOLD`` samples, (n_holds, 3); ``heading``: per heading point (a static
    sample with |pitch| < ``MAX_PITCH_DEG``, not moving by the truth when there is one),
    in row order, ``heading_deg``, ``dip_deg``, ``field_ut`` and, with a reference,
    ``error_deg`` and ``raw_error_deg`` (None: no compass)."""
    summary: dict
    n_static: int
    means: dict
    heading: dict | None = None


MIN_HOLD = 5            # samples: shorter static holds are not scored
MAX_PITCH_DEG = 60.0    # heading points: steeper attitudes are left out


def static_pass(cal, df: pd.DataFrame, static, *, compass: bool = False, truth=None,
                min_len: int = MIN_HOLD) -> StaticPass:
    """Calibrate the static rows of ``df`` and keep what validation uses
    (:class:`StaticPass`), in one compiled pass
    (:func:`~thermocal.models.holds.static_holds_pass`).  ``compass``: collect the heading
    points; ``truth``: the simulator truth of ``df`` (its true heading the reference, its
    moving samples left out of the heading points)."""
    from thermocal.models.calibration import sensor_array
    from thermocal.models.heading import tilt_compensated_heading
    from thermocal.models.holds import static_holds_pass

    have = {s for s in ("accel", "mag") if getattr(cal, s) is not None}
    compass = compass and have == {"accel", "mag"}
    ref, still = _heading_reference(truth, len(df)) if compass else (None, None)
    got = static_holds_pass(cal, df, static, min_len, compass=compass, keep=still,
                            max_pitch_deg=MAX_PITCH_DEG)
    heading = None
    pts = got["points"]
    if pts is not None:
        heading = {"heading_deg": pts["heading_deg"], "dip_deg": pts["dip_deg"],
                   "field_ut": pts["field"]}
        if ref is not None:
            at = pts["rows"]
            raw_h = tilt_compensated_heading(np.take(sensor_array(df, ACCEL), at, axis=0),
                                             np.take(sensor_array(df, MAG), at, axis=0))
            heading["error_deg"] = (pts["heading_deg"] - ref[at] + 180.0) % 360.0 - 180.0
            heading["raw_error_deg"] = (raw_h - ref[at] + 180.0) % 360.0 - 180.0
    return StaticPass(got["summary"], got["n_static"], got["means"], heading)


def _heading_reference(truth: dict | None, n: int):
    """(true heading (n,) deg, not-moving mask (n,)) from the simulator truth, or Nones."""
    if truth is None:
        return None, None
    try:
        from thermocal.models.heading import true_heading_from_rotation

        from .truth import true_state

        state = true_state(truth)
        if len(state["die_c"]) == n:
            return (np.asarray(true_heading_from_rotation(state["rot"].as_matrix()), float),
                    ~np.asarray(state["moving"], bool))
    except Exception as exc:  # noqa: BLE001 - truth optional
        log.info("truth not usable: %s", exc)
    return None, None


def residual_metrics(cal, sp: StaticPass) -> dict:
    """Self-consistency after calibration, per static hold (hold means: noise averaged out).

    gyro: RMS of |hold-mean rate| (true rate 0), °/s; accel: RMS of |f| − g over
    hold means, mg; mag: spread of |B| over holds, % of the mean; dip: std of the
    angle between field and gravity over holds, °.  No reference needed.
    """
    m: dict[str, Any] = {"n_static": sp.n_static}
    have, means = sp.summary["calibrated"], sp.means
    if not means or len(next(iter(means.values()))) < 3:
        return m
    m["n_holds"] = int(len(next(iter(means.values()))))
    if "gyro" in have:
        g = means["gyro"]
        m["gyro_resid_rms_dps"] = float(np.degrees(np.sqrt(np.mean(np.sum(g ** 2, axis=1)))))
    if "accel" in have:
        f = means["accel"]
        e = np.linalg.norm(f, axis=1) - float(getattr(cal.accel, "gravity", GRAVITY))
        m["accel_gravity_err_rms_mg"] = float(np.sqrt(np.mean(e ** 2)) / GRAVITY * 1000)
    if "mag" in have:
        b = means["mag"]
        nb = np.linalg.norm(b, axis=1)
        m["mag_field_spread_pct"] = float(np.std(nb) / np.mean(nb) * 100)
        m["mag_field_ut"] = float(np.mean(nb))
        if "accel" in have:
            f = means["accel"]
            c = np.sum(f * b, axis=1) / (np.linalg.norm(f, axis=1) * nb)
            dip = np.degrees(np.arcsin(np.clip(-c, -1, 1)))
            m["dip_deg"] = float(np.mean(dip))
            m["dip_std_deg"] = float(np.std(dip))
    if sp.summary.get("n_extrapolated"):
        m["n_extrapolated"] = int(sp.summary["n_extrapolated"])
    return m


def heading_curve(cal, sp: StaticPass, n_max: int = 400):
    """Per heading point (subsampled to ``n_max`` evenly in heading order): heading, error
    vs the reference (NaN without one), dip and field error ({column: (k,)}); and the
    heading metrics."""
    hd = sp.heading
    if hd is None or len(hd["heading_deg"]) == 0:
        return None, {}
    h, dip = hd["heading_deg"], hd["dip_deg"]
    order = _sorted_order(h)
    pick = order if len(h) <= n_max else order[np.linspace(0, len(h) - 1, n_max).astype(int)]
    curve = {"heading_deg": h[pick], "dip_error_deg": dip[pick] - np.mean(dip),
             "field_error_ut": hd["field_ut"][pick] - float(cal.mag.field_ut)}
    metrics = {}
    if "error_deg" in hd:
        err = hd["error_deg"]
        curve["heading_error_deg"] = err[pick]
        metrics = {"heading_rms_deg": float(np.sqrt(np.mean(err ** 2))),
                   "heading_max_deg": float(np.max(np.abs(err))),
                   "heading_rms_raw_deg": float(np.sqrt(np.mean(hd["raw_error_deg"] ** 2)))}
    else:
        curve["heading_error_deg"] = np.full(len(pick), np.nan)
    return curve, metrics


def _sorted_order(x: np.ndarray) -> np.ndarray:
    """The row order ``pd.DataFrame.sort_values`` gives a float column (quicksort, NaN last)."""
    nan = np.isnan(x)
    if not nan.any():
        return x.argsort(kind="quicksort")
    ok = np.flatnonzero(~nan)
    return np.concatenate([ok[x[ok].argsort(kind="quicksort")], np.flatnonzero(nan)])


def bias_curve(cal) -> dict[str, np.ndarray]:
    """Bias versus temperature of each sensor (display units) on a 1 °C grid:
    {"temp_c": (k,), "<sensor>_<axis>_<unit>": (k,) ...}."""
    lo, hi = cal.temp_range_c or [cal.t_ref_c - 1, cal.t_ref_c + 1]
    T = np.arange(np.floor(lo), np.ceil(hi) + 0.5, 1.0)
    curve = {"temp_c": T}
    for sensor, unit, bias in (
            ("gyro", "dps", lambda: cal.gyro.model.evaluate(T, clamp=True) * RAD2DEG),
            ("accel", "mg", lambda: cal.accel.bias(T) * 1000.0 / GRAVITY),
            ("mag", "ut", lambda: cal.mag.offsets(T))):
        if getattr(cal, sensor) is not None:
            b = bias()
            curve.update({f"{sensor}_{a}_{unit}": b[:, k] for k, a in enumerate("xyz")})
    return curve


BIAS_PLOT_COLUMNS = {"gyro": "gyro_bias_dps", "accel": "accel_bias_mg", "mag": "mag_offset_ut"}
PLOT_FLOAT_FORMAT = "%.6g"


def bias_plot_csv(bias: dict, axis: str) -> str:
    """One axis of :func:`bias_curve` as its ``dvc plots`` file (``dvc plots`` draws one
    series per file): temp_c and each sensor's bias on that axis."""
    cols = {"temp_c": bias["temp_c"]}
    for sensor, name in BIAS_PLOT_COLUMNS.items():
        for key in bias:
            if key.startswith(f"{sensor}_{axis}_"):
                cols[name] = bias[key]
    return float_csv(cols, PLOT_FLOAT_FORMAT)


def heading_plot_csv(curve: dict) -> str:
    """:func:`heading_curve`'s points as their ``dvc plots`` file."""
    return float_csv(curve, PLOT_FLOAT_FORMAT)


def acceptance(cal, metrics: dict, limits: dict) -> tuple[bool, list[str]]:
    """Pass/fail of one unit with the reasons (model QC + params.yaml acceptance limits)."""
    lim = {**DEFAULT_PARAMS["acceptance"], **(limits or {})}
    reasons: list[str] = []
    if lim["require_model_qc"]:
        reasons += list(cal.qc.get("reasons", []))
        for s in cal.sensors:
            q = getattr(getattr(cal, s), "qc", None) or {}
            if not qc_passed(q):
                rs = [r for r in q.get("reasons", []) if f"{s}: {r}" not in reasons]
                reasons += [f"{s}: {r}" for r in rs] or [f"{s}: model QC failed"]
    span = (cal.temp_range_c[1] - cal.temp_range_c[0]) if cal.temp_range_c else 0.0
    if cal.gyro is not None and span < lim["min_temp_span_c"]:
        reasons.append(f"temperature span {span:.1f} °C < {lim['min_temp_span_c']} °C "
                       "(acceptance.min_temp_span_c)")
    checks = (("gyro_resid_rms_dps", "gyro_resid_max_dps", "gyro residual RMS", "°/s"),
              ("accel_gravity_err_rms_mg", "accel_gravity_err_max_mg", "accel |g| error RMS",
               "mg"),
              ("mag_field_spread_pct", "mag_field_spread_max_pct", "field magnitude spread", "%"),
              ("dip_std_deg", "dip_std_max_deg", "dip angle std", "°"),
              ("heading_rms_deg", "heading_rms_max_deg", "heading RMS error", "°"))
    for where in ("self", "validation"):
        m = metrics.get(where) or {}
        for key, lkey, label, unit in checks:
            v, L = m.get(key), lim.get(lkey)
            if v is not None and L is not None and v > L:
                reasons.append(f"{label} {v:.3g} {unit} > {L:g} {unit} on the {where} data "
                               f"(acceptance.{lkey})")
    return not reasons, reasons
