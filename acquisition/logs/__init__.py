"""Flight-controller logs as recordings: one reader module per format behind one interface.

Like python-can's ``can.io`` package, each format lives in its own module and
registers a reader for its file suffixes in :data:`READERS`:

* :mod:`.ulog` — PX4 ULog (``.ulg``) with pyulog;
* :mod:`.dataflash` — ArduPilot DataFlash (``.bin``) with pymavlink's DFReader.

A reader returns a :class:`FlightLog`: per sensor the instances the log holds
(:class:`SensorStream`: times, readings in the samples contract's SI units,
the sensor's own temperature, its ``device_id``), the autopilot's firmware
version and calibration parameters, the topics the log has, and where reading
stopped.  :func:`log_to_samples` then picks one instance per sensor, puts them
on one time base and returns a samples table plus the metadata that goes into
its Parquet schema (``thermocal.source``): device ids, firmware, parameters,
the temperature used.  :func:`ingest_flight_log` writes it.

API::

    log = read_flight_log("flight.ulg")                  # FlightLog
    df, meta = log_to_samples(log, instances={"mag": 1})  # DataFrame, dict
    report = ingest_flight_log("flight.ulg", "out/")      # out/flight/<unit>.parquet + ingest.json
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from ..samples import SENSORS, new_folder, validate_samples, write_json_atomic, write_samples

SENSOR_NAMES = ("gyro", "accel", "mag")
TEMP_COLUMNS = {s: f"temp_{s}_c" for s in SENSOR_NAMES}   # each sensor's own reading


class LogError(ValueError):
    """A flight log that cannot be used; the message names the file and what to do."""


@dataclass
class SensorStream:
    """One sensor instance of a log, in the samples contract's units."""

    sensor: str                       # gyro | accel | mag
    instance: int
    time_s: np.ndarray                # (n,) s since the log's start
    xyz: np.ndarray                   # (n, 3) rad/s, m/s² or µT
    temp_c: np.ndarray                # (n,) °C, NaN where the sensor has none
    device_id: int | None
    source: str                       # topic / message, e.g. "sensor_gyro[0]"
    corrected: bool = False           # calibration / thermal correction applied on board
    external: bool | None = None      # magnetometer outside the board (PX4 is_external)
    notes: list[str] = field(default_factory=list)

    @property
    def has_temperature(self) -> bool:
        return bool(len(self.temp_c)) and bool(np.isfinite(self.temp_c).any())

    def summary(self) -> dict:
        t = self.temp_c[np.isfinite(self.temp_c)]
        return {"instance": self.instance, "source": self.source, "samples": int(len(self.time_s)),
                "device_id": self.device_id, "device": describe_device_id(self.device_id),
                "rate_hz": round(_rate(self.time_s), 3),
                "temperature_c": ([round(float(t.min()), 3), round(float(t.max()), 3)]
                                  if len(t) else None),
                "corrected": self.corrected, "external": self.external}


@dataclass
class FlightLog:
    """What a reader found in one log."""

    path: str
    format: str                       # ulog | dataflash
    autopilot: str                    # PX4 | ArduPilot
    firmware: dict                    # version information of the log
    params: dict                      # calibration parameters (CAL_*, TC_*, INS_*, COMPASS_*, ...)
    streams: dict[str, list[SensorStream]]
    topics: list[str]                 # every topic / message type the log has
    board: str | None = None          # board identity (PX4 sys_uuid, ArduPilot hardware id)
    complete: bool = True
    stopped_at: str | None = None
    reason: str | None = None
    warnings: list[str] = field(default_factory=list)


# suffix -> reader(path, allow_corrected) -> FlightLog; filled by the format modules
READERS: dict[str, Callable[..., FlightLog]] = {}


def _register() -> None:
    from . import dataflash, ulog  # noqa: F401  (each registers its suffixes)


def is_flight_log(path: str | os.PathLike) -> bool:
    """True for the suffixes a flight-log reader handles (.ulg, .bin)."""
    return Path(path).suffix.lower() in FLIGHT_LOG_SUFFIXES


FLIGHT_LOG_SUFFIXES = (".ulg", ".bin")


def read_flight_log(path: str | os.PathLike, allow_corrected: bool = False) -> FlightLog:
    """Read a flight log with the reader registered for its suffix."""
    _register()
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: log file not found")
    if path.stat().st_size == 0:
        raise LogError(f"{path}: log file is empty")
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise LogError(f"{path}: not a flight-controller log ('{path.suffix}'); use .ulg (PX4) "
                       "or .bin (ArduPilot DataFlash)")
    return reader(path, allow_corrected=allow_corrected)


# ============================================================================ device ids
# PX4 and ArduPilot share the device-id layout (union DeviceStructure):
# bus_type:3, bus:5, address:8, devtype:8 (low to high bits).
BUS_TYPES = {0: "unknown", 1: "I2C", 2: "SPI", 3: "UAVCAN", 4: "SIMULATION", 5: "SERIAL",
             6: "MAVLINK"}


def describe_device_id(device_id: int | None) -> str | None:
    """'SPI bus 1 address 0x00 devtype 0x24' for a PX4/ArduPilot device id."""
    if device_id is None:
        return None
    d = int(device_id)
    bus_type, bus, addr, devtype = d & 0x7, (d >> 3) & 0x1F, (d >> 8) & 0xFF, (d >> 16) & 0xFF
    return (f"{BUS_TYPES.get(bus_type, f'bus type {bus_type}')} bus {bus} address 0x{addr:02x} "
            f"devtype 0x{devtype:02x}")


# ============================================================================ instance choice
def parse_instances(text: str | None) -> dict[str, int]:
    """``'accel=0,gyro=0,mag=1'`` -> {'accel': 0, 'gyro': 0, 'mag': 1}."""
    out: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        m = re.fullmatch(r"(gyro|accel|mag)\s*=\s*(\d+)", part)
        if not m:
            raise LogError(f"--instance {text!r}: '{part}' is not SENSOR=N with SENSOR one of "
                           "gyro, accel, mag (e.g. accel=0,gyro=0,mag=1)")
        out[m.group(1)] = int(m.group(2))
    return out


def choose_streams(log: FlightLog, instances: dict[str, int] | None
                   ) -> tuple[dict[str, SensorStream], list[str]]:
    """One stream per sensor: the named instance, else instance 0 with a warning when the
    log has several.  Returns (chosen, warnings)."""
    instances = dict(instances or {})
    chosen: dict[str, SensorStream] = {}
    warnings: list[str] = []
    for sensor in SENSOR_NAMES:
        have = log.streams.get(sensor) or []
        by_inst = {s.instance: s for s in have}
        listing = ", ".join(f"{s.instance} (id {s.device_id}, {len(s.time_s)} samples)"
                            for s in have)
        if sensor in instances:
            k = instances.pop(sensor)
            if k not in by_inst:
                raise LogError(f"{log.path}: no {sensor} instance {k}; the log has "
                               f"{listing or 'none'} (--instance {sensor}=N)")
            chosen[sensor] = by_inst[k]
        elif have:
            first = min(by_inst)
            chosen[sensor] = by_inst[first]
            if len(have) > 1:
                warnings.append(f"{sensor}: the log has instances {listing}; took instance "
                                f"{first} (choose with --instance {sensor}=N)")
    if not chosen:
        raise LogError(f"{log.path}: no IMU or magnetometer data; the log has "
                       f"{', '.join(log.topics[:40]) or 'no topics'}"
                       + (" ..." if len(log.topics) > 40 else ""))
    return chosen, warnings


# ============================================================================ time alignment
def _rate(t: np.ndarray) -> float:
    return float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 and t[-1] > t[0] else 0.0


def _interp(t_new: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Linear interpolation of (n,) or (n, k) ``v`` sampled at ``t`` onto ``t_new``."""
    if v.ndim == 1:
        return np.interp(t_new, t, v)
    return np.stack([np.interp(t_new, t, v[:, k]) for k in range(v.shape[1])], axis=1)


def _strictly_increasing(s: SensorStream) -> SensorStream:
    """Drop repeated / backwards timestamps (a reset logger clock) keeping the first."""
    t = s.time_s
    if len(t) < 2 or (np.diff(t) > 0).all():
        return s
    keep = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
    s.notes.append(f"{int((~keep).sum())} samples with repeated or backwards timestamps dropped")
    return SensorStream(s.sensor, s.instance, t[keep], s.xyz[keep], s.temp_c[keep], s.device_id,
                        s.source, s.corrected, s.external, s.notes)


def align(chosen: dict[str, SensorStream], base: str | None = None
          ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray], dict]:
    """Put the sensors on one time base.

    The base is the fastest sensor (or ``base``); its samples are kept as they
    are and every other sensor is linearly interpolated onto its timestamps
    within the common time span (samples outside it are dropped).  Returns
    (time_s, {sensor: (n,3)}, {sensor: temp (n,)}, description).
    """
    chosen = {k: _strictly_increasing(s) for k, s in chosen.items()}
    chosen = {k: s for k, s in chosen.items() if len(s.time_s) >= 2}
    if not chosen:
        raise LogError("fewer than 2 samples of every sensor; nothing to align")
    if base is None:   # the fastest sensor; the gyro unless another is clearly faster
        fastest = max(_rate(s.time_s) for s in chosen.values())
        base = next(k for k in ("gyro", "accel", "mag")
                    if k in chosen and _rate(chosen[k].time_s) >= 0.8 * fastest)
    if base not in chosen:
        raise LogError(f"--time-base {base}: the log has no {base} data "
                       f"(it has {', '.join(chosen)})")
    lo = max(s.time_s[0] for s in chosen.values())
    hi = min(s.time_s[-1] for s in chosen.values())
    tb = chosen[base].time_s
    keep = (tb >= lo) & (tb <= hi)
    t = tb[keep]
    if len(t) < 2:
        raise LogError("the sensors' time spans do not overlap; check the instances chosen")
    xyz, temp, how = {}, {}, {}
    for k, s in chosen.items():
        if k == base:
            xyz[k], temp[k] = s.xyz[keep], s.temp_c[keep]
            how[k] = "time base (samples kept as logged)"
            continue
        same = len(s.time_s) == len(tb) and np.array_equal(s.time_s, tb)
        if same:
            xyz[k], temp[k] = s.xyz[keep], s.temp_c[keep]
            how[k] = "same timestamps as the time base"
            continue
        xyz[k] = _interp(t, s.time_s, s.xyz)
        temp[k] = _interp(t, s.time_s, s.temp_c)
        r = _rate(s.time_s) / max(_rate(t), 1e-12)
        how[k] = (f"linearly interpolated onto the {base} timestamps "
                  f"({_rate(s.time_s):.3g} Hz -> {_rate(t):.3g} Hz"
                  + ("; up-sampled: consecutive rows are correlated and white noise is reduced "
                     "to 71-100 % of its sigma" if r < 1 else "; down-sampled by interpolation")
                  + ")")
    desc = {"base": base, "rate_hz": round(_rate(t), 4), "rows": int(len(t)),
            "span_s": [float(t[0]), float(t[-1])], "dropped_outside_overlap": int((~keep).sum()),
            "sensors": how}
    return t, xyz, temp, desc


# ============================================================================ samples
def choose_temperature(chosen: dict[str, SensorStream], temps: dict[str, np.ndarray],
                       temp_from: str | None, path: str) -> tuple[str, list[str]]:
    """Which sensor's temperature becomes ``temp_c``: the named one, else gyro, accel, mag
    (the first that has readings).  Returns (sensor, notes)."""
    notes = []
    if temp_from:
        if temp_from not in chosen:
            raise LogError(f"{path}: --temp-from {temp_from}: the log has no {temp_from} data "
                           f"(it has {', '.join(chosen)})")
        if not np.isfinite(temps[temp_from]).any():
            raise LogError(f"{path}: --temp-from {temp_from}: {chosen[temp_from].source} has no "
                           "temperature readings (all NaN); name another sensor")
        src = temp_from
    else:
        have = [s for s in SENSOR_NAMES if s in temps and np.isfinite(temps[s]).any()]
        if not have:
            raise LogError(f"{path}: no sensor in the log has a temperature reading "
                           f"({', '.join(c.source for c in chosen.values())}); thermocal "
                           "needs the unit's temperature")
        src = have[0]
    for s, c in chosen.items():
        if s != src and not np.isfinite(temps[s]).any():
            notes.append(f"{s}: {c.source} has no temperature (NaN); the {src} temperature "
                         f"({chosen[src].source}) is used for it")
    return src, notes


def log_to_samples(log: FlightLog, instances: dict[str, int] | None = None,
                   temp_from: str | None = None, unit_id: str | None = None,
                   time_base: str | None = None) -> tuple[pd.DataFrame, dict]:
    """Samples table of one sensor set of ``log`` and its source metadata."""
    chosen, warnings = choose_streams(log, instances)
    t, xyz, temps, how = align(chosen, time_base)
    src, tnotes = choose_temperature(chosen, temps, temp_from, log.path)
    uid = unit_id or default_unit_id(log, chosen)
    df = pd.DataFrame({"time_s": t, "unit_id": uid, "temp_c": temps[src]})
    for sensor in SENSOR_NAMES:
        if sensor in xyz:
            for k, c in enumerate(SENSORS[sensor]):
                df[c] = xyz[sensor][:, k]
    for sensor in SENSOR_NAMES:
        if sensor in temps and np.isfinite(temps[sensor]).any():
            df[TEMP_COLUMNS[sensor]] = temps[sensor]
    bad = ~np.isfinite(df["temp_c"].to_numpy())
    if bad.any():
        df = df.loc[~bad].reset_index(drop=True)
        tnotes.append(f"{int(bad.sum())} rows without a {src} temperature dropped")
    df = validate_samples(df, f"{log.path} ({', '.join(c.source for c in chosen.values())})")
    corrected = sorted(s for s, c in chosen.items() if c.corrected)
    meta = {
        "format": log.format, "autopilot": log.autopilot, "log": os.path.basename(log.path),
        "firmware": log.firmware, "board": log.board, "unit_id": uid,
        "sensors": {s: c.summary() for s, c in chosen.items()},
        "device_ids": {s: c.device_id for s, c in chosen.items()},
        "instances": {s: c.instance for s, c in chosen.items()},
        "temperature": {"temp_c_from": src, "source": chosen[src].source, "notes": tnotes},
        "time_alignment": how, "params": log.params, "corrected": corrected,
        "complete": log.complete, "stopped_at": log.stopped_at, "reason": log.reason,
        "warnings": log.warnings + warnings + [n for c in chosen.values() for n in c.notes],
    }
    return df, json_safe(meta)


def json_safe(obj):
    """numpy scalars to Python, non-finite floats to None (metadata is strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


def recordings_source(paths, allow_corrected: bool = False) -> dict | None:
    """The flight-log source metadata shared by one unit's recordings (None when they
    carry none).  Refuses recordings of different sensors (device ids) and, unless
    ``allow_corrected``, data the flight controller had already corrected."""
    from ..samples import read_source

    found = []
    for p in paths:
        try:
            src = read_source(p)
        except Exception:       # unreadable files are reported by read_samples
            src = {}
        if src:
            found.append((p, src))
    if not found:
        return None
    p0, first = found[0]
    for p, src in found:
        if src.get("corrected") and not allow_corrected:
            raise LogError(f"{p}: {', '.join(src['corrected'])} data was already corrected by "
                           f"the flight controller ({src.get('autopilot')} calibration / "
                           "thermal compensation applied); fitting it characterises the "
                           "residual only - log raw data, or pass --allow-corrected")
        if src.get("device_ids") != first.get("device_ids"):
            raise LogError(f"{p}: device ids {src.get('device_ids')} differ from {p0}'s "
                           f"{first.get('device_ids')}: the recordings are of different "
                           "sensors; fit each sensor set on its own")
    return first


def default_unit_id(log: FlightLog, chosen: dict[str, SensorStream]) -> str:
    """The board's id (PX4 sys_uuid / ArduPilot board id) or the log's name."""
    base = log.board or Path(log.path).stem
    return re.sub(r"[^0-9A-Za-z_.-]", "_", str(base))[:64]


def ingest_flight_log(path: str | os.PathLike, out_dir: str | os.PathLike,
                      instance_sets: list[dict[str, int]] | None = None,
                      temp_from: str | None = None, unit_id: str | None = None,
                      time_base: str | None = None, allow_corrected: bool = False) -> dict:
    """Write ``out_dir/<log stem>/<unit>.parquet`` (one per instance set) + ``ingest.json``."""
    path = Path(path)
    log = read_flight_log(path, allow_corrected=allow_corrected)
    sets = instance_sets or [{}]
    dest = Path(out_dir) / path.stem
    report = {"log": str(path), "format": log.format, "autopilot": log.autopilot,
              "firmware": log.firmware, "complete": log.complete, "stopped_at": log.stopped_at,
              "reason": log.reason, "topics": log.topics,
              "available": {s: [x.summary() for x in v] for s, v in log.streams.items()},
              "samples": {}, "units": {}}
    tables = []
    for k, inst in enumerate(sets):
        uid = unit_id if (unit_id and len(sets) == 1) else None
        df, meta = log_to_samples(log, inst, temp_from, uid, time_base)
        if len(sets) > 1:
            uid = (f"{unit_id or default_unit_id(log, {})}-"
                   + "".join(f"{s[0]}{i}" for s, i in meta["instances"].items()))
            df["unit_id"] = uid
            meta["unit_id"] = uid
        tables.append((meta["unit_id"], df, meta))
    ids = [u for u, _, _ in tables]
    if len(set(ids)) < len(ids):
        raise LogError(f"{path}: two --instance sets give the same sensors; give distinct sets")
    with new_folder(dest) as work:       # a new folder appears only when complete
        _write_tables(work, dest, tables, report)
    return report


def _write_tables(work: Path, dest: Path, tables: list, report: dict) -> None:
    """Each unit's samples (named by the one reversible unit-id mapping) + ingest.json."""
    from ..unit_ids import unit_filename

    for uid, df, meta in tables:
        name = f"{unit_filename(uid)}.parquet"
        write_samples(df, work / name, metadata=meta)
        report["samples"][uid] = str(dest / name)
        report["units"][uid] = {"rows": int(len(df)), "instances": meta["instances"],
                                "device_ids": meta["device_ids"],
                                "temperature": meta["temperature"],
                                "time_alignment": meta["time_alignment"],
                                "corrected": meta["corrected"], "warnings": meta["warnings"]}
    write_json_atomic(work / "ingest.json", report)
