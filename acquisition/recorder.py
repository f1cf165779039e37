"""Record thermocal units from any python-can interface.

A rig configuration (YAML, see ``docs/rig-example.yaml``) names the python-can
``interface`` and ``channel`` (socketcan, pcan, kvaser, vector, virtual, ...),
the node id -> unit serial map and the recording options.  The recorder writes
into its output folder::

    raw.blf | raw.asc        every frame as received (python-can writer), flushed each second
    chunks/chunk-NNNNNN.parquet   decoded samples, one chunk per flush (<= 1 s); every
                                  ``compact_every`` chunks are merged into seg-AAAAAA-BBBBBB.parquet
    samples/<unit_id>.parquet     final per-unit tables in the samples contract (on stop)
    events.jsonl                  start/stop, sequence gaps, error frames, bus-off, silent units
    status.json                   latest status (rewritten each second)
    recording.json                summary written on stop

Decoded samples follow ``acquisition/samples.py``: one row per IMU sample
(an IMU_GYRO frame paired with the IMU_ACCEL frame of the same ``seq``),
``time_s`` from the first frame of the recording.  The slower channels are
interpolated linearly to each IMU sample's time between the frames before and
after it (frames at most ``interp_max_gap_s`` apart; otherwise the last value
is held).  ``mag_age_s`` / ``temp_age_s`` is the time since the frame before;
``mag_held_s`` / ``temp_held_s`` the residual timing error: 0 where
interpolated, the hold time where held (summarised per unit by
:meth:`SampleAssembler.timing`); ``seq`` and ``status`` (OR of the
gyro and accel status bytes) are carried as extra columns.  Rows before a
unit's first magnetometer and temperature frames are dropped.

Crash safety: chunks are written to a temporary name and renamed, at least
once per ``flush_interval_s`` (<= 1 s), so a ``kill -9`` loses at most the last
second; :func:`read_recording` reads a folder whether or not the recorder
stopped cleanly and :func:`finalize_recording` merges the chunks of a crashed
run into ``samples/``.

Python API (used by the chamber sweep runner)::

    from thermocal.acquisition.recorder import Recorder, load_rig

    rig = load_rig("rig.yaml")            # or a dict with the same keys
    with Recorder(rig, "out/run1") as rec:    # start() on enter, stop() on exit
        ...
        st = rec.status()   # {unit_id: {"temp_c", "accel", "rows", "gaps", "lost_frames",
                            #            "silent", "last_time_s", "frames", "node", ...}}
        rec.summary()       # {"running", "error", "time_s", "received_frames",
                            #  "received_time_s", "frames", "error_frames",
                            #  "bus_errors", "bus_reopens", "units": rec.status()}
        rec.mark("setpoint", chamber_c=40.0)   # an event in events.jsonl at the current time_s
    summary = rec.stop()    # idempotent; the final summary() plus output paths

    # simulated units (thermocal.acquisition.sim) are recorded by the same code: a bus
    # factory opens the bus and, as a finite source, starts and stops the units:
    rec = Recorder(rig, "out/sim", bus_factory=SimulatedRig(rig))   # rig with a simulate: section

``bus_factory(rig)`` opens the bus (default :func:`open_bus`; called again to
reopen it after a bus error).  A factory that is also a finite source of frames
(the simulated rig's ``SimulatedRig``) may have ``start()`` — called once the
recorder listens —, ``done`` (True when it has sent everything: the recorder
then stops waiting and flags nobody silent) and ``stop()``.  This module never
imports the simulated rig: a rig file's ``simulate:`` section is only checked
here and run by the caller (``thermocal acquire``).

``Recorder.start()`` raises ValueError before recording if the output folder
cannot be written or has less than ``min_free_mb`` free.  A write error or free
space below ``min_free_mb / 2`` during the run stops it cleanly: ``summary()
["error"]`` says why and everything flushed so far is kept.  Error frames are
counted; a bus that raises or reports bus-off is shut down and reopened with
back-off.  A unit that sends nothing for ``silent_after_s`` (default 1 s) is
flagged silent within 2 s (status and an event).
"""
from __future__ import annotations

import contextlib
import copy
import difflib
import errno
import json
import logging
import math
import os
import re
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from thermocal.acquisition.unit_ids import check_unit_id, unit_filename, unit_from_filename
from thermocal.acquisition.can_codec import (ACCEL, GYRO, MAG, MAX_NODES, NODE_MASK, TEMP, CanCodec,
                                   CodecError, messages_to_arrays)
from thermocal.acquisition.samples import (SENSORS, atomic_output, read_yaml_file, to_arrow, validate_samples,
                                 write_json_atomic)

LOG = logging.getLogger(__name__)

CHANNELS = {"gyro": GYRO, "accel": ACCEL, "mag": MAG, "temp": TEMP}
CHANNEL_COLUMNS = {GYRO: SENSORS["gyro"], ACCEL: SENSORS["accel"], MAG: SENSORS["mag"],
                   TEMP: ["temp_c"]}
SAMPLE_COLUMNS = (["time_s", "unit_id", "temp_c"] + SENSORS["gyro"] + SENSORS["accel"]
                  + SENSORS["mag"] + ["seq", "status", "mag_age_s", "temp_age_s",
                                      "mag_held_s", "temp_held_s"])
RAW_LOG_FORMATS = ("blf", "asc", "none")
# sections of a shared rig file that belong to other tools (chamber sweep runner)
FOREIGN_SECTIONS = {"rig", "name", "chamber", "safety", "operator", "virtual", "profile", "notes"}
_CHUNK_RE = re.compile(r"^(?:chunk-(\d{6})|seg-(\d{6})-(\d{6}))\.parquet$")


def _blf_safe(msg):
    """BLF stores the channel as uint16, taken from a channel name's trailing digits:
    a name like "sim-12345678" would overflow it, so such frames go to channel 1."""
    from can.util import channel2int

    ch = channel2int(msg.channel)
    if ch is not None and not 0 <= ch < 0xFFFF:
        msg = copy.copy(msg)
        msg.channel = None
    return msg


class RecorderError(ValueError):
    """Bad rig configuration or output folder; the message names the setting and the fix."""


# --------------------------------------------------------------------------- config
@dataclass
class RigConfig:
    """A rig: which CAN interface to open and how to record it."""
    interface: str
    channel: Any = None
    bitrate: int | None = None
    bus_kwargs: dict = field(default_factory=dict)
    dbc: str | None = None
    units: dict[int, str] = field(default_factory=dict)
    channels: list[str] = field(default_factory=lambda: ["gyro", "accel", "mag", "temp"])
    raw_log: str = "blf"
    flush_interval_s: float = 0.5
    silent_after_s: float = 1.0
    min_free_mb: float = 100.0
    holdback_s: float = 0.1
    compact_every: int = 120
    simulate: dict | None = None
    dronecan: dict | None = None     # {nodes: {node id: serial}}: record DroneCAN nodes too
    source: str = "rig"

    def unit_id(self, node: int) -> str:
        return self.units.get(int(node), f"node{int(node):02d}")


def load_rig(rig: str | os.PathLike | dict | RigConfig) -> RigConfig:
    """A :class:`RigConfig` from a YAML file, a dict with the same keys, or itself."""
    if isinstance(rig, RigConfig):
        return rig
    base = None
    if isinstance(rig, (str, os.PathLike)):
        path = Path(rig)
        try:
            raw = read_yaml_file(path, "rig file", "see docs/rig-example.yaml")
        except ValueError as exc:
            raise RecorderError(str(exc)) from None
        source, base = str(path), path.parent
    else:
        raw, source = dict(rig), "rig config"
    if not isinstance(raw, dict):
        raise RecorderError(f"{source}: the rig file must be a mapping with 'interface' and "
                            "'channel'; see docs/rig-example.yaml")
    if isinstance(raw.get("can"), dict):      # a shared rig file may nest the CAN settings
        raw = {**{k: v for k, v in raw.items() if k != "can"}, **raw["can"]}
    known = set(RigConfig.__dataclass_fields__) - {"source"}
    unknown = sorted(set(raw) - known - FOREIGN_SECTIONS)
    for key in unknown:
        close = difflib.get_close_matches(key, known, n=1, cutoff=0.8)
        if close:
            raise RecorderError(f"{source}: unknown setting '{key}'; did you mean '{close[0]}'?")
    if unknown:
        LOG.info("%s: ignoring settings not used by the recorder: %s", source, ", ".join(unknown))
    raw = {k: v for k, v in raw.items() if k in known}
    if not raw.get("interface"):
        raise RecorderError(f"{source}: setting 'interface' is missing; give a python-can "
                            "interface such as socketcan, pcan, kvaser, vector or virtual")
    cfg = RigConfig(**{k: v for k, v in raw.items() if v is not None or k in ("channel", "dbc")},
                    source=source)
    cfg.interface = str(cfg.interface)
    cfg.units = _parse_units(cfg.units, source)
    bad = [c for c in cfg.channels if c not in CHANNELS]
    if bad or "gyro" not in cfg.channels:
        raise RecorderError(f"{source}: setting 'channels' must include gyro and only use "
                            f"{', '.join(CHANNELS)} (got {bad[0] if bad else cfg.channels!r})")
    cfg.raw_log = str(cfg.raw_log).lower()
    if cfg.raw_log not in RAW_LOG_FORMATS:
        raise RecorderError(f"{source}: setting 'raw_log' is {cfg.raw_log!r}; use blf, asc or none")
    for name, lo, hi in (("flush_interval_s", 0.05, 1.0), ("silent_after_s", 0.1, 60.0),
                         ("min_free_mb", 0.0, 1e9), ("holdback_s", 0.0, 5.0)):
        try:
            val = float(getattr(cfg, name))
        except (TypeError, ValueError):
            raise RecorderError(f"{source}: setting '{name}' must be a number") from None
        if not lo <= val <= hi:
            raise RecorderError(f"{source}: setting '{name}' = {val} out of range; use {lo}..{hi}")
        setattr(cfg, name, val)
    try:
        cfg.compact_every = int(cfg.compact_every)
    except (TypeError, ValueError):
        raise RecorderError(f"{source}: setting 'compact_every' must be a whole number") from None
    if cfg.compact_every < 2:
        raise RecorderError(f"{source}: setting 'compact_every' = {cfg.compact_every}; use >= 2")
    if not isinstance(cfg.bus_kwargs, dict):
        raise RecorderError(f"{source}: setting 'bus_kwargs' must be a mapping of can.Bus arguments")
    if cfg.dbc and base is not None and not Path(cfg.dbc).is_absolute():
        cfg.dbc = str(base / cfg.dbc)
    if cfg.simulate is not None:
        if not isinstance(cfg.simulate, dict):
            raise RecorderError(f"{source}: setting 'simulate' must be a mapping (units, speed, "
                                "duration_s, seed, rates)")
        if cfg.interface != "virtual":
            raise RecorderError(f"{source}: setting 'simulate' needs interface: virtual (simulated "
                                f"units only exist on a virtual bus), not {cfg.interface!r}")
    _dronecan_decoder(cfg)                   # the dronecan section's settings, checked here
    return cfg


def _first(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _parse_units(spec, source: str) -> dict[int, str]:
    """``units``: a mapping node id -> unit id, or a list whose items are unit
    ids (node = position) or mappings with ``id`` and optional ``node``."""
    units: dict[int, str] = {}
    if spec is None:
        return units
    if isinstance(spec, dict):
        items = list(spec.items())
    elif isinstance(spec, list):
        items = []
        for i, u in enumerate(spec):
            if isinstance(u, dict):
                uid = u.get("id", u.get("unit_id"))
                if uid is None:
                    raise RecorderError(f"{source}: units[{i}] has no 'id'; give the unit serial")
                items.append((u.get("node", i), uid))
            else:
                items.append((i, u))
    else:
        raise RecorderError(f"{source}: setting 'units' must map node ids to unit ids "
                            "(e.g. {0: U001}) or list the unit ids")
    for node, uid in items:
        try:
            n = int(node)
        except (TypeError, ValueError):
            raise RecorderError(f"{source}: units node id {node!r} is not a number; use 0..15") from None
        if not 0 <= n < MAX_NODES:
            raise RecorderError(f"{source}: units node id {n} out of range; use 0..{MAX_NODES - 1}")
        if n in units:
            raise RecorderError(f"{source}: setting 'units' gives node {n} twice")
        try:
            units[n] = check_unit_id(uid, f"{source}: units node {n}")
        except ValueError as exc:
            raise RecorderError(str(exc)) from None
    if len(set(units.values())) != len(units):
        raise RecorderError(f"{source}: setting 'units' gives one unit id to two nodes; "
                            "make the unit ids unique")
    return units


def open_bus(cfg: RigConfig):
    """``can.Bus`` for a rig; errors become one-line RecorderErrors."""
    import can

    if cfg.interface == "modbus":           # units polled over Modbus, see modbus_units.py
        from thermocal.acquisition.modbus_units import ModbusUnitsBus

        try:
            return ModbusUnitsBus(cfg)
        except ValueError:
            raise
        except Exception as exc:
            raise RecorderError(f"{cfg.source}: cannot reach the Modbus units at {cfg.channel!r} "
                                f"({_first(exc)}); check 'channel' and the wiring") from None
    kwargs = dict(cfg.bus_kwargs)
    if cfg.bitrate and cfg.interface != "virtual":
        kwargs.setdefault("bitrate", int(cfg.bitrate))
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, ignore_config=True, **kwargs)
    except Exception as exc:
        raise RecorderError(f"{cfg.source}: cannot open CAN interface '{cfg.interface}' channel "
                            f"{cfg.channel!r} ({_first(exc)}); check 'interface', 'channel' and the "
                            "adapter driver") from None


# --------------------------------------------------------------------------- assembly
class _Stream:
    """Decoded frames of one message from one node not yet consumed."""
    __slots__ = ("t", "v", "seq", "st")

    def __init__(self, k: int):
        self.t = np.zeros(0)
        self.v = np.zeros((0, k))
        self.seq = np.zeros(0, dtype=np.int64)
        self.st = np.zeros(0, dtype=np.int64)

    def append(self, t, v, seq, st):
        self.t = np.concatenate([self.t, t])
        self.v = np.concatenate([self.v, v])
        self.seq = np.concatenate([self.seq, seq])
        self.st = np.concatenate([self.st, st])

    def keep_from(self, i: int):
        self.t, self.v, self.seq, self.st = self.t[i:], self.v[i:], self.seq[i:], self.st[i:]


@dataclass
class UnitState:
    node: int
    unit_id: str
    frames: dict = field(default_factory=lambda: {m: 0 for m in CHANNEL_COLUMNS})
    last_seq: dict = field(default_factory=dict)
    gaps: int = 0
    lost_frames: int = 0
    duplicates: int = 0
    rows: int = 0
    dropped_unpaired: int = 0
    dropped_warmup: int = 0
    dropped_nonmonotonic: int = 0
    status_bits: int = 0
    temp_c: float = math.nan
    accel: tuple | None = None
    max_t: float = -math.inf
    last_emit_t: float = -math.inf
    last_seen_wall: float | None = None
    silent: bool = False
    streams: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"node": self.node, "unit_id": self.unit_id, "frames": dict(self.frames),
                "rows": self.rows, "gaps": self.gaps, "lost_frames": self.lost_frames,
                "duplicates": self.duplicates, "dropped_unpaired": self.dropped_unpaired,
                "dropped_warmup": self.dropped_warmup,
                "dropped_nonmonotonic": self.dropped_nonmonotonic,
                "status_bits": self.status_bits,
                "temp_c": None if math.isnan(self.temp_c) else round(self.temp_c, 4),
                "accel": None if self.accel is None else [round(a, 4) for a in self.accel],
                "last_time_s": None if self.last_emit_t == -math.inf else self.last_emit_t,
                "silent": self.silent,
                # slow channels: rows interpolated to the IMU time, rows held and the
                # longest hold (the residual timing error), per channel
                "slow_channel_timing": {("mag" if n == MAG else "temp"): dict(v)
                                        for n, v in self.timing.items()}}


class SampleAssembler:
    """Decoded CAN frames -> samples rows, incrementally (recorder) or at once (ingest).

    :meth:`feed` takes arrays from :func:`thermocal.acquisition.can_codec.messages_to_arrays`;
    :meth:`emit` returns the rows that are complete (IMU samples older than the
    newest frame of their unit by ``holdback_s``; all of them with
    ``final=True``).  Both paths share this code, so a live recording and an
    ingest of its raw log give the same samples.
    """

    def __init__(self, codec: CanCodec, units: dict[int, str] | None = None,
                 channels=("gyro", "accel", "mag", "temp"), holdback_s: float = 0.1,
                 pair_window_s: float = 0.25, t0: float | None = None,
                 interp_max_gap_s: float = 0.25):
        self.codec = codec
        self.unit_names = dict(units or {})
        self.channels = [CHANNELS[c] for c in channels]
        self.holdback_s = holdback_s
        self.pair_window_s = pair_window_s
        self.interp_max_gap_s = interp_max_gap_s
        self.t0 = t0
        self.units: dict[int, UnitState] = {}
        self.error_frames = 0
        self.foreign_frames = 0
        self.frames = 0
        for msg in CHANNEL_COLUMNS:
            have = {s.name for s in codec.message(msg).signals}
            need = set(CHANNEL_COLUMNS[msg]) | {"seq", "status"}
            if need - have:
                raise CodecError(f"{codec.path}: message {msg} lacks signal "
                                 f"'{sorted(need - have)[0]}'; the recorder needs "
                                 f"{', '.join(sorted(need))}")

    def unit(self, node: int) -> UnitState:
        st = self.units.get(node)
        if st is None:
            st = UnitState(node, self.unit_names.get(node, f"node{node:02d}"))
            st.streams = {m: _Stream(len(CHANNEL_COLUMNS[m])) for m in CHANNEL_COLUMNS}
            st.timing = {m: {"interpolated": 0, "held": 0, "max_held_s": 0.0}
                         for m in (MAG, TEMP)}
            self.units[node] = st
        return st

    def feed(self, arrays: dict[str, np.ndarray], wall: float | None = None) -> dict:
        """Add frames; returns {"gaps": [(unit_id, message, lost), ...], "error_frames": n}."""
        ts, err = arrays["timestamp"], arrays["is_error"]
        n = len(ts)
        self.frames += n
        events = {"gaps": [], "error_frames": int(err.sum())}
        if n == 0:
            return events
        self.error_frames += events["error_frames"]
        if self.t0 is None and (~err).any():
            self.t0 = float(ts[~err][0])
        blocks = self.codec.decode_bulk(arrays["arbitration_id"], arrays["data"],
                                        np.where(err, -1, arrays["dlc"]), arrays["is_extended"])
        self.foreign_frames += int((~err).sum()) - sum(len(b) for b in blocks.values())
        for name, block in blocks.items():
            if name not in CHANNEL_COLUMNS or not len(block):
                continue
            cols = CHANNEL_COLUMNS[name]
            for node in np.unique(block.node):
                sel = block.node == node
                u = self.unit(int(node))
                idx = block.index[sel]
                t = np.round(ts[idx] - self.t0, 6)   # µs, the resolution of BLF/ASC logs
                v = np.column_stack([block.signals[c][sel] for c in cols])
                seq = block.signals["seq"][sel].astype(np.int64)
                stb = block.signals["status"][sel].astype(np.int64)
                prev = u.last_seq.get(name)
                d = np.diff(seq if prev is None else np.concatenate([[prev], seq])) % 256
                lost = int((d[d > 1] - 1).sum())
                if lost:
                    u.gaps += int((d > 1).sum())
                    u.lost_frames += lost
                    events["gaps"].append((u.unit_id, name, lost))
                u.duplicates += int((d == 0).sum())
                u.last_seq[name] = int(seq[-1])
                u.frames[name] += len(t)
                u.status_bits |= int(np.bitwise_or.reduce(stb))
                u.max_t = max(u.max_t, float(t.max()))
                if name == TEMP:
                    u.temp_c = float(v[-1, 0])
                elif name == ACCEL:
                    u.accel = tuple(float(a) for a in v[-1])
                if wall is not None and u.last_seen_wall is None:
                    u.last_seen_wall = wall
                u.streams[name].append(t, v, seq, stb)
        return events

    def timing(self) -> dict:
        """Per unit and slow channel: rows interpolated between frames, rows held, the
        longest hold [s] (the residual timing error of held rows)."""
        return {u.unit_id: {("mag" if n == MAG else "temp"): dict(v) for n, v in u.timing.items()}
                for u in self.units.values()}

    def emit(self, final: bool = False) -> pd.DataFrame | None:
        """Rows complete so far for all units (None when there are none)."""
        parts = [p for node in sorted(self.units) if (p := self._emit_unit(self.units[node], final))
                 is not None]
        if not parts:
            return None
        return pd.concat(parts, ignore_index=True)

    def _emit_unit(self, u: UnitState, final: bool) -> pd.DataFrame | None:
        G = u.streams[GYRO]
        horizon = math.inf if final else u.max_t - self.holdback_s
        if not final:                 # wait for the slow frame after a row (interpolation)
            for name in (MAG, TEMP):
                S = u.streams[name]
                if name in self.channels and len(S.t):
                    horizon = min(horizon, max(float(S.t[-1]), u.max_t - self.interp_max_gap_s))
        ng = int(np.searchsorted(G.t, horizon, side="right"))
        if ng == 0:
            return None
        tg = G.t[:ng]
        ok = np.ones(ng, dtype=bool)
        cols: dict[str, np.ndarray] = {"time_s": tg}
        status = G.st[:ng].copy()
        for c, j in zip(CHANNEL_COLUMNS[GYRO], range(3)):
            cols[c] = G.v[:ng, j]
        if ACCEL in self.channels:
            A = u.streams[ACCEL]
            best = np.full(ng, -1, dtype=np.int64)
            if len(A.t):
                pos = np.searchsorted(A.t, tg)
                bestdt = np.full(ng, np.inf)
                for off in (0, -1, 1, -2):
                    k = np.clip(pos + off, 0, len(A.t) - 1)
                    dt = np.abs(A.t[k] - tg)
                    good = ((pos + off >= 0) & (pos + off < len(A.t)) & (A.seq[k] == G.seq[:ng])
                            & (dt <= self.pair_window_s) & (dt < bestdt))
                    best[good], bestdt[good] = k[good], dt[good]
            paired = best >= 0
            u.dropped_unpaired += int((~paired).sum())
            ok &= paired
            kb = np.clip(best, 0, None)
            for c, j in zip(CHANNEL_COLUMNS[ACCEL], range(3)):
                cols[c] = A.v[kb, j] if len(A.t) else np.full(ng, np.nan)
            if len(A.t):
                status |= np.where(paired, A.st[kb], 0)
            if final:
                A.keep_from(len(A.t))
            else:
                A.keep_from(int(np.searchsorted(A.t, horizon - self.pair_window_s, side="right")))
        warm = np.ones(ng, dtype=bool)
        tinfo: dict[str, tuple] = {}
        for name, age_col, held_col in ((MAG, "mag_age_s", "mag_held_s"),
                                        (TEMP, "temp_age_s", "temp_held_s")):
            if name not in self.channels:
                continue
            S = u.streams[name]
            im = np.searchsorted(S.t, tg, side="right") - 1
            have = im >= 0
            warm &= have
            k = np.clip(im, 0, None)
            if not len(S.t):
                for c in CHANNEL_COLUMNS[name]:
                    cols[c] = np.full(ng, np.nan)
                cols[age_col] = cols[held_col] = np.full(ng, np.nan)
            else:
                nx = np.minimum(k + 1, len(S.t) - 1)
                gap = S.t[nx] - S.t[k]
                interp = have & (nx > k) & (gap > 0) & (gap <= self.interp_max_gap_s)
                w = np.where(interp, (tg - S.t[k]) / np.where(gap > 0, gap, 1.0), 0.0)
                for j, c in enumerate(CHANNEL_COLUMNS[name]):
                    cols[c] = S.v[k, j] + w * (S.v[nx, j] - S.v[k, j])
                cols[age_col] = tg - S.t[k]
                cols[held_col] = np.where(interp, 0.0, tg - S.t[k])
                tinfo[name] = (interp, cols[held_col])
            # keep the last frame at or before the horizon: it is held for later rows
            S.keep_from(max(0, int(np.searchsorted(S.t, horizon, side="right")) - 1))
        u.dropped_warmup += int((ok & ~warm).sum())
        ok &= warm
        # strictly increasing time per unit
        tk = np.where(ok, tg, -np.inf)
        runmax = np.maximum.accumulate(np.concatenate([[u.last_emit_t], tk]))[:-1]
        mono = tg > runmax
        u.dropped_nonmonotonic += int((ok & ~mono).sum())
        ok &= mono
        cols["seq"] = G.seq[:ng]
        cols["status"] = status
        G.keep_from(ng)
        if not ok.any():
            return None
        for name, (interp, held) in tinfo.items():
            t = u.timing[name]
            t["interpolated"] += int((interp & ok).sum())
            t["held"] += int((~interp & ok).sum())
            t["max_held_s"] = max(t["max_held_s"], float(np.max(held[ok])))
        df = pd.DataFrame({c: v[ok] for c, v in cols.items()})
        df.insert(1, "unit_id", u.unit_id)
        df = df[[c for c in SAMPLE_COLUMNS if c in df.columns]]
        u.rows += len(df)
        u.last_emit_t = float(df["time_s"].iloc[-1])
        return df


# --------------------------------------------------------------------------- folder I/O
def _chunk_files(folder: Path) -> list[Path]:
    """Chunk and segment files of a folder in recording order.  A chunk already
    copied into a segment (a crash between compaction and clean-up) is skipped."""
    d = folder / "chunks"
    if not d.is_dir():
        return []
    pieces = []
    for p in d.iterdir():
        m = _CHUNK_RE.match(p.name)
        if m:
            first, last = int(m.group(1) or m.group(2)), int(m.group(3) or m.group(1) or m.group(2))
            pieces.append((first, last, p))
    segs = [(a, b) for a, b, p in pieces if p.name.startswith("seg-")]
    keep = [(a, b, p) for a, b, p in pieces
            if p.name.startswith("seg-") or not any(x <= a <= y for x, y in segs)]
    return [p for _, _, p in sorted(keep, key=lambda t: (t[0], -t[1]))]


def write_chunk(folder: str | os.PathLike, n: int, rows: pd.DataFrame) -> Path:
    """Samples rows as ``chunks/chunk-NNNNNN.parquet`` (written, then renamed): what
    :func:`read_recording` and :func:`finalize_recording` read after a crash."""
    import pyarrow.parquet as pq

    path = Path(folder) / "chunks" / f"chunk-{n:06d}.parquet"
    with atomic_output(path) as tmp:
        pq.write_table(to_arrow(rows), tmp)
    return path


def compact_chunks(folder: str | os.PathLike, chunks: list[Path]) -> Path | None:
    """Copy consecutive ``chunks`` into one segment file (temp + rename), then
    delete them.  Safe to interrupt at any point."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    chunks = [p for p in chunks if p.name.startswith("chunk-")]
    if len(chunks) < 2:
        return None
    nums = [int(_CHUNK_RE.match(p.name).group(1)) for p in chunks]
    dest = Path(folder) / "chunks" / f"seg-{nums[0]:06d}-{nums[-1]:06d}.parquet"
    tables = [pq.read_table(p) for p in chunks]
    table = pa.concat_tables(tables, promote_options="default")
    with atomic_output(dest) as tmp:
        pq.write_table(table, tmp)
    for p in chunks:
        p.unlink()
    return dest


def read_recording(folder: str | os.PathLike) -> dict[str, pd.DataFrame]:
    """Per-unit samples of a recording folder: the final ``samples/*.parquet``
    when the run stopped cleanly, otherwise whatever chunks were flushed
    (after a crash or kill -9).  Temporary files of an interrupted write are
    ignored."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    out: dict[str, pd.DataFrame] = {}
    sdir = folder / "samples"
    if sdir.is_dir():
        for p in sorted(sdir.glob("*.parquet")):
            out[unit_from_filename(p.stem)] = pd.read_parquet(p)
    for attempt in range(5):      # a live recorder may compact chunks while we read
        chunks = _chunk_files(folder)
        try:
            tables = [pq.read_table(p).to_pandas() for p in chunks]
            break
        except FileNotFoundError:
            if attempt == 4:
                raise
            time.sleep(0.05)
    if chunks:
        df = pd.concat(tables, ignore_index=True)
        for uid, part in df.groupby("unit_id", sort=True):
            if str(uid) not in out:
                out[str(uid)] = part.reset_index(drop=True)
    if not out and not (folder / "recording.json").exists() and not chunks:
        raise RecorderError(f"{folder}: no recording here (no samples/ or chunks/); give the "
                            "folder passed to thermocal acquire -o")
    return out


REFERENCE_COLUMNS = ("chamber_c",)


def _events(folder: str | os.PathLike, kind: str):
    """The ``kind`` events of a recording folder's events.jsonl (a line cut by a crash
    is skipped)."""
    path = Path(folder) / "events.jsonl"
    if not path.exists():
        return
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(ev, dict) and ev.get("event") == kind:
                yield ev


def reference_readings(folder: str | os.PathLike) -> dict[str, np.ndarray]:
    """``reference`` events of a recording folder: column -> (k, 2) [time_s, value]."""
    rows: dict[str, list] = {}
    for ev in _events(folder, "reference"):
        if ev.get("column") in REFERENCE_COLUMNS:
            rows.setdefault(ev["column"], []).append((float(ev["time_s"]), float(ev["value"])))
    return {c: np.array(sorted(v)) for c, v in rows.items()}


def dronecan_identities(folder: str | os.PathLike) -> dict[str, dict]:
    """unit id -> source metadata ``{"dronecan": {node, id_source, node_info}}`` of the
    DroneCAN nodes of a recording folder (its ``dronecan_node`` events)."""
    out: dict[str, dict] = {}
    for ev in _events(folder, "dronecan_node"):
        if ev.get("unit_id") is not None:
            out.setdefault(str(ev["unit_id"]), {"dronecan": {
                k: ev.get(k) for k in ("node", "id_source", "node_info")}})
    return out


def _with_reference(df: pd.DataFrame, refs: dict[str, np.ndarray]) -> pd.DataFrame:
    for col, tv in refs.items():
        if len(tv) and "time_s" in df.columns:
            df[col] = np.interp(df["time_s"].to_numpy(float), tv[:, 0], tv[:, 1])
    return df


def finalize_recording(folder: str | os.PathLike) -> dict[str, Path]:
    """Merge the chunks of a folder into ``samples/<unit_id>.parquet`` (one pass,
    streaming: every chunk is read once) and remove the chunks; returns
    unit_id -> path.  Used on stop and to recover a crashed run."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    chunks = _chunk_files(folder)
    if not chunks:
        return {}
    sdir = folder / "samples"
    sdir.mkdir(exist_ok=True)
    refs = reference_readings(folder)
    ids = dronecan_identities(folder)
    writers: dict[str, list] = {}          # uid -> [ParquetWriter, tmp path, last time_s]
    try:
        for p in chunks:
            df = pq.read_table(p).to_pandas()
            for uid, part in df.groupby("unit_id", sort=False):
                uid = str(uid)
                w = writers.get(uid)
                part = part[part["time_s"] > (w[2] if w else -math.inf)]
                if not len(part):
                    continue
                part = validate_samples(part.reset_index(drop=True), f"{p} unit {uid}")
                part = _with_reference(part, refs)
                table = to_arrow(part, ids.get(uid))
                if w is None:
                    tmp = sdir / f".{_safe_name(uid)}.parquet.{os.getpid()}.tmp"
                    w = writers[uid] = [pq.ParquetWriter(tmp, table.schema), tmp, -math.inf]
                w[0].write_table(table.cast(w[0].schema) if table.schema != w[0].schema else table)
                w[2] = float(part["time_s"].iloc[-1])
        for w in writers.values():
            w[0].close()
        written: dict[str, Path] = {}
        for uid, w in writers.items():
            dest = sdir / f"{_safe_name(uid)}.parquet"
            os.replace(w[1], dest)
            written[uid] = dest
    except BaseException:
        for w in writers.values():
            with contextlib.suppress(Exception):
                w[0].close()
            with contextlib.suppress(OSError):
                w[1].unlink()
        raise
    for p in (folder / "chunks").iterdir():     # also copies skipped as already in a segment
        if _CHUNK_RE.match(p.name):
            p.unlink()
    with contextlib.suppress(OSError):
        (folder / "chunks").rmdir()
    return written


def mark_interrupted(folder: str | os.PathLike, data: dict[str, pd.DataFrame]) -> dict:
    """After a crash: write ``recording.json`` (status ``interrupted``, the last
    sample time) if the recorder never wrote it; returns ``{"last_time_s",
    "last_sample_utc"}`` (None when there are no samples)."""
    from datetime import datetime, timezone

    folder = Path(folder)
    last_t = max((float(df["time_s"].iloc[-1]) for df in data.values() if len(df)), default=None)
    status: dict = {}
    with contextlib.suppress(OSError, ValueError):
        status = json.loads((folder / "status.json").read_text())
    t0 = status.get("t0_epoch")
    utc = (datetime.fromtimestamp(t0 + last_t, timezone.utc).isoformat(timespec="seconds")
           if t0 is not None and last_t is not None else None)
    last = {"last_time_s": last_t, "last_sample_utc": utc}
    if not (folder / "recording.json").exists() and (status or data):
        summary = {**status, "running": False, "status": "interrupted", **last,
                   "error": status.get("error") or "the recorder was killed (no clean stop); "
                   "samples recovered by thermocal acquire --recover",
                   "samples": {u: str(folder / "samples" / f"{_safe_name(u)}.parquet")
                               for u in data}, "output": str(folder)}
        write_json_atomic(folder / "recording.json", summary)
    return last


def _safe_name(uid: str) -> str:
    """The file name of a unit's samples (reversible: ids are data, never paths)."""
    return unit_filename(uid)


def _disk_free_mb(folder: Path) -> float:
    return shutil.disk_usage(folder).free / 1e6


def check_new_output(folder: str | os.PathLike) -> Path:
    """Refuse an output folder that already holds a recording (creates nothing)."""
    folder = Path(folder)
    if folder.is_dir() and ((folder / "recording.json").exists() or _chunk_files(folder)
                            or (folder / "status.json").exists()):
        raise RecorderError(f"{folder}: already holds a recording; choose a new output folder")
    if folder.exists() and not folder.is_dir():
        raise RecorderError(f"{folder}: is a file; choose a folder for -o")
    return folder


def preflight(folder: str | os.PathLike, min_free_mb: float) -> Path:
    """Check an output folder before recording; ValueError naming the problem."""
    folder = check_new_output(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecorderError(f"{folder}: cannot create the output folder ({exc.strerror or exc}); "
                            "choose a writable folder with -o") from None
    probe = folder / f".write-probe-{os.getpid()}"
    try:
        probe.write_bytes(b"x" * 4096)
        probe.unlink()
    except OSError as exc:
        with contextlib.suppress(OSError):
            probe.unlink()
        raise RecorderError(f"{folder}: output folder is not writable ({exc.strerror or exc}); "
                            "choose a writable folder with -o") from None
    free = _disk_free_mb(folder)
    if free < min_free_mb:
        raise RecorderError(f"{folder}: only {free:.0f} MB free, the rig needs min_free_mb = "
                            f"{min_free_mb:.0f}; free disk space or record elsewhere")
    return folder


# --------------------------------------------------------------------------- recorder
class Recorder:
    """Record a rig into a folder; see the module docstring for the API."""

    def __init__(self, rig, out_dir: str | os.PathLike, *,
                 bus_factory: Callable[[RigConfig], Any] | None = None,
                 on_event: Callable[[dict], None] | None = None):
        self.rig = load_rig(rig)
        self.out_dir = Path(out_dir)
        self.codec = CanCodec(self.rig.dbc)
        if self.rig.simulate is not None and bus_factory is None:
            raise RecorderError(f"{self.rig.source}: the rig has a 'simulate' section; record "
                                "it with 'thermocal acquire' (or pass bus_factory="
                                "thermocal.acquisition.sim.can_node.SimulatedRig(rig))")
        self._bus_factory = bus_factory or open_bus
        self._on_event = on_event
        self.dronecan = _dronecan_decoder(self.rig)
        self._dronecan_known: set[int] = set()
        self._dronecan_seen: dict[int, tuple[int, float]] = {}    # node -> (frames, wall)
        self.assembler = SampleAssembler(self.codec, self.rig.units, self.rig.channels,
                                         holdback_s=self.rig.holdback_s)
        for node in self.rig.units:
            self.assembler.unit(node)
        self._lock = threading.Lock()
        self._pending: list = []
        self._stop_evt = threading.Event()
        self._threads: list[threading.Thread] = []
        self._bus = None
        self._raw_writer = None
        self._events_file = None
        self._chunk_no = 0
        self._uncompacted: list[Path] = []
        self._started = False
        self._stopped = False
        self._summary: dict | None = None
        self.error: str | None = None
        self.bus_reopens = 0
        self.bus_errors = 0
        self.start_epoch: float | None = None
        self._t_start_wall = 0.0
        self.cpu_s = {"reader": 0.0, "writer": 0.0}
        self._last_rx: list[float | None] = [None] * MAX_NODES
        self._rx_frames = 0                  # frames taken off the bus (flushed or not)
        self._rx_newest = -math.inf          # time stamp of the newest of them

    # -- lifecycle ----------------------------------------------------------
    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._started and not self._stopped and not self._stop_evt.is_set()

    def start(self) -> "Recorder":
        if self._started:
            raise RecorderError(f"{self.out_dir}: recorder already started; make a new Recorder")
        existed = self.out_dir.exists()
        preflight(self.out_dir, self.rig.min_free_mb)
        try:
            self._bus = self._bus_factory(self.rig)
        except BaseException:
            if not existed:                     # leave no empty folder behind
                with contextlib.suppress(OSError):
                    self.out_dir.rmdir()
            raise
        self._started = True
        self._t_start_wall = time.monotonic()
        self.start_epoch = time.time()
        try:
            self._events_file = open(self.out_dir / "events.jsonl", "a", encoding="utf-8")
            if self.rig.raw_log != "none":
                import can

                path = self.out_dir / f"raw.{self.rig.raw_log}"
                self._raw_writer = (can.BLFWriter(path) if self.rig.raw_log == "blf"
                                    else can.ASCWriter(path))
            (self.out_dir / "chunks").mkdir(exist_ok=True)
            write_json_atomic(self.out_dir / "status.json", self.summary())
        except OSError as exc:
            self._bus.shutdown()
            raise RecorderError(f"{self.out_dir}: cannot write the output folder "
                                f"({exc.strerror or exc}); choose a writable folder") from None
        self._event("start", interface=self.rig.interface, channel=str(self.rig.channel),
                    units={str(k): v for k, v in self.rig.units.items()})
        self._threads = [threading.Thread(target=self._reader, name="thermocal-can-reader",
                                          daemon=True),
                         threading.Thread(target=self._writer, name="thermocal-can-writer",
                                          daemon=True)]
        for t in self._threads:
            t.start()
        source_start = getattr(self._bus_factory, "start", None)
        if callable(source_start):          # a finite source (simulated units): now it may send
            source_start()
        return self

    @property
    def source_done(self) -> bool:
        """True when the bus factory is a finite source that has sent everything."""
        return bool(getattr(self._bus_factory, "done", False))

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the simulated units have sent everything (True) or the
        run stopped on an error or timeout (False).  Without simulated units
        it just waits for ``timeout`` or an error stop."""
        end = None if timeout is None else time.monotonic() + timeout
        while not self._stop_evt.is_set():
            if self.source_done:
                time.sleep(max(2 * self.rig.flush_interval_s, 0.2))   # let the last frames land
                self._wait_frames_taken_in()
                self._wait_dronecan_ids()
                return True
            if end is not None and time.monotonic() >= end:
                return False
            time.sleep(0.05)
        return False

    def _wait_frames_taken_in(self, limit_s: float = 60.0) -> None:
        """A finite source that counts what it sent (``frames_sent``): wait until the
        receiver has taken in that many frames (a loaded machine lags behind its bus), at
        most ``limit_s`` (a safety net; frames lost on the bus never arrive)."""
        sent = getattr(self._bus_factory, "frames_sent", None)
        if not isinstance(sent, int):
            return
        end = time.monotonic() + limit_s
        while (self.assembler.frames < sent and time.monotonic() < end
               and not self._stop_evt.is_set()):
            time.sleep(0.02)

    def _wait_dronecan_ids(self) -> None:
        """Give DroneCAN nodes still asked for GetNodeInfo the time to answer (or to run out
        of tries) before a finite source's recording stops."""
        dc = self.dronecan
        if dc is None or dc.local_node_id is None:
            return
        end = time.monotonic() + dc.info_tries * dc.info_timeout_s + 4 * self.rig.flush_interval_s
        while dc.pending_ids and time.monotonic() < end and not self._stop_evt.is_set():
            time.sleep(0.05)

    def stop(self) -> dict:
        """Stop recording, flush everything, merge chunks into samples/; idempotent."""
        if self._summary is not None:
            return self._summary
        if not self._started:
            raise RecorderError(f"{self.out_dir}: recorder was never started")
        source_stop = getattr(self._bus_factory, "stop", None)
        if callable(source_stop):
            source_stop()
        self._stop_evt.set()
        for t in self._threads:
            t.join(timeout=30)
        self._stopped = True
        with contextlib.suppress(Exception):
            self._bus.shutdown()
        samples: dict[str, str] = {}
        try:
            samples = {u: str(p) for u, p in finalize_recording(self.out_dir).items()}
        except (OSError, ValueError) as exc:
            msg = f"merging chunks into samples/ failed ({exc}); the chunks are kept"
            self.error = msg if self.error is None else f"{self.error}; {msg}"
        self._event("stop", error=self.error)
        summary = self.summary()
        if self.dronecan is not None:
            summary["dronecan"] = {**self.dronecan.summary(),
                                   "units": self.dronecan.unit_summaries()}
        summary.update({"output": str(self.out_dir), "samples": samples,
                        "raw_log": None if self.rig.raw_log == "none"
                        else str(self.out_dir / f"raw.{self.rig.raw_log}"),
                        "start_epoch": self.start_epoch, "cpu_s": dict(self.cpu_s),
                        "wall_s": time.monotonic() - self._t_start_wall,
                        "rig": {"interface": self.rig.interface, "channel": str(self.rig.channel),
                                "source": self.rig.source}})
        with contextlib.suppress(OSError, ValueError):
            write_json_atomic(self.out_dir / "recording.json", summary)
            write_json_atomic(self.out_dir / "status.json", summary)
        if self._events_file is not None:
            with contextlib.suppress(OSError):
                self._events_file.close()
        self._summary = summary
        return summary

    # -- status / events ----------------------------------------------------
    def status(self) -> dict[str, dict]:
        """Per unit: {unit_id: {"temp_c", "accel", "rows", "gaps", "lost_frames", "silent",
        "last_time_s", "frames", "node", ...}} (what the sweep runner polls)."""
        with self._lock:
            units = {u.unit_id: u.summary() for u in self.assembler.units.values()}
            if self.dronecan is not None:       # DroneCAN nodes, once their unit id is known
                units.update(self._dronecan_status())
        if self.error is not None:      # a run stopped on an error: nothing is being recorded
            for d in units.values():
                d.update(silent=True, error=self.error)
        return units

    def summary(self) -> dict:
        """Recorder-level status: running, error, time_s, frame counts, bus errors, units."""
        units = self.status()
        t0, newest = self.assembler.t0, self._rx_newest
        return {"running": self.running, "error": self.error,
                "time_s": max([u["last_time_s"] or 0.0 for u in units.values()] or [0.0]),
                # what a kill now would lose: received_time_s - a unit's last_time_s
                "received_frames": self._rx_frames,
                "received_time_s": (None if t0 is None or newest == -math.inf
                                    else round(newest - t0, 6)),
                "frames": self.assembler.frames, "error_frames": self.assembler.error_frames,
                "foreign_frames": self.assembler.foreign_frames,
                "bus_errors": self.bus_errors, "bus_reopens": self.bus_reopens,
                "chunks_written": self._chunk_no, "t0_epoch": self.assembler.t0, "units": units}

    def reference(self, column: str, value: float) -> None:
        """A reference reading at the current recording time (e.g. ``chamber_c``, the
        chamber's process value).  Written to events.jsonl; on stop (and recovery)
        each unit's samples get the column, interpolated linearly in time between
        readings and held before the first and after the last."""
        if column not in REFERENCE_COLUMNS:
            raise ValueError(f"recorder reference: column '{column}' unknown; use "
                             f"{', '.join(REFERENCE_COLUMNS)}")
        if value is None or not math.isfinite(float(value)):
            return
        self._event("reference", column=column, value=float(value),
                    time_s=self.summary()["time_s"])

    def mark(self, text: str, **fields) -> None:
        """Write an event (e.g. a chamber setpoint) at the current recording time."""
        self._event("mark", text=str(text), time_s=self.summary()["time_s"], **fields)

    def _event(self, kind: str, **fields) -> None:
        ev = {"event": kind, "wall_s": round(time.monotonic() - self._t_start_wall, 3),
              "epoch": round(time.time(), 3), **fields}
        if kind in ("gap", "error_frames", "bus_error", "silent", "disk", "write_error"):
            LOG.warning("%s: %s", kind, {k: v for k, v in fields.items()})
        if self._events_file is not None and not self._events_file.closed:
            with contextlib.suppress(OSError, ValueError):
                self._events_file.write(json.dumps(ev, default=str) + "\n")
                self._events_file.flush()
        if self._on_event is not None:
            with contextlib.suppress(Exception):
                self._on_event(ev)

    # -- threads ------------------------------------------------------------
    def _reader(self) -> None:
        import can

        backoff = 0.1
        recv_timeout = 0.05
        ours = set(self.codec.tables)
        last_rx = self._last_rx
        try:
            while not self._stop_evt.is_set():
                try:
                    msg = self._bus.recv(timeout=recv_timeout)
                    if msg is None:
                        if _bus_off(self._bus):
                            raise can.CanOperationError("bus-off reported by the interface")
                        continue
                    batch = [msg]
                    # drain what is queued without blocking
                    while len(batch) < 4096:
                        m = self._bus.recv(timeout=0.0)
                        if m is None:
                            break
                        batch.append(m)
                    now = time.monotonic()
                    newest = self._rx_newest
                    for m in batch:
                        if m.arbitration_id & ~NODE_MASK in ours:
                            last_rx[m.arbitration_id & NODE_MASK] = now
                        if m.timestamp > newest:
                            newest = m.timestamp
                    self._rx_newest = newest
                    self._rx_frames += len(batch)
                    with self._lock:
                        self._pending.extend(batch)
                    backoff = 0.1
                except Exception as exc:     # CanError, or a driver failing otherwise
                    self.bus_errors += 1
                    self._event("bus_error", message=str(exc).splitlines()[0] if str(exc) else
                                type(exc).__name__)
                    with contextlib.suppress(Exception):
                        self._bus.shutdown()
                    while not self._stop_evt.is_set():
                        self._stop_evt.wait(backoff)
                        backoff = min(2 * backoff, 2.0)
                        try:
                            self._bus = self._bus_factory(self.rig)
                            self.bus_reopens += 1
                            self._event("bus_reopened", reopens=self.bus_reopens)
                            break
                        except Exception as exc2:
                            self._event("bus_error", message=f"reopen failed: {exc2}")
        finally:
            self.cpu_s["reader"] = time.thread_time()

    def _writer(self) -> None:
        tick = min(0.25, self.rig.flush_interval_s)
        next_flush = time.monotonic() + self.rig.flush_interval_s
        next_status = time.monotonic() + 1.0
        try:
            while True:
                stopping = self._stop_evt.wait(tick)
                now = time.monotonic()
                self._check_silent(now)
                if stopping or now >= next_flush:
                    try:
                        self._flush(final=stopping)
                        free = _disk_free_mb(self.out_dir)
                        if free < self.rig.min_free_mb / 2:
                            self._fail(f"only {free:.0f} MB left on the disk of {self.out_dir} "
                                       f"(below min_free_mb/2 = {self.rig.min_free_mb / 2:.0f}); "
                                       "recording stopped, data so far kept", "disk")
                    except OSError as exc:
                        what = ("disk full" if exc.errno == errno.ENOSPC
                                else exc.strerror or type(exc).__name__)
                        self._fail(f"writing {self.out_dir} failed ({what}); recording stopped, "
                                   "data flushed before is kept", "write_error")
                    except Exception as exc:     # never die silently: stop and say why
                        LOG.exception("recorder writer failed")
                        self._fail(f"internal error {type(exc).__name__}: {exc}; recording "
                                   "stopped, data flushed before is kept", "write_error")
                    next_flush = now + self.rig.flush_interval_s
                if now >= next_status or stopping:
                    with contextlib.suppress(OSError, ValueError):
                        write_json_atomic(self.out_dir / "status.json", self.summary())
                    next_status = now + 1.0
                if stopping:
                    break
        finally:
            self.cpu_s["writer"] = time.thread_time()

    def _fail(self, message: str, kind: str) -> None:
        if self.error is None:
            self.error = message
            self._event(kind, message=message)
        self._stop_evt.set()

    def _flush(self, final: bool = False) -> None:
        with self._lock:
            batch, self._pending = self._pending, []
        wall = time.monotonic()
        if self._raw_writer is not None and (batch or final):
            for m in batch:
                if self.rig.raw_log == "blf":
                    m = _blf_safe(m)
                self._raw_writer.on_message_received(m)
            if hasattr(self._raw_writer, "_flush"):
                self._raw_writer._flush()     # BLF: close the current container
            self._raw_writer.file.flush()
            if final:
                self._raw_writer.stop()
                self._raw_writer = None
        arrays = messages_to_arrays(batch)
        with self._lock:
            ev = self.assembler.feed(arrays, wall=wall)
            rows = self.assembler.emit(final=final)
            if self.dronecan is not None:            # DroneCAN nodes beside the DBC units
                rows = self._dronecan_rows(batch, rows, final, wall)
        for uid, name, lost in ev["gaps"]:
            self._event("gap", unit_id=uid, message=name, lost_frames=lost)
        if ev["error_frames"]:
            self._event("error_frames", count=ev["error_frames"])
        if rows is not None and len(rows):
            self._write_chunk(rows)

    def _dronecan_rows(self, batch, rows, final: bool, batch_time: float):
        """DroneCAN rows beside the DBC rows; GetNodeInfo requests to unmapped nodes sent,
        warnings and each node's identity written as events."""
        dc = self.dronecan
        n_warn = len(dc.warnings)
        rows = dc.rows_beside(batch, rows, self.assembler.t0, final)
        for msg in ([] if final else dc.requests(batch_time)):
            try:
                self._bus.send(msg)
            except Exception as exc:              # a bus that cannot send: the node falls back
                self._event("dronecan", message=f"sending GetNodeInfo failed: {exc}")
                break
        for st in dc.nodes.values():              # when each node was last heard (wall)
            if self._dronecan_seen.get(st.node, (None,))[0] != st.frames:
                self._dronecan_seen[st.node] = (st.frames, batch_time)
        for w in dc.warnings[n_warn:]:
            self._event("dronecan", message=w)
        for st in dc.nodes.values():
            if st.unit_id is not None and st.node not in self._dronecan_known:
                self._dronecan_known.add(st.node)
                self._event("dronecan_node", node=st.node, unit_id=st.unit_id,
                            id_source=st.id_source, node_info=st.info)
        return rows

    def _dronecan_status(self) -> dict[str, dict]:
        """The DroneCAN units' status (under the lock); silent: no frame from the node for
        ``silent_after_s`` (not once a finite source has sent everything)."""
        now, limit = time.monotonic(), self.rig.silent_after_s
        units = self.dronecan.unit_summaries(live=True)
        for u in units.values():
            nodes = [u["dronecan"]["node"], *u["dronecan"].get("other_nodes", [])]
            seen = max((self._dronecan_seen.get(n, (0, -math.inf))[1] for n in nodes))
            u["silent"] = not self.source_done and now - seen > limit
        return units

    def _write_chunk(self, rows: pd.DataFrame) -> None:
        self._chunk_no += 1
        path = write_chunk(self.out_dir, self._chunk_no, rows)
        self._uncompacted.append(path)
        if len(self._uncompacted) >= self.rig.compact_every:
            compact_chunks(self.out_dir, self._uncompacted)
            self._uncompacted = []

    def _check_silent(self, now: float) -> None:
        if self.source_done:
            return      # the simulated units have sent everything: quiet by design, not silent
        if getattr(self._bus_factory, "frames_sent", None) == 0:
            return      # a finite source still starting (a loaded machine): nothing sent yet
        limit = self.rig.silent_after_s
        with self._lock:
            units = list(self.assembler.units.values())
        for u in units:
            u.last_seen_wall = self._last_rx[u.node]
            seen = u.last_seen_wall if u.last_seen_wall is not None else self._t_start_wall
            quiet = now - seen
            if quiet > limit and not u.silent:
                u.silent = True
                self._event("silent", unit_id=u.unit_id, node=u.node, quiet_s=round(quiet, 3),
                            never_seen=u.last_seen_wall is None)
            elif u.silent and quiet <= limit:
                u.silent = False
                self._event("resumed", unit_id=u.unit_id, node=u.node)


def _dronecan_decoder(rig: RigConfig):
    """The DroneCAN receiver of a rig with a ``dronecan`` section (else None)."""
    if rig.dronecan is None:
        return None
    from thermocal.acquisition.dronecan_rx import dronecan_decoder

    try:
        return dronecan_decoder(rig, live=True)
    except ValueError as exc:
        raise RecorderError(str(exc)) from None


def _bus_off(bus) -> bool:
    """True when the interface reports bus-off (``BusState.ERROR``); False if it cannot say."""
    import can

    try:
        return bus.state == can.BusState.ERROR
    except Exception:
        return False


def record(rig, out_dir, duration_s: float | None = None,
           stop_event: threading.Event | None = None,
           progress: Callable[[dict], None] | None = None, progress_s: float = 10.0,
           bus_factory: Callable[[RigConfig], Any] | None = None) -> dict:
    """Record for ``duration_s`` seconds (or until a finite source — simulated units
    — finishes, ``stop_event`` is set or Ctrl-C); returns the summary of
    :meth:`Recorder.stop`.  ``progress(summary)`` is called every ``progress_s``
    seconds; ``bus_factory`` as for :class:`Recorder`."""
    rec = Recorder(rig, out_dir, bus_factory=bus_factory)
    rec.start()
    try:
        end = None if duration_s is None else time.monotonic() + float(duration_s)
        next_progress = time.monotonic() + progress_s
        while rec.running:
            if progress is not None and time.monotonic() >= next_progress:
                progress(rec.summary())
                next_progress += progress_s
            if stop_event is not None and stop_event.is_set():
                break
            if end is not None and time.monotonic() >= end:
                break
            if end is None and rec.source_done:
                rec.wait(0)
                break
            time.sleep(0.05)
    except KeyboardInterrupt:      # Ctrl-C ends the recording cleanly
        pass
    finally:
        summary = rec.stop()
    return summary
