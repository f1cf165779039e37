"""DroneCAN nodes on the CAN rig: frames -> per-node samples rows.

Uses the ``dronecan`` package: its ``TransferManager`` reassembles transfers from
the 29-bit frames (tail byte: start/end/toggle/transfer id), its DSDL definitions
give each message's data type id, signature CRC and field layout.  Recorded from
every node on the bus:

* ``uavcan.equipment.ahrs.RawIMU`` (1003): gyro = ``rate_gyro_integral /
  integration_interval`` (float32) when the interval is > 0, else
  ``rate_gyro_latest`` (float16); accel likewise; one sample row per RawIMU;
* ``uavcan.equipment.ahrs.MagneticFieldStrength2`` (1002): gauss × 100 → µT,
  the latest value held onto the RawIMU rows (within ``hold_s``);
* ``uavcan.equipment.device.Temperature`` (1110): kelvin → °C, held likewise
  (within ``temp_hold_s``; float16: 0.25 K steps near 300 K);
* ``uavcan.protocol.NodeStatus`` (341): uptime, health and mode per node.

The fixed-layout messages are decoded with :mod:`struct` from a layout built from
their DSDL fields (:func:`struct_layout`; ~50× faster than the generic decoder,
which is still used for NodeStatus and checked against in the tests).

Each node is a unit.  Its unit id comes from, in this order: the rig file's map
``dronecan: {nodes: {12: GPS-0001}}``; the node's ``uavcan.protocol.GetNodeInfo``
response (its 16-byte unique id and name -> :func:`node_serial`, e.g.
``f405_MatekGPS-3A0021000B51333136383831``; the raw name, unique id and versions are
kept in :attr:`NodeState.info`); else ``dronecan-node12`` with a recorded warning.
Live (``local_node_id`` set), :meth:`DroneCANDecoder.requests` gives the GetNodeInfo
request frames to send to each unmapped node (``info_tries`` times,
``info_timeout_s`` apart, wall clock); passively (a log), responses to whoever asked
(a flight controller's node monitor asks every node it sees) are used when they come
within ``info_wait_s`` of log time after the node was first heard.  A node's rows
are held until its unit id is known.

Checked, each a recorded warning: a multi-frame transfer whose CRC fails (a node
using another DSDL version of the type, i.e. a wrong data type signature, or
damaged frames: the transfer is dropped and counted); a payload too short for its
type, or a fixed-size single-frame type of another length; a node whose uptime
restarts (reboot); a node that changes its node id mid-run: with unique ids known,
the same unique id under a new node id (its samples continue under the same unit
id, the change is recorded; two nodes sending at once with one unique id are kept
apart as ``<serial>-node<id>``), without them a node id that falls silent while a
new id appears with the uptime continuing (its samples stay under the new id's
unit, never merged into the old one).
"""
from __future__ import annotations

import re
import struct
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from thermocal.acquisition.recorder import SAMPLE_COLUMNS
from thermocal.acquisition.samples import SENSORS

KELVIN = 273.15
GAUSS_TO_UT = 100.0
RAW_IMU, MAG2, TEMPERATURE, NODE_STATUS = 1003, 1002, 1110, 341
IMU_COLUMNS = SENSORS["gyro"] + SENSORS["accel"]
GET_NODE_INFO = 1                      # uavcan.protocol.GetNodeInfo, a service type id
SERVICE_PRIORITY = 30                  # low: a request never delays sensor traffic
FIXED_SIZE = {TEMPERATURE: 5, NODE_STATUS: 7}   # single-frame types without a dynamic tail
DEFAULTS = {"local_node_id": 127, "info_timeout_s": 0.5, "info_tries": 3, "info_wait_s": 10.0}


def dronecan_settings(spec, live: bool) -> dict:
    """DroneCANDecoder keyword arguments from a rig file's ``dronecan`` section
    (``nodes``, ``ask_node_info``, ``local_node_id``, ``info_timeout_s``, ``info_tries``,
    ``info_wait_s``); ValueError naming the setting.  ``live``: a recording (asks
    GetNodeInfo unless ``ask_node_info: false``), else a log (passive)."""
    spec = spec if isinstance(spec, dict) else {}
    known = {"nodes", "ask_node_info", *DEFAULTS}
    bad = sorted(set(spec) - known)
    if bad:
        raise ValueError(f"setting 'dronecan.{bad[0]}' unknown; use {', '.join(sorted(known))}")
    nodes = spec.get("nodes") or {}
    if not isinstance(nodes, dict) or not all(str(k).isdigit() and 1 <= int(k) <= 127
                                              for k in nodes):
        raise ValueError("setting 'dronecan.nodes' must map node ids 1..127 to unit serials, "
                         "e.g. {12: GPS-0001}")
    out = {"nodes": nodes}
    for key, lo, hi, kind in (("local_node_id", 1, 127, int), ("info_timeout_s", 0.01, 60, float),
                              ("info_tries", 1, 20, int), ("info_wait_s", 0.0, 3600, float)):
        v = spec.get(key, DEFAULTS[key])
        try:
            v = kind(v)
            ok = lo <= v <= hi and (kind is float or float(spec.get(key, v)) == v)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"setting 'dronecan.{key}' = {spec.get(key)!r}; use {lo}..{hi}")
        out[key] = v
    ask = spec.get("ask_node_info", True)
    if not isinstance(ask, bool):
        raise ValueError(f"setting 'dronecan.ask_node_info' = {ask!r}; use true or false")
    if not (live and ask):
        out["local_node_id"] = None
    elif out["local_node_id"] in {int(k) for k in nodes}:
        raise ValueError(f"setting 'dronecan.local_node_id' = {out['local_node_id']} is also a "
                         "node in dronecan.nodes; give the recorder a free node id")
    return out


def dronecan_decoder(rig=None, live: bool = False) -> "DroneCANDecoder":
    """The DroneCAN receiver for a rig (a RigConfig or None): its ``dronecan`` section's
    node map and settings; ValueError naming the rig file and the setting."""
    try:
        opts = dronecan_settings(getattr(rig, "dronecan", None), live)
    except ValueError as exc:
        raise ValueError(f"{getattr(rig, 'source', 'rig')}: {exc}") from None
    return DroneCANDecoder(holdback_s=getattr(rig, "holdback_s", 0.1), **opts)


def node_serial(name: str, unique_id: bytes) -> str | None:
    """A readable unit serial from a GetNodeInfo response: the last part of the node's
    name and its unique id in hex without the trailing zero bytes (an STM32's 96-bit
    id fills 12 of the 16 bytes), e.g. ``f405_MatekGPS-3A0021000B51333136383831``.
    None when the unique id is all zeros (not unique)."""
    uid = bytes(unique_id).rstrip(b"\0")
    if not uid:
        return None
    tail = re.sub(r"[^A-Za-z0-9_-]+", "-", str(name or "").rsplit(".", 1)[-1]).strip("-")
    return f"{tail[:40] or 'dronecan'}-{uid.hex().upper()}"


def _types():
    import dronecan

    u = dronecan.uavcan
    return {RAW_IMU: u.equipment.ahrs.RawIMU, MAG2: u.equipment.ahrs.MagneticFieldStrength2,
            TEMPERATURE: u.equipment.device.Temperature, NODE_STATUS: u.protocol.NodeStatus}


def struct_layout(msg_type) -> tuple[struct.Struct, list[tuple[str, int]]]:
    """A little-endian ``struct`` for the byte-aligned fixed fields at the start of a DSDL
    message (stops at the first dynamic array), from the dronecan type's fields.

    Returns (Struct, [(field name, number of values)])."""
    import dronecan

    dt = dronecan.get_dronecan_data_type(msg_type())
    codes = {("float", 16): "e", ("float", 32): "f", ("float", 64): "d", ("unsigned", 8): "B",
             ("unsigned", 16): "H", ("unsigned", 32): "I", ("unsigned", 64): "Q",
             ("signed", 8): "b", ("signed", 16): "h", ("signed", 32): "i", ("signed", 64): "q"}
    fmt, names = "<", []
    for f in dt.fields:
        t = f.type
        if t.category == t.CATEGORY_COMPOUND and t.full_name == "uavcan.Timestamp":
            fmt += "7s"                                  # uint56 usec
            names.append((f.name, 1))
            continue
        if t.category == t.CATEGORY_ARRAY:
            if t.mode != t.MODE_STATIC:
                break                                    # dynamic (TAO) tail: not decoded
            v = t.value_type
            kind = {v.KIND_FLOAT: "float", v.KIND_UNSIGNED_INT: "unsigned",
                    v.KIND_SIGNED_INT: "signed"}.get(v.kind)
            fmt += f"{t.max_size}{codes[(kind, v.bitlen)]}"
            names.append((f.name, t.max_size))
            continue
        if t.category != t.CATEGORY_PRIMITIVE:
            raise ValueError(f"{dt.full_name}.{f.name}: not a fixed primitive field")
        kind = {t.KIND_FLOAT: "float", t.KIND_UNSIGNED_INT: "unsigned",
                t.KIND_SIGNED_INT: "signed"}.get(t.kind)
        if (kind, t.bitlen) not in codes:
            raise ValueError(f"{dt.full_name}.{f.name}: {t.bitlen}-bit field is not byte aligned")
        fmt += codes[(kind, t.bitlen)]
        names.append((f.name, 1))
    return struct.Struct(fmt), names


@dataclass
class NodeState:
    node: int
    unit_id: str | None                            # None until GetNodeInfo answers (or not)
    imu: list = field(default_factory=list)        # (t, gx, gy, gz, ax, ay, az, transfer id)
    mag: list = field(default_factory=list)        # (t, mx, my, mz) µT
    temp: list = field(default_factory=list)       # (t, °C)
    frames: int = 0
    transfers: dict = field(default_factory=dict)  # dtid -> count
    crc_errors: dict = field(default_factory=dict)
    short: int = 0
    uptime: int | None = None
    first_uptime: int | None = None
    health: int | None = None
    last_t: float | None = None
    first_t: float | None = None
    heard_t: float | None = None                   # first frame of this node (log time)
    last_mag: tuple | None = None
    last_temp: tuple | None = None
    last_accel: tuple | None = None                # (ax, ay, az) m/s² of the last RawIMU
    rows: int = 0
    incomplete: int = 0
    id_source: str | None = None                   # rig file | GetNodeInfo | node id
    info: dict | None = None                       # GetNodeInfo: name, unique_id, versions
    asked: int = 0                                 # GetNodeInfo requests sent
    next_ask: float = 0.0                          # wall clock (time.monotonic)
    id_checked: bool = False
    lost_transfers: int = 0                        # RawIMU transfer id jumps
    last_tid: int | None = None

    @property
    def label(self) -> str:
        return self.unit_id or "unit id not known yet"

    def summary(self) -> dict:
        return {"unit_id": self.unit_id, "node": self.node, "frames": self.frames,
                "transfers": {str(k): v for k, v in self.transfers.items()},
                "crc_errors": {str(k): v for k, v in self.crc_errors.items()},
                "short_payloads": self.short, "uptime_s": self.uptime, "health": self.health,
                "rows": self.rows, "rows_without_mag_or_temp": self.incomplete,
                "lost_transfers": self.lost_transfers, "id_source": self.id_source,
                "node_info": self.info}


def _from_last_before(stream: list, t: float) -> list:
    i = int(np.searchsorted([x[0] for x in stream], t, side="right")) - 1
    return stream[max(i, 0):]


def _version(v) -> str:
    return f"{int(v.major)}.{int(v.minor)}"


class DroneCANDecoder:
    """Feed python-can messages; :meth:`emit` returns complete samples rows.

    ``nodes``: node id -> unit serial (the rig file's map).  ``local_node_id``: the
    node id this receiver asks GetNodeInfo with (live recording; :meth:`requests`),
    None for a passive decoder (a log).  Settings: :data:`DEFAULTS`."""

    def __init__(self, nodes: dict | None = None, hold_s: float = 0.5, temp_hold_s: float = 3.0,
                 holdback_s: float = 0.1, t0: float | None = None,
                 local_node_id: int | None = None,
                 info_timeout_s: float = DEFAULTS["info_timeout_s"],
                 info_tries: int = DEFAULTS["info_tries"],
                 info_wait_s: float = DEFAULTS["info_wait_s"]):
        self._dronecan = None                      # imported with the first 29-bit frame
        self.names = {int(k): str(v) for k, v in (nodes or {}).items()}
        self.hold_s, self.temp_hold_s = hold_s, temp_hold_s
        self.holdback_s, self.t0 = holdback_s, t0
        self.local_node_id = local_node_id
        self.info_timeout_s, self.info_tries = float(info_timeout_s), int(info_tries)
        self.info_wait_s = float(info_wait_s)
        self.nodes: dict[int, NodeState] = {}
        self.frames = 0
        self.other_frames = 0
        self.info_requests = 0
        self.warnings: list[str] = []
        self._warned: set = set()
        self._tid: dict[int, int] = {}
        self.decode_s = 0.0

    def _setup(self) -> None:
        """The dronecan package's types, layouts and transfer reassembly (imported only
        when a log or bus has 29-bit frames: a DBC-only ingest does not pay for it)."""
        import dronecan
        from dronecan.dsdl import common

        self._crc = common.crc16_from_bytes
        self.types = _types()
        self.dt = {k: dronecan.get_dronecan_data_type(v()) for k, v in self.types.items()}
        self.layouts = {k: struct_layout(self.types[k]) for k in (RAW_IMU, MAG2, TEMPERATURE)}
        self.tm = dronecan.transport.TransferManager()
        self._dronecan = dronecan

    def node(self, n: int, t: float | None = None) -> NodeState:
        st = self.nodes.get(n)
        if st is None:
            st = self.nodes[n] = NodeState(n, self.names.get(n), heard_t=t)
            if st.unit_id is not None:
                st.id_source = "rig file"
        return st

    def _warn(self, key, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(text)

    # ---------------------------------------------------------------- frames
    def feed(self, msgs) -> None:
        c0 = time.process_time()
        Frame = None if self._dronecan is None else self._dronecan.transport.Frame
        for m in msgs:
            if not m.is_extended_id or m.is_error_frame or m.is_remote_frame or not m.dlc:
                continue
            if Frame is None:
                self._setup()
                Frame = self._dronecan.transport.Frame
            mid = m.arbitration_id
            if mid & 0x80:                               # a service transfer
                if (mid >> 16) & 0xFF == GET_NODE_INFO and not mid & 0x8000:
                    self._service_frame(Frame(mid, m.data[:m.dlc], ts_monotonic=m.timestamp))
                else:
                    self.other_frames += 1
                continue
            if not mid & 0x7F:                           # anonymous: not samples
                self.other_frames += 1
                continue
            dtid = (mid >> 8) & 0xFFFF
            if dtid not in self.types:
                self.other_frames += 1
                continue
            self.frames += 1
            if self.t0 is None:
                self.t0 = float(m.timestamp)
            st = self.node(mid & 0x7F, float(m.timestamp) - self.t0)
            st.frames += 1
            frames = self.tm.receive_frame(Frame(mid, m.data[:m.dlc], ts_monotonic=m.timestamp))
            if frames is not None:
                self._transfer(st, dtid, frames, float(frames[0].ts_monotonic) - self.t0)
        self.decode_s += time.process_time() - c0

    def _transfer(self, st: NodeState, dtid: int, frames, t: float) -> None:
        payload = b"".join(bytes(f.bytes[:-1]) for f in frames)
        name = self.dt[dtid].full_name
        if len(frames) > 1:
            crc = payload[0] | (payload[1] << 8)
            payload = payload[2:]
            if self._crc(payload, initial=self.dt[dtid].base_crc) != crc:
                st.crc_errors[dtid] = st.crc_errors.get(dtid, 0) + 1
                self._warn(("crc", st.node, dtid),
                           f"DroneCAN node {st.node} ({st.label}): {name} transfer failed "
                           "its CRC: the node uses another data type signature (DSDL version) "
                           "of it, or frames were damaged; such transfers are dropped "
                           "(counted in crc_errors)")
                return
        st.transfers[dtid] = st.transfers.get(dtid, 0) + 1
        size = FIXED_SIZE.get(dtid)
        s = None if dtid == NODE_STATUS else self.layouts[dtid][0]
        bad = (len(payload) != size) if size is not None else (len(payload) < s.size)
        if bad:                                  # fixed types: exactly; others: the fixed part
            st.short += 1
            self._warn(("size", st.node, dtid),
                       f"DroneCAN node {st.node} ({st.label}): {name} payload of "
                       f"{len(payload)} bytes, the type has {size or s.size}"
                       f"{'' if size else ' before its dynamic tail'}: wrong data type "
                       "signature (another DSDL version) or a different message; dropped")
            return
        if dtid == NODE_STATUS:
            self._node_status(st, payload, t)
            return
        v = s.unpack_from(payload)
        if st.first_t is None:
            st.first_t = t
        st.last_t = t
        if dtid == RAW_IMU:
            tid = frames[0].bytes[-1] & 0x1F
            if st.last_tid is not None:
                st.lost_transfers += (tid - st.last_tid - 1) & 0x1F
            st.last_tid = tid
            dt_int = v[1]
            if dt_int > 0:
                g = np.array(v[5:8]) / dt_int
                a = np.array(v[11:14]) / dt_int
            else:
                g, a = np.array(v[2:5]), np.array(v[8:11])
            st.imu.append((t, *g, *a, tid))
            st.last_accel = tuple(float(x) for x in a)
        elif dtid == MAG2:
            st.last_mag = (t, v[1] * GAUSS_TO_UT, v[2] * GAUSS_TO_UT, v[3] * GAUSS_TO_UT)
            st.mag.append(st.last_mag)
        elif dtid == TEMPERATURE:
            st.last_temp = (t, v[1] - KELVIN)
            st.temp.append(st.last_temp)

    def _node_status(self, st: NodeState, payload: bytes, t: float) -> None:
        from dronecan.transport import bits_from_bytes

        msg = self.types[NODE_STATUS]()
        msg._unpack(bits_from_bytes(bytearray(payload)), True)
        up = int(msg.uptime_sec)
        if st.uptime is not None and up < st.uptime:
            self._warn(("reboot", st.node, up), f"DroneCAN node {st.node} ({st.label}) "
                       f"restarted at {t:.1f} s (uptime {st.uptime} -> {up} s)")
        if st.first_uptime is None:
            st.first_uptime = up
            st.heard_t = t if st.heard_t is None else st.heard_t
        st.uptime, st.health = up, int(msg.health)
        self._check_id_change(st)

    # ---------------------------------------------------------------- identity
    def _service_frame(self, frame) -> None:
        """A frame of a GetNodeInfo response (to us or to anyone else on the bus)."""
        frames = self.tm.receive_frame(frame)
        if frames is None:
            return
        src = frame.message_id & 0x7F
        x = self._dronecan.transport.Transfer()
        try:
            x.from_frames(frames)                    # checks the CRC with the type's signature
        except Exception as exc:
            self._warn(("info-crc", src),
                       f"DroneCAN node {src}: its uavcan.protocol.GetNodeInfo response is "
                       f"unreadable ({str(exc).split(':')[0]}): another data type signature "
                       "(DSDL version) or damaged frames; its unit id cannot come from it")
            return
        r = x.payload
        info = {"name": bytes(r.name).decode("utf-8", "replace"),
                "unique_id": bytes(r.hardware_version.unique_id).hex(),
                "software_version": _version(r.software_version),
                "software_vcs_commit": int(r.software_version.vcs_commit),
                "hardware_version": _version(r.hardware_version),
                "uptime_s": int(r.status.uptime_sec)}
        t = float(frames[0].ts_monotonic) - self.t0 if self.t0 is not None else 0.0
        self._identify(self.node(src, t), info, t)

    def _identify(self, st: NodeState, info: dict, t: float) -> None:
        if st.info is not None:
            return
        st.info = dict(info, time_s=round(t, 3))
        if st.unit_id is not None:                   # the rig file's map wins
            self._check_id_change(st)
            return
        serial = node_serial(info["name"], bytes.fromhex(info["unique_id"]))
        if serial is None:
            self._fallback(st, f"reports an all-zero unique id in GetNodeInfo (name "
                               f"{info['name']!r}), not a serial")
            return
        twin = next((o for o in self.nodes.values() if o is not st and o.info
                     and o.info["unique_id"] == info["unique_id"]), None)
        heard = st.heard_t if st.heard_t is not None else t
        if twin is not None and twin.last_t is not None and heard - twin.last_t < 0.5:
            serial = f"{serial}-node{st.node}"
            self._warn(("twin", twin.node, st.node),
                       f"DroneCAN nodes {twin.node} and {st.node} both send with the unique id "
                       f"{info['unique_id']} ({info['name']}): two units cannot share it; node "
                       f"{st.node} is recorded as {serial}, apart from {twin.unit_id} - give "
                       "each its serial in the rig file's dronecan.nodes")
        st.unit_id, st.id_source = serial, "GetNodeInfo"
        self._check_id_change(st)

    def _fallback(self, st: NodeState, why: str) -> None:
        st.unit_id, st.id_source = f"dronecan-node{st.node:02d}", "node id"
        self._warn(("noinfo", st.node),
                   f"DroneCAN node {st.node} {why}: recorded as unit {st.unit_id}; give its "
                   "serial in the rig file's dronecan.nodes (e.g. {"
                   f"{st.node}: SERIAL}})")

    @property
    def pending_ids(self) -> list[int]:
        """Nodes with sensor data whose unit id is not known yet (GetNodeInfo pending)."""
        return [st.node for st in self.nodes.values()
                if st.unit_id is None and st.first_t is not None]

    def requests(self, batch_time: float | None = None) -> list:
        """GetNodeInfo request frames (python-can Messages) due for the nodes whose unit
        id is not known; a node that has not answered ``info_tries`` requests gets its
        fallback id.  Empty for a passive decoder.

        ``batch_time``: when the frames just fed were taken off the bus (monotonic clock;
        default now).  A request counts as unanswered only once a batch taken at least
        ``info_timeout_s`` after it was sent has been fed, so a receiver running behind
        its bus (a backlog of frames) does not give up on answers still queued."""
        import can

        if self.local_node_id is None:
            return []
        now = time.monotonic() if batch_time is None else batch_time
        out = []
        for st in self.nodes.values():
            if st.unit_id is not None or st.first_t is None or now < st.next_ask:
                continue                                 # known, no sensor data, or waiting
            if st.asked >= self.info_tries:
                self._fallback(st, f"did not answer uavcan.protocol.GetNodeInfo ({st.asked} "
                                   f"requests, {self.info_timeout_s:g} s apart)")
                continue
            tid = self._tid[st.node] = (self._tid.get(st.node, -1) + 1) & 0x1F
            x = self._dronecan.transport.Transfer(
                transfer_id=tid, source_node_id=self.local_node_id, dest_node_id=st.node,
                payload=self._dronecan.uavcan.protocol.GetNodeInfo.Request(),
                transfer_priority=SERVICE_PRIORITY, service_not_message=True,
                request_not_response=True)
            out += [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes),
                                is_extended_id=True) for f in x.to_frames()]
            st.asked += 1
            st.next_ask = time.monotonic() + self.info_timeout_s     # from when it is sent
            self.info_requests += 1
        return out

    def _resolve_waiting(self, final: bool) -> None:
        """Passive decoder: a node heard for ``info_wait_s`` of log time (or the end of the
        log) without a GetNodeInfo response gets its fallback id."""
        for st in self.nodes.values():
            if st.unit_id is not None or not (st.imu or final and (st.crc_errors or st.short)):
                continue                                 # known, or no sensor data
            if final:
                self._fallback(st, "sent no uavcan.protocol.GetNodeInfo response before the "
                                   "end" if self.local_node_id is None else
                                   "did not answer uavcan.protocol.GetNodeInfo before the "
                                   "recording stopped")
            elif (self.local_node_id is None and st.heard_t is not None
                  and st.imu[-1][0] - st.heard_t > self.info_wait_s):
                self._fallback(st, "sent no uavcan.protocol.GetNodeInfo response (nobody "
                                   f"asked for it) in the first {self.info_wait_s:g} s of its "
                                   "traffic")

    def _check_id_change(self, new: NodeState) -> None:
        """A node id first heard mid-run that is the node of another id: the same unique id
        (GetNodeInfo) under a node id that has fallen silent, or, without unique ids, an
        uptime continuing that of a node silent ≥ 0.5 s (a sensor node sends at 50-100 Hz)."""
        if (new.id_checked or new.unit_id is None or new.first_uptime is None
                or new.heard_t is None):
            return
        new.id_checked = True
        t, up = new.heard_t, new.first_uptime
        if t < 2.0:
            return                                        # nodes appearing at the start
        for old in self.nodes.values():
            if old is new or old.last_t is None or old.unit_id is None:
                continue
            quiet = t - old.last_t
            if new.info and old.info:
                if new.info["unique_id"] == old.info["unique_id"] and quiet >= 0.5:
                    same = new.unit_id == old.unit_id
                    self._warn(("idchange", old.node, new.node),
                               f"DroneCAN node {old.node} ({old.unit_id}) changed its node id to "
                               f"{new.node} at {t:.1f} s (same unique id {new.info['unique_id']} "
                               "in GetNodeInfo): "
                               + (f"its samples continue as unit {new.unit_id}" if same else
                                  f"the rig file maps the two ids to {old.unit_id} and "
                                  f"{new.unit_id}; they are kept apart - fix the rig file's "
                                  "dronecan.nodes"))
                continue
            if old.uptime is None:
                continue
            if 0.5 <= quiet <= 10.0 and old.uptime <= up <= old.uptime + quiet + 2:
                self._warn(("idchange", old.node, new.node),
                           f"DroneCAN node {old.node} ({old.unit_id}) fell silent at "
                           f"{old.last_t:.1f} s and node {new.node} appeared at {t:.1f} s with "
                           f"its uptime continuing ({old.uptime} -> {up} s): the node changed "
                           f"its id; its samples from then on are unit {new.unit_id}, not "
                           f"merged into {old.unit_id} - fix the node id or the rig file's "
                           "dronecan.nodes")

    # ---------------------------------------------------------------- rows
    def emit(self, final: bool = False) -> pd.DataFrame | None:
        """Rows older than ``holdback_s`` behind each node's newest (all with ``final``);
        a node's rows wait while its unit id is not known."""
        self._resolve_waiting(final)
        parts = []
        for n in sorted(self.nodes):
            st = self.nodes[n]
            if not st.imu or st.unit_id is None:
                continue
            horizon = np.inf if final else (st.last_t or 0.0) - self.holdback_s
            imu = np.array(st.imu)
            k = int(np.searchsorted(imu[:, 0], horizon, side="right"))
            if k == 0:
                continue
            rows, st.imu = imu[:k], st.imu[k:]
            t = rows[:, 0]
            temp, temp_age = self._held(st.temp, t, self.temp_hold_s)
            mag, mag_age = self._held(st.mag, t, self.hold_s)
            cols = {"time_s": np.round(t, 6), "unit_id": st.unit_id, "temp_c": temp[:, 0]}
            for j, c in enumerate(IMU_COLUMNS):
                cols[c] = rows[:, 1 + j]
            for j, c in enumerate(("mag_x", "mag_y", "mag_z")):
                cols[c] = mag[:, j]
            # the recorder's columns, in its order (chunks of one unit share one schema):
            # seq = RawIMU transfer id, status 0 (DroneCAN has no such flags; NodeStatus
            # health is in the summary), slow channels held (held = age)
            cols.update(seq=rows[:, 7].astype(np.int64), status=np.zeros(len(t), np.int64),
                        mag_age_s=mag_age, temp_age_s=temp_age, mag_held_s=mag_age,
                        temp_held_s=temp_age)
            df = pd.DataFrame({c: cols[c] for c in SAMPLE_COLUMNS})
            # keep the slow values the rows still to come may hold (from the last one at or
            # before the last row emitted)
            st.mag, st.temp = _from_last_before(st.mag, t[-1]), _from_last_before(st.temp, t[-1])
            ok = df[["temp_c", "mag_x"]].notna().all(axis=1).to_numpy()
            st.incomplete += int((~ok).sum())      # before the first mag / temperature
            df = df.loc[ok].reset_index(drop=True)
            st.rows += len(df)
            if len(df):
                parts.append(df)
        return pd.concat(parts, ignore_index=True) if parts else None

    def _held(self, stream: list, t: np.ndarray, hold_s: float):
        """The latest value of a slow stream at each row time (NaN if older than hold_s)
        and its age (s)."""
        if not stream:
            return np.full((len(t), 3), np.nan), np.full(len(t), np.nan)
        a = np.array(stream)
        i = np.searchsorted(a[:, 0], t, side="right") - 1
        j = np.clip(i, 0, None)
        out = a[j, 1:].copy()
        age = np.round(t - a[j, 0], 6)
        stale = (i < 0) | (age > hold_s)
        out[stale] = np.nan
        age[stale] = np.nan
        return out, age

    def rows_beside(self, batch, rows: pd.DataFrame | None, t0: float | None,
                    final: bool = False) -> pd.DataFrame | None:
        """Feed ``batch`` (the frames the DBC assembler got) on its time base ``t0`` and
        return the DBC ``rows`` with this batch's DroneCAN rows appended."""
        if self.t0 is None:
            self.t0 = t0                                # one time base for all units
        self.feed(batch)
        more = self.emit(final=final)
        if more is None:
            return rows
        return more if rows is None or not len(rows) else pd.concat([rows, more],
                                                                    ignore_index=True)

    def unit_summaries(self, live: bool = False) -> dict[str, dict]:
        """unit id -> a unit summary in the shape of the DBC units' (node, rows, gaps,
        lost_frames, temp_c, accel, last_time_s, ...) plus ``dronecan`` {node, id_source,
        node_info}, for every node that gave rows (``live``: every identified node with
        sensor data, the recorder's status); a node that changed its id: rows and losses
        summed, the latest values from the node heard last."""
        out: dict[str, dict] = {}
        for st in self.nodes.values():
            if st.unit_id is None or not (st.rows or live and st.first_t is not None):
                continue
            u = out.get(st.unit_id)
            if u is None:
                u = out[st.unit_id] = {
                    "node": st.node, "unit_id": st.unit_id, "rows": 0, "gaps": 0,
                    "lost_frames": 0, "temp_c": None, "accel": None, "last_time_s": None,
                    "silent": False,
                    "dronecan": {"node": st.node, "id_source": st.id_source,
                                 "node_info": st.info}}
            else:
                u["dronecan"].setdefault("other_nodes", []).append(st.node)
            u["rows"] += st.rows
            u["gaps"] += st.lost_transfers
            u["lost_frames"] += st.lost_transfers
            if st.last_t is not None and (u["last_time_s"] is None
                                          or st.last_t >= u["last_time_s"]):
                u.update(node=st.node, last_time_s=st.last_t,
                         temp_c=None if st.last_temp is None else round(st.last_temp[1], 4),
                         accel=None if st.last_accel is None
                         else [round(a, 4) for a in st.last_accel])
        return out

    def summary(self) -> dict:
        return {"frames": self.frames, "other_frames": self.other_frames,
                "decode_cpu_s": round(self.decode_s, 4), "info_requests": self.info_requests,
                "nodes": self._node_summaries(), "warnings": list(self.warnings)}

    def _node_summaries(self) -> dict:
        out = {}
        for st in self.nodes.values():
            key = st.unit_id or f"(node {st.node})"
            out[key if key not in out else f"{key} (node {st.node})"] = st.summary()
        return out
