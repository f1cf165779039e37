"""PX4 ULog (``.ulg``) reader, with pyulog.

Raw sensor data in PX4 logs: the ``sensor_gyro``, ``sensor_accel`` and
``sensor_mag`` topics (one multi-instance per physical sensor, each with
``device_id`` and ``temperature``) are published by the drivers before the
calibration (``CAL_*`` offsets/scales, board rotation) and the thermal
compensation (``TC_*``) are applied; those are applied downstream, in
``vehicle_imu`` / ``vehicle_angular_velocity`` / ``vehicle_acceleration`` /
``sensor_combined`` / ``vehicle_magnetometer``, which are therefore corrected
data.  Units: gyro rad/s, accel m/s², mag gauss (converted here to µT,
1 G = 100 µT).  The driver's own rotation (``CAL_*_ROT`` of external sensors)
is applied before publishing ``sensor_*`` in PX4 ≥ 1.11 drivers.

A log without ``sensor_*`` topics but with corrected ones is refused unless
``allow_corrected`` (then ``sensor_combined`` and ``vehicle_magnetometer`` are
read, marked corrected, temperature from ``vehicle_imu_status`` when present).
"""
from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np

from . import (READERS, Columns, FileWindow, FlightLog, LogError, SensorStream, as_int64,
               scaled)

RAW_TOPICS = {"gyro": "sensor_gyro", "accel": "sensor_accel", "mag": "sensor_mag"}
CORRECTED_TOPICS = ("sensor_combined", "vehicle_imu", "vehicle_angular_velocity",
                    "vehicle_acceleration", "vehicle_magnetometer")
GAUSS_TO_UT = 100.0
PARAM_PATTERN = re.compile(r"^(CAL_(ACC|GYRO|MAG)\d|CAL_(ACC|GYRO|MAG)_PRIME|TC_|SENS_BOARD_)")
ULOG_MAGIC = b"ULog\x01\x12\x35"


def px4_version(info: dict) -> str | None:
    """'v1.11.2' from ver_sw_release (0xAABBCCTT: major, minor, patch, type)."""
    rel = info.get("ver_sw_release")
    if not rel:
        return None
    rel = int(rel)
    major, minor, patch, typ = (rel >> 24) & 0xFF, (rel >> 16) & 0xFF, (rel >> 8) & 0xFF, rel & 0xFF
    kind = {255: "", 192: "-rc", 128: "-beta", 64: "-alpha", 0: "-dev"}.get(typ, f"-{typ}")
    return f"v{major}.{minor}.{patch}{kind}"


class _Data:
    """One topic instance's data (the part of pyulog's ``Data`` the reader uses)."""

    def __init__(self, name: str, multi_id: int, data: dict):
        self.name, self.multi_id, self.data = name, multi_id, data


class _Dropout:
    def __init__(self, duration: int):
        self.duration = duration


# message types of a ULog (PX4 docs, "ULog File Format")
_KNOWN_TYPES = frozenset(b"BFIMPQALCSROD")
WINDOW = 1 << 21           # bytes of the file scanned at a time (cache-sized, reused buffers)
# the fields of a sensor topic that a SensorStream needs (x y z and the vector fields are
# gathered as one (n, 3) block each)
KEEP_FIELDS = ("timestamp", "timestamp_sample", "device_id", "temperature", "is_external",
               "accelerometer_timestamp_relative", "temperature_accel")
VECTORS = {"xyz": ("x", "y", "z"), "gyro_rad": tuple(f"gyro_rad[{k}]" for k in range(3)),
           "accelerometer_m_s2": tuple(f"accelerometer_m_s2[{k}]" for k in range(3)),
           "magnetometer_ga": tuple(f"magnetometer_ga[{k}]" for k in range(3))}


def _header(path: Path):
    """pyulog's parse of the definitions section: formats, info, initial parameters, flags."""
    from pyulog import ULog

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return ULog(str(path), None, disable_str_exceptions=True, parse_header_only=True)
    except Exception as exc:   # pyulog raises its own and struct/index errors on bad files
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise LogError(f"{path}: not a readable ULog ({msg}); check that this is a PX4 .ulg "
                       "file") from None


def _fields(dtype: np.dtype) -> list[tuple[str, int, np.dtype]]:
    """(name, byte offset, dtype) of the fields of a topic record the reader keeps;
    ``timestamp`` only where there is no ``timestamp_sample``."""
    names = dtype.names
    out = []
    for name in KEEP_FIELDS:
        if name in names and not (name == "timestamp" and "timestamp_sample" in names):
            out.append((name, dtype.fields[name][1], dtype.fields[name][0]))
    for vec, parts in VECTORS.items():
        if all(p in names for p in parts):
            offs = [dtype.fields[p][1] for p in parts]
            dt = dtype.fields[parts[0]][0]
            if all(dtype.fields[p][0] == dt for p in parts) and \
                    offs == [offs[0] + k * dt.itemsize for k in range(3)]:
                out.append((vec, offs[0], np.dtype((dt, 3))))
            else:
                out += [(p, dtype.fields[p][1], dtype.fields[p][0]) for p in parts]
    return out


class _Walker:
    """The data section of a ULog, walked message by message without a Python step per
    message.

    In each window of the file (:class:`FileWindow`) the candidate data messages
    (type byte 'D', a subscribed msg_id, the size that msg_id's data messages have)
    are found with numpy and chained where each one's end is the next one's start;
    the walk steps in Python only where a chain breaks (other message types, the
    first data message of a subscription, a candidate that is payload bytes of
    another message), so every message taken is one the walk reached: nothing is
    guessed.  Subscriptions are parsed with pyulog's ``_MessageAddLogged`` (its
    record layouts); the fields the samples need are gathered from the window with
    one strided view per field.
    """

    def __init__(self, f, size: int, head, wanted: set[str]):
        self.size, self.head, self.wanted = size, head, wanted
        self.win = FileWindow(f, size, WINDOW, 65536 + 8)
        self.subs: dict[int, object] = {}
        self.dsize = np.full(65536, -1, np.int64)   # subscribed msg_id -> its data size
        self.fields: dict[int, list] = {}           # wanted msg_id -> [(name, offset, dtype)]
        self.columns: dict[int, Columns] = {}
        self.dropouts: list = []
        self.last_us = 0
        self.cut = None
        self._cmp = np.empty(WINDOW, bool)

    def _candidates(self, a: int, b: int):
        """Chained candidate data messages starting in [a, b): (cand, end, stops), file
        offsets."""
        w = self.win
        hi = min(b + 2, self.size - 3) - w.base   # type byte at p + 2, msg_id up to p + 4
        lo = a + 2 - w.base
        if hi <= lo:
            z = np.zeros(0, np.int64)
            return z, z, z
        m = np.equal(w.buf[lo:hi], 0x44, out=self._cmp[:hi - lo])
        rel = np.flatnonzero(m) + (lo - 2)
        size = w.u16[rel]
        # a subscribed msg_id with the size its data messages have (learnt from the first
        # one, which the walk steps to)
        ok = size == self.dsize[w.u16[rel + 3]]
        cand = rel[ok] + w.base
        end = cand + 3 + size[ok]
        nxt = np.zeros(len(cand), bool)            # chained: the next starts where this ends
        if len(cand) > 1:
            nxt[:-1] = cand[1:] == end[:-1]
        stops = np.flatnonzero(~nxt)
        return cand, end, stops            # a chain through i ends at the first stop >= i

    def _step(self, pos: int):
        """One message the chains did not cover: parse it.  Returns its end, -1 for the
        first data message of a subscription (taken; the candidates are found again),
        or None (cut at the end of the file); raises _Resync for bytes only pyulog can
        read."""
        buf, r = self.win.buf, pos - self.win.base
        typ = int(buf[r + 2])
        end = pos + 3 + int(self.win.u16[r])
        if end > self.size:
            self.cut = pos
            return None
        if typ == 68:                                      # 'D' outside a chain
            if end - pos - 3 < 2:
                _resync()
            mid = int(self.win.u16[r + 3])
            if mid in self.subs:
                if self.dsize[mid] >= 0 or end - pos - 5 < self.subs[mid].dtype.itemsize:
                    _resync()    # sizes vary, or short of the format: pyulog decides
                self.dsize[mid] = end - pos - 3
                return -1
        elif typ == 65:                                    # 'A' subscription
            from pyulog import ULog

            raw = bytes(buf[r:r + end - pos])
            hdr = ULog._MessageHeader()
            hdr.initialize(raw[:3])
            try:
                a = ULog._MessageAddLogged(raw[3:], hdr, self.head.message_formats)
            except Exception:
                _resync()
            self.subs[a.msg_id] = a
            if a.message_name in self.wanted:
                self.fields[a.msg_id] = _fields(a.dtype)
        elif typ == 79:                                    # 'O' dropout
            self.dropouts.append(_Dropout(int(self.win.u16[r + 3])))
        elif typ not in _KNOWN_TYPES:
            _resync()
        return end

    def _take(self, positions: np.ndarray) -> None:
        """Gather the kept fields of the data messages at ``positions`` (file offsets)."""
        if not len(positions) or not self.fields:
            return
        w = self.win
        rel = positions - w.base
        ids = w.u16[rel + 3]
        for mid, fields in self.fields.items():
            p = rel[ids == mid]
            if not len(p):
                continue
            if mid not in self.columns:
                self.columns[mid] = Columns([(n, dt) for n, _, dt in fields],
                                            self.size // (int(self.dsize[mid]) + 3) + 1)
            p = p + 5
            self.columns[mid].gather({n: w.view(dt)[off:] for n, off, dt in fields}, p)
            a = self.subs[mid]
            if a.timestamp_idx >= 0:
                self.last_us = max(self.last_us, int(w.view(np.dtype("<u8"))[
                    int(p[-1]) + a.timestamp_offset]))

    def run(self, pos: int = 16) -> int:
        size = self.size
        while pos + 3 <= size and self.cut is None:
            b = self.win.load(pos)
            cand, end, stops = self._candidates(pos, b)
            taken = []
            while pos < b and pos + 3 <= size:
                i = int(np.searchsorted(cand, pos))
                if i < len(cand) and cand[i] == pos:       # a chain of data messages
                    j = int(stops[np.searchsorted(stops, i)])
                    if end[j] > size:                       # the last one is cut
                        taken.append(cand[i:j])
                        self.cut = int(cand[j])
                        break
                    taken.append(cand[i:j + 1])
                    pos = int(end[j])
                    continue
                nxt = self._step(pos)
                if nxt is None:
                    break
                if nxt == -1:          # data of a msg_id newly known: new candidates
                    taken.append(np.array([pos], np.int64))
                    pos += 3 + int(self.win.u16[pos - self.win.base])
                    break
                pos = nxt
            if taken:
                self._take(np.concatenate(taken))
        self.win.close()
        return int(pos)

    def data(self) -> list:
        return [_Data(self.subs[mid].message_name, self.subs[mid].multi_id, c.result())
                for mid, c in sorted(self.columns.items())]


class _Resync(Exception):
    """The data section needs pyulog's resynchronising parser."""


def _resync():
    raise _Resync


def _read_data(path: Path, head, wanted: set[str]):
    """The data section read by :class:`_Walker`.  Returns (data_list, topics, dropouts,
    complete, stopped_at, reason), or None when the file needs pyulog's
    resynchronising parser (corrupt bytes)."""
    size = path.stat().st_size
    with open(path, "rb", buffering=0) as f:
        w = _Walker(f, size, head, wanted)
        try:
            pos = w.run()
        except _Resync:
            return None
        finally:
            w.win.close()
    data_list = w.data()
    topics = sorted({a.message_name for a in w.subs.values()})
    if w.cut is None and pos == size:
        return data_list, topics, w.dropouts, True, None, None
    t = (w.last_us - head.start_timestamp) / 1e6 if w.last_us else 0.0
    return (data_list, topics, w.dropouts, False,
            f"byte {w.cut if w.cut is not None else pos} of {size} (log time {t:.3f} s)",
            "file truncated: the last message is incomplete (everything before it is kept)")


def _read_pyulog(path: Path, wanted: set[str]):
    """The whole file with pyulog's own parser, which resynchronises after corrupt bytes."""
    from pyulog import ULog

    with contextlib.redirect_stdout(io.StringIO()):
        u = ULog(str(path), sorted(wanted), disable_str_exceptions=True)
        everything = ULog(str(path), [], disable_str_exceptions=True)
    topics = sorted({s.message_name for s in everything._subscriptions.values()}
                    | {d.name for d in u.data_list})
    data_list = [_Data(d.name, d.multi_id, d.data) for d in u.data_list]
    bad = bool(u.file_corruption)
    return (data_list, topics, list(u.dropouts), not bad,
            "corrupt data inside the log" if bad else None,
            "corrupt bytes: pyulog skipped to the next sync marker (the damaged messages are "
            "lost, the rest is kept)" if bad else None)


def _vector(data: dict, vec: str) -> np.ndarray:
    """The (n, 3) block ``vec`` (gathered as one, or stacked from pyulog's columns)."""
    if vec in data:
        return data[vec]
    return np.stack([data[c] for c in VECTORS[vec]], axis=1)


def _stream(d, sensor: str, t0: int, corrected: bool) -> SensorStream | None:
    data = d.data
    ts_field = "timestamp_sample" if "timestamp_sample" in data else "timestamp"
    t = as_int64(data[ts_field])
    if not len(t):
        return None
    has_xyz = "xyz" in data or "x" in data
    if sensor == "mag":
        values = scaled(_vector(data, "xyz" if has_xyz else "magnetometer_ga"), GAUSS_TO_UT)
    elif has_xyz:
        values = scaled(_vector(data, "xyz"))
    else:
        values = scaled(_vector(data, "gyro_rad" if sensor == "gyro" else "accelerometer_m_s2"))
        if sensor == "accel" and "accelerometer_timestamp_relative" in data:
            t = t + data["accelerometer_timestamp_relative"].astype(np.int64)
    temp = data["temperature"] if "temperature" in data else np.full(len(t), np.nan)
    notes = []
    dev = None
    if "device_id" in data:
        ids = data["device_id"]
        dev = int(ids[0])
        other = ids != ids[0]
        if other.any():
            change = int(np.argmax(other))
            raise LogError(f"{d.name}[{d.multi_id}] changes device_id from {dev} to "
                           f"{int(ids[change])} at log time "
                           f"{(t[change] - t0) / 1e6:.3f} s: the log mixes two boards/sensors "
                           "in one instance; split the log or choose another --instance")
    ext = None
    if "is_external" in data:
        ext = bool(data["is_external"][0])
    return SensorStream(sensor, int(d.multi_id), t, t0, values, temp, dev,
                        f"{d.name}[{d.multi_id}]", corrected, ext, notes)


def read_ulog(path: str | Path, allow_corrected: bool = False) -> FlightLog:
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:7] != ULOG_MAGIC:
        raise LogError(f"{path}: not a ULog file (no 'ULog' header); PX4 logs are .ulg files "
                       "from the SD card's log/ folder")
    head = _header(path)
    info = dict(head.msg_info_dict)
    params = {k: (float(v) if isinstance(v, float) else int(v))
              for k, v in head.initial_parameters.items() if PARAM_PATTERN.match(k)}
    t0 = int(head.start_timestamp)
    wanted = set(RAW_TOPICS.values()) | set(CORRECTED_TOPICS) | {"vehicle_imu_status"}
    got = None if head.has_data_appended else _read_data(path, head, wanted)
    if got is None:
        got = _read_pyulog(path, wanted)
    data_list, topics, dropouts, complete, stopped_at, reason = got
    streams: dict[str, list[SensorStream]] = {}
    by_name: dict[str, list] = {}
    for d in data_list:
        by_name.setdefault(d.name, []).append(d)
    raw = {s: by_name.get(topic, []) for s, topic in RAW_TOPICS.items()}
    warnings: list[str] = []
    corrected_present = sorted(n for n in CORRECTED_TOPICS if n in by_name)
    if any(raw.values()):
        for sensor, ds in raw.items():
            for d in sorted(ds, key=lambda d: d.multi_id):
                s = _stream(d, sensor, t0, corrected=False)
                if s is not None:
                    streams.setdefault(sensor, []).append(s)
        en = {k: params.get(f"TC_{k}_ENABLE") for k in ("G", "A", "M")}
        if any(en.values()):
            warnings.append("thermal compensation was enabled (" + ", ".join(
                f"TC_{k}_ENABLE={v}" for k, v in en.items() if v) + "): it applies downstream "
                "of the sensor_* topics read here, which are raw; the fit is not affected")
    elif corrected_present:
        if not allow_corrected:
            raise LogError(f"{path}: only corrected topics ({', '.join(corrected_present)}; "
                           "calibration and thermal compensation already applied), no raw "
                           "sensor_gyro/sensor_accel/sensor_mag; log them (SDLOG_PROFILE "
                           "'thermal calibration' or 'sensor comparison') or pass "
                           "--allow-corrected to ingest the corrected data anyway")
        streams = _corrected_streams(by_name, t0)
        warnings.append("CORRECTED data: sensor_combined / vehicle_magnetometer already have "
                        "PX4's calibration (CAL_*) and thermal compensation (TC_*) applied; a "
                        "fit of it characterises the residual, not the sensor")
    if dropouts:
        lost = sum(int(x.duration) for x in dropouts)
        warnings.append(f"{len(dropouts)} logger dropouts ({lost} ms of data not written)")
    firmware = {"px4_version": px4_version(info), "ver_sw": info.get("ver_sw"),
                "ver_sw_branch": info.get("ver_sw_branch"), "ver_hw": info.get("ver_hw"),
                "sys_name": info.get("sys_name")}
    return FlightLog(str(path), "ulog", "PX4", {k: v for k, v in firmware.items() if v},
                     params, streams, topics, info.get("sys_uuid") or None, complete,
                     stopped_at, reason, warnings)


def _corrected_streams(by_name: dict, t0: int) -> dict[str, list[SensorStream]]:
    out: dict[str, list[SensorStream]] = {}
    temp = None
    for d in by_name.get("vehicle_imu_status", [])[:1]:
        if "temperature_accel" in d.data:
            ts = d.data["timestamp" if "timestamp" in d.data else "timestamp_sample"]
            temp = ((ts.astype(np.int64) - t0) / 1e6,
                    d.data["temperature_accel"].astype(float))
    for d in by_name.get("sensor_combined", [])[:1]:
        for sensor in ("gyro", "accel"):
            s = _stream(d, sensor, t0, corrected=True)
            if s is not None:
                if temp is not None:
                    s.temp_c = np.interp(s.time_s, *temp)
                s.source = f"sensor_combined ({sensor})"
                out.setdefault(sensor, []).append(s)
    for d in by_name.get("vehicle_magnetometer", []):
        s = _stream(d, "mag", t0, corrected=True)
        if s is not None:
            if temp is not None:
                s.temp_c = np.interp(s.time_s, *temp)
            out.setdefault("mag", []).append(s)
    return out


READERS[".ulg"] = read_ulog
