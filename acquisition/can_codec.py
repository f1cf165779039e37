"""Unit telemetry on CAN: the DBC (``acquisition/thermocal.dbc``) and its codec.

The DBC defines four messages per unit (ids for node 0)::

    IMU_GYRO  0x100  gyro_x/y/z  int16 x 0.25 mrad/s   seq, status  (IMU rate, 200 Hz)
    IMU_ACCEL 0x110  accel_x/y/z int16 x 2.5 mm/s^2    seq, status  (IMU rate)
    MAG       0x120  mag_x/y/z   int16 x 0.01 uT       seq, status  (100 Hz)
    TEMP      0x130  temp_c      int16 x 0.01 degC     seq, status  (10 Hz)

A unit's node id (0..15) is added to the message id: IMU_GYRO of node 3 is
0x103.  ``seq`` is an 8-bit per-message counter (IMU_GYRO and IMU_ACCEL of one
sample carry the same value); ``status`` is a bit field (0x01 saturated,
0x02 sensor fault, 0x04 over temperature, 0x80 simulated unit).

:class:`CanCodec` encodes and decodes single frames through the cantools
database (no hand-packed bytes) and decodes arrays of frames in bulk with
numpy (:meth:`CanCodec.decode_bulk`), using shift/mask/scale tables built from
the signal definitions cantools loaded.  The bulk decoder handles little- and
big-endian, signed and unsigned integer signals; it refuses multiplexed and
float signals with a ValueError.  ``tests/test_can.py`` checks it against
``cantools``' own decode.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DEFAULT_DBC = Path(__file__).with_name("thermocal.dbc")
NODE_BITS = 4
NODE_MASK = (1 << NODE_BITS) - 1          # node id in the low 4 bits
MAX_NODES = NODE_MASK + 1                 # 16 units per bus
GYRO, ACCEL, MAG, TEMP = "IMU_GYRO", "IMU_ACCEL", "MAG", "TEMP"
STATUS_SATURATED, STATUS_FAULT, STATUS_OVERTEMP, STATUS_SIMULATED = 0x01, 0x02, 0x04, 0x80


class CodecError(ValueError):
    """Bad DBC or frame; the message names the file/message/signal and the fix."""


@dataclass
class _SignalTable:
    name: str
    big_endian: bool
    shift: int          # right shift of the 64-bit word (LE word or BE word)
    mask: np.uint64
    length: int
    signed: bool
    scale: float
    offset: float


@dataclass
class _MessageTable:
    name: str
    frame_id: int
    length: int
    signals: list[_SignalTable] = field(default_factory=list)


@dataclass
class DecodedBlock:
    """Frames of one message type decoded to columns.

    ``index`` are the positions of these frames in the input arrays, ``node``
    their node ids, ``signals`` maps signal name to float64 physical values.
    """
    message: str
    index: np.ndarray
    node: np.ndarray
    signals: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.index)


def _signal_table(msg, sig, source: str) -> _SignalTable:
    if getattr(sig, "is_float", False):
        raise CodecError(f"{source}: signal {msg.name}.{sig.name} is a float signal; the bulk "
                         "decoder supports integer signals only")
    if getattr(sig, "multiplexer_ids", None) or getattr(sig, "is_multiplexer", False):
        raise CodecError(f"{source}: signal {msg.name}.{sig.name} is multiplexed; the bulk "
                         "decoder does not support multiplexing")
    if sig.length > 64:
        raise CodecError(f"{source}: signal {msg.name}.{sig.name} is longer than 64 bits")
    if sig.byte_order == "little_endian":
        big, shift = False, sig.start
    else:
        # DBC big-endian start bit is the MSB in "sawtooth" numbering; convert
        # it to a position counted from the MSB of the big-endian 64-bit word.
        msb = 8 * (sig.start // 8) + (7 - sig.start % 8)
        big, shift = True, 64 - msb - sig.length
    if shift < 0 or shift + sig.length > 64:
        raise CodecError(f"{source}: signal {msg.name}.{sig.name} lies outside 8 data bytes")
    mask = np.uint64((1 << sig.length) - 1) if sig.length < 64 else np.uint64(0xFFFFFFFFFFFFFFFF)
    return _SignalTable(sig.name, big, shift, mask, sig.length, bool(sig.is_signed),
                        float(sig.scale), float(sig.offset))


class CanCodec:
    """The DBC loaded with cantools, plus a vectorised bulk decoder.

    Message ids in the DBC are those of node 0 and must have the low
    ``NODE_BITS`` bits clear; a frame's node id is ``arbitration_id & 0xF``.
    """

    def __init__(self, dbc: str | Path | None = None):
        import cantools

        self.path = Path(dbc) if dbc else DEFAULT_DBC
        if not self.path.exists():
            raise CodecError(f"{self.path}: DBC file not found; give the path of the unit "
                             "telemetry DBC (default acquisition/thermocal.dbc)")
        try:
            self.db = cantools.database.load_file(str(self.path), strict=True)
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CodecError(f"{self.path}: cannot load DBC ({first}); fix the file") from None
        self.tables: dict[int, _MessageTable] = {}
        for msg in self.db.messages:
            if msg.is_extended_frame or msg.frame_id & NODE_MASK or msg.frame_id > 0x7FF:
                raise CodecError(f"{self.path}: message {msg.name} id 0x{msg.frame_id:X} must be "
                                 "a standard id with the low 4 bits 0 (they carry the node id)")
            if msg.length > 8:
                raise CodecError(f"{self.path}: message {msg.name} is longer than 8 bytes; "
                                 "classic CAN only")
            table = _MessageTable(msg.name, msg.frame_id, msg.length)
            table.signals = [_signal_table(msg, s, str(self.path)) for s in msg.signals]
            self.tables[msg.frame_id] = table
        self._by_name = {m.name: m for m in self.db.messages}
        # lookup: (arbitration id >> NODE_BITS) -> message index, -1 = not ours
        self._lut = np.full(1 << (11 - NODE_BITS), -1, dtype=np.int16)
        self._order = list(self.tables.values())
        for i, t in enumerate(self._order):
            self._lut[t.frame_id >> NODE_BITS] = i

    # ---- single frames, through cantools --------------------------------
    def message(self, name: str):
        try:
            return self._by_name[name]
        except KeyError:
            raise CodecError(f"{self.path}: no message '{name}' in the DBC; it has "
                             f"{', '.join(self._by_name)}") from None

    def frame_id(self, name: str, node: int) -> int:
        if not 0 <= int(node) < MAX_NODES:
            raise CodecError(f"node id {node} out of range; use 0..{MAX_NODES - 1}")
        return self.message(name).frame_id | int(node)

    def signal_range(self, name: str) -> dict[str, tuple[float, float]]:
        """(minimum, maximum) in physical units of each signal of a message."""
        return {s.name: (float(s.minimum), float(s.maximum)) for s in self.message(name).signals}

    def encode(self, name: str, node: int, values: dict) -> tuple[int, bytes]:
        """(arbitration id, data) of message ``name`` from ``node``, encoded by cantools."""
        msg = self.message(name)
        return self.frame_id(name, node), bytes(msg.encode(values, scaling=True, strict=True))

    def decode(self, arbitration_id: int, data: bytes) -> tuple[str, int, dict] | None:
        """(message name, node, signals) decoded by cantools; None for a foreign id."""
        base = arbitration_id & ~NODE_MASK
        table = self.tables.get(base)
        if table is None or arbitration_id > 0x7FF:
            return None
        msg = self._by_name[table.name]
        values = msg.decode(bytes(data), decode_choices=False, scaling=True)
        return msg.name, arbitration_id & NODE_MASK, values

    # ---- arrays of frames, with numpy -----------------------------------
    def decode_bulk(self, arbitration_id: np.ndarray, data: np.ndarray,
                    dlc: np.ndarray | None = None,
                    is_extended: np.ndarray | None = None) -> dict[str, DecodedBlock]:
        """Decode arrays of frames to columns per message.

        ``arbitration_id``: (N,) ints; ``data``: (N, 8) uint8 (shorter payloads
        zero padded); ``dlc``: (N,) payload lengths (frames shorter than the
        message are skipped); ``is_extended``: (N,) bools (extended ids are
        skipped).  Frames with ids not in the DBC are skipped.
        """
        ids = np.asarray(arbitration_id, dtype=np.int64)
        data = np.ascontiguousarray(data, dtype=np.uint8)
        if data.ndim != 2 or data.shape[1] != 8 or data.shape[0] != ids.shape[0]:
            raise CodecError(f"decode_bulk: data must have shape (N, 8) with N = {len(ids)}, "
                             f"got {data.shape}")
        ok = (ids >= 0) & (ids <= 0x7FF)
        if is_extended is not None:
            ok &= ~np.asarray(is_extended, dtype=bool)
        msg_idx = np.full(len(ids), -1, dtype=np.int16)
        msg_idx[ok] = self._lut[ids[ok] >> NODE_BITS]
        le = data.view("<u8")[:, 0]
        be = None
        out: dict[str, DecodedBlock] = {}
        for i, table in enumerate(self._order):
            sel = msg_idx == i
            if dlc is not None:
                sel &= np.asarray(dlc) >= table.length
            index = np.flatnonzero(sel)
            signals: dict[str, np.ndarray] = {}
            for s in table.signals:
                if s.big_endian and be is None:
                    be = data.view(">u8")[:, 0]
                word = (be if s.big_endian else le)[index]
                raw = (word >> np.uint64(s.shift)) & s.mask
                if s.signed and s.length < 64:
                    val = raw.astype(np.int64)
                    val -= (val >> (s.length - 1) & 1) << s.length
                elif s.signed:
                    val = raw.view(np.int64)
                else:
                    val = raw
                signals[s.name] = val * s.scale + s.offset
            out[table.name] = DecodedBlock(table.name, index, (ids[index] & NODE_MASK).astype(np.int64),
                                           signals)
        return out


def messages_to_arrays(messages) -> dict[str, np.ndarray]:
    """python-can Messages to arrays: timestamp, arbitration_id, dlc, data (N, 8),
    is_extended, is_error (error frames and remote frames get dlc 0)."""
    msgs = list(messages)
    n = len(msgs)
    ts = np.fromiter((m.timestamp for m in msgs), dtype=np.float64, count=n)
    ids = np.fromiter((m.arbitration_id for m in msgs), dtype=np.int64, count=n)
    ext = np.fromiter((m.is_extended_id for m in msgs), dtype=bool, count=n)
    err = np.fromiter((m.is_error_frame for m in msgs), dtype=bool, count=n)
    rtr = np.fromiter((m.is_remote_frame for m in msgs), dtype=bool, count=n)
    raw = b"".join(bytes(m.data[:8]).ljust(8, b"\0") for m in msgs)
    data = np.frombuffer(raw, dtype=np.uint8).reshape(n, 8).copy() if n else np.zeros((0, 8), np.uint8)
    dlc = np.fromiter((min(len(m.data), 8) for m in msgs), dtype=np.int64, count=n)
    dlc[err | rtr] = 0
    return {"timestamp": ts, "arbitration_id": ids, "dlc": dlc, "data": data,
            "is_extended": ext, "is_error": err}
