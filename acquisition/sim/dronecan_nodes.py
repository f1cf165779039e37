"""Simulated DroneCAN nodes for the virtual rig and the tests.

:func:`node_frames` turns one unit's samples into the frames a DroneCAN IMU /
compass node sends (fixed node id, no dynamic allocation): ``RawIMU`` at
``imu_hz``, ``MagneticFieldStrength2`` at ``mag_hz``, ``device.Temperature`` at
``temp_hz`` and ``NodeStatus`` at 1 Hz, each payload laid out from the dronecan
package's DSDL definitions (the same ``struct_layout`` the receiver uses; the
tests check it against dronecan's own serialiser) and split into frames with
the multi-frame CRC seeded by the type's signature, as DroneCAN does.
``signature_crc`` replaces a type's CRC seed to simulate a node built with
another DSDL version (a wrong data type signature).

:class:`DroneCANNodes` sends several nodes' frames on a python-can bus
(``virtual`` channel) at ``speed`` × real time from a thread, and answers
``uavcan.protocol.GetNodeInfo`` requests addressed to its nodes (until stopped,
also after the last frame) with each node's :func:`node_info`: a name in the
style of real ArduPilot periph firmware (``org.ardupilot.f405_MatekGPS``,
``org.cuav.gps``) and an STM32-style unique id (96-bit chip id: wafer x/y,
wafer number, 7-character lot, then four zero bytes), serialised with the
dronecan package (a multi-frame response).  Nodes in ``silent_info`` do not
answer.
"""
from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np
import pandas as pd

from thermocal.acquisition.dronecan_rx import (GAUSS_TO_UT, KELVIN, MAG2, NODE_STATUS, RAW_IMU,
                                               TEMPERATURE, struct_layout)

PRIORITY = 20
NODE_NAMES = ("org.ardupilot.f405_MatekGPS", "org.cuav.gps", "org.ardupilot.ap_periph")


def node_info(node: int, seed: int = 0) -> dict:
    """A simulated node's GetNodeInfo identity: {"name", "unique_id" (16 bytes),
    "software_version", "hardware_version"}; deterministic in (node, seed)."""
    rng = np.random.default_rng([int(node), int(seed), 0xDC])
    x, y = (int(v) for v in rng.integers(1, 400, 2))
    lot = "".join(chr(int(c)) for c in rng.integers(65, 91, 3)) + f"{int(rng.integers(0, 9999)):04d}"
    uid = struct.pack("<HHB", x, y, int(rng.integers(1, 26))) + lot.encode() + bytes(4)
    return {"name": NODE_NAMES[(node + seed) % len(NODE_NAMES)], "unique_id": uid,
            "software_version": (1, 6), "hardware_version": (1, 0)}


def info_response(info: dict, node: int, to_node: int, transfer_id: int, uptime_s: int,
                  timestamp: float):
    """The frames (python-can Messages) of a GetNodeInfo response from ``node``."""
    import can
    import dronecan

    r = dronecan.uavcan.protocol.GetNodeInfo.Response()
    r.status.uptime_sec = max(int(uptime_s), 0)
    r.software_version.major, r.software_version.minor = info["software_version"]
    r.hardware_version.major, r.hardware_version.minor = info["hardware_version"]
    r.hardware_version.unique_id = list(info["unique_id"])
    r.name = info["name"]
    x = dronecan.transport.Transfer(transfer_id=transfer_id, source_node_id=node,
                                    dest_node_id=to_node, payload=r, transfer_priority=30,
                                    service_not_message=True, request_not_response=False)
    return [can.Message(timestamp=timestamp, arbitration_id=f.message_id, data=bytes(f.bytes),
                        is_extended_id=True) for f in x.to_frames()]


def _crc_table() -> np.ndarray:
    """CRC-16-CCITT (poly 0x1021) table, the transfer CRC of DroneCAN."""
    t = np.zeros(256, np.uint16)
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        t[i] = c & 0xFFFF
    return t


_TABLE = _crc_table()


def crc16_rows(payloads: np.ndarray, initial: int) -> np.ndarray:
    """The DroneCAN transfer CRC of each row of a (n, k) uint8 array (vectorised
    ``dronecan.dsdl.common.crc16_from_bytes``)."""
    crc = np.full(len(payloads), initial, np.uint32)
    for k in range(payloads.shape[1]):
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[((crc >> 8) ^ payloads[:, k]) & 0xFF]
    return crc.astype(np.uint16)


def _frames(payloads: np.ndarray, t: np.ndarray, mid: int, base_crc: int, tid0: int = 0):
    """Frames of n transfers with equal payloads (n, k): (times, ids, data (m, 8), dlc)."""
    n, k = payloads.shape
    if k > 7:
        crc = crc16_rows(payloads, base_crc)
        payloads = np.concatenate([(crc & 0xFF).astype(np.uint8)[:, None],
                                   (crc >> 8).astype(np.uint8)[:, None], payloads], axis=1)
        k += 2
    nf = -(-k // 7)
    pad = np.zeros((n, nf * 7), np.uint8)
    pad[:, :k] = payloads
    body = pad.reshape(n, nf, 7)
    tid = (np.arange(n) + tid0) & 0x1F
    j = np.arange(nf)
    tail = ((j == 0) * 0x80 | (j == nf - 1) * 0x40 | (j % 2) * 0x20)[None, :] | tid[:, None]
    data = np.concatenate([body, np.zeros((n, nf, 1), np.uint8)], axis=2)
    last_len = k - 7 * (nf - 1)
    dlc = np.full((n, nf), 8)
    dlc[:, -1] = last_len + 1
    data[:, :-1, 7] = tail[:, :-1]
    data[np.arange(n), -1, last_len] = tail[:, -1]
    return (np.repeat(t, nf), np.full(n * nf, mid), data.reshape(n * nf, 8), dlc.ravel())


def _ticks(t: np.ndarray, hz: float) -> np.ndarray:
    k = np.floor((t - t[0]) * hz + 1e-9)
    return np.concatenate([[True], np.diff(k) > 0])


def _packed(layout: struct.Struct, rows: list) -> np.ndarray:
    """Payloads of equal layout as (n, size) uint8 (struct per row: exact DSDL layout)."""
    return np.frombuffer(b"".join(layout.pack(*r) for r in rows), np.uint8).reshape(
        len(rows), layout.size)


def node_frames(df: pd.DataFrame, node: int, *, imu_hz: float = 100.0, mag_hz: float = 50.0,
                temp_hz: float = 1.0, t0: float = 0.0, uptime0: int = 0,
                signature_crc: dict | None = None) -> dict:
    """Frames of one node sending ``df`` (time_s, temp_c, gyro, accel, mag in the samples
    contract): {"t", "id", "data" (m, 8), "dlc"} sorted by time."""
    import dronecan

    from thermocal.acquisition.dronecan_rx import _types

    types = _types()
    crc = {k: dronecan.get_dronecan_data_type(v()).base_crc for k, v in types.items()}
    crc.update(signature_crc or {})
    t = df["time_s"].to_numpy()
    g = df[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    a = df[["accel_x", "accel_y", "accel_z"]].to_numpy()
    m = df[["mag_x", "mag_y", "mag_z"]].to_numpy() / GAUSS_TO_UT
    dt = float(np.float32(1.0 / imu_hz))
    parts = []

    def add(dtid, sel, rows, layout):
        mid = (PRIORITY << 24) | (dtid << 8) | node
        parts.append(_frames(_packed(layout, rows), t0 + t[sel], mid, crc[dtid]))

    sel = np.flatnonzero(_ticks(t, imu_hz))
    add(RAW_IMU, sel, [(int(round(t[i] * 1e6)).to_bytes(7, "little"), dt, *g[i], *(g[i] * dt),
                        *a[i], *(a[i] * dt)) for i in sel], struct_layout(types[RAW_IMU])[0])
    sel = np.flatnonzero(_ticks(t, mag_hz))
    add(MAG2, sel, [(0, *m[i]) for i in sel], struct_layout(types[MAG2])[0])
    sel = np.flatnonzero(_ticks(t, temp_hz))
    add(TEMPERATURE, sel, [(0, df["temp_c"].iat[i] + KELVIN, 0) for i in sel],
        struct_layout(types[TEMPERATURE])[0])
    sel = np.flatnonzero(_ticks(t, 1.0))
    add(NODE_STATUS, sel, [(uptime0 + int(t[i] - t[0]), 0, 0) for i in sel],
        struct.Struct("<IBH"))
    out = {k: np.concatenate([p[j] for p in parts]) for j, k in enumerate(("t", "id", "data",
                                                                           "dlc"))}
    order = np.argsort(out["t"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def merge_frames(*frames: dict) -> dict:
    """Several nodes' frames in one time order."""
    out = {k: np.concatenate([f[k] for f in frames]) for k in ("t", "id", "data", "dlc")}
    order = np.argsort(out["t"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def to_messages(frames: dict):
    import can

    return [can.Message(timestamp=float(ts), arbitration_id=int(mid), data=bytes(d[:n]),
                        is_extended_id=True, dlc=int(n))
            for ts, mid, d, n in zip(frames["t"], frames["id"], frames["data"], frames["dlc"])]


class NodeInfoResponder:
    """Answers the GetNodeInfo requests to the nodes in ``info`` that arrive on ``bus``;
    the answers are stamped ``clock()`` (the simulated clock of the frames sent), with
    the uptime counted from ``start``."""

    def __init__(self, bus, info: dict, clock, start: float):
        self.bus, self.info, self.clock, self.start = bus, info, clock, start
        self.answered = 0

    def answer(self, wait_s: float) -> None:
        """Answer the requests that arrive within ``wait_s``."""
        end = time.monotonic() + wait_s
        while True:
            m = self.bus.recv(timeout=max(end - time.monotonic(), 0.0))
            if m is None:
                return
            mid = m.arbitration_id
            dest = (mid >> 8) & 0x7F
            if (m.is_extended_id and mid & 0x80 and mid & 0x8000 and (mid >> 16) & 0xFF == 1
                    and dest in self.info and m.data):
                now = self.clock()
                for r in info_response(self.info[dest], dest, mid & 0x7F, m.data[-1] & 0x1F,
                                       int(now - self.start), now):
                    self.bus.send(r)
                self.answered += 1


def _infos(nodes, info: dict | None, silent_info, seed: int) -> dict:
    out = ({int(n): node_info(int(n), seed) for n in nodes} if info is None
           else {int(k): v for k, v in info.items()})
    for n in silent_info:
        out.pop(int(n), None)
    return out


class DroneCANNodes:
    """Send pre-built node frames on a python-can ``virtual`` channel from a thread and
    answer GetNodeInfo requests to the nodes in ``info`` ({node: :func:`node_info`},
    default: every node in the frames, except ``silent_info``)."""

    def __init__(self, frames: dict, channel: str, speed: float = math.inf,
                 info: dict | None = None, silent_info=(), seed: int = 0):
        import can

        self.frames = to_messages(frames)
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True,
                           preserve_timestamps=True)
        self.speed = speed
        self.info = _infos(frame_nodes(frames), info, silent_info, seed)
        self.sent = 0
        self._now = 0.0                     # time stamp of the last frame sent
        self._stop = threading.Event()
        self._all_sent = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dronecan-sim", daemon=True)

    @property
    def answered(self) -> int:
        return self._responder.answered

    def start(self) -> "DroneCANNodes":
        self._start_wall = self._now = time.time()
        self._responder = NodeInfoResponder(self.bus, self.info, lambda: self._now,
                                            self._start_wall)
        self._thread.start()
        return self

    @property
    def done(self) -> bool:
        return self._all_sent.is_set()

    def _run(self) -> None:
        t_first = self.frames[0].timestamp if self.frames else 0.0
        answer = self._responder.answer
        try:
            for i, msg in enumerate(self.frames):
                if self._stop.is_set():
                    break
                ts = msg.timestamp
                if math.isfinite(self.speed):
                    lag = (ts - t_first) / self.speed - (time.time() - self._start_wall)
                    if lag > 0:
                        answer(lag)
                msg.timestamp = self._now = self._start_wall + ts - t_first
                self.bus.send(msg)
                self.sent += 1
                if not i % 64:
                    answer(0.0)
        finally:
            self._all_sent.set()
        while not self._stop.is_set():          # still on the bus: keep answering
            answer(0.05)

    def wait(self, timeout: float | None = None) -> bool:
        """True once every frame was sent (the nodes still answer requests until stop)."""
        return self._all_sent.wait(timeout)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def frame_nodes(frames: dict) -> list[int]:
    """The node ids sending in ``frames``."""
    return sorted({int(i) & 0x7F for i in np.unique(frames["id"])}) if len(frames["id"]) else []


# --------------------------------------------------------------------------- simulated rig
DEFAULT_FIRST_NODE = 10


def simulated_node_ids(spec) -> list[int]:
    """Node ids of a rig's ``simulate.dronecan_nodes``: a count (ids 10, 11, ...) or a list
    of ids 1..126; ValueError naming the setting."""
    ids = (list(range(DEFAULT_FIRST_NODE, DEFAULT_FIRST_NODE + spec))
           if isinstance(spec, int) and not isinstance(spec, bool) else spec)
    if (not isinstance(ids, list) or not ids or len(set(ids)) != len(ids)
            or not all(isinstance(n, int) and 1 <= n <= 126 for n in ids)):
        raise ValueError(f"setting 'simulate.dronecan_nodes' = {spec!r}; give a count 1..32 "
                         "or a list of distinct node ids 1..126")
    if len(ids) > 32:
        raise ValueError(f"setting 'simulate.dronecan_nodes' = {spec!r}: at most 32 nodes")
    return ids


def rig_stream(frames: dict):
    """``frames`` as the virtual rig's extra frames: (time_s, order, id, data) in time
    order (order keeps equal times apart without comparing the data)."""
    for i, (t, mid, d, n) in enumerate(zip(frames["t"], frames["id"], frames["data"],
                                            frames["dlc"])):
        yield float(t), 1_000_000 + i, int(mid), bytes(d[:n])


class NodeInfoService:
    """GetNodeInfo answers for simulated nodes sent by the virtual rig: a thread with its
    own bus on the rig's channel, until :meth:`stop`."""

    def __init__(self, channel: str, info: dict, clock, start: float):
        import can

        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True,
                           preserve_timestamps=True)
        self.responder = NodeInfoResponder(self.bus, info, clock, start)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dronecan-info", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.responder.answer(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()
