"""Validation of a calibration file when it is read (docs/calibration-file.md).

The whole file is checked once, before any number in it is used: shapes (three
axes, 3×3 matrices, polynomial lengths), finiteness of every coefficient,
conditioning of the matrices, ordered ranges and a valid unit id.  The first
problem is reported with the file and the key path::

    error: cal.json: gyro.model.coeffs[0][0] is NaN; re-run 'thermocal fit' …

so a damaged file never gives all-NaN or all-zero output, a half-written
export or an internal error.
"""
from __future__ import annotations

import math
from typing import Any

MAX_CONDITION = 1e6        # a sensor matrix worse conditioned than this is not a calibration
MIN_ABS_DET = 1e-9
AXES = 3


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; the message names the key path."""


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "NaN"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:g}"
    return repr(v)


def _number(v, where: str, problems: list[str], *, positive: bool = False) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        problems.append(f"{where} is {_fmt(v)}, not a number")
        return None
    v = float(v)
    if not math.isfinite(v):
        problems.append(f"{where} is {_fmt(v)}")
        return None
    if positive and not v > 0:
        problems.append(f"{where} is {_fmt(v)}, must be > 0")
        return None
    return v


def _rows(v, where: str, problems: list[str], *, min_cols: int = 0,
          cols: int | None = None) -> list[list[float]] | None:
    """A per-axis table: 3 rows of equal length of finite numbers."""
    if not isinstance(v, list):
        problems.append(f"{where} is not a list (got {type(v).__name__})")
        return None
    if len(v) != AXES:
        problems.append(f"{where} has {len(v)} row(s), needs {AXES} (x, y, z)")
        return None
    out = []
    for i, row in enumerate(v):
        if not isinstance(row, list):
            problems.append(f"{where}[{i}] is not a list")
            return None
        if cols is not None and len(row) != cols:
            problems.append(f"{where} is {len(v)}×{len(row)}, needs {AXES}×{cols}")
            return None
        if len(row) < min_cols:
            problems.append(f"{where}[{i}] has {len(row)} value(s), needs at least {min_cols}")
            return None
        for j, x in enumerate(row):
            if _number(x, f"{where}[{i}][{j}]", problems) is None:
                return None
        out.append([float(x) for x in row])
    if len({len(r) for r in out}) > 1:
        problems.append(f"{where}: the axes have different lengths "
                        f"({', '.join(str(len(r)) for r in out)})")
        return None
    return out


def _matrix(v, where: str, problems: list[str]) -> None:
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v) and \
            (len(v) != AXES or any(len(r) != AXES for r in v)):
        problems.append(f"{where} is {len(v)}×{len(v[0])}, needs {AXES}×{AXES}")
        return
    m = _rows(v, where, problems, cols=AXES)
    if m is None:
        return
    import numpy as np

    a = np.asarray(m, float)
    det = float(np.linalg.det(a))
    cond = float(np.linalg.cond(a)) if abs(det) > 0 else math.inf
    if abs(det) < MIN_ABS_DET or not cond < MAX_CONDITION:
        problems.append(f"{where} is singular (determinant {det:.3g}, condition number "
                        f"{cond:.3g}); it would zero or blow up the output")


def _range(d: dict, lo_key: str, hi_key: str, where: str, problems: list[str]) -> None:
    lo, hi = d.get(lo_key), d.get(hi_key)
    vals = []
    for k, v in ((lo_key, lo), (hi_key, hi)):
        vals.append(None if v is None else _number(v, f"{where}.{k}", problems))
    if vals[0] is not None and vals[1] is not None and vals[0] > vals[1]:
        problems.append(f"{where}.{lo_key} {vals[0]:g} > {where}.{hi_key} {vals[1]:g} "
                        "(the validity range is reversed)")


def _require(d: dict, key: str, where: str, problems: list[str]) -> Any:
    if key not in d or d[key] is None:
        problems.append(f"{where}.{key} is missing")
        return None
    return d[key]


def _poly_model(m, where: str, problems: list[str]) -> None:
    if not isinstance(m, dict):
        problems.append(f"{where} is not a mapping")
        return
    if _require(m, "t_ref_c", where, problems) is not None:
        _number(m["t_ref_c"], f"{where}.t_ref_c", problems)
    coeffs = _require(m, "coeffs", where, problems)
    if coeffs is None:
        return
    rows = _rows(coeffs, f"{where}.coeffs", problems, min_cols=1)
    order = m.get("order")
    if rows is not None and order is not None:
        if isinstance(order, bool) or not isinstance(order, int) or order < 0:
            problems.append(f"{where}.order is {_fmt(order)}, not an order")
        elif len(rows[0]) != order + 1:
            problems.append(f"{where}.coeffs has {len(rows[0])} coefficient(s) per axis; order "
                            f"{order} needs {order + 1}")
    _range(m, "t_min_c", "t_max_c", where, problems)


def _gyro(g: dict, problems: list[str]) -> None:
    model = _require(g, "model", "gyro", problems)
    if model is not None:
        _poly_model(model, "gyro.model", problems)
    fits = g.get("fits") or {}
    if not isinstance(fits, dict):
        problems.append("gyro.fits is not a mapping")
    else:
        for k, m in fits.items():
            _poly_model(m, f"gyro.fits.{k}", problems)
    for k, v in (g.get("temperature") or {}).items():
        if k in ("quantum_c", "lag_tau_s") and v is not None:
            x = _number(v, f"gyro.temperature.{k}", problems)
            # lag_tau_s < 0 is a lead (thermal.lag_filter): any finite value
            if k == "quantum_c" and x is not None and x < 0:
                problems.append(f"gyro.temperature.{k} is {x:g}, must be >= 0")


# per sensor: (key, kind, required); kinds: number, positive, matrix, poly (3 × ≥1), rows (3 × ≥0)
FIELDS = {
    "accel": (("t_ref_c", "number", True), ("matrix", "matrix", True),
              ("bias_coeffs", "poly", True), ("scale_coeffs", "rows", False),
              ("gravity", "positive", False)),
    "mag": (("matrix", "matrix", True), ("offset_poly", "poly", True),
            ("sens_tc_per_c", "number", False), ("t_ref_c", "number", False),
            ("field_ut", "positive", False)),
}


def _fields(d: dict, sensor: str, problems: list[str]) -> None:
    for key, kind, required in FIELDS[sensor]:
        where = f"{sensor}.{key}"
        v = _require(d, key, sensor, problems) if required else d.get(key)
        if v is None:
            continue
        if kind == "matrix":
            _matrix(v, where, problems)
        elif kind in ("poly", "rows"):
            _rows(v, where, problems, min_cols=1 if kind == "poly" else 0)
        else:
            _number(v, where, problems, positive=kind == "positive")
    _range(d, "t_min_c", "t_max_c", sensor, problems)


def calibration_problems(d) -> list[str]:
    """Every problem of a calibration dict ("<key path> <what is wrong>"), [] when usable."""
    from thermocal.acquisition.unit_ids import unit_id_problem
    from thermocal.models.calibration import FORMAT, VERSION

    if not isinstance(d, dict):
        return [f"is not a calibration (a JSON {type(d).__name__}, not a mapping)"]
    problems: list[str] = []
    if d.get("format") != FORMAT:
        return [f"not a thermocal calibration (format is {d.get('format')!r}, not '{FORMAT}')"]
    v = d.get("version", 0)
    if isinstance(v, bool) or not isinstance(v, int):
        problems.append(f"version is {_fmt(v)}, not an integer")
    elif v > VERSION:
        problems.append(f"version {v} is newer than this software reads ({VERSION}); "
                        "upgrade thermocal")
    if "unit_id" not in d:
        problems.append("unit_id is missing")
    else:
        why = unit_id_problem(d["unit_id"])
        if why:
            problems.append(f"unit_id {str(d['unit_id'] if d['unit_id'] is not None else '')!r}"
                            f" {why}")
    if "t_ref_c" not in d:
        problems.append("t_ref_c is missing")
    else:
        _number(d["t_ref_c"], "t_ref_c", problems)
    tr = d.get("temp_range_c")
    if tr is not None:
        if not isinstance(tr, list) or len(tr) != 2:
            problems.append(f"temp_range_c is {tr!r}, needs [min, max]")
        else:
            lo = _number(tr[0], "temp_range_c[0]", problems)
            hi = _number(tr[1], "temp_range_c[1]", problems)
            if lo is not None and hi is not None and lo > hi:
                problems.append(f"temp_range_c [{lo:g}, {hi:g}] is reversed (min > max)")
    sensors = [s for s in ("gyro", "accel", "mag") if d.get(s) is not None]
    for s in ("gyro", "accel", "mag"):
        if d.get(s) is None:
            continue
        if not isinstance(d[s], dict):
            problems.append(f"{s} is not a mapping")
        elif s == "gyro":
            _gyro(d[s], problems)
        else:
            _fields(d[s], s, problems)
    if not sensors:
        problems.append("holds no sensor calibration (gyro, accel and mag are all empty)")
    if d.get("mounting") is not None:
        try:
            from thermocal.models.heading import mounting_matrix
            mounting_matrix(d["mounting"])
        except (ValueError, TypeError, KeyError) as exc:
            problems.append(f"mounting {d['mounting']!r}: {exc}")
    return problems


def validate_calibration(d, source: str) -> None:
    """:class:`CalibrationFileError` naming ``source`` and the first problem's key path."""
    problems = calibration_problems(d)
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise CalibrationFileError(f"{source}: {problems[0]}{more}; re-run 'thermocal fit' or "
                                   "restore the file")
