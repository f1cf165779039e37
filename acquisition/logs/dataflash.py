"""ArduPilot DataFlash (``.bin``) reader: a vectorised walk, pymavlink's formats.

The log is walked message by message without a Python step per message
(:class:`_Walker`): in each window of the file the message headers
(0xA3 0x95 type) of known types are found with numpy and chained where each
one's end (its FMT length) is the next one's start; the walk steps in Python
only where a chain breaks — a new FMT, bytes that are no message (skipped to the
next header of a known type, exactly as pymavlink's ``DFReader`` does, and
counted), the cut end of the file.  FMT messages become pymavlink ``DFFormat``
objects (their struct layouts and multipliers), PARM and MSG are unpacked with
them, and the fields of the bulk ``IMU`` and ``MAG`` messages are gathered
straight from the window into columns per instance.
``tests/test_fc_logs.py`` checks the result against pymavlink's ``DFReader``
message by message.

ArduPilot logs CORRECTED data.  ``IMU`` (``GyrX…`` rad/s, ``AccX…`` m/s², ``T``
°C) is logged after, in this order (``AP_InertialSensor_Backend::
_rotate_and_correct_accel/gyro``): the sensor rotation, the temperature
calibration ``INS_TCALn`` (``AP_InertialSensor_TCal::correct_sensor``: T and
CALTEMP clamped to TMIN..TMAX, ``v -= p(T − 35) − p(CALTEMP − 35)``, p the
cubic without constant term, coefficients × 1e-6), the offsets
``INS_ACCOFFS`` / ``INS_GYROFFS`` (subtracted), the accel scale ``INS_ACCSCAL``
(multiplied) and the board rotation ``AHRS_ORIENTATION``.  ``MAG`` (``MagX…``
milligauss, int16) is logged after ``AP_Compass_Backend::correct_field``:
``(mat · ((m + OFS) · COMPASS_SCALE)) + motor offset`` with mat the symmetric
DIA/ODI matrix, after the rotation of ``rotate_field``.  This reader undoes all
of it from the logged parameters (the way ``Tools/scripts/tempcal_IMU.py``
removes the active INS_TCAL correction, and further: offsets, scale, board
orientation), chunk by chunk as the samples table is written, so the samples are
the sensors' raw readings; the report says which corrections were undone.  The
parameter values in force are the first logged; a calibration parameter that
changes later in the log is reported (the undo would be wrong after it).
"""
from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from . import (READERS, Columns, FileWindow, FlightLog, LogError, SensorStream, as_int64,
               stack_columns)

MGAUSS_TO_UT = 0.1
TEMP_REFERENCE_C = 35.0          # AP_InertialSensor_tempcal.cpp TEMP_REFERENCE
TCAL_SCALE = 1e-6                # INV_SCALE_FACTOR
PARAM_PATTERN = re.compile(r"^(INS_(ACC|GYR)\d?_?(ID|OFFS|SCAL|CALTEMP)|INS_TCAL\d_|"
                           r"INS_ACC\d?(OFFS|SCAL)_|INS_GYR\d?OFFS_|COMPASS_(DEV_ID|OFS|DIA|ODI|"
                           r"SCALE|ORIENT|EXTERN|USE)|AHRS_ORIENTATION|INS_TCAL_OPTIONS)")
DF_MAGIC = b"\xa3\x95"
def _rotation(orientation: int) -> np.ndarray:
    """ArduPilot rotation ``orientation`` as a matrix (pymavlink's rotmat)."""
    from pymavlink.rotmat import Vector3

    if orientation == 0:
        return np.eye(3)
    cols = []
    for e in np.eye(3):
        v = Vector3(*e).rotate_by_id(int(orientation))
        if v is None:
            raise LogError(f"AHRS_ORIENTATION / COMPASS_ORIENT {orientation}: a rotation "
                           "pymavlink does not know (custom rotation?); cannot undo it")
        cols.append([v.x, v.y, v.z])
    return np.array(cols).T


def _tcal_poly(p: dict, n: int, key: str, u: np.ndarray) -> np.ndarray:
    c = np.array([[p.get(f"INS_TCAL{n}_{key}{k}_{a}", 0.0) for k in (1, 2, 3)] for a in "XYZ"],
                 np.float32).astype(float) * TCAL_SCALE
    u = np.asarray(u, float)[:, None]
    return (c[:, 0] + (c[:, 1] + c[:, 2] * u) * u) * u


def imu_undo(p: dict, imu: int):
    """How to get IMU ``imu``'s (0-based) raw readings back from what ArduPilot logged:
    (gyro(v, T), accel(v, T), the corrections undone), each function mapping logged
    (m, 3) readings and their temperatures to raw ones."""
    n = imu + 1
    sfx = "" if n == 1 else str(n)
    done = []
    orient = int(p.get("AHRS_ORIENTATION", 0))
    R = _rotation(orient)
    if orient:
        done.append(f"AHRS_ORIENTATION {orient}")
    goff = np.array([p.get(f"INS_GYR{sfx}OFFS_{x}", 0.0) for x in "XYZ"])
    aoff = np.array([p.get(f"INS_ACC{sfx}OFFS_{x}", 0.0) for x in "XYZ"])
    ascl = np.array([p.get(f"INS_ACC{sfx}SCAL_{x}", 1.0) or 1.0 for x in "XYZ"])
    if goff.any():
        done.append(f"INS_GYR{sfx}OFFS")
    if aoff.any() or (ascl != 1).any():
        done.append(f"INS_ACC{sfx}OFFS/SCAL")
    tcal = int(p.get(f"INS_TCAL{n}_ENABLE", 0)) == 1
    tmin, tmax = p.get(f"INS_TCAL{n}_TMIN", 0.0), p.get(f"INS_TCAL{n}_TMAX", 0.0)
    if tcal:
        done.append(f"INS_TCAL{n} (active: v -= p(T-35) - p(CALTEMP-35) undone)")

    def tcal_corr(key: str, T: np.ndarray) -> np.ndarray:
        T = np.clip(T, tmin, tmax)
        cal_t = float(np.clip(p.get(f"INS_{key}{n}_CALTEMP", TEMP_REFERENCE_C), tmin, tmax))
        return _tcal_poly(p, n, key, T - TEMP_REFERENCE_C) - \
            _tcal_poly(p, n, key, np.full(len(T), cal_t - TEMP_REFERENCE_C))

    def gyro(v: np.ndarray, T: np.ndarray) -> np.ndarray:
        v = (v @ R if orient else v) + goff    # v_body = R v -> v = Rᵀ v_body (rows: @ R)
        return v + tcal_corr("GYR", T) if tcal else v

    def accel(v: np.ndarray, T: np.ndarray) -> np.ndarray:
        v = (v @ R if orient else v) / ascl + aoff
        return v + tcal_corr("ACC", T) if tcal else v

    return gyro, accel, done


def undo_imu(p: dict, imu: int, gyro: np.ndarray, accel: np.ndarray, temp: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Raw gyro/accel of IMU ``imu`` (0-based) from ArduPilot's logged values."""
    g, a, done = imu_undo(p, imu)
    return g(gyro, temp), a(accel, temp), done


def mag_undo(p: dict, inst: int):
    """How to get compass ``inst``'s (0-based) raw field (mGauss) back from the logged
    MAG values: (fn(mag, ofs, mot), the corrections undone)."""
    sfx = "" if inst == 0 else str(inst + 1)
    diag = np.array([p.get(f"COMPASS_DIA{sfx}_{x}", 0.0) for x in "XYZ"])
    if not diag.any():
        diag = np.ones(3)
    od = [p.get(f"COMPASS_ODI{sfx}_{x}", 0.0) for x in "XYZ"]
    mat = np.array([[diag[0], od[0], od[1]], [od[0], diag[1], od[2]], [od[1], od[2], diag[2]]])
    scale = p.get(f"COMPASS_SCALE{sfx}", 0.0)
    scale = scale if 0.8 < scale < 1.3 else 1.0          # AP's sanity range
    done = ["COMPASS offsets (logged OfsX..)"]
    identity = bool((mat == np.eye(3)).all())
    inv_t = np.linalg.inv(mat).T
    if not np.allclose(mat, np.eye(3)):
        done.append(f"COMPASS_DIA{sfx}/ODI{sfx}")
    if scale != 1.0:
        done.append(f"COMPASS_SCALE{sfx}")
    ext_name = "COMPASS_EXTERNAL" if inst == 0 else f"COMPASS_EXTERN{inst + 1}"
    external = int(p.get(ext_name, 0)) > 0
    orient = int(p.get(f"COMPASS_ORIENT{sfx}", 0)) if external else \
        int(p.get("AHRS_ORIENTATION", 0))
    R = _rotation(orient)
    if orient:
        done.append(("COMPASS_ORIENT" + sfx if external else "AHRS_ORIENTATION") + f" {orient}")

    def undo(mag: np.ndarray, ofs: np.ndarray, mot: np.ndarray) -> np.ndarray:
        m = mag - mot
        m = (m if identity else m @ inv_t) / scale - ofs
        return m @ R if orient else m

    return undo, done


def undo_mag(p: dict, inst: int, mag: np.ndarray, ofs: np.ndarray, mot: np.ndarray
             ) -> tuple[np.ndarray, list[str]]:
    """Raw field (mGauss) of compass ``inst`` (0-based) from the logged MAG values."""
    undo, done = mag_undo(p, inst)
    return undo(mag, ofs, mot), done


def _changed_later(history, first_sample_us: int) -> list[str]:
    """Calibration parameters whose value changes after the first sample."""
    seen: dict = {}
    out = []
    for t, name, v in history:
        if not PARAM_PATTERN.match(name):
            continue
        if name in seen and v != seen[name] and t > first_sample_us:
            out.append(f"{name} {seen[name]:g} -> {v:g} at {t / 1e6:.1f} s")
        seen[name] = v
    return out


FMT_TYPE, FMT_LEN = 0x80, 89
WINDOW = 1 << 21
BULK = {"IMU": ("TimeUS", "I", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ", "T"),
        "MAG": ("TimeUS", "I", "MagX", "MagY", "MagZ", "OfsX", "OfsY", "OfsZ",
                "MOX", "MOY", "MOZ")}
PARSED = ("PARM", "MSG")          # unpacked message by message (few)
_NP = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "f": "<f4",
       "d": "<f8", "q": "<i8", "Q": "<u8", "c": "<i2", "C": "<u2", "e": "<i4", "E": "<u4",
       "L": "<i4", "M": "i1", "g": "<f2"}


def _layout(fmt, names) -> list[tuple[str, int, np.dtype, float | None]]:
    """(column, byte offset in the message, dtype, pymavlink multiplier) of the columns
    ``names`` of a pymavlink ``DFFormat`` that it has."""
    out, off = [], 3
    for col, ch, mult in zip(fmt.columns, fmt.msg_fmts, fmt.msg_mults):
        size = struct.calcsize("<" + struct_char(ch))
        if col in names and ch in _NP:
            out.append((col, off, np.dtype(_NP[ch]), mult))
        off += size
    return out


def struct_char(ch: str) -> str:
    from pymavlink.DFReader import FORMAT_TO_STRUCT

    return FORMAT_TO_STRUCT[ch][0]


class _Walker:
    """The messages of a DataFlash log, walked without a Python step per message (see
    the module's docstring)."""

    def __init__(self, f, size: int, path):
        from pymavlink.DFReader import DFFormat

        self.size, self.path = size, path
        self.win = FileWindow(f, size, WINDOW, 512)
        self.L = np.zeros(256, np.int64)                  # type -> message length
        self.L[FMT_TYPE] = FMT_LEN
        self.formats = {FMT_TYPE: DFFormat(FMT_TYPE, "FMT", FMT_LEN, "BBnNZ",
                                           "Type,Length,Name,Format,Columns")}
        self.layouts: dict[int, list] = {}                # bulk type -> its columns
        self.columns: dict[tuple[int, int], Columns] = {}  # (type, instance) -> columns
        self.parsed: dict[str, list] = {n: [] for n in PARSED}
        self.skips: list[list[int]] = []                  # [start, bytes] of skipped runs
        self.cut = None                                   # a message cut by the file's end
        self.last_end = 0                                 # end of the last whole message
        self._cmp = np.empty(WINDOW, bool)

    def _candidates(self, a: int, b: int):
        """Headers of known types starting in [a, b), chained: (cand, end, stops)."""
        w = self.win
        lo, hi = a - w.base, min(b, self.size - 2) - w.base
        if hi <= lo:
            z = np.zeros(0, np.int64)
            return z, z, z
        m = np.equal(w.buf[lo:hi], 0xA3, out=self._cmp[:hi - lo])
        m &= w.buf[lo + 1:hi + 1] == 0x95
        rel = np.flatnonzero(m) + lo
        length = self.L[w.buf[rel + 2]]
        ok = length > 0
        cand = rel[ok] + w.base
        end = cand + length[ok]
        nxt = np.zeros(len(cand), bool)
        if len(cand) > 1:
            nxt[:-1] = cand[1:] == end[:-1]
        stops = np.flatnonzero(~nxt)
        return cand, end, stops            # a chain through i ends at the first stop >= i

    def _fmt(self, pos: int) -> bool:
        """Parse the FMT message at ``pos``; True when it defines a new type."""
        from pymavlink.DFReader import DFFormat, null_term

        r = pos - self.win.base
        body = bytes(self.win.buf[r + 3:r + FMT_LEN])
        ftype, length, name, fmt, cols = struct.unpack(self.formats[FMT_TYPE].msg_struct, body)
        try:
            f = DFFormat(ftype, null_term(name), length, null_term(fmt), null_term(cols),
                         oldfmt=self.formats.get(ftype))
        except Exception:
            return False                   # pymavlink skips an FMT it cannot use, too
        if ftype == FMT_TYPE:
            return False
        old = self.formats.get(ftype)
        if old is not None and old.len != length:
            raise LogError(f"{self.path}: FMT redefines message type {ftype} ({f.name}) with "
                           f"length {length} instead of {old.len}; the log's format table is "
                           "damaged")
        self.formats[ftype] = f
        if f.name in BULK:
            if struct.calcsize(f.msg_struct) + 3 != length:
                raise LogError(f"{self.path}: FMT of {f.name} says {length} bytes, its format "
                               f"'{f.format}' {struct.calcsize(f.msg_struct) + 3}; the log's "
                               "format table is damaged")
            self.layouts[ftype] = _layout(f, BULK[f.name])
        new = self.L[ftype] == 0
        self.L[ftype] = length
        return bool(new)

    def _take(self, positions: np.ndarray) -> None:
        """The bulk columns, PARM and MSG of the whole messages at ``positions``."""
        from pymavlink.DFReader import null_term

        w = self.win
        rel = positions - w.base
        types = w.buf[rel + 2]
        for t, cols in self.layouts.items():
            p = rel[types == t]
            if not len(p):
                continue
            inst_col = next((c for c in cols if c[0] == "I"), None)
            inst = w.view(inst_col[2])[p + inst_col[1]] if inst_col else np.zeros(len(p), int)
            which = np.unique(inst)
            for i in which:
                q = p[inst == i] if len(which) > 1 else p
                key = (t, int(i))
                if key not in self.columns:
                    self.columns[key] = Columns([(c, dt) for c, _, dt, _ in cols],
                                                self.size // int(self.L[t]) + 1)
                self.columns[key].gather({c: w.view(dt)[off:] for c, off, dt, _ in cols}, q)
        for name in PARSED:
            t = next((k for k, f in self.formats.items() if f.name == name), None)
            if t is None:
                continue
            fmt = self.formats[t]
            for r in rel[types == t]:
                v = struct.unpack(fmt.msg_struct, bytes(w.buf[r + 3:r + fmt.len]))
                self.parsed[name].append({c: (null_term(x) if isinstance(x, bytes) else x)
                                          for c, x in zip(fmt.columns, v)})

    def _skip(self, pos: int, cand: np.ndarray, b: int) -> int:
        """Bytes at ``pos`` that are no message of a known type: on to the next header of
        a known type (pymavlink's DFReader skips the same bytes); returns where."""
        k = int(np.searchsorted(cand, pos + 1))
        nxt = int(cand[k]) if k < len(cand) else b
        if self.skips and self.skips[-1][0] + self.skips[-1][1] == pos:
            self.skips[-1][1] += nxt - pos
        else:
            self.skips.append([pos, nxt - pos])
        return nxt

    def run(self) -> None:
        size, pos = self.size, 0
        while pos + 3 <= size and self.cut is None:
            b = self.win.load(pos)
            cand, end, stops = self._candidates(pos, b)
            taken = []
            reload = False
            while pos < b and pos + 3 <= size and not reload:
                i = int(np.searchsorted(cand, pos))
                if i < len(cand) and cand[i] == pos:       # a chain of whole messages
                    j = int(stops[np.searchsorted(stops, i)])
                    if end[j] > size:
                        self.cut = int(cand[j])
                        j -= 1
                    if j >= i:
                        chain = cand[i:j + 1]
                        taken.append(chain)
                        pos = self.last_end = int(end[j])
                        fmts = chain[self.win.buf[chain - self.win.base + 2] == FMT_TYPE]
                        for q in fmts:      # new types: find the headers again from here
                            reload |= self._fmt(int(q))
                    if self.cut is not None:
                        break
                    continue
                r = pos - self.win.base
                t = int(self.win.buf[r + 2])
                if self.win.buf[r] == 0xA3 and self.win.buf[r + 1] == 0x95 and self.L[t]:
                    # a type that became known after this window's headers were found
                    if pos + self.L[t] > size:
                        self.cut = pos
                        break
                    taken.append(np.array([pos], np.int64))
                    pos = self.last_end = pos + int(self.L[t])
                    reload = True
                    if t == FMT_TYPE:
                        self._fmt(pos - FMT_LEN)
                    continue
                pos = self._skip(pos, cand, b)
            if taken:
                self._take(np.concatenate(taken))
        if pos < size and self.cut is None:                 # < 3 bytes left: no message
            if self.skips and sum(self.skips[-1]) == pos:
                self.skips[-1][1] += size - pos
            else:
                self.skips.append([pos, size - pos])
        self.win.close()

    def bulk(self, name: str) -> dict[int, dict[str, np.ndarray]]:
        """instance -> columns of the bulk message ``name`` (pymavlink's multipliers
        applied, as float64, where a column has one)."""
        out = {}
        for (t, inst), c in sorted(self.columns.items()):
            if self.formats[t].name != name:
                continue
            cols = c.result()
            for col, _, _, mult in self.layouts[t]:
                if mult is not None:
                    cols[col] = cols[col] * mult
            out[inst] = cols
        return out


def read_messages(path: str | Path) -> _Walker:
    """Walk a DataFlash log: the walker's formats, bulk columns, parsed PARM/MSG, skipped
    bytes and end (the readers' and the cross-check test's view of the file)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb", buffering=0) as f:
        w = _Walker(f, size, path)
        w.run()
    return w


def _params(parm: list[dict]) -> tuple[dict, list[tuple[int, str, float]]]:
    """(first value of each parameter, every PARM as (time, name, value))."""
    first: dict = {}
    history = []
    for m in parm:
        history.append((int(m["TimeUS"]), m["Name"], float(m["Value"])))
        first.setdefault(m["Name"], float(m["Value"]))
    return first, history


def read_dataflash(path: str | Path, allow_corrected: bool = False) -> FlightLog:
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(2)
    if head != DF_MAGIC:
        raise LogError(f"{path}: not a DataFlash log (no 0xA3 0x95 message header); ArduPilot "
                       "binary logs are the .bin files from the SD card's APM/LOGS folder")
    w = read_messages(path)
    size = w.size
    topics = sorted(f.name for f in w.formats.values())
    first, history = _params(w.parsed["PARM"])
    texts = [str(m["Message"]) for m in w.parsed["MSG"]]
    params = {k: v for k, v in first.items() if PARAM_PATTERN.match(k)}
    imu, mag = w.bulk("IMU"), w.bulk("MAG")
    warnings: list[str] = []
    if not imu and not mag:
        raise LogError(f"{path}: no IMU or MAG messages; the log has "
                       f"{', '.join(topics[:40]) or 'no messages'}"
                       + (" ..." if len(topics) > 40 else "") + " (LOG_BITMASK must include IMU)")
    t_all = [c["TimeUS"] for c in (*imu.values(), *mag.values())]
    t0 = int(min(int(t.min()) for t in t_all))
    complete, stopped_at, reason = True, None, None
    last = max(int(t.max()) for t in t_all)
    trailing = bool(w.skips) and sum(w.skips[-1]) == size
    inside = w.skips[:-1] if trailing else w.skips
    if w.cut is not None or trailing:
        complete = False
        stopped_at = f"byte {w.last_end} of {size} (log time {(last - t0) / 1e6:.3f} s)"
        reason = ("file truncated: the last message is incomplete (everything before it is "
                  "kept)" if w.cut is not None else "unreadable bytes after the last message")
    elif inside:
        complete = False
        stopped_at = "corrupt data inside the log"
        reason = (f"{len(inside)} corrupt byte position(s) ({sum(n for _, n in inside)} bytes) "
                  "skipped to the next message header, as pymavlink's DFReader does (the "
                  "damaged messages are lost, the rest is kept)")
    streams: dict[str, list[SensorStream]] = {}
    undone_all: list[str] = []
    for i, c in imu.items():
        sfx = "" if i == 0 else str(i + 1)
        gyro, accel, done = imu_undo(first, i)
        undone_all += [f"IMU[{i}]: {d}" for d in done]
        t, T = as_int64(c["TimeUS"]), c["T"]
        for sensor, fn, names, idname in (
                ("gyro", gyro, ("GyrX", "GyrY", "GyrZ"), f"INS_GYR{sfx}_ID"),
                ("accel", accel, ("AccX", "AccY", "AccZ"), f"INS_ACC{sfx}_ID")):
            dev = int(first[idname]) if idname in first else None
            streams.setdefault(sensor, []).append(SensorStream(
                sensor, i, t, t0, _imu_values(fn, [c[n] for n in names], T), T, dev,
                f"IMU[{i}]", False, None,
                [f"IMU[{i}] corrections undone: {', '.join(done) or 'none active'}"]))
    for i, c in mag.items():
        undo, done = mag_undo(first, i)
        undone_all += [f"MAG[{i}]: {d}" for d in done]
        sfx = "" if i == 0 else str(i + 1)
        dev = first.get(f"COMPASS_DEV_ID{sfx}")
        ext_name = "COMPASS_EXTERNAL" if i == 0 else f"COMPASS_EXTERN{i + 1}"
        mot = [c[n] for n in ("MOX", "MOY", "MOZ")] if "MOX" in c else None
        streams.setdefault("mag", []).append(SensorStream(
            "mag", i, as_int64(c["TimeUS"]), t0,
            _mag_values(undo, [c[n] for n in ("MagX", "MagY", "MagZ")],
                        [c[n] for n in ("OfsX", "OfsY", "OfsZ")], mot),
            np.broadcast_to(np.float32(np.nan), (len(c["TimeUS"]),)), int(dev) if dev else None,
            f"MAG[{i}]", False, bool(first.get(ext_name, 0)) if ext_name in first else None,
            [f"MAG[{i}] corrections undone: {', '.join(done)}"]))
    changed = _changed_later(history, t0)
    ids_changed = [c for c in changed if "_ID" in c]
    if ids_changed:
        raise LogError(f"{path}: sensor device ids change during the log ({'; '.join(ids_changed)})"
                       ": it mixes two boards or sensor sets; split the log")
    if changed:
        warnings.append("calibration parameters change during the log (" + "; ".join(changed)
                        + "): corrections were undone with the first values; samples after the "
                        "change are off by the difference")
    if undone_all:
        warnings.append("ArduPilot logs corrected data; undone from the logged parameters "
                        "(as tempcal_IMU.py does for INS_TCAL): " + "; ".join(undone_all))
    version = next((t for t in texts if re.match(r"^(Ardu\w+|APM:\w+|Blimp|AP_Periph)\b", t)),
                   None)
    board = next((t for t in texts if re.match(r"^\S+ [0-9A-F]{8} [0-9A-F]{8} [0-9A-F]{8}$", t)),
                 None)
    return FlightLog(str(path), "dataflash", "ArduPilot",
                     {k: v for k, v in {"version": version, "board": board}.items() if v},
                     params, streams, topics,
                     board.split(" ", 1)[1].replace(" ", "") if board else None,
                     complete, stopped_at, reason, warnings)


def _imu_values(fn, xyz: list[np.ndarray], T: np.ndarray):
    """``values`` of an IMU sensor: the logged columns, ArduPilot's corrections undone."""
    return lambda rows: fn(stack_columns(xyz, rows), np.asarray(T[rows], np.float64))


def _mag_values(undo, mag: list[np.ndarray], ofs: list[np.ndarray], mot):
    """``values`` of a compass in µT: the logged MAG field, its corrections undone."""
    def values(rows):
        m = stack_columns(mag, rows)
        o = stack_columns(mot, rows) if mot is not None else np.zeros_like(m)
        return undo(m, stack_columns(ofs, rows), o) * MGAUSS_TO_UT
    return values


READERS[".bin"] = read_dataflash
