"""Flight-controller logs as recordings: one reader module per format behind one interface.

Like python-can's ``can.io`` package, each format lives in its own module and
registers a reader for its file suffixes in :data:`READERS`:

* :mod:`.ulog` — PX4 ULog (``.ulg``): pyulog's definitions, a vectorised walk of
  the data section;
* :mod:`.dataflash` — ArduPilot DataFlash (``.bin``): a vectorised walk with
  pymavlink's formats (checked against pymavlink's DFReader in the tests).

Both read the file a window at a time (:class:`FileWindow`) into compact columns
(:class:`Columns`).  A reader returns a :class:`FlightLog`: per sensor the
instances the log holds (:class:`SensorStream`: the log's timestamps and
readings, converted to the samples contract's SI units row range by row range,
the sensor's own temperature, its ``device_id``), the autopilot's firmware
version and calibration parameters, the topics the log has, and where reading
stopped.  :func:`plan_samples` picks one instance per sensor, puts them on one
time base (:class:`Alignment`) and settles the temperature and the metadata that
goes into the Parquet schema (``thermocal.source``): device ids, firmware,
parameters, the temperature used; :func:`write_samples_chunks` writes the table
chunk by chunk (bounded memory), :func:`log_to_samples` builds it whole.

API::

    log = read_flight_log("flight.ulg")                  # FlightLog
    df, meta = log_to_samples(log, instances={"mag": 1})  # DataFrame, dict (whole table)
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

from ..samples import (SENSORS, atomic_output, check_plausible_temperature, new_folder, to_arrow,
                       validate_samples, write_json_atomic)

SENSOR_NAMES = ("gyro", "accel", "mag")
TEMP_COLUMNS = {s: f"temp_{s}_c" for s in SENSOR_NAMES}   # each sensor's own reading


class LogError(ValueError):
    """A flight log that cannot be used; the message names the file and what to do."""


@dataclass
class SensorStream:
    """One sensor instance of a log, kept as compact as the log holds it.

    ``t_us`` are the log's own timestamps (int64 µs) and ``time_s`` is
    ``(t_us - t0_us) / 1e6``; ``values(rows)`` gives the readings of ``rows`` (a
    slice or index array) in the samples contract's units, float64 (a reader
    converts there: gauss -> µT, ArduPilot's logged corrections undone), so the
    float32 readings of a large log are never held in float64 as a whole;
    ``temp`` is the sensor's own temperature as logged (°C, NaN where none).
    ``time_s``, ``xyz`` and ``temp_c`` are the whole stream converted (small logs,
    tests); :func:`write_samples_chunks` converts chunk by chunk.
    """

    sensor: str                       # gyro | accel | mag
    instance: int
    t_us: np.ndarray                  # (n,) int64 µs, the log's clock
    t0_us: int                        # the log's start
    values: Callable                  # rows -> (m, 3) float64 rad/s, m/s² or µT
    temp: np.ndarray                  # (n,) °C as logged, NaN where the sensor has none
    device_id: int | None
    source: str                       # topic / message, e.g. "sensor_gyro[0]"
    corrected: bool = False           # calibration / thermal correction applied on board
    external: bool | None = None      # magnetometer outside the board (PX4 is_external)
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t_us)

    def time_at(self, rows) -> np.ndarray:
        return (self.t_us[rows] - self.t0_us) / 1e6

    def temp_at(self, rows) -> np.ndarray:
        return np.asarray(self.temp[rows], np.float64)

    @property
    def time_s(self) -> np.ndarray:
        return self.time_at(slice(None))

    @property
    def xyz(self) -> np.ndarray:
        return self.values(slice(None))

    @property
    def temp_c(self) -> np.ndarray:
        return self.temp_at(slice(None))

    @temp_c.setter
    def temp_c(self, value) -> None:
        self.temp = np.asarray(value, np.float64)

    @property
    def has_temperature(self) -> bool:
        return bool(len(self.temp)) and bool(np.isfinite(self.temp).any())

    def rate_hz(self) -> float:
        return _rate(self.time_at([0, -1]), len(self)) if len(self) else 0.0

    def subset(self, keep: np.ndarray) -> "SensorStream":
        """The stream restricted to the rows ``keep`` (an index array)."""
        values = self.values
        return SensorStream(self.sensor, self.instance, self.t_us[keep], self.t0_us,
                            lambda rows: values(keep[rows]), self.temp[keep], self.device_id,
                            self.source, self.corrected, self.external, self.notes)

    def summary(self) -> dict:
        fin = np.isfinite(self.temp)
        return {"instance": self.instance, "source": self.source, "samples": len(self),
                "device_id": self.device_id, "device": describe_device_id(self.device_id),
                "rate_hz": round(self.rate_hz(), 3),
                "temperature_c": ([round(float(self.temp[fin].min()), 3),
                                   round(float(self.temp[fin].max()), 3)] if fin.any() else None),
                "corrected": self.corrected, "external": self.external}


def as_int64(t: np.ndarray) -> np.ndarray:
    """Timestamps as int64 (a view of uint64 µs: no copy; logs' clocks are far below 2⁶³)."""
    if t.dtype == np.uint64:
        return t.view(np.int64)
    return t.astype(np.int64)


def stack_columns(columns, rows, scale: float = 1.0) -> np.ndarray:
    """Rows ``rows`` of three columns (any numeric dtype) as one float64 (m, 3) array,
    column-major (each axis a contiguous column of the samples table), times ``scale``."""
    parts = [c[rows] for c in columns]
    out = np.empty((len(parts), len(parts[0])))
    for i, p in enumerate(parts):
        out[i] = p
        if scale != 1.0:
            out[i] *= scale
    return out.T


def scaled(xyz: np.ndarray, scale: float = 1.0) -> Callable:
    """``values`` of a stream logged as an (n, 3) array (any float dtype) in a unit
    ``scale`` times the contract's: rows -> float64 (n, 3)."""
    return lambda rows: stack_columns([xyz[:, i] for i in range(3)], rows, scale)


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


def small_pages(fn: Callable) -> Callable:
    """Run ``fn`` with numpy's transparent-huge-page advice off.  The readers fill large
    arrays once, front to back; with huge pages every first touch zeroes (and may
    compact) 2 MB in the kernel, which measured 2-4x the kernel time of 4 kB pages on
    the development machine (bench/bench_logs.py).  Restored afterwards."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            from numpy._core.multiarray import _set_madvise_hugepage
        except ImportError:                     # another numpy: leave it as it is
            return fn(*args, **kwargs)
        before = _set_madvise_hugepage(False)
        try:
            return fn(*args, **kwargs)
        finally:
            _set_madvise_hugepage(before)
    return wrapper


# suffix -> reader(path, allow_corrected) -> FlightLog; filled by the format modules
READERS: dict[str, Callable[..., FlightLog]] = {}


def _register() -> None:
    from . import dataflash, ulog  # noqa: F401  (each registers its suffixes)


def is_flight_log(path: str | os.PathLike) -> bool:
    """True for the suffixes a flight-log reader handles (.ulg, .bin)."""
    return Path(path).suffix.lower() in FLIGHT_LOG_SUFFIXES


FLIGHT_LOG_SUFFIXES = (".ulg", ".bin")


@small_pages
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


# ============================================================================ reading in windows
class FileWindow:
    """A log read ``window`` bytes at a time into one reused buffer, with ``margin``
    bytes more so that any message starting inside the window is whole in it.  The
    readers scan each window with numpy; a log of any size costs one window of
    memory (no page of the file stays resident, nothing is memory-mapped)."""

    def __init__(self, f, size: int, window: int, margin: int):
        self.f, self.size, self.window = f, size, window
        self._raw = bytearray(window + margin)
        self.base, self.n = 0, 0
        self.buf = self.u16 = None

    def load(self, pos: int) -> int:
        """Read from file offset ``pos``; returns the window's end (file offset)."""
        self.buf = self.u16 = None           # release the views before refilling
        self.f.seek(pos)
        view, n = memoryview(self._raw), 0
        while n < len(view):                 # a raw read may return less than asked
            k = self.f.readinto(view[n:])
            if not k:
                break
            n += k
        del view
        self.n = n
        self.base = pos
        self.buf = np.frombuffer(self._raw, np.uint8, self.n)
        self.u16 = self.view(np.dtype("<u2"))
        return min(pos + self.window, self.size)

    def view(self, dtype: np.dtype) -> np.ndarray:
        """Values of ``dtype`` starting at every byte of the window (index: byte - base)."""
        return np.ndarray((max(self.n - dtype.itemsize + 1, 0),), dtype, self._raw,
                          strides=(1,))

    def close(self) -> None:
        self.buf = self.u16 = None


class Columns:
    """Columns of one message type filled window by window, in arrays sized for the most
    messages the file could hold (memory never written is never resident)."""

    def __init__(self, fields: list[tuple[str, np.dtype]], capacity: int):
        self.arrays = {name: np.empty(capacity, dt) for name, dt in fields}
        self.n = 0

    def gather(self, sources: dict[str, np.ndarray], rows: np.ndarray) -> None:
        """Append ``sources[name][rows]`` to each column (gathered straight into it)."""
        for name, src in sources.items():    # (np.take(out=) is slow on unaligned views)
            self.arrays[name][self.n:self.n + len(rows)] = src[rows]
        self.n += len(rows)

    def result(self) -> dict[str, np.ndarray]:
        return {name: a[:self.n] for name, a in self.arrays.items()}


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
CHUNK_ROWS = 256 * 1024       # rows per chunk of the samples table (one Parquet row group)


def _rate(t_ends, n: int) -> float:
    """Samples per second of ``n`` samples whose first and last times are ``t_ends``."""
    span = float(t_ends[-1] - t_ends[0]) if n > 1 else 0.0
    return (n - 1) / span if span > 0 else 0.0


def _strictly_increasing(s: SensorStream) -> SensorStream:
    """Drop repeated / backwards timestamps (a reset logger clock) keeping the first."""
    t = s.t_us
    if len(t) < 2 or (t[1:] > t[:-1]).all():
        return s
    keep = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
    s.notes.append(f"{int((~keep).sum())} samples with repeated or backwards timestamps dropped")
    return s.subset(np.flatnonzero(keep))


@dataclass
class Alignment:
    """The sensors on one time base: the base sensor's rows ``rows`` (as logged), every
    other sensor copied (same timestamps) or linearly interpolated onto them."""

    base: str
    rows: slice                          # the base stream's rows inside the common span
    streams: dict[str, SensorStream]
    same: set[str]                       # sensors on the base's own timestamps
    desc: dict

    def __len__(self) -> int:
        return self.rows.stop - self.rows.start

    def at(self, k: int):
        """Base-stream row positions of aligned rows ``k`` (slice or index array)."""
        if isinstance(k, slice):
            return slice(self.rows.start + k.start, self.rows.start + k.stop)
        return self.rows.start + k

    def time(self, k) -> np.ndarray:
        return self.streams[self.base].time_at(self.at(k))

    def sensor(self, sensor: str, k, t: np.ndarray | None = None, temp: bool = False
               ) -> np.ndarray:
        """Readings (or, with ``temp``, temperatures) of ``sensor`` at aligned rows ``k``
        (``t`` their times, computed when not given)."""
        s = self.streams[sensor]
        if sensor == self.base or sensor in self.same:
            r = self.at(k)
            return s.temp_at(r) if temp else s.values(r)
        t = self.time(k) if t is None else t
        # the stream's samples around [t0, t1]: np.interp on them gives exactly what it
        # gives on the whole stream (the same bracketing samples)
        t_int = self.streams[self.base].t_us[self.at(k)]
        j0 = max(int(np.searchsorted(s.t_us, t_int[0], "right")) - 2, 0)
        j1 = min(int(np.searchsorted(s.t_us, t_int[-1], "left")) + 2, len(s))
        ts = s.time_at(slice(j0, j1))
        if temp:
            return np.interp(t, ts, s.temp_at(slice(j0, j1)))
        v = s.values(slice(j0, j1))
        return np.stack([np.interp(t, ts, v[:, i]) for i in range(v.shape[1])], axis=1)


def align(chosen: dict[str, SensorStream], base: str | None = None) -> Alignment:
    """Put the sensors on one time base.

    The base is the fastest sensor (or ``base``); its samples are kept as they
    are and every other sensor is linearly interpolated onto its timestamps
    within the common time span (samples outside it are dropped).  Nothing is
    converted here: :class:`Alignment` gives the aligned values chunk by chunk.
    """
    chosen = {k: _strictly_increasing(s) for k, s in chosen.items()}
    chosen = {k: s for k, s in chosen.items() if len(s) >= 2}
    if not chosen:
        raise LogError("fewer than 2 samples of every sensor; nothing to align")
    rates = {k: s.rate_hz() for k, s in chosen.items()}
    if base is None:   # the fastest sensor; the gyro unless another is clearly faster
        fastest = max(rates.values())
        base = next(k for k in ("gyro", "accel", "mag")
                    if k in chosen and rates[k] >= 0.8 * fastest)
    if base not in chosen:
        raise LogError(f"--time-base {base}: the log has no {base} data "
                       f"(it has {', '.join(chosen)})")
    lo = max(int(s.t_us[0]) for s in chosen.values())
    hi = min(int(s.t_us[-1]) for s in chosen.values())
    tb = chosen[base].t_us
    rows = slice(int(np.searchsorted(tb, lo, "left")), int(np.searchsorted(tb, hi, "right")))
    if rows.stop - rows.start < 2:
        raise LogError("the sensors' time spans do not overlap; check the instances chosen")
    al = Alignment(base, rows, chosen, set(), {})
    t_ends = al.time(np.array([0, len(al) - 1]))
    rate = _rate(t_ends, len(al))
    how = {}
    for k, s in chosen.items():
        if k == base:
            how[k] = "time base (samples kept as logged)"
        elif len(s) == len(tb) and np.array_equal(s.t_us, tb):
            al.same.add(k)
            how[k] = "same timestamps as the time base"
        else:
            r = rates[k] / max(rate, 1e-12)
            how[k] = (f"linearly interpolated onto the {base} timestamps "
                      f"({rates[k]:.3g} Hz -> {rate:.3g} Hz"
                      + ("; up-sampled: consecutive rows are correlated and white noise is "
                         "reduced to 71-100 % of its sigma" if r < 1
                         else "; down-sampled by interpolation") + ")")
    al.desc = {"base": base, "rate_hz": round(rate, 4), "rows": len(al),
               "span_s": [float(t_ends[0]), float(t_ends[-1])],
               "dropped_outside_overlap": int(len(tb) - len(al)), "sensors": how}
    return al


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


@dataclass
class SamplesPlan:
    """One sensor set of a log ready to be written chunk by chunk: the alignment, the
    aligned temperatures (one float64 column per sensor that has readings), the rows
    kept (those with a ``temp_c``) and the source metadata."""

    alignment: Alignment
    unit_id: str
    temp_src: str
    temps: dict[str, np.ndarray]         # sensor -> aligned temperature, every aligned row
    keep: np.ndarray | None              # aligned rows kept (None: all)
    meta: dict
    source: str                          # for error messages: the log and its topics

    @property
    def rows(self) -> int:
        return len(self.alignment) if self.keep is None else len(self.keep)

    def columns(self) -> list[str]:
        al = self.alignment
        cols = ["time_s", "unit_id", "temp_c"]
        cols += [c for s in SENSOR_NAMES if s in al.streams for c in SENSORS[s]]
        return cols + [TEMP_COLUMNS[s] for s in SENSOR_NAMES if s in self.temps]

    def chunk(self, a: int, b: int, step: int = 1) -> dict[str, np.ndarray]:
        """Columns (float64 arrays; unit_id left out) of the table's rows a..b (every
        ``step``-th)."""
        al = self.alignment
        if step > 1:
            k = np.arange(a, b, step) if self.keep is None else self.keep[a:b:step]
        else:
            k = slice(a, b) if self.keep is None else self.keep[a:b]
        t = al.time(k)
        out = {"time_s": t, "temp_c": self.temps[self.temp_src][k]}
        for s in SENSOR_NAMES:
            if s in al.streams:
                v = al.sensor(s, k, t)
                out.update({c: v[:, i] for i, c in enumerate(SENSORS[s])})
        for s in SENSOR_NAMES:
            if s in self.temps:
                out[TEMP_COLUMNS[s]] = self.temps[s][k]
        return out

    def chunks(self, rows: int = CHUNK_ROWS):
        """(a, b, columns) over the table, ``rows`` at a time (a short last chunk is
        joined to the one before, so every chunk is a fair sample for the checks)."""
        n = self.rows
        edges = list(range(0, n, rows)) + [n]
        if len(edges) > 2 and edges[-1] - edges[-2] < rows // 2:
            del edges[-2]
        for a, b in zip(edges[:-1], edges[1:]):
            yield a, b, self.chunk(a, b)

    def frame(self, cols: dict[str, np.ndarray]) -> pd.DataFrame:
        """Columns as a samples frame (no copy of the float columns)."""
        data = {"time_s": pd.Series(cols["time_s"], copy=False),
                "unit_id": pd.Series(np.full(len(cols["time_s"]), self.unit_id, object))}
        data.update((c, pd.Series(cols[c], copy=False)) for c in self.columns()[2:])
        return pd.DataFrame(data, copy=False)

    def validate(self, sample_rows: int = 65536) -> None:
        """The samples contract's checks (``validate_samples``) on rows spread over the
        whole table, and on every row the temperature range (here) and finite readings
        (:meth:`check_finite`, chunk by chunk): the statistical unit checks need a
        sample, not every row."""
        step = max(1, -(-self.rows // sample_rows))
        cols = self.chunk(0, self.rows, step)
        ok = np.logical_and.reduce([np.isfinite(v) for v in cols.values()])
        if not ok.all():                      # named by check_finite, chunk by chunk
            cols = {c: v[ok] for c, v in cols.items()}
        validate_samples(self.frame(cols), self.source, copy=False)
        t = self.temps[self.temp_src]
        check_plausible_temperature(t if self.keep is None else t[self.keep], self.source)

    def check_finite(self, cols: dict[str, np.ndarray]) -> None:
        """Every reading of a chunk finite; else one line naming the column and log time."""
        for c, v in cols.items():
            bad = ~np.isfinite(v)
            if bad.any():
                t = cols["time_s"]
                raise LogError(f"{self.source}: column '{c}' has NaN or inf at log time "
                               f"{t[int(np.argmax(bad))]:.3f} s ({int(bad.sum())} such rows "
                               f"between {t[0]:.1f} and {t[-1]:.1f} s); the log holds "
                               "invalid readings there: cut the log, or choose another "
                               "--instance")


def plan_samples(log: FlightLog, instances: dict[str, int] | None = None,
                 temp_from: str | None = None, unit_id: str | None = None,
                 time_base: str | None = None) -> SamplesPlan:
    """The samples table of one sensor set of ``log``, planned: instances chosen, time
    base and temperature decided, metadata complete; the rows are made by chunks."""
    chosen, warnings = choose_streams(log, instances)
    al = align(chosen, time_base)
    everything = slice(0, len(al))
    temps, shared = {}, {}
    for s, st in al.streams.items():     # gyro and accel of one IMU share their readings
        key = id(st.temp) if (s == al.base or s in al.same) else (s,)
        if not st.has_temperature:        # no readings: NaN without memory
            shared[key] = np.broadcast_to(np.nan, (len(al),))
        elif key not in shared:
            shared[key] = al.sensor(s, everything, temp=True)
        temps[s] = shared[key]
    del shared
    src, tnotes = choose_temperature(al.streams, temps, temp_from, log.path)
    temps = {s: v for s, v in temps.items() if s == src or np.isfinite(v).any()}
    uid = unit_id or default_unit_id(log, chosen)
    bad = ~np.isfinite(temps[src])
    keep = None
    if bad.any():
        keep = np.flatnonzero(~bad)
        tnotes.append(f"{int(bad.sum())} rows without a {src} temperature dropped")
        if not len(keep):
            raise LogError(f"{log.path}: every row lacks a {src} temperature; name another "
                           "sensor with --temp-from")
    del bad
    corrected = sorted(s for s, c in chosen.items() if c.corrected)
    meta = {
        "format": log.format, "autopilot": log.autopilot, "log": os.path.basename(log.path),
        "firmware": log.firmware, "board": log.board, "unit_id": uid,
        "sensors": {s: c.summary() for s, c in chosen.items()},
        "device_ids": {s: c.device_id for s, c in chosen.items()},
        "instances": {s: c.instance for s, c in chosen.items()},
        "temperature": {"temp_c_from": src, "source": chosen[src].source, "notes": tnotes},
        "time_alignment": al.desc, "params": log.params, "corrected": corrected,
        "complete": log.complete, "stopped_at": log.stopped_at, "reason": log.reason,
        "warnings": list(dict.fromkeys(   # one IMU's gyro and accel share their notes
            log.warnings + warnings + [n for c in chosen.values() for n in c.notes])),
    }
    source = f"{log.path} ({', '.join(c.source for c in chosen.values())})"
    return SamplesPlan(al, uid, src, temps, keep, json_safe(meta), source)


@small_pages
def log_to_samples(log: FlightLog, instances: dict[str, int] | None = None,
                   temp_from: str | None = None, unit_id: str | None = None,
                   time_base: str | None = None) -> tuple[pd.DataFrame, dict]:
    """Samples table of one sensor set of ``log`` (the whole table in memory) and its
    source metadata.  :func:`ingest_flight_log` writes large logs chunk by chunk."""
    plan = plan_samples(log, instances, temp_from, unit_id, time_base)
    plan.validate()
    cols = plan.chunk(0, plan.rows)
    plan.check_finite(cols)
    return plan.frame(cols), plan.meta


@small_pages
def write_samples_chunks(plan: SamplesPlan, path: str | os.PathLike,
                         rows: int = CHUNK_ROWS) -> tuple[Path, int]:
    """Write ``plan``'s table to Parquet chunk by chunk (one row group each), atomically:
    a failure leaves no file.  The contract's checks: :meth:`SamplesPlan.validate` once,
    :meth:`SamplesPlan.check_finite` on every chunk.  Returns (path, rows written).
    Peak memory: the log's streams, the aligned temperatures and one chunk."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    names = plan.columns()
    written = 0
    plan.validate()
    with atomic_output(path) as tmp:
        writer = None
        try:
            for a, b, cols in plan.chunks(rows):
                plan.check_finite(cols)
                if writer is None:      # the schema write_samples gives the same table
                    schema = to_arrow(plan.frame(plan.chunk(0, 1)), plan.meta).schema
                    floats = [c for c in names if c != "unit_id"]
                    # float32 readings in float64: byte-stream split leaves their zero
                    # low bytes to the compressor (about half the size of plain snappy)
                    writer = pq.ParquetWriter(tmp, schema, use_dictionary=["unit_id"],
                                              use_byte_stream_split=floats,
                                              compression="zstd", compression_level=1)
                arrays = [pa.array(cols[c]) if c != "unit_id" else
                          pa.repeat(pa.scalar(plan.unit_id), b - a) for c in names]
                writer.write_table(pa.Table.from_arrays(arrays, schema=schema),
                                   row_group_size=rows * 2)
                written += b - a
                del arrays, cols
        finally:
            if writer is not None:
                writer.close()
    return path, written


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
    """The board's id (PX4 sys_uuid / ArduPilot board id) or the log's name; when any
    sensor is not instance 0, the instances follow (``<board>-g0a0m1``), so the sensor
    sets of one board never share a unit id."""
    base = re.sub(r"[^0-9A-Za-z_.-]", "_", str(log.board or Path(log.path).stem))[:64]
    if any(c.instance for c in chosen.values()):
        return f"{base}-{instance_suffix({s: c.instance for s, c in chosen.items()})}"
    return base


def instance_suffix(instances: dict[str, int]) -> str:
    """``g0a0m1``: each sensor's initial and instance, in the order chosen."""
    return "".join(f"{s[0]}{i}" for s, i in instances.items())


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
    plans = []
    for inst in sets:
        uid = unit_id if (unit_id and len(sets) == 1) else None
        plan = plan_samples(log, inst, temp_from, uid, time_base)
        if len(sets) > 1:
            plan.unit_id = (f"{unit_id or default_unit_id(log, {})}-"
                            + instance_suffix(plan.meta["instances"]))
            plan.meta["unit_id"] = plan.unit_id
        plans.append(plan)
    ids = [p.unit_id for p in plans]
    if len(set(ids)) < len(ids):
        raise LogError(f"{path}: two --instance sets give the same sensors; give distinct sets")
    with new_folder(dest) as work:       # a new folder appears only when complete
        _write_tables(work, dest, plans, report)
    return report


def _write_tables(work: Path, dest: Path, plans: list, report: dict) -> None:
    """Each unit's samples (named by the one reversible unit-id mapping), written chunk by
    chunk, + ingest.json."""
    from ..unit_ids import unit_filename

    for plan in plans:
        uid, meta = plan.unit_id, plan.meta
        name = f"{unit_filename(uid)}.parquet"
        _, rows = write_samples_chunks(plan, work / name)
        report["samples"][uid] = str(dest / name)
        report["units"][uid] = {"rows": rows, "instances": meta["instances"],
                                "device_ids": meta["device_ids"],
                                "temperature": meta["temperature"],
                                "time_alignment": meta["time_alignment"],
                                "corrected": meta["corrected"], "warnings": meta["warnings"]}
    write_json_atomic(work / "ingest.json", report)
