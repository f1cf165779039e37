"""Sensor description: how a maker's recording maps onto the samples contract.

A small YAML file (``--sensor FILE`` on ``fit``/``apply``/``ingest``)::

    unit_id: BOARD-7            # optional; default: the recording's file name
    columns:                    # input column -> contract column
      mx: mag_x
      my: mag_y
      mz: mag_z
    scale:                      # per group: contract unit per LSB, or "unknown"
      mag: 0.15 uT/LSB          # "unknown": counts kept, the fit scales the field
      accel: 1/16384 g/LSB      #            to the expected magnitude
      gyro: 1/16.4 deg/s/LSB
      temp: {scale: 0.01, offset_c: 25}
    rate_hz: 100                # time base when there is no time column
    time_unit: ms               # unit of the time column (s, ms, us)
    axis_map: +X-Y-Z            # hint: accelerometer axes from magnetometer axes
    shots: false                # true: every row is an averaged static shot

Everything is optional.  ``apply`` needs the same file as ``fit`` so the raw
counts are read the same way.  Pure data handling: no printing.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .samples import COLUMNS, GRAVITY, SENSOR_ATTR, SENSORS, SampleError, read_yaml_file

FORMAT = "thermocal.sensor"
GROUPS = ("gyro", "accel", "mag", "temp")
# unit name -> factor to the contract unit, per group
_UNITS: dict[str, dict[str, float]] = {
    "mag": {"ut": 1.0, "µt": 1.0, "nt": 1e-3, "mt": 1e3, "t": 1e6, "g": 100.0, "gauss": 100.0,
            "mg": 0.1, "mgauss": 0.1},
    "accel": {"m/s^2": 1.0, "m/s2": 1.0, "g": GRAVITY, "mg": GRAVITY / 1000.0},
    "gyro": {"rad/s": 1.0, "deg/s": math.pi / 180.0, "dps": math.pi / 180.0,
             "mrad/s": 1e-3, "mdps": math.pi / 180e3},
    "temp": {"degc": 1.0, "c": 1.0, "°c": 1.0},
}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}
_AXIS_RE = re.compile(r"^([+-][XYZ]){3}$")
_KEYS = {"format", "unit_id", "columns", "scale", "rate_hz", "time_unit", "axis_map", "shots"}


@dataclass
class SensorDescription:
    """A parsed sensor description (see the module docstring)."""
    source: str = "sensor description"
    unit_id: str | None = None
    columns: dict[str, str] = field(default_factory=dict)
    scale: dict[str, float | str] = field(default_factory=dict)   # group -> factor | "unknown"
    temp_offset_c: float = 0.0
    rate_hz: float | None = None
    time_unit: str = "s"
    axis_map: str | None = None
    shots: bool = False

    def to_dict(self) -> dict:
        return {"source": self.source, "unit_id": self.unit_id, "columns": dict(self.columns),
                "scale": dict(self.scale), "temp_offset_c": self.temp_offset_c,
                "rate_hz": self.rate_hz, "time_unit": self.time_unit,
                "axis_map": self.axis_map, "shots": self.shots}

    @property
    def mag_scale_unknown(self) -> bool:
        return self.scale.get("mag") == "unknown"


def _bad(source: str, key: str, msg: str) -> SampleError:
    return SampleError(f"{source}: '{key}' {msg}")


def parse_scale(text, group: str, source: str = "sensor description") -> float | str:
    """``0.15``, ``"0.15 uT/LSB"``, ``"1/16384 g/LSB"``, ``"unknown"`` → factor or "unknown"."""
    key = f"scale.{group}"
    if isinstance(text, bool):
        raise _bad(source, key, f"is {text!r}; give a number, 'VALUE UNIT/LSB' or unknown")
    if isinstance(text, (int, float)):
        value, unit = float(text), None
    else:
        s = str(text).strip()
        if s.lower() == "unknown":
            if group != "mag":
                raise _bad(source, key, "unknown is only allowed for mag (the fit scales the "
                           "field to the expected magnitude); give the scale")
            return "unknown"
        m = re.fullmatch(r"([0-9.eE+-]+)(?:\s*/\s*([0-9.eE+-]+))?\s*(.*?)\s*(?:/\s*lsb)?",
                         s, flags=re.IGNORECASE)
        if not m:
            raise _bad(source, key, f"'{s}' is not a scale; write e.g. 0.15 uT/LSB")
        try:
            value = float(m.group(1)) / (float(m.group(2)) if m.group(2) else 1.0)
        except (ValueError, ZeroDivisionError):
            raise _bad(source, key, f"'{s}' is not a number; write e.g. 1/16384 g/LSB") from None
        unit = m.group(3).strip().lower() or None
    if unit is not None:
        units = _UNITS[group]
        if unit not in units:
            raise _bad(source, key, f"unit '{unit}' unknown for {group}; use one of "
                       f"{', '.join(sorted(units))}")
        value *= units[unit]
    if not (math.isfinite(value) and value != 0):
        raise _bad(source, key, f"is {value}; a scale must be finite and non-zero")
    return value


def parse_sensor(data: dict, source: str = "sensor description") -> SensorDescription:
    """Sensor description from its YAML mapping; SampleError naming the key on bad input."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SampleError(f"{source}: a sensor description is a YAML mapping (columns, scale, "
                          "rate_hz, ...)")
    extra = sorted(set(data) - _KEYS)
    if extra:
        raise _bad(source, extra[0], f"is not a sensor description key; use "
                   f"{', '.join(sorted(_KEYS - {'format'}))}")
    sd = SensorDescription(source=source)
    if data.get("unit_id") is not None:
        sd.unit_id = str(data["unit_id"])
    cols = data.get("columns") or {}
    if not isinstance(cols, dict):
        raise _bad(source, "columns", "must map input column names to contract names")
    for src, dst in cols.items():
        if str(dst) not in COLUMNS:
            raise _bad(source, f"columns.{src}", f"maps to '{dst}', not a contract column; use "
                       f"one of {', '.join(COLUMNS)}")
    if len(set(map(str, cols.values()))) != len(cols):
        raise _bad(source, "columns", "maps two input columns onto one contract column")
    sd.columns = {str(k): str(v) for k, v in cols.items()}
    scale = data.get("scale") or {}
    if not isinstance(scale, dict):
        raise _bad(source, "scale", "must be a mapping group -> scale (mag, accel, gyro, temp)")
    for g, v in scale.items():
        if g not in GROUPS:
            raise _bad(source, f"scale.{g}", f"is not a sensor group; use {', '.join(GROUPS)}")
        if g == "temp" and isinstance(v, dict):
            sd.temp_offset_c = float(v.get("offset_c", 0.0))
            v = v.get("scale", 1.0)
        sd.scale[g] = parse_scale(v, g, source)
    if data.get("rate_hz") is not None:
        r = data["rate_hz"]
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0:
            raise _bad(source, "rate_hz", f"is {r!r}; give the sample rate in Hz (> 0)")
        sd.rate_hz = float(r)
    tu = str(data.get("time_unit", "s")).lower()
    if tu not in _TIME_UNITS:
        raise _bad(source, "time_unit", f"'{tu}' unknown; use {', '.join(_TIME_UNITS)}")
    sd.time_unit = tu
    said = next((u for src, dst in sd.columns.items() if dst == "time_s"
                 for u in (_named_time_unit(src),) if u and u != tu), None)
    if said and "time_unit" not in data:
        src = next(k for k, v in sd.columns.items() if v == "time_s")
        raise _bad(source, f"columns.{src}", f"maps a column whose name says {said} onto time_s "
                   f"(seconds) without time_unit; add 'time_unit: {said}' (or "
                   "'time_unit: s' if it really holds seconds)")
    if data.get("axis_map") is not None:
        am = str(data["axis_map"]).upper().replace(" ", "").replace(",", "")
        if not _AXIS_RE.match(am) or len({c for c in am if c in "XYZ"}) != 3:
            raise _bad(source, "axis_map", f"'{data['axis_map']}' is not a signed permutation "
                       "like +X-Y-Z")
        sd.axis_map = am
    sd.shots = bool(data.get("shots", False))
    return sd


def _named_time_unit(name: str) -> str | None:
    """The time unit a column's name states (``time_ms``, ``t [us]``, ``timestamp_ns``,
    ``millis``), or None."""
    n = re.sub(r"[^a-zµ]", "", str(name).lower())
    for unit, ends in (("ms", ("ms", "msec", "millis", "milliseconds")),
                       ("us", ("us", "µs", "usec", "micros", "microseconds")),
                       ("ns", ("ns", "nsec", "nanos", "nanoseconds"))):
        if n.endswith(ends):
            return unit
    return None


def load_sensor(path: str | Path) -> SensorDescription:
    """Read and check a sensor description file."""
    data = read_yaml_file(path, "sensor description", "pass --sensor FILE (see "
                          "docs/field-calibration.md)")
    return parse_sensor(data, str(path))


def apply_sensor(df: pd.DataFrame, sd: SensorDescription | None, source: str,
                 default_scale: dict | None = None, default_rate_hz: float | None = None
                 ) -> pd.DataFrame:
    """Raw table → contract columns: rename, scale each group, time base, unit id.

    ``default_scale`` is the reader's own knowledge of its format (e.g. MotionCal's
    0.1 µT/LSB); the description overrides it.  Returns a new frame whose
    ``attrs["thermocal.sensor"]`` records what was done.
    """
    sd = sd or SensorDescription(source="(none)")
    df = df.copy()
    missing = [c for c in sd.columns if c not in df.columns]
    if missing and sd.columns:
        raise SampleError(f"{source}: column '{missing[0]}' named in {sd.source} 'columns' is "
                          f"not in the file (it has {', '.join(map(str, df.columns[:12]))})")
    clash = [d for s, d in sd.columns.items() if d in df.columns and s != d]
    if clash:
        raise SampleError(f"{source}: {sd.source} maps a column onto '{clash[0]}', which the "
                          "file already has; remove one of them")
    df = df.rename(columns=sd.columns)
    scales = dict(default_scale or {})
    scales.update(sd.scale)
    done = {}
    for g, s in scales.items():
        cols = ["temp_c"] if g == "temp" else SENSORS[g]
        if not all(c in df.columns for c in cols):
            continue
        if s == "unknown":
            done[g] = "unknown"
            continue
        for c in cols:
            df[c] = pd.to_numeric(df[c], errors="coerce").astype(float) * float(s)
        if g == "temp" and sd.temp_offset_c:
            df["temp_c"] = df["temp_c"] + sd.temp_offset_c
        done[g] = float(s)
    time_base = "time column"
    if "time_s" in df.columns:
        if sd.time_unit != "s":
            df["time_s"] = pd.to_numeric(df["time_s"], errors="coerce") * _TIME_UNITS[sd.time_unit]
            time_base = f"time column in {sd.time_unit}"
    else:
        rate = sd.rate_hz or default_rate_hz
        if rate:
            time_base = f"fixed rate {rate:g} Hz"
        else:
            rate = 1.0
            time_base = "sample index (no time column and no rate_hz)"
        df.insert(0, "time_s", np.arange(len(df), dtype=float) / rate)
    if "unit_id" not in df.columns:
        df.insert(1, "unit_id", sd.unit_id or Path(source).stem)
    elif sd.unit_id:
        df["unit_id"] = sd.unit_id
    df.attrs[SENSOR_ATTR] = {"description": sd.source, "scale": done,
                                    "time_base": time_base, "axis_map": sd.axis_map,
                                    "shots": sd.shots}
    return df
