"""Compensation tables and firmware exports of one unit's calibration.

Every sensor of a calibration is brought to one correction form (°C, SI)::

    y = R · (M · (x − b(T)) ⊘ k(T))    T clamped to [t_min_c, t_max_c]

x raw (3,), y corrected in the body frame, M a 3×3 matrix, b(T) the per-axis
bias polynomial in ΔT = T − t_ref_c (low order first) and k(T) the per-axis
scale divisor polynomial (constant term 1), ⊘ element-wise division, R the
output rotation (identity, or body → device axes when a mounting is set):

* gyro:  M = I, b = the chosen thermal model, k = 1;
* accel: M = C0 (symmetric), b = bias(T), k = 1 + s(T) (scale tempco);
* mag:   M = A (full, |det| = 1, into the accelerometer frame), b = hard-iron
  offsets(T), k = 1 + s·ΔT (sensitivity tempco).

This is exactly what the models' ``correct`` methods compute (checked by
:func:`check_form`), so the exports need no maths of their own.

Outputs (:func:`export_unit`):

* ``tables/<unit>.csv`` and ``.json``: b(T) and k(T) on a uniform grid per
  sensor, the step chosen so that linear interpolation stays within the
  stated tolerance of the fitted model (the error achieved is computed on a
  fine grid and written out), plus the polynomial coefficients and M;
* ``firmware/<unit>/<unit>_cal.h``: static const coefficients, tables and M
  for the reference C implementation ``firmware/thermocal_apply.[ch]``
  (polynomial or table interpolation, same clamping);
* ``firmware/<unit>/<unit>_fit_start.h`` and ``.json``: the starting point of the
  on-board magnetometer fit ``firmware/thermocal_fit.[ch]`` (docs/embedded-fit.md);
* ``firmware/<unit>/<unit>.px4.params``: PX4 TC_G0/TC_A0/TC_M0 + CAL_ACC0/
  CAL_MAG0 (QGroundControl parameter file);
* ``firmware/<unit>/<unit>.ardupilot.parm``: INS_TCAL1_*, INS_ACC*, INS_GYR*,
  COMPASS_*;
  each with a note of what the format cannot represent and the error that
  costs, computed by re-applying the exported values the way the autopilot
  does (:func:`px4_apply`, :func:`ardupilot_apply`).
"""
from __future__ import annotations

import functools
import json
import math
import re
import shutil
import sys
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.linalg import polar

from thermocal.acquisition.samples import atomic_output
from thermocal.models.constants import GRAVITY, SENSOR_GROUPS as SENSORS, SENSOR_UNITS
from thermocal.models import polyval as _poly   # coeffs (3, k) low first, dT (n,) → (n, 3)

from .config import DEFAULT_PARAMS
from .filetext import FloatRows, csv_text, float_rows, json_text

UNITS = SENSOR_UNITS
TABLE_FORMAT = "thermocal.compensation-table"
TABLE_VERSION = 1
# default interpolation tolerances and grid step (params.yaml tables: pipeline/config.py)
DEFAULT_TOLERANCE = DEFAULT_PARAMS["tables"]["interp_tolerance"]
STEPS_C = (5.0, 4.0, 2.5, 2.0, 1.0, 0.5, 0.25, 0.2, 0.1, 0.05, 0.02)
AP_TEMP_REFERENCE = 35.0   # ArduPilot INS_TCAL fixed reference temperature, °C
AP_SCALE = 1.0e6           # ArduPilot stores INS_TCAL coefficients × 1e6
# an autopilot file whose own correction leaves more heading error than this (°) is said
# on the console, not only in its header (the few degrees the formats cost every unit —
# no compass temperature model, small rotations dropped — stay in the header)
AUTOPILOT_HEADING_WARN_DEG = 30.0


# ============================================================================ the common form
def _finite(v, default):
    return float(v) if v is not None and np.isfinite(v) else float(default)


def sensor_forms(cal, with_mounting: bool = True) -> dict[str, dict]:
    """{sensor: form} for the sensors of a :class:`~thermocal.models.calibration.Calibration`.

    form: unit, t_ref_c, t_min_c, t_max_c, matrix (3×3), bias_coeffs (3×k, ΔT,
    low first), scale_coeffs (3×m, k(ΔT) with constant term 1), model (text).
    """
    lo_c, hi_c = (cal.temp_range_c or [cal.t_ref_c, cal.t_ref_c])
    forms: dict[str, dict] = {}
    if cal.gyro is not None:
        m = cal.gyro.model
        forms["gyro"] = {
            "t_ref_c": float(m.t_ref_c), "t_min_c": _finite(m.t_min_c, lo_c),
            "t_max_c": _finite(m.t_max_c, hi_c), "matrix": np.eye(3).tolist(),
            "bias_coeffs": np.asarray(m.coeffs, float).tolist(),
            "scale_coeffs": [[1.0]] * 3, "order": int(m.order),
            "model": f"gyro bias polynomial order {m.order} (selection: "
                     f"{cal.gyro.selection.get('method', '?')})"}
    if cal.accel is not None:
        a = cal.accel
        sc = np.asarray(a.scale_coeffs, float).reshape(3, -1)
        forms["accel"] = {
            "t_ref_c": float(a.t_ref_c), "t_min_c": _finite(a.t_min_c, lo_c),
            "t_max_c": _finite(a.t_max_c, hi_c), "matrix": np.asarray(a.matrix, float).tolist(),
            "bias_coeffs": np.asarray(a.bias_coeffs, float).tolist(),
            "scale_coeffs": np.concatenate([np.ones((3, 1)), sc], axis=1).tolist(),
            "order": int(np.asarray(a.bias_coeffs).shape[1] - 1),
            "model": f"accel {a.method}: f = diag(1/(1+s(dT))) C0 (a - b(dT))"}
    if cal.mag is not None:
        g = cal.mag
        s = float(g.sens_tc_per_c or 0.0)
        forms["mag"] = {
            "t_ref_c": float(g.t_ref_c), "t_min_c": _finite(g.t_min_c, lo_c),
            "t_max_c": _finite(g.t_max_c, hi_c), "matrix": np.asarray(g.matrix, float).tolist(),
            "bias_coeffs": np.asarray(g.offset_poly, float).tolist(),
            "scale_coeffs": [[1.0, s]] * 3,
            "order": int(np.asarray(g.offset_poly).shape[1] - 1),
            "field_ut": _finite(g.field_ut, float("nan")) if g.field_ut is not None else None,
            "dip_deg": _finite(g.dip_deg, 60.0) if g.dip_deg is not None else 60.0,
            "model": f"mag {g.method}: b = A (m - h(dT)) / (1 + s dT)"}
    rot = _mounting(cal) if with_mounting else None
    prep = dict((cal.gyro.temperature or {}) if cal.gyro is not None else {})
    for name, f in forms.items():
        f["unit"] = UNITS[name]
        if not f["t_max_c"] > f["t_min_c"]:
            f["t_max_c"] = f["t_min_c"] + 1e-6
        f["rotation"] = np.eye(3).tolist()
        if rot is not None:  # outputs in device axes: y_device = rotᵀ y_body
            f["rotation"] = rot.T.tolist()
            f["mounting"] = cal.mounting
        if any(float(v or 0) for v in prep.values() if isinstance(v, (int, float))):
            f["temperature_prep"] = prep
    return forms


def _mounting(cal):
    if not getattr(cal, "mounting", None):
        return None
    from thermocal.models.heading import mounting_matrix

    return np.asarray(mounting_matrix(cal.mounting), float)


def model_correct(cal, sensor: str, raw: np.ndarray, temp_c) -> np.ndarray:
    """The models' own correction at a given (already prepared) temperature, as apply does."""
    if sensor == "gyro":
        y = raw - cal.gyro.model.evaluate(temp_c, clamp=True)
    else:
        y = getattr(cal, sensor).correct(raw, temp_c)
    rot = _mounting(cal)
    return y @ rot if rot is not None else y


def _clamp(form: dict, temp_c) -> np.ndarray:
    return np.clip(np.asarray(temp_c, float), form["t_min_c"], form["t_max_c"])


def form_bias(form: dict, temp_c) -> np.ndarray:
    T = _clamp(form, np.atleast_1d(temp_c))
    return _poly(form["bias_coeffs"], T - form["t_ref_c"])


def form_scale(form: dict, temp_c) -> np.ndarray:
    T = _clamp(form, np.atleast_1d(temp_c))
    return _poly(form["scale_coeffs"], T - form["t_ref_c"])


def apply_form(form: dict, raw: np.ndarray, temp_c) -> np.ndarray:
    """y = M (x − b(T)) ⊘ k(T) with the polynomials (what the C ``tc_apply_poly`` does)."""
    x = np.atleast_2d(np.asarray(raw, float))
    T = np.broadcast_to(np.asarray(temp_c, float), (len(x),))
    y = ((x - form_bias(form, T)) @ np.asarray(form["matrix"]).T) / form_scale(form, T)
    return y @ np.asarray(form.get("rotation", np.eye(3))).T


def apply_table(table: dict, raw: np.ndarray, temp_c) -> np.ndarray:
    """Same with b and k interpolated linearly in the table (C ``tc_apply_table``)."""
    x = np.atleast_2d(np.asarray(raw, float))
    T = np.broadcast_to(np.asarray(temp_c, float), (len(x),))
    b, k = interp_table(table, T)
    y = ((x - b) @ np.asarray(table["matrix"]).T) / k
    return y @ np.asarray(table.get("rotation", np.eye(3))).T


def interp_table(table: dict, temp_c) -> tuple[np.ndarray, np.ndarray]:
    t0, dt, n = table["grid"]["t0_c"], table["grid"]["step_c"], table["grid"]["n"]
    bias, scale = np.asarray(table["bias"], float), np.asarray(table["scale"], float)
    T = np.clip(np.asarray(temp_c, float), t0, t0 + (n - 1) * dt)
    u = (T - t0) / dt
    i = np.clip(np.floor(u).astype(int), 0, n - 2)
    f = (u - i)[:, None]
    both = np.concatenate([bias, scale], axis=1)    # one gather for the two: b, k side by side
    y = both[i] + f * (both[1:] - both[:-1])[i]     # the steps: row j + 1 − row j
    return y[:, :bias.shape[1]], y[:, bias.shape[1]:]


def check_form(cal, forms: dict | None = None, n: int = 64, seed: int = 0) -> dict:
    """Max relative difference between ``apply_form`` and each model's own correct()."""
    forms = forms or sensor_forms(cal)
    rng = np.random.default_rng(seed)
    out = {}
    for name, f in forms.items():
        T = rng.uniform(f["t_min_c"] - 5, f["t_max_c"] + 5, n)
        x = rng.normal(0, {"gyro": 0.5, "accel": 9.8, "mag": 50.0}[name], (n, 3))
        ref = model_correct(cal, name, x, T)
        got = apply_form(f, x, T)
        out[name] = float(np.max(np.abs(got - ref)) / max(np.max(np.abs(ref)), 1e-30))
    return out


# ============================================================================ tables
def _grid(lo: float, hi: float, step: float) -> tuple[float, float, int]:
    n = max(2, int(math.ceil((hi - lo) / step - 1e-9)) + 1)
    return lo, (hi - lo) / (n - 1), n


def _interp_error(form: dict, t0: float, dt: float, n: int, sub: int = 16) -> tuple:
    grid = t0 + dt * np.arange(n)
    fine = t0 + dt * np.arange((n - 1) * sub + 1) / sub
    tab = {"grid": {"t0_c": t0, "step_c": dt, "n": n}, "bias": form_bias(form, grid),
           "scale": form_scale(form, grid)}
    b, k = interp_table(tab, fine)
    eb = np.max(np.abs(b - form_bias(form, fine)), axis=0)
    k_fine = form_scale(form, fine)
    ek = np.max(np.abs(k - k_fine) / np.abs(k_fine), axis=0)
    return eb, ek, tab


def build_table(form: dict, tolerance: dict, max_step_c: float = 1.0) -> dict:
    """Uniform grid over the sensor's validity range, coarsest step meeting the tolerance.

    Returns the table dict (grid, temp_c, bias, scale, matrix, coefficients,
    interp_error: max |interpolated − model| over a 16× finer grid).
    """
    name_tol = float(tolerance[form["sensor"]])
    scale_tol = float(tolerance.get("scale", DEFAULT_TOLERANCE["scale"]))
    lo, hi = form["t_min_c"], form["t_max_c"]
    steps = sorted({s for s in STEPS_C if s <= max_step_c} | {float(max_step_c)}, reverse=True)
    chosen = None
    for step in steps:
        t0, dt, n = _grid(lo, hi, step)
        eb, ek, tab = _interp_error(form, t0, dt, n)
        chosen = (step, t0, dt, n, eb, ek, tab)
        if np.all(eb <= name_tol) and np.all(ek <= scale_tol):
            break
    step, t0, dt, n, eb, ek, tab = chosen
    met = bool(np.all(eb <= name_tol) and np.all(ek <= scale_tol))
    grid = t0 + dt * np.arange(n)
    return {
        "sensor": form["sensor"], "unit": form["unit"], "model": form["model"],
        "t_ref_c": form["t_ref_c"], "t_min_c": lo, "t_max_c": hi,
        "matrix": form["matrix"], "rotation": form.get("rotation", np.eye(3).tolist()),
        "bias_coeffs": form["bias_coeffs"],
        "scale_coeffs": form["scale_coeffs"],
        "grid": {"t0_c": float(t0), "step_c": float(dt), "n": int(n)},
        "temp_c": grid.tolist(),
        "bias": FloatRows(tab["bias"]), "scale": FloatRows(tab["scale"]),   # JSON and C
        "interp_error": {"bias_max": eb.tolist(), "scale_rel_max": ek.tolist(),
                         "bias_unit": form["unit"], "tolerance": name_tol,
                         "scale_tolerance": scale_tol, "met": met,
                         "method": "max |linear interpolation - model| over a 16x finer grid"},
        **({"temperature_prep": form["temperature_prep"]} if form.get("temperature_prep")
           else {}),
        **({"mounting": form["mounting"]} if form.get("mounting") else {}),
    }


def compensation_tables(cal, tolerance: dict | None = None, max_step_c: float = 1.0) -> dict:
    """The JSON compensation-table document of one calibration."""
    tol = {**DEFAULT_TOLERANCE, **(tolerance or {})}
    forms = sensor_forms(cal)
    tables = {}
    for name, f in forms.items():
        tables[name] = build_table({**f, "sensor": name}, tol, max_step_c)
    return {"format": TABLE_FORMAT, "version": TABLE_VERSION, "unit_id": cal.unit_id,
            "correction": "y = R (M (x - b(T)) / k(T) per axis); T clamped to [t_min_c, t_max_c]; "
                          "b, k polynomials in dT = T - t_ref_c (low order first) or linear "
                          "interpolation in the table",
            "units": {"temperature": "degC", **UNITS, "scale": "1"},
            "temperature_input": _temperature_input(forms),
            "sensors": tables, "form_check_rel": check_form(cal, forms),
            "software_version": (cal.provenance or {}).get("software_version")}


def _temperature_input(forms: dict) -> str:
    prep = next(iter(forms.values()), {}).get("temperature_prep") or {}
    parts = []
    if float(prep.get("lag_tau_s") or 0):
        parts.append(f"the reading passed through {_lag_text(float(prep['lag_tau_s']), 2)}")
    if float(prep.get("quantum_c") or 0):
        parts.append(f"de-quantised ({float(prep['quantum_c']):g} degC steps)")
    return ("the unit's temperature reading, " + " and ".join(parts)) if parts else \
        "the unit's temperature reading as recorded"


TABLE_COLUMNS = ["sensor", "temp_c", "bias_x", "bias_y", "bias_z", "scale_x", "scale_y",
                 "scale_z", "bias_unit"]


def _table_columns(doc: dict) -> list:
    """The table CSV's columns (one row per sensor and grid temperature): text, or numbers
    for :func:`~thermocal.pipeline.filetext.csv_text` to format."""
    sensors = doc["sensors"].values()
    rows = np.concatenate([np.column_stack([t["temp_c"], t["bias"], t["scale"]])
                           for t in sensors]) if sensors else np.zeros((0, 7))
    names = [n for n, t in doc["sensors"].items() for _ in t["temp_c"]]
    units = [t["unit"] for t in sensors for _ in t["temp_c"]]
    return [names, *rows.T, units]


def tables_csv_text(doc: dict) -> str:
    """The CSV compensation table: '#' comment lines (header), then one row per grid point."""
    lines = [f"# thermocal compensation table, unit {doc['unit_id']}: {doc['correction']}"]
    for name, t in doc["sensors"].items():
        e = t["interp_error"]
        lines.append(f"# {name}: grid {t['grid']['t0_c']:.3f} degC step "
                     f"{t['grid']['step_c']:.4f} n {t['grid']['n']}; linear interpolation "
                     f"error max {max(e['bias_max']):.3g} {t['unit']} (tolerance "
                     f"{e['tolerance']:.3g}), scale {max(e['scale_rel_max']):.3g} relative; "
                     f"M = {json.dumps(t['matrix'])}; bias coeffs (dT = T - {t['t_ref_c']}) "
                     f"{json.dumps(t['bias_coeffs'])}; scale coeffs {json.dumps(t['scale_coeffs'])}")
    lines += [f"# {h}" for h in doc.get("header_lines", [])]
    return "\n".join(lines) + "\n" + csv_text(TABLE_COLUMNS, _table_columns(doc),
                                              [None] + ["%.10g"] * 7 + [None])


def read_tables_csv(path) -> pd.DataFrame:
    return pd.read_csv(path, comment="#")


# ============================================================================ C export
C_FILES = ("thermocal_apply.h", "thermocal_apply.c", "tc_vectors.c",
           "thermocal_fit.h", "thermocal_fit.c", "thermocal_fit_record.c")   # + on-board fit


def c_identifier(unit_id: str) -> str:
    s = re.sub(r"[^0-9A-Za-z_]", "_", str(unit_id))
    return s if re.match(r"[A-Za-z_]", s) else "U" + s


def _c_string(text: str) -> str:
    """``text`` inside a C string literal."""
    return "".join(c if c.isascii() and c.isprintable() and c not in '"\\?' else
                   "".join(f"\\{b:03o}" for b in c.encode("utf-8")) for c in str(text))


def _c_comment(text: str) -> str:
    """``text`` safe inside a C block comment."""
    return str(text).replace("*/", "* /")


def _c_num(v: float) -> str:
    return repr(float(v)) if np.isfinite(v) else "0.0"


def _c_array(vals) -> str:
    return "{" + _c_numbers(np.asarray(vals, float).ravel().tolist()) + "}"


def _c_numbers(values: list) -> str:
    """Floats as C literals, comma-separated (NaN and ±inf as 0.0)."""
    text = ", ".join(map(float.__repr__, values))
    if "n" in text:             # only 'nan' and 'inf' have an n
        text = ", ".join(repr(v) if math.isfinite(v) else "0.0" for v in values)
    return text


def _c_rows(rows) -> str:
    """The rows of a (n, 3) table as C initialisers, one a line (the numbers' texts of a
    :class:`~thermocal.pipeline.filetext.FloatRows` as the JSON document has them)."""
    rows = rows if isinstance(rows, FloatRows) else FloatRows(rows)
    text = ",\n".join(["    {" + ", ".join(r) + "}" for r in rows.texts()])
    if "n" in text:             # only 'nan' and 'inf' have an n: those are 0.0 in C
        text = ",\n".join("    {" + _c_numbers(r) + "}" for r in rows)
    return text


def c_header(doc: dict) -> str:
    """Per-unit header: one ``tc_sensor_t`` per sensor (see firmware/thermocal_apply.h)."""
    uid = doc["unit_id"]
    ident = c_identifier(uid).upper()
    out = [f"/* thermocal calibration of unit {_c_comment(uid)} - generated, do not edit.",
           f" * {doc['correction']}",
           " * Units: temperature degC, gyro rad/s, accel m/s^2, mag uT (body frame).",
           f" * Temperature input: {doc.get('temperature_input', '')}.",
           " * Use with thermocal_apply.c: tc_apply_poly(&TC_<SENSOR>, temp_c, raw, out) or",
           " * tc_apply_table(...). */",
           f"#ifndef TC_CAL_{ident}_H", f"#define TC_CAL_{ident}_H", "",
           '#include "thermocal_apply.h"', "",
           f'#define TC_UNIT_ID "{_c_string(uid)}"']
    for name in SENSORS:
        t = doc["sensors"].get(name)
        up = name.upper()
        if t is None:
            out.append(f"#define TC_HAS_{up} 0")
            continue
        out.append(f"#define TC_HAS_{up} 1")
        bc = np.asarray(t["bias_coeffs"], float)
        sc = np.asarray(t["scale_coeffs"], float)
        if bc.shape[1] > 8 or sc.shape[1] > 8:
            raise ValueError(f"unit {uid}: {name} polynomial order above 7; the C export "
                             "supports up to TC_MAX_COEFFS = 8 coefficients")
        pad = lambda c: np.concatenate([c, np.zeros((3, 8 - c.shape[1]))], axis=1)  # noqa: E731
        e = t["interp_error"]
        g = t["grid"]
        out += ["", f"/* {name}: {t['model']}; table step {g['step_c']:.4f} degC, linear",
                f" * interpolation error <= {max(e['bias_max']):.3g} {t['unit']} bias, "
                f"{max(e['scale_rel_max']):.3g} relative scale */",
                f"static const double TC_{up}_BIAS_TABLE[{g['n']}][3] = {{",
                _c_rows(t["bias"]), "};",
                f"static const double TC_{up}_SCALE_TABLE[{g['n']}][3] = {{",
                _c_rows(t["scale"]), "};",
                f"static const tc_sensor_t TC_{up} = {{",
                f"    {_c_num(t['t_ref_c'])}, {_c_num(t['t_min_c'])}, {_c_num(t['t_max_c'])},",
                f"    {_c_array(t['matrix'])},",
                f"    {_c_array(t.get('rotation', np.eye(3)))},",
                f"    {bc.shape[1]}, {{{', '.join(_c_array(r) for r in pad(bc))}}},",
                f"    {sc.shape[1]}, {{{', '.join(_c_array(r) for r in pad(sc))}}},",
                f"    {_c_num(g['t0_c'])}, {_c_num(g['step_c'])}, {g['n']},",
                f"    &TC_{up}_BIAS_TABLE[0][0], &TC_{up}_SCALE_TABLE[0][0]",
                "};"]
    out += ["", f"#endif /* TC_CAL_{ident}_H */", ""]
    acc = doc.get("acceptance")
    if acc is not None:   # acceptance state and run after the first comment line
        out[1:1] = [f" * {_c_comment(h)}" for h in doc.get("header_lines", [])]
        out.insert(out.index('#include "thermocal_apply.h"') + 2,
                   f"#define TC_ACCEPTANCE_PASS {1 if acc['pass'] else 0}")
    return "\n".join(out)


def firmware_source_dir() -> Path:
    """Folder of the shipped C sources (package data ``pipeline/firmware``)."""
    return Path(str(resources.files("thermocal.pipeline") / "firmware"))


def c_sources() -> dict[str, bytes]:
    """{file name: contents} of the reference C sources (:data:`C_FILES`)."""
    return {name: (firmware_source_dir() / name).read_bytes() for name in C_FILES}


def copy_c_sources(dest: Path, only_changed: bool = False) -> list[Path]:
    """The reference C sources into ``dest`` (each written, then renamed); with
    ``only_changed`` the ones already there with the same bytes are left alone."""
    dest.mkdir(parents=True, exist_ok=True)
    out = []
    for name in C_FILES:
        src = firmware_source_dir() / name
        if only_changed and (dest / name).is_file() and \
                (dest / name).read_bytes() == src.read_bytes():
            continue
        with atomic_output(dest / name) as tmp:
            shutil.copyfile(src, tmp)
        out.append(dest / name)
    return out


VECTOR_COLUMNS = ["sensor", "mode", "temp_c", "x", "y", "z", "expected_x", "expected_y",
                  "expected_z", "clamped"]


def test_vectors_csv(cal, doc: dict, n: int = 40, seed: int = 0) -> str:
    """Raw inputs → expected outputs for the C implementation (and any other port), as
    the ``<unit>_vectors.csv`` text (numbers with 17 digits).

    mode ``p``: expected = the model's own ``correct`` (gyro: raw − bias model);
    mode ``t``: expected = table interpolation (:func:`apply_table`).
    Temperatures span the validity range and 5 °C beyond it (clamped).
    """
    if not doc["sensors"]:
        return "\n"
    rng = np.random.default_rng(seed)
    lines = [",".join(VECTOR_COLUMNS)]          # names, numbers: nothing to quote
    scale = {"gyro": 0.5, "accel": GRAVITY, "mag": 50.0}
    for name, t in doc["sensors"].items():
        T = rng.uniform(t["t_min_c"] - 5.0, t["t_max_c"] + 5.0, n)
        T[:3] = [t["t_min_c"], t["t_max_c"], t["t_ref_c"]]
        x = rng.normal(0.0, scale[name], (n, 3))
        exact = model_correct(cal, name, x, T)
        table = apply_table(t, x, T)
        clamped = ((T < t["t_min_c"]) | (T > t["t_max_c"])).astype(int).tolist()
        inputs = float_rows(np.column_stack([T, x]), "%.17g")    # the same for both modes
        for mode, y in (("p", exact), ("t", table)):
            lines += [f"{name},{mode},{i},{o},{c}"
                      for i, o, c in zip(inputs, float_rows(y, "%.17g"), clamped)]
    return "\n".join(lines) + "\n"


# ============================================================================ autopilot formats
def _shift_poly(coeffs: np.ndarray, shift: float) -> np.ndarray:
    """Coefficients of p(u + shift) in u (low order first), per row."""
    c = np.asarray(coeffs, float)
    k = c.shape[1]
    out = np.zeros_like(c)
    for j in range(k):
        for i in range(j, k):
            out[:, j] += c[:, i] * math.comb(i, j) * shift ** (i - j)
    return out


def _pad(c, k):
    c = np.asarray(c, float)
    return np.concatenate([c, np.zeros((c.shape[0], max(0, k - c.shape[1])))], axis=1)


def _f32(x):
    return np.asarray(x, dtype=np.float32).astype(float)


@functools.lru_cache(maxsize=4)
def _directions(n_dir: int = 2000) -> np.ndarray:
    """(n_dir + 6, 4): unit vectors (golden spiral: every orientation within ~4.5° for 2000,
    plus ±x, ±y, ±z), each with a 1 appended (the same for every unit: once per process)."""
    k = np.arange(n_dir) + 0.5
    z = 1 - 2 * k / n_dir
    r = np.sqrt(1 - z ** 2)
    phi = k * math.pi * (3 - math.sqrt(5))
    dirs = np.concatenate([np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1),
                           np.eye(3), -np.eye(3)])
    out = np.concatenate([dirs, np.ones((len(dirs), 1))], axis=1)
    out.setflags(write=False)
    return out


def _test_temps(form: dict, n_temp: int = 41, extra_t=()) -> np.ndarray:
    """Temperatures over the form's validity range for worst-case errors: 41 steps plus
    ``extra_t`` inside the range (e.g. the autopilot's own clamp limits)."""
    lo, hi = form["t_min_c"], form["t_max_c"]
    return np.unique(np.concatenate([np.linspace(lo, hi, n_temp),
                                     [t for t in extra_t if lo <= t <= hi]]))


def _affine_at(form: dict, fn, scale: float, T: np.ndarray) -> np.ndarray:
    """``fn(_raw_from_body(form, y, T), T)`` as an affine map of the body-frame reading y at
    each temperature of ``T``: (len(T), 4, 3), rows 0–2 the change per unit of y_x, y_y, y_z
    and row 3 the value at y = 0, so that fn = [y / scale, 1] @ W[t].

    Every autopilot format is affine in the raw reading at a fixed temperature (offsets,
    a matrix, a scale), and so is the raw reading in y, so four evaluations per
    temperature (y = 0 and ``scale`` along each axis) give it exactly up to rounding; a
    fifth (an oblique y) checks that ``fn`` is affine."""
    nT = len(T)
    basis = np.concatenate([np.zeros((1, 3)), scale * np.eye(3), scale * _OBLIQUE[None]])
    Tb = np.repeat(np.asarray(T, float), len(basis))
    raw = _raw_from_body(form, np.tile(basis, (nT, 1)), Tb)
    v = np.asarray(fn(raw, Tb), float).reshape(nT, len(basis), 3)
    W = np.concatenate([v[:, 1:4] - v[:, :1], v[:, :1]], axis=1)
    size = max(float(np.max(np.abs(v))), float(np.max(np.abs(raw))), scale)
    if not _close(np.append(_OBLIQUE, 1.0) @ W, v[:, 4], 1e-9 * size):
        raise RuntimeError("export error check: the format's correction is not affine in "
                           "the raw reading at a fixed temperature")
    return W


_OBLIQUE = np.array([0.6, -0.48, 0.64])      # a unit vector off every axis


def _close(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    """``np.allclose(a, b, rtol=0, atol=atol)``, numpy's expression without the relative
    term: within ``atol`` where ``b`` is finite, else equal."""
    with np.errstate(invalid="ignore"):
        return bool(np.all(((np.abs(a - b) <= atol) & np.isfinite(b)) | (a == b)))


def _worst_error(form: dict, err_fn, scale: float, *, norm: bool, extra_t=()) -> float:
    """Worst case of a format's error ``err_fn(x, T)`` (format − full model, affine in the
    raw x at fixed T) over the test points: readings of magnitude ``scale`` in every
    direction of :func:`_directions` × every temperature of :func:`_test_temps`, the raw x
    they come from (:func:`_raw_from_body`).  ``norm``: the largest vector norm, else the
    largest absolute component.

    The error is affine in the direction at each temperature (:func:`_affine_at`), so the
    2006 × 41+ points cost one matrix product, not three sensor models per point."""
    from thermocal.models.worst_case import worst_affine_error

    T = _test_temps(form, extra_t=extra_t)
    W = _affine_at(form, err_fn, scale, T)                     # (nT, 4, 3)
    return max(worst_affine_error(_directions(), W, norm))     # over directions × T


def _raw_from_body(form: dict, y: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Invert y = M (x − b) ⊘ k (body frame; autopilot forms have no output rotation)."""
    return (y * form_scale(form, T)) @ np.linalg.inv(np.asarray(form["matrix"])).T + \
        form_bias(form, T)


@functools.lru_cache(maxsize=1)
def _attitude_grid():
    """Inverse rotations of every attitude where the heading is defined: yaw 0..360,
    pitch ±80, roll ±180 (the same grid for every unit: built once per process)."""
    from scipy.spatial.transform import Rotation

    h, p, r = np.meshgrid(np.arange(0, 360, 10), np.arange(-80, 81, 10),
                          np.arange(-180, 180, 15), indexing="ij")
    return Rotation.from_euler("zyx", np.stack([h.ravel(), p.ravel(), r.ravel()], axis=1),
                               degrees=True).inv()


HEADING_SWITCH_PITCH_DEG = 70.0   # tilt_compensated_heading's default


@functools.lru_cache(maxsize=1)
def _heading_basis() -> np.ndarray:
    """(2 n, 21) for the n attitudes of :func:`_attitude_grid` (the same for every unit:
    built once per process): with a field m = cos(dip) w_y − sin(dip) w_z (w = the world
    axes in the body frame) corrected by m' = m G + m0, rows [0, n) @ [cos·G, −sin·G, m0]
    give |v| sin(error) and rows [n, 2n) |v| cos(error), v the heading vector of m' and
    error its tilt-compensated heading minus the true one.

    ``tilt_compensated_heading(g_body, m')`` = atan2(m'·e, m'·u) with u = h − (h·up) up
    and e = up × h, h the forward axis (the up face beyond 70° of pitch): its east and
    north vectors are e and u divided by the same |m' × up|, which atan2 ignores.  The
    true heading (of m, whose vertical part e and u do not see) has the unit vector
    (c, s) ∝ (w_y·u, w_y·e), so sin and cos of the error are m'·(c e − s u) and
    m'·(c u + s e) over |v|: linear in G and m0."""
    from thermocal.models.heading import mounting_axes

    R_inv = _attitude_grid()
    up = R_inv.apply(np.array([0.0, 0.0, GRAVITY]))
    up = up / np.linalg.norm(up, axis=1, keepdims=True)
    _, f, u_dev = mounting_axes(None)
    sin_p = up @ f
    h = np.broadcast_to(f, up.shape).copy()
    sw = np.abs(sin_p) > np.sin(np.deg2rad(HEADING_SWITCH_PITCH_DEG))
    h[sw] = -np.sign(sin_p[sw])[:, None] * u_dev[None, :]
    east = np.cross(up, h)
    north = h - np.sum(h * up, axis=1, keepdims=True) * up
    wy, wz = R_inv.apply(np.array([0.0, 1.0, 0.0])), R_inv.apply(np.array([0.0, 0.0, 1.0]))
    c, s = np.sum(wy * north, axis=1), np.sum(wy * east, axis=1)
    r = np.hypot(c, s)
    c, s = (c / r)[:, None], (s / r)[:, None]
    rows = []
    for X in (c * east - s * north, c * north + s * east):     # sin, cos of the error
        rows.append(np.concatenate([(wy[:, :, None] * X[:, None, :]).reshape(-1, 9),
                                    (wz[:, :, None] * X[:, None, :]).reshape(-1, 9), X],
                                   axis=1))
    out = np.concatenate(rows)
    out.setflags(write=False)
    return out


def _heading_error(form_mag: dict, apply_fn) -> float:
    """Max heading error (deg) of ``apply_fn`` (the autopilot's magnetometer correction,
    affine in the raw field at fixed T) against the full model over all attitudes (pitch
    up to ±80°, any roll and yaw) at 9 temperatures over the validity range.

    The field is the one seen during calibration (magnitude and dip): its raw reading in
    each attitude made through the full model, corrected by ``apply_fn``, and the
    tilt-compensated heading compared with the true one — computed as one affine map per
    temperature (:func:`_affine_at`) and one matrix product (:func:`_heading_basis`)."""
    from thermocal.models.worst_case import largest_tangent

    F = form_mag.get("field_ut") or 50.0
    F = F if math.isfinite(F) else 50.0
    dip = math.radians(form_mag.get("dip_deg", 60.0))   # the field the unit saw
    T = np.linspace(form_mag["t_min_c"], form_mag["t_max_c"], 9)
    W = _affine_at(form_mag, apply_fn, F, T)       # (9, 4, 3): m' = [m / F, 1] @ W[t]
    G = W[:, :3].reshape(len(T), 9).T              # [(i, j), t]: m_i → m'_j
    coef = np.concatenate([math.cos(dip) * G, -math.sin(dip) * G, W[:, 3].T])
    K = _heading_basis()
    n = len(K) // 2
    sc = K @ coef
    sin_e, cos_e = sc[:n], sc[n:]
    tan = largest_tangent(sin_e, cos_e)
    if tan is not None:            # errors under 90°: the largest tangent is the largest error
        return math.degrees(math.atan(tan))
    return math.degrees(float(np.max(np.arctan2(np.abs(sin_e), cos_e))))


def _mag_symmetric(form: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """A = U P (polar): the symmetric part P autopilots store and the dropped rotation
    (the PX4 and the ArduPilot file of one export share it: computed once)."""
    A = np.asarray(form["matrix"], float)
    return _polar_parts(A.tobytes(), A.shape)    # the bytes: -0.0 and NaN are kept apart


@functools.lru_cache(maxsize=4)
def _polar_parts(matrix: bytes, shape: tuple) -> tuple[np.ndarray, np.ndarray, float]:
    A = np.frombuffer(matrix).reshape(shape)
    U, P = polar(A)   # A = U @ P, U orthogonal, P symmetric positive
    U.setflags(write=False)
    P.setflags(write=False)
    ang = math.degrees(math.acos(np.clip((np.trace(U) - 1) / 2, -1, 1))) \
        if np.linalg.det(U) > 0 else float("nan")
    return P, U, ang


def _lag_text(tau_s: float, digits: int) -> str:
    """The temperature preparation's time constant in words (thermal.lag_filter: a
    first-order lag for tau_s > 0, its inverse, a lead, for tau_s < 0)."""
    if tau_s > 0:
        return f"a first-order lag of {tau_s:.{digits}f} s"
    return (f"a first-order lead of {-tau_s:.{digits}f} s (T + {-tau_s:.{digits}f} s × dT/dt, "
            f"the slope of a centred moving average)")


def _prep_notes(forms: dict, who: str) -> list[str]:
    f = next(iter(forms.values()), {})
    out = []
    prep = f.get("temperature_prep") or {}
    if float(prep.get("lag_tau_s") or 0):
        out.append(f"temperature: the models expect the reading passed through "
                   f"{_lag_text(float(prep['lag_tau_s']), 1)}; {who} uses the raw reading")
    if float(prep.get("quantum_c") or 0):
        out.append(f"temperature: readings quantised to {float(prep['quantum_c']):g} degC are "
                   f"de-quantised in thermocal; {who} uses the raw steps")
    if f.get("mounting"):
        out.append(f"mounting {f['mounting']}: set the autopilot's board rotation instead; "
                   "these values are in the sensor's body frame")
    return out


def _generator(doc: dict) -> str:
    v = doc.get("software_version")
    return f"thermocal {v}" if v else "thermocal"


# firmware the parameter files are written for (stated in their headers)
PX4_VALID = ("PX4 v1.15 or later (TC_M* magnetometer thermal compensation, PX4 PR #20288, "
             "first released in v1.15; CAL_*_ID matching by device id); for v1.11-v1.14 drop "
             "the TC_M* lines")
AP_VALID = ("ArduPilot 4.1 or later whose AP_InertialSensor_tempcal.cpp applies INS_TCALn "
            "about the fixed 35 degC reference (TEMP_REFERENCE; the first INS_TCAL code "
            "referenced (TMIN+TMAX)/2)")
NO_ID_LINE = ("# WARNING: device ids unknown (--no-device-id): {who} will apply NONE of these "
              "values until {names} are set to the sensors' device ids")


def device_ids_of(cal, override: dict | None = None) -> dict | None:
    """Device ids the export is made for: ``override`` (``--device-id``), else the ids the
    recordings carried (flight-log ingest, ``provenance.source``).  None when unknown.

    Returns {"ids": {sensor: id}, "instances": {sensor: n}, "autopilot", "params",
    "mag_external", "origin"}."""
    src = (getattr(cal, "provenance", None) or {}).get("source") or {}
    ids = {k: int(v) for k, v in (src.get("device_ids") or {}).items() if v}
    origin = f"{src.get('autopilot', '?')} log {src.get('log', '?')}" if ids else None
    if override:
        ids = {**ids, **{k: int(v) for k, v in override.items()}}
        origin = "--device-id" + (f" and {origin}" if origin else "")
    if not ids:
        return None
    ext = ((src.get("sensors") or {}).get("mag") or {}).get("external")
    return {"ids": ids, "instances": dict(src.get("instances") or {}),
            "autopilot": src.get("autopilot"), "params": dict(src.get("params") or {}),
            "mag_external": ext, "origin": origin}


def parse_device_ids(text: str) -> dict[str, int]:
    """``'gyro=2424842,accel=2424842,mag=396825'`` (decimal or 0x hex) -> dict."""
    out = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        m = re.fullmatch(r"(gyro|accel|mag)\s*=\s*(0x[0-9a-fA-F]+|\d+)", part)
        if not m:
            raise ValueError(f"--device-id {text!r}: '{part}' is not SENSOR=ID with SENSOR one "
                             "of gyro, accel, mag (e.g. gyro=2424842,accel=2424842,mag=396825)")
        out[m.group(1)] = int(m.group(2), 0)
    return out


def _for_autopilot(dev: dict | None, autopilot: str) -> dict | None:
    """The ids usable in ``autopilot``'s file: PX4 and ArduPilot number their device types
    differently, so ids read from one autopilot's log are never written into the other's
    file (only ``--device-id`` values are)."""
    if not dev or not dev.get("autopilot") or dev["autopilot"] == autopilot \
            or dev["origin"].startswith("--device-id"):
        return dev
    return {**dev, "ids": {}, "foreign": dev["autopilot"]}


def _px4_slot(dev: dict | None, sensor: str) -> int:
    """Parameter slot for a sensor: the CAL_<S>n / TC_<S>n slot that already holds its
    device id in the log's parameters, else its topic instance, else 0."""
    if not dev or sensor not in dev["ids"]:
        return 0
    cal_name = {"gyro": "GYRO", "accel": "ACC", "mag": "MAG"}[sensor]
    for n in range(4):
        if int(dev["params"].get(f"CAL_{cal_name}{n}_ID", -1)) == dev["ids"][sensor]:
            return n
    return min(int(dev["instances"].get(sensor, 0)), 3 if sensor == "mag" else 2)


def px4_params(doc: dict, forms: dict, dev: dict | None = None) -> tuple[str, dict]:
    """PX4 QGroundControl parameter file and its representation errors; ``dev`` the device
    ids (:func:`device_ids_of`), None for an id-less file (it says so in its header)."""
    uid = doc["unit_id"]
    dev = _for_autopilot(dev, "PX4")
    rows: list[tuple[str, float, int]] = []
    notes: list[str] = []
    err: dict[str, Any] = {}
    rep: dict[str, dict] = {}

    def add(name, value, typ=9):
        rows.append((name, value, typ))

    def tc(prefix, form, coeffs, sensor):
        c = np.asarray(coeffs, float)
        if c.shape[1] > 4:
            notes.append(f"{sensor}: order {c.shape[1] - 1} polynomial; PX4 TC holds a cubic "
                         "- terms above 3 dropped")
        c = _pad(c, 4)[:, :4]
        add(f"{prefix}_ID", ids.get(sensor, 0), 6)
        add(f"{prefix}_TREF", form["t_ref_c"])
        add(f"{prefix}_TMIN", form["t_min_c"])
        add(f"{prefix}_TMAX", form["t_max_c"])
        for k in (3, 2, 1, 0):
            for ax in range(3):
                add(f"{prefix}_X{k}_{ax}", c[ax, k])
        return c

    ids = (dev or {}).get("ids") or {}
    sg, sa, sm = (_px4_slot(dev, s) for s in ("gyro", "accel", "mag"))
    g = forms.get("gyro")
    if g:
        add("TC_G_ENABLE", 1, 6)
        c = tc(f"TC_G{sg}", g, g["bias_coeffs"], "gyro")
        if "gyro" in ids:
            add(f"CAL_GYRO{sg}_ID", ids["gyro"], 6)
        add(f"CAL_GYRO{sg}_XOFF", 0.0)
        add(f"CAL_GYRO{sg}_YOFF", 0.0)
        add(f"CAL_GYRO{sg}_ZOFF", 0.0)
        rep["gyro"] = {"coeffs": _f32(c), **g}

        def gyro_px4(x, T, c=_f32(c), g=g):
            Tc = np.clip(T, _f32(g["t_min_c"]), _f32(g["t_max_c"]))
            return x - _poly(c, Tc - float(_f32(g["t_ref_c"])))
        err["gyro_max_rads"] = _worst_error(
            g, lambda x, T: gyro_px4(x, T) - apply_form(g, x, T), 0.5, norm=False)
    a = forms.get("accel")
    if a:
        add("TC_A_ENABLE", 1, 6)
        c = tc(f"TC_A{sa}", a, a["bias_coeffs"], "accel")
        M = np.asarray(a["matrix"], float)
        diag = np.diag(M)
        if "accel" in ids:
            add(f"CAL_ACC{sa}_ID", ids["accel"], 6)
        for ax, n in enumerate("XYZ"):
            add(f"CAL_ACC{sa}_{n}OFF", 0.0)
        for ax, n in enumerate("XYZ"):
            add(f"CAL_ACC{sa}_{n}SCALE", diag[ax])
        off = float(np.max(np.abs(M - np.diag(diag))))
        notes.append(f"accel: cross-axis terms of C0 (largest {off:.2e}) and the scale "
                     f"tempco (k(T) - 1 up to "
                     f"{float(np.max(np.abs(form_scale(a, np.linspace(a['t_min_c'], a['t_max_c'], 50)) - 1))):.2e}) "
                     "cannot be represented: PX4 holds TC offsets and a diagonal scale only")

        def accel_px4(x, T, c=_f32(c), a=a, s=_f32(diag)):
            Tc = np.clip(T, _f32(a["t_min_c"]), _f32(a["t_max_c"]))
            return (x - _poly(c, Tc - float(_f32(a["t_ref_c"])))) * s
        err["accel_max_ms2"] = _worst_error(
            a, lambda x, T: accel_px4(x, T) - apply_form(a, x, T), GRAVITY, norm=True)
        err["accel_max_mg"] = err["accel_max_ms2"] / GRAVITY * 1000
    m = forms.get("mag")
    if m:
        P, U, ang = _mag_symmetric(m)
        h = np.asarray(m["bias_coeffs"], float)
        # constant term in CAL_MAG0_*OFF (gauss), temperature-varying part in TC_M0
        add("TC_M_ENABLE", 1 if h.shape[1] > 1 else 0, 6)
        tc_h = h.copy()
        tc_h[:, 0] = 0.0
        c = tc(f"TC_M{sm}", m, tc_h / 100.0, "mag")
        add(f"CAL_MAG{sm}_ID", ids.get("mag", 0), 6)
        ext = (dev or {}).get("mag_external")
        board_rot = int((dev or {}).get("params", {}).get("SENS_BOARD_ROT", 0))
        # PX4 Magnetometer::ParametersUpdate: an internal magnetometer follows the board
        # rotation and its CAL_MAGn_ROT is forced to -1; an external one uses CAL_MAGn_ROT
        # (sensor -> body).  thermocal's fit puts the mag into the accelerometer's sensor
        # frame, which PX4 turns into the body frame with SENS_BOARD_ROT.
        rot = board_rot if ext else -1
        add(f"CAL_MAG{sm}_ROT", rot, 6)
        notes.append(
            f"CAL_MAG{sm}_ROT = {rot}: " + (
                f"external magnetometer; the fit expresses it in the accelerometer frame, "
                f"which PX4 rotates to the body with SENS_BOARD_ROT = {board_rot}, so the "
                "same rotation is written" if ext else
                "internal magnetometer (or not known to be external): PX4 forces -1 and "
                "applies the board rotation SENS_BOARD_ROT, as for the accelerometer; for an "
                "external one set CAL_MAGn_ROT to the log's SENS_BOARD_ROT"))
        for ax, n in enumerate("XYZ"):
            add(f"CAL_MAG{sm}_{n}OFF", h[ax, 0] / 100.0)
        for ax, n in enumerate("XYZ"):
            add(f"CAL_MAG{sm}_{n}SCALE", P[ax, ax])
        add(f"CAL_MAG{sm}_XODIAG", P[0, 1])
        add(f"CAL_MAG{sm}_YODIAG", P[0, 2])
        add(f"CAL_MAG{sm}_ZODIAG", P[1, 2])
        notes.append(f"mag: the {ang:.2f} deg rotation of the magnetometer into the "
                     "accelerometer frame cannot be represented (CAL_MAG0 holds a symmetric "
                     "matrix; CAL_MAG0_ROT only 45-degree steps); the sensitivity tempco "
                     f"({m['scale_coeffs'][0][1]:.2e}/degC) cannot either (it changes |B|, "
                     "not the heading). Offsets are in gauss (1 G = 100 uT).")

        def mag_px4(x, T, c=_f32(c), P=_f32(P), h0=_f32(h[:, 0] / 100.0), m=m):
            Tc = np.clip(T, _f32(m["t_min_c"]), _f32(m["t_max_c"]))
            g_ = x / 100.0 - _poly(c, Tc - float(_f32(m["t_ref_c"])))
            return ((g_ - h0) @ P.T) * 100.0
        err["mag_heading_max_deg"] = _heading_error(m, mag_px4)
        err["mag_rotation_dropped_deg"] = ang
    if ids:
        notes.append("device ids " + ", ".join(f"{s} {v} ({_describe_id(v)})"
                                                for s, v in ids.items())
                     + f" from {dev['origin']}: PX4 applies TC_*n / CAL_*n only to the sensor "
                     "whose device_id matches")
    notes += _prep_notes(forms, "PX4")
    lines = [f"# Onboard parameters for thermocal unit {uid} (generated by {_generator(doc)})",
             f"# Valid for {PX4_VALID}.",
             "# Load with QGroundControl (Parameters > Tools > Load from file)."]
    if not ids:
        lines.append(NO_ID_LINE.format(who="PX4", names="TC_G0_ID/TC_A0_ID/TC_M0_ID and "
                                       "CAL_MAG0_ID") + _foreign(dev))
    lines.append("# Notes (what PX4 parameters cannot represent, how values were mapped):")
    lines += [f"#  - {n}" for n in notes]
    lines += [f"# Error of this file against the full model over the validity range: "
              f"{json.dumps({k: round(v, 6) for k, v in err.items()})}",
              "#", "# Vehicle-Id\tComponent-Id\tName\tValue\tType"]
    for name, value, typ in rows:
        val = str(int(value)) if typ == 6 else f"{float(value):.9g}"
        lines.append(f"1\t1\t{name}\t{val}\t{typ}")
    return "\n".join(lines) + "\n", {"errors": err, "notes": notes, "params": {
        n: v for n, v, _ in rows}, "device_ids": ids or None, "valid_for": PX4_VALID}


def _foreign(dev: dict | None) -> str:
    f = (dev or {}).get("foreign")
    return (f" ({f} ids from {dev['origin']} are not valid here; give --device-id)" if f
            else "")


def _describe_id(v: int) -> str:
    from thermocal.acquisition.logs import describe_device_id

    return describe_device_id(v)


def _ap_imu(dev: dict | None) -> int:
    """ArduPilot IMU number (1-based) the file is for; gyro and accel must be one IMU."""
    inst = (dev or {}).get("instances") or {}
    g, a = inst.get("gyro"), inst.get("accel")
    if g is not None and a is not None and int(g) != int(a):
        raise ValueError(f"gyro instance {g} and accel instance {a} are different IMUs; an "
                         "ArduPilot INS_TCALn set holds the gyro and accel of ONE IMU - "
                         "calibrate them from one instance (--instance gyro=N,accel=N)")
    return int(g if g is not None else (a if a is not None else 0)) + 1


def ardupilot_params(doc: dict, forms: dict, dev: dict | None = None) -> tuple[str, dict]:
    """ArduPilot .parm (INS_TCALn_*, INS_ACC*/INS_GYR* offsets, COMPASS_*) and its errors;
    ``dev`` the device ids the file is made for (written in its header)."""
    uid = doc["unit_id"]
    dev = _for_autopilot(dev, "ArduPilot")
    n_imu = _ap_imu(dev)
    sfx = "" if n_imu == 1 else str(n_imu)      # INS_GYROFFS_X, INS_GYR2OFFS_X, ...
    tc_ = f"INS_TCAL{n_imu}"
    rows: list[tuple[str, float]] = []
    notes: list[str] = []
    err: dict[str, Any] = {}
    add = lambda n, v: rows.append((n, float(v)))  # noqa: E731
    g, a, m = forms.get("gyro"), forms.get("accel"), forms.get("mag")
    imu = [f for f in (g, a) if f]
    if imu:
        tmin = max(f["t_min_c"] for f in imu)
        tmax = min(f["t_max_c"] for f in imu)
        tmin, tmax = max(tmin, -70.0), min(tmax, 80.0)
        if tmax < tmin + 10.0:
            notes.append(f"INS_TCAL1 range {tmin:.1f}..{tmax:.1f} degC is under 10 degC")
        t_cal = float(np.clip(imu[0]["t_ref_c"], tmin, tmax))
        add(f"{tc_}_ENABLE", 1)
        add(f"{tc_}_TMIN", tmin)
        add(f"{tc_}_TMAX", tmax)

    def tcal(form, key, sensor):
        c = np.asarray(form["bias_coeffs"], float)
        if c.shape[1] > 4:
            notes.append(f"{sensor}: order {c.shape[1] - 1}; INS_TCAL holds a cubic")
        d = _shift_poly(_pad(c, 4)[:, :4], AP_TEMP_REFERENCE - form["t_ref_c"])
        for k in (1, 2, 3):
            for ax, n in enumerate("XYZ"):
                add(f"{tc_}_{key}{k}_{n}", d[ax, k] * AP_SCALE)
        return d

    def tcal_apply(x, T, d, off, scale):
        d = _f32(d[:, 1:] * AP_SCALE) / AP_SCALE
        Tc = np.clip(T, tmin, tmax)

        def p(u):
            return _poly(np.concatenate([np.zeros((3, 1)), d], axis=1), u)
        v = x - p(Tc - AP_TEMP_REFERENCE) + p(np.full(len(T), t_cal) - AP_TEMP_REFERENCE)
        return (v - _f32(off)) * _f32(scale)

    if g:
        d = tcal(g, "GYR", "gyro")
        off = form_bias(g, t_cal)[0]
        for ax, n in enumerate("XYZ"):
            add(f"INS_GYR{sfx}OFFS_{n}", off[ax])
        add(f"INS_GYR{n_imu}_CALTEMP", t_cal)
        # over the gyro's own validity range: the common TMIN/TMAX clamps it early
        err["gyro_max_rads"] = _worst_error(
            g, lambda x, T: tcal_apply(x, T, d, off, np.ones(3)) - apply_form(g, x, T), 0.5,
            norm=False, extra_t=(tmin, tmax))
        notes.append("gyro: INS_GYROFFS_* is re-measured at boot when INS_GYR_CAL = 1 (the "
                     "temperature calibration then corrects relative to the boot temperature, "
                     "as intended)")
    if a:
        d = tcal(a, "ACC", "accel")
        M = np.asarray(a["matrix"], float)
        off = form_bias(a, t_cal)[0]
        for ax, n in enumerate("XYZ"):
            add(f"INS_ACC{sfx}OFFS_{n}", off[ax])
        for ax, n in enumerate("XYZ"):
            add(f"INS_ACC{sfx}SCAL_{n}", M[ax, ax])
        add(f"INS_ACC{n_imu}_CALTEMP", t_cal)
        err["accel_max_ms2"] = _worst_error(
            a, lambda x, T: tcal_apply(x, T, d, off, np.diag(M)) - apply_form(a, x, T),
            GRAVITY, norm=True, extra_t=(tmin, tmax))
        err["accel_max_mg"] = err["accel_max_ms2"] / GRAVITY * 1000
        notes.append(f"accel: cross-axis terms of C0 (largest "
                     f"{float(np.max(np.abs(M - np.diag(np.diag(M))))):.2e}) and the scale "
                     "tempco cannot be represented (INS_ACCSCAL is diagonal, INS_TCAL holds "
                     "offsets only); the constant term goes into INS_ACCOFFS at "
                     f"INS_ACC1_CALTEMP = {t_cal:.1f} degC")
    if imu:
        notes.append(f"{tc_} clamps to {tmin:.1f}..{tmax:.1f} degC (the common range of "
                     "gyro and accel, limited to -70..80), polynomials re-expanded about "
                     "ArduPilot's fixed 35 degC reference, x 1e6")
    if m:
        P, U, ang = _mag_symmetric(m)
        h0 = form_bias(m, m["t_ref_c"])[0]
        for ax, n in enumerate("XYZ"):
            add(f"COMPASS_OFS_{n}", -h0[ax] * 10.0)   # mGauss, added to the raw field
        add("COMPASS_DIA_X", P[0, 0])
        add("COMPASS_DIA_Y", P[1, 1])
        add("COMPASS_DIA_Z", P[2, 2])
        add("COMPASS_ODI_X", P[0, 1])
        add("COMPASS_ODI_Y", P[0, 2])
        add("COMPASS_ODI_Z", P[1, 2])
        add("COMPASS_SCALE", 1.0)
        add("COMPASS_ORIENT", 0)
        drift = float(np.max(np.abs(form_bias(m, np.linspace(m["t_min_c"], m["t_max_c"], 50))
                                    - h0)))
        notes.append(f"compass: no temperature model in COMPASS_* (offsets at "
                     f"{m['t_ref_c']:.1f} degC; hard-iron drift over the range up to "
                     f"{drift:.2f} uT and the sensitivity tempco are lost); the {ang:.2f} deg "
                     "rotation into the accelerometer frame cannot be represented (symmetric "
                     "DIA/ODI matrix, COMPASS_ORIENT in 45-degree steps); offsets in milligauss, "
                     "added to the raw field")

        def mag_ap(x, T, P=_f32(P), o=_f32(-h0 * 10.0)):
            return ((x * 10.0 + o) @ P.T) / 10.0
        err["mag_heading_max_deg"] = _heading_error(m, mag_ap)
        err["mag_rotation_dropped_deg"] = ang
    notes += _prep_notes(forms, "ArduPilot")
    ids = (dev or {}).get("ids") or {}
    lines = [f"# ArduPilot parameters for thermocal unit {uid} (generated by {_generator(doc)})",
             f"# Valid for {AP_VALID}.",
             "# Load with MAVProxy 'param load' or Mission Planner (Config > Full Parameter "
             "List > Load)."]
    id_names = {"gyro": f"INS_GYR{sfx}_ID", "accel": f"INS_ACC{sfx}_ID",
                "mag": "COMPASS_DEV_ID"}
    if ids:
        lines.append(f"# Made for IMU {n_imu} and device ids " + ", ".join(
            f"{id_names[s]}={v}" for s, v in ids.items() if s in id_names)
            + f" ({dev['origin']}): load it only on a vehicle whose parameters show these ids")
    else:
        lines.append(NO_ID_LINE.format(who="you", names="the vehicle's " + "/".join(
            id_names.values()) + " (check them:" + " this file does not know them)")
            + _foreign(dev))
    lines.append("# Notes (what ArduPilot parameters cannot represent, how values were mapped):")
    lines += [f"#  - {n}" for n in notes]
    lines.append(f"# Error of this file against the full model over the validity range: "
                 f"{json.dumps({k: round(v, 6) for k, v in err.items()})}")
    for name, value in rows:
        lines.append(f"{name},{value:.9g}")
    return "\n".join(lines) + "\n", {"errors": err, "notes": notes,
                                     "params": dict(rows), "device_ids": ids or None,
                                     "imu": n_imu, "valid_for": AP_VALID}


def parse_px4_params(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        _, _, name, value, _ = line.split("\t")
        out[name] = float(value)
    return out


def parse_ardupilot_parm(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, value = re.split(r"[,\s]+", line.strip(), maxsplit=1)
        out[name] = float(value)
    return out


# ============================================================================ one unit
class ExportRefused(ValueError):
    """A unit that failed acceptance, exported only with ``--allow-fail``."""


def acceptance_of(cal) -> dict:
    """{"pass", "reasons"} of a calibration's own QC (the fit's acceptance)."""
    from thermocal.models import qc_passed

    return {"pass": qc_passed(cal.qc), "reasons": list((cal.qc or {}).get("reasons") or [])}


def export_header(cal, acceptance: dict, run: dict | None = None) -> list[str]:
    """The lines every exported file carries: acceptance state and the run exported."""
    if acceptance["pass"]:
        lines = ["acceptance: PASS"]
    else:
        why = "; ".join(acceptance["reasons"]) or "failed acceptance"
        lines = [f"acceptance: FAIL (exported with --allow-fail; do not ship): {why}"]
    prov = cal.provenance or {}
    run = dict(run or {})
    if "run_id" not in run:
        from .fleet import run_id_of
        run["run_id"] = run_id_of(cal.to_dict())
    parts = [f"run {run['name']}" if run.get("name") else "run", f"run_id {run['run_id']}"]
    if run.get("recorded_utc"):
        parts.append(f"recorded {run['recorded_utc']}")
    if prov.get("created_utc"):
        parts.append(f"fitted {prov['created_utc']}")
    if run.get("choice"):
        parts.append(run["choice"])
    lines.append("calibration " + ", ".join(parts))
    return lines


def _comment_in(text: str, lines: list[str], prefix: str = "# ") -> str:
    """``text`` with ``lines`` as comments after its first line."""
    head, _, rest = text.partition("\n")
    return "\n".join([head, *(prefix + ln for ln in lines), rest])


def export_files(cal, params: dict | None = None, *, acceptance: dict | None = None,
                 run: dict | None = None, allow_fail: bool = False,
                 device_ids: dict | None = None, require_ids: bool = False) -> tuple[dict, dict]:
    """Every file of one unit's export, computed in memory: ({relative path: text}, summary).

    Paths: tables/<name>.csv|.json and firmware/<name>/… with <name> the unit's
    file name (:func:`thermocal.acquisition.unit_ids.unit_filename`).  A unit that
    failed acceptance raises :class:`ExportRefused` unless ``allow_fail``; then
    every file says FAIL and why in its header.

    ``device_ids`` ({sensor: id}, ``--device-id``) override the ids the recordings
    carried; with ``require_ids`` a calibration without any ids is refused (the
    autopilot files would be ignored by the firmware).
    """
    from thermocal.acquisition.unit_ids import unit_filename

    p = (params or {}).get("tables", {})
    tol = {**DEFAULT_TOLERANCE, **(p.get("interp_tolerance") or {})}
    step = float(p.get("grid_step_c", DEFAULT_PARAMS["tables"]["grid_step_c"]))
    if not step > 0:
        raise ValueError(f"tables.grid_step_c (--grid-step) = {step:g}: must be > 0 °C")
    for k, v in tol.items():
        if not float(v) > 0:
            raise ValueError(f"tables.interp_tolerance.{k} = {v}: must be > 0")
    dev = device_ids_of(cal, device_ids)
    if dev is None and require_ids:
        raise ValueError(f"unit {cal.unit_id}: no device ids (the recordings did not come from "
                         "a flight-controller log); pass --device-id gyro=ID,accel=ID,mag=ID "
                         "(the vehicle's CAL_GYRO0_ID / CAL_ACC0_ID / CAL_MAG0_ID), or "
                         "--no-device-id to write files the autopilot ignores until set")
    acc = dict(acceptance or acceptance_of(cal))
    uid = cal.unit_id
    if not acc["pass"] and not allow_fail:
        raise ExportRefused(f"unit {uid} failed acceptance ({'; '.join(acc['reasons']) or 'QC'})"
                            "; not exported (pass --allow-fail to export it marked FAIL)")
    name = unit_filename(uid)
    run = dict(run or {})
    if "run_id" not in run:        # once: the header and the on-board fit's start name it
        from .fleet import run_id_of
        run["run_id"] = run_id_of(cal.to_dict())
    header = export_header(cal, acc, run)
    doc = compensation_tables(cal, tol, step)
    head = {k: doc.pop(k) for k in ("format", "version", "unit_id")}
    doc = {**head, "acceptance": acc, "run": header[-1][len("calibration "):],
           "header_lines": header, **doc}
    forms = sensor_forms(cal, with_mounting=False)
    px4_text, px4 = px4_params(doc, forms, dev)
    ap_text, ap = ardupilot_params(doc, forms, dev)
    vectors = test_vectors_csv(cal, doc)
    if not acc["pass"]:   # the vectors CSV has no comment lines unless it must say FAIL
        vectors = "".join(f"# {h}\n" for h in header) + vectors
    summary = {
        "unit_id": uid, "file_name": name, "header_lines": header, "acceptance": acc,
        "run": doc["run"],
        "interp_error": {s: {"bias_max": max(t["interp_error"]["bias_max"]),
                             "unit": t["unit"],
                             "scale_rel_max": max(t["interp_error"]["scale_rel_max"]),
                             "step_c": t["grid"]["step_c"], "n": t["grid"]["n"],
                             "met": t["interp_error"]["met"]}
                         for s, t in doc["sensors"].items()},
        "px4": {"errors": px4["errors"], "notes": px4["notes"],
                "device_ids": px4["device_ids"], "valid_for": px4["valid_for"]},
        "ardupilot": {"errors": ap["errors"], "notes": ap["notes"],
                      "device_ids": ap["device_ids"], "imu": ap["imu"],
                      "valid_for": ap["valid_for"]},
        "form_check_rel": doc["form_check_rel"],
    }
    fw = f"firmware/{name}"
    files = {f"tables/{name}.csv": tables_csv_text(doc),
             f"tables/{name}.json": json_text(doc) + "\n",
             f"{fw}/{c_identifier(uid)}_cal.h": c_header(doc),
             f"{fw}/{name}.px4.params": _comment_in(px4_text, header),
             f"{fw}/{name}.ardupilot.parm": _comment_in(ap_text, header),
             f"{fw}/{name}_vectors.csv": vectors,
             f"{fw}/export.json": json_text(summary) + "\n"}
    if cal.mag is not None:     # the unit's starting point for its on-board fit
        from .onboard import fit_start_files
        for k, v in fit_start_files(cal, c_identifier(uid), run["run_id"]).items():
            files[f"{fw}/{k}"] = _with_header(k, v, header, acc)
    return files, summary


def _with_header(name: str, text: str, header: list[str], acc: dict) -> str:
    """A C header or JSON document that carries the export header lines too."""
    if name.endswith(".json"):
        doc = json.loads(text)
        doc = {"acceptance": acc, "header_lines": header, **doc}
        return json_text(doc) + "\n"
    return "/* " + "\n * ".join(_c_comment(h) for h in header) + " */\n" + text


def write_export(files: dict[str, str], out: Path, sources: bool = True) -> list[Path]:
    """Write the files of one export under ``out``: each into a temporary file beside
    its destination first, then, once all are written, each renamed into place, so a
    failure leaves nothing new (the temporary files and the folders made for them are
    removed).  ``sources``: the reference C sources into ``out/firmware`` too (the
    export stage writes them once per run instead: :func:`copy_c_sources`)."""
    import os
    import tempfile

    out = Path(out)
    def items():
        yield from files.items()
        if sources:
            yield from ((f"firmware/{n}", data) for n, data in c_sources().items())

    made: list[Path] = []
    pending: list[tuple[Path, Path]] = []
    try:
        for rel, data in items():
            dest = out / rel
            if not dest.parent.is_dir():
                new = [d for d in (dest.parent, *dest.parent.parents) if not d.exists()]
                dest.parent.mkdir(parents=True, exist_ok=True)
                made += reversed(new)
            fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
            pending.append((Path(tmp), dest))
            try:                    # the bytes as they are (no newline translation)
                os.fchmod(fd, 0o644)
                view = memoryview(data if isinstance(data, bytes) else data.encode("utf-8"))
                while view:
                    view = view[os.write(fd, view):]
            finally:
                os.close(fd)
        done = []
        while pending:              # everything is written: now rename into place
            tmp, dest = pending[0]
            os.replace(tmp, dest)
            pending.pop(0)
            done.append(dest)
        return done
    except BaseException:
        for tmp, _ in pending:
            tmp.unlink(missing_ok=True)
        for d in reversed(made):
            try:
                d.rmdir()
            except OSError:
                pass
        raise


def export_unit(cal, out: Path, params: dict | None = None, device_ids: dict | None = None,
                require_ids: bool = False, *, acceptance: dict | None = None,
                run: dict | None = None, allow_fail: bool = False,
                sources: bool = True) -> dict:
    """Write tables and firmware exports of one calibration under ``out``.

    Files: out/tables/<name>.csv|.json, out/firmware/<name>/<ID>_cal.h,
    <name>.px4.params, <name>.ardupilot.parm, <name>_vectors.csv, export.json
    (errors and notes), and (``sources``) the reference C sources in out/firmware/.
    <name> is the unit id as a safe file name.  Returns the summary.
    """
    files, summary = export_files(cal, params, acceptance=acceptance, run=run,
                                  allow_fail=allow_fail, device_ids=device_ids,
                                  require_ids=require_ids)
    write_export(files, Path(out), sources)
    return summary


def export_paths(cal, out: Path) -> list[Path]:
    """The files :func:`export_unit` would write for ``cal`` under ``out``."""
    from thermocal.acquisition.unit_ids import unit_filename

    name = unit_filename(cal.unit_id)
    fw = Path(out) / "firmware" / name
    return [Path(out) / "tables" / f"{name}.csv", Path(out) / "tables" / f"{name}.json",
            fw / f"{c_identifier(cal.unit_id)}_cal.h", fw / f"{name}.px4.params",
            fw / f"{name}.ardupilot.parm", fw / f"{name}_vectors.csv", fw / "export.json",
            *(Path(out) / "firmware" / f for f in C_FILES)]


# ============================================================================ CLI
def autopilot_warnings(summary: dict) -> list[str]:
    """One line per autopilot file whose correction leaves a large heading error."""
    lines = []
    for key, who in (("px4", "PX4"), ("ardupilot", "ArduPilot")):
        errors = (summary.get(key) or {}).get("errors") or {}
        worst = errors.get("mag_heading_max_deg")
        if worst is not None and worst > AUTOPILOT_HEADING_WARN_DEG:
            turn = errors.get("mag_rotation_dropped_deg") or 0.0
            why = (f"the magnetometer's {turn:.1f}° rotation into the accelerometer frame "
                   "cannot be represented there" if turn > AUTOPILOT_HEADING_WARN_DEG
                   else "the file's header says why")
            lines.append(f"warning: {summary['unit_id']}: with the {who} parameter file the "
                         f"heading error can reach {worst:.1f}° ({why}); the tables and the "
                         "C header carry the full calibration")
    return lines


def cmd_export(args) -> int:
    from .commands import load_calibration
    from .config import load_params
    from .safety import refuse_output_over_input

    params = load_params(args.params)
    if args.grid_step is not None:
        params["tables"]["grid_step_c"] = args.grid_step
    out = Path(args.output)
    ids = parse_device_ids(args.device_id) if args.device_id else None
    cals, seen = [], {}
    for path in args.calibrations:       # everything checked before anything is written
        cal = load_calibration(path)
        if cal.unit_id in seen:
            raise ValueError(f"{path}: unit {cal.unit_id} is also in {seen[cal.unit_id]}; "
                             "export one calibration per unit")
        seen[cal.unit_id] = path
        refuse_output_over_input(export_paths(cal, out), args.calibrations)
        cals.append(cal)
    pending = []
    for path, cal in zip(args.calibrations, cals):
        pending.append(export_files(cal, params, allow_fail=args.allow_fail, device_ids=ids,
                                    require_ids=not args.no_device_id))
    for (files, s), cal in zip(pending, cals):
        write_export(files, out)
        errs = ", ".join(f"{k} {v['bias_max']:.2g} {v['unit']} (step {v['step_c']:.2f} °C)"
                         for k, v in s["interp_error"].items())
        state = "" if s["acceptance"]["pass"] else "; marked FAIL (--allow-fail)"
        print(f"{cal.unit_id}: tables {out / 'tables'}, firmware "
              f"{out / 'firmware' / s['file_name']}; interpolation error {errs}{state}")
        for line in autopilot_warnings(s):
            print(line, file=sys.stderr)
    return 0
