"""Recorded CAN logs -> per-unit samples tables.

One reader class per log format behind one interface (:class:`LogFormat`), as
python-can's ``can.io`` does; the frames themselves are parsed by python-can's
own readers (``BLFReader``, ``ASCReader``, ``CanutilsLogReader``,
``CSVReader``, ``TRCReader``, ``MF4Reader``).  Frames are decoded in bulk with
:meth:`thermocal.acquisition.can_codec.CanCodec.decode_bulk` and assembled
with the recorder's :class:`~thermocal.acquisition.recorder.SampleAssembler`,
so an ingest of a recorder's raw log gives the samples it recorded live.

Damaged logs cost only the damaged part:

* text logs (candump ``.log``, python-can ``.csv``, Vector ``.asc``, also
  gzip-compressed): a line python-can cannot parse, a line with undecodable
  bytes, a frame whose data length disagrees with its DLC, or (ASC) a line
  that is no ASC statement is skipped and reading resumes on the next line;
* BLF: a log container that does not decompress or whose header is
  overwritten is skipped and reading resumes at the next intact container
  (objects split across the damaged container are lost with it); a second
  ``LOGG`` file header (two BLF files concatenated) starts a new recording.

Every damaged range is listed in the report (``damaged``: line or byte range,
frames lost, why).  A time stamp that jumps back by more than
:data:`JUMP_BACK_S` and stays there starts a new recording (two logs
concatenated); a single frame whose time is out of line with both neighbours
is a damaged frame.  A log without a single CAN frame is an :class:`IngestError`.

To add a format, subclass :class:`LogFormat` and register the suffix in
:data:`FORMATS` (``open_log`` dispatches on it).

API::

    parts, report = read_log("raw.blf", rig=None)   # [{unit_id: DataFrame}, ...] per recording
    tables, report = ingest_log("raw.blf")          # {unit_id: DataFrame} (one recording)
    reports = ingest(["a.blf", "b.asc"], "out/")    # writes out/<log stem>/<unit_id>.parquet
"""
from __future__ import annotations

import contextlib
import glob
import gzip
import io
import math
import mmap
import os
import re
import shutil
import struct
import tempfile
import zlib
from pathlib import Path
from typing import Iterator

import pandas as pd

from thermocal.acquisition.can_codec import CanCodec, messages_to_arrays
from thermocal.acquisition.dronecan_rx import dronecan_decoder
from thermocal.acquisition.recorder import SampleAssembler, _safe_name, load_rig
from thermocal.acquisition.samples import validate_samples, write_json_atomic, write_samples

#: A time stamp this far (s) behind the newest one starts a new recording.
JUMP_BACK_S = 1.0
#: Frames handed to the decoder at once.
BATCH_FRAMES = 100_000
#: Damaged ranges shown on the console line (all of them are in ingest.json).
SHOWN_RANGES = 4
BLF_HEADER_SIZE = 144
_CTRL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f\ufffd]")


class IngestError(ValueError):
    """A log that cannot be read at all; the message names the file and the fix."""


# =========================================================================== formats
class LogFormat:
    """One log file read as python-can Messages, skipping what is damaged.

    :meth:`messages` yields ``(message, where)`` with ``where`` the line number
    (text logs) or byte offset (binary logs) the frame came from; damaged ranges
    are appended to :attr:`damaged` as ``{first, last, lost, why}`` and a
    truncated end is described in :attr:`truncated`.  ``unit`` says what
    ``where`` counts ("line" or "byte").
    """

    unit = "frame"
    name = "log"

    def __init__(self, path: Path):
        self.path = path
        self.damaged: list[dict] = []
        self.truncated: str | None = None

    def messages(self) -> Iterator[tuple[object, int]]:  # pragma: no cover - interface
        raise NotImplementedError

    def _damage(self, first: int, last: int, lost: int | None, why: str) -> None:
        d = self.damaged
        if d and self.unit == "line" and d[-1]["last"] + 1 >= first >= d[-1]["first"]:
            d[-1]["last"] = last                 # consecutive damaged lines: one range
            if why not in d[-1]["why"]:
                d[-1]["why"] += f"; {why}"
            d[-1]["lost"] = (d[-1]["lost"] or 0) + (lost or 0)
        else:
            d.append({"first": first, "last": last, "lost": lost, "why": why})


class _Lines:
    """Text lines for a python-can reader: counts them, keeps those read since
    the last frame, and can push lines back (a header for a restarted reader)."""

    def __init__(self, f):
        self._f = f
        self.line = 0
        self.pending: list[tuple[int, str]] = []
        self._back: list[str] = []

    def __iter__(self):
        return self

    def __next__(self) -> str:
        if self._back:
            return self._back.pop()
        s = self._f.readline()
        if not s:
            raise StopIteration
        self.line += 1
        self.pending.append((self.line, s))
        return s

    def readline(self) -> str:
        try:
            return next(self)
        except StopIteration:
            return ""

    def push_back(self, s: str) -> None:
        self._back.append(s)

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self) -> None:
        self._f.close()


class TextLog(LogFormat):
    """A line-per-frame text log read by a python-can text reader that is
    restarted on the line after one it could not parse."""

    unit = "line"
    reader_name = ""

    def _open_text(self):
        if self.path.suffix.lower() == ".gz":
            return gzip.open(self.path, "rt", encoding="utf-8", errors="replace", newline=None)
        return open(self.path, "r", encoding="utf-8", errors="replace", newline=None)

    def _new_reader(self, lines: _Lines, previous):
        import can

        return getattr(can, self.reader_name)(lines)

    def _known(self, lineno: int, text: str) -> bool:
        """Whether a line the reader skipped without a frame is a legitimate one."""
        return not text.strip()

    def messages(self):
        with self._open_text() as f:
            lines = _Lines(f)
            reader = None
            while True:
                reader = self._new_reader(lines, reader)
                try:
                    for msg in reader:
                        *skipped, (lineno, text) = lines.pending
                        lines.pending = []
                        self._check_skipped(skipped)
                        why = _bad_text_frame(msg, text)
                        if why:
                            self._damage(lineno, lineno, 1, why)
                            continue
                        yield msg, lineno
                    self._check_skipped(lines.pending)
                    break
                except (ValueError, IndexError, KeyError, TypeError, struct.error) as exc:
                    *skipped, (lineno, text) = lines.pending or [(lines.line, "")]
                    lines.pending = []
                    self._check_skipped(skipped)
                    self._damage(lineno, lineno, 1, f"unreadable line ({_first_line(exc)})")
                except (EOFError, OSError, zlib.error) as exc:   # e.g. a cut-off .gz
                    self.truncated = f"reading stopped at line {lines.line}: {_first_line(exc)}"
                    break
            if lines.line and not self.truncated:
                self._check_end(f, lines)

    def _check_skipped(self, skipped) -> None:
        for lineno, text in skipped:
            if _CTRL.search(text) or not self._known(lineno, text):
                self._damage(lineno, lineno, 1, "not a frame line (garbage)")

    def _check_end(self, f, lines: _Lines) -> None:
        if self.path.suffix.lower() == ".gz":
            return
        size = self.path.stat().st_size
        with open(self.path, "rb") as b:
            b.seek(max(0, size - 64))
            tail = b.read()
        if not tail.endswith((b"\n", b"\r")):
            self.truncated = (f"the last line ({lines.line}) is incomplete (file truncated); "
                              "it was checked like any other")


def _bad_text_frame(msg, text: str) -> str | None:
    """Why a frame parsed from a text line cannot be trusted (None when it can)."""
    if _CTRL.search(text):
        return "undecodable bytes in the line"
    if not math.isfinite(msg.timestamp):
        return "time stamp is not a number"
    if not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd) and len(msg.data) != msg.dlc:
        return f"{len(msg.data)} data bytes for DLC {msg.dlc}"
    return None


class CandumpLog(TextLog):
    """``candump -L`` / python-can ``CanutilsLogWriter`` (``.log``)."""

    name = "candump"
    reader_name = "CanutilsLogReader"


class CsvLog(TextLog):
    """python-can ``CSVWriter`` (``.csv``: ``timestamp,arbitration_id,extended,remote,error,dlc,data``)."""

    name = "csv"
    reader_name = "CSVReader"
    HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data\n"

    def _new_reader(self, lines, previous):
        if previous is not None:
            lines.push_back(self.HEADER)    # CSVReader skips its first line as the header
        return super()._new_reader(lines, previous)

    def _known(self, lineno, text):
        return lineno == 1 or not text.strip()


class AscLog(TextLog):
    """Vector ASC (``.asc``) as written by CANalyzer/CANoe or python-can ``ASCWriter``."""

    name = "asc"
    reader_name = "ASCReader"
    _STATEMENT = re.compile(r"\s*(\d+\.\d+\s|date\s|base\s|//|(no\s+)?internal\s+events|"
                            r"begin\s+triggerblock|end\s+triggerblock|$)", re.IGNORECASE)

    def _new_reader(self, lines, previous):
        reader = super()._new_reader(lines, previous)
        if previous is not None:            # keep base / start time; skip the header parse
            state = {k: v for k, v in vars(previous).items() if k != "file"}
            vars(reader).update(state)
            lines.push_back("no internal events logged\n")
        return reader

    def _known(self, lineno, text):
        return bool(self._STATEMENT.match(text))

    def _check_end(self, f, lines):
        super()._check_end(f, lines)
        if self.truncated is None and self.path.suffix.lower() != ".gz":
            with open(self.path, "rb") as b:
                b.seek(max(0, self.path.stat().st_size - 256))
                tail = b.read().lower()
            if b"end triggerblock" not in tail:
                self.truncated = ("no 'End TriggerBlock' line: the log was not closed "
                                  "(truncated?)")


class PythonCanLog(LogFormat):
    """Any other format python-can reads (``.trc``, ``.mf4``, ``.blf.gz``, ...):
    read to the first damage, which ends the log."""

    unit = "frame"

    def messages(self):
        import can

        reader = can.LogReader(str(self.path))
        n = 0
        try:
            for msg in reader:
                n += 1
                yield msg, n
        except Exception as exc:
            self.truncated = f"reading stopped after frame {n}: {_first_line(exc)}"
        finally:
            with contextlib.suppress(Exception):
                reader.stop()


class BlfLog(LogFormat):
    """Vector BLF: the file is walked container by container (each is checked by
    decompressing it); python-can's ``BLFReader`` parses the objects inside.
    A damaged container is skipped and reading resumes at the next intact one;
    a second ``LOGG`` header (two BLF files concatenated) is read as a new file."""

    unit = "byte"
    name = "blf"
    header_file_size = 0

    def messages(self):
        import can
        import can.io.blf as blf

        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = _blf_header(f.read(blf.FILE_HEADER_STRUCT.size), blf)
            if head is None:
                raise IngestError(f"{self.path}: not a BLF file (no 'LOGG' header); check the "
                                  "file type")
            self.header_file_size = head[10]
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                scan = self._scan(buf, size, head[1], blf)
                header, resync = bytes(buf[:head[1]]), False
                while True:
                    stream = _BlfStream(header, scan, resync, blf)
                    try:
                        for msg in can.BLFReader(stream):
                            yield msg, stream.current
                    except (blf.BLFParseError, struct.error, ValueError) as exc:
                        self._damage(stream.current, stream.current_end - 1, None,
                                     f"damaged object in the BLF container at byte "
                                     f"{stream.current} ({_first_line(exc)})")
                        resync = True
                        continue
                    if stream.stop is None:      # end of file
                        break
                    header, resync = stream.stop
            finally:
                buf.close()

    def _scan(self, buf, size: int, pos: int, blf):
        """``(pos, end, data)`` per intact container; ``("break", header or None)``
        where the chain of containers is interrupted (damage or a new file)."""
        while pos < size:
            if size - pos < blf.OBJ_HEADER_BASE_STRUCT.size:
                self.truncated = f"file truncated: {size - pos} byte(s) after the last object"
                return
            item = _blf_container(buf, pos, size, blf)
            if item is not None:
                end, data, cut = item
                if cut:
                    self.truncated = (f"file truncated: the BLF container starting at byte "
                                      f"{pos} is incomplete (its readable part is kept)")
                if data is not None:
                    yield pos, end, data
                pos = end
                continue
            head = _blf_header(buf[pos:pos + blf.FILE_HEADER_STRUCT.size], blf)
            nxt = pos if head is not None else self._next_intact(buf, pos + 1, size, blf)
            if nxt > pos:
                self._damage(pos, nxt - 1, None, "damaged BLF container (does not decompress "
                             "or its header is overwritten)")
            head = _blf_header(buf[nxt:nxt + blf.FILE_HEADER_STRUCT.size], blf)
            if head is not None:                  # a second BLF file starts here
                yield "break", (bytes(buf[nxt:nxt + head[1]]), False)
                pos = nxt + head[1]
            else:
                yield "break", None
                pos = nxt

    @staticmethod
    def _next_intact(buf, start: int, size: int, blf) -> int:
        """Offset of the next intact container or BLF file header at or after ``start``."""
        pos = start
        while True:
            lobj, logg = buf.find(b"LOBJ", pos), buf.find(b"LOGG", pos)
            cands = sorted(c for c in (lobj, logg) if c >= 0)
            if not cands:
                return size
            c = cands[0]
            if c == logg and _blf_header(buf[c:c + blf.FILE_HEADER_STRUCT.size], blf):
                return c
            if c == lobj and _blf_container(buf, c, size, blf, containers_only=True):
                return c
            pos = c + 1


def _blf_header(data: bytes, blf):
    if len(data) < blf.FILE_HEADER_STRUCT.size:
        return None
    head = blf.FILE_HEADER_STRUCT.unpack_from(data)
    if head[0] != b"LOGG" or not blf.FILE_HEADER_STRUCT.size <= head[1] <= 4096:
        return None
    return head


def _blf_container(buf, pos: int, size: int, blf, containers_only: bool = False):
    """``(end, data, truncated)`` for the object at ``pos`` (data None for a top-level
    object that is no container), or None when it is damaged."""
    base = blf.OBJ_HEADER_BASE_STRUCT
    if pos + base.size > size:
        return None
    sig, hsize, _, obj_size, obj_type = base.unpack_from(buf, pos)
    if sig != b"LOBJ" or obj_size < base.size:
        return None
    end = pos + obj_size + obj_size % 4
    if obj_type != blf.LOG_CONTAINER:
        return None if containers_only or end > size else (end, None, False)
    if hsize != base.size or obj_size < base.size + blf.LOG_CONTAINER_STRUCT.size:
        return None
    method, usize = blf.LOG_CONTAINER_STRUCT.unpack_from(buf, pos + base.size)
    cut = pos + obj_size > size
    body = buf[pos + base.size + blf.LOG_CONTAINER_STRUCT.size:min(pos + obj_size, size)]
    try:
        if method == blf.ZLIB_DEFLATE and cut:
            data = b""
            with contextlib.suppress(zlib.error):
                data = zlib.decompressobj().decompress(body)
        elif method == blf.ZLIB_DEFLATE:
            data = zlib.decompress(body)
        elif method == blf.NO_COMPRESSION:
            data = bytes(body)
        else:
            return None
    except zlib.error:
        return None
    if cut:                  # the last container, cut off: keep what decompresses
        return size, data, True
    return (end, data, False) if len(data) == usize else None


class _BlfStream(io.RawIOBase):
    """A BLF file made of a header and already-checked container payloads, served
    lazily (each as an uncompressed container) to python-can's ``BLFReader``;
    it ends where the scan reports a break (kept in :attr:`stop`)."""

    def __init__(self, header: bytes, scan, resync: bool, blf):
        self._scan = scan
        self._blf = blf
        self._header = header
        self._buf = bytearray(header)
        self._resync = resync          # the first object may be the rest of a lost one
        self._done = False
        self.stop = None
        self.current = self.current_end = 0

    def readable(self) -> bool:
        return True

    def _more(self) -> bool:
        if self._done:
            return False
        item = next(self._scan, None)
        if item is None or item[0] == "break":
            self._done = True
            if item is not None:       # same file after damage, or the next file's header
                self.stop = item[1] if item[1] is not None else (self._header, True)
            return False
        pos, end, data = item
        if self._resync:
            k = data.find(b"LOBJ")
            data = data[k:] if k >= 0 else b""
            self._resync = False
        blf = self._blf
        size = blf.OBJ_HEADER_BASE_STRUCT.size + blf.LOG_CONTAINER_STRUCT.size + len(data)
        self._buf += blf.OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", blf.OBJ_HEADER_BASE_STRUCT.size, 1,
                                                     size, blf.LOG_CONTAINER)
        self._buf += blf.LOG_CONTAINER_STRUCT.pack(blf.NO_COMPRESSION, len(data))
        self._buf += data
        self._buf += b"\0" * (size % 4)
        self.current, self.current_end = pos, end
        return True

    def read(self, n: int = -1) -> bytes:
        while (n is None or n < 0 or len(self._buf) < n) and self._more():
            pass
        n = len(self._buf) if n is None or n < 0 else min(n, len(self._buf))
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out


#: suffix -> reader class; ``.gz`` is looked through for the text formats.
FORMATS: dict[str, type[LogFormat]] = {".asc": AscLog, ".log": CandumpLog, ".csv": CsvLog,
                                        ".blf": BlfLog, ".trc": PythonCanLog,
                                        ".mf4": PythonCanLog}
FORMAT_HINT = ".blf, .asc, .log (candump) or .csv (python-can), optionally .gz"


def log_format(path: Path) -> type[LogFormat]:
    """The reader class for a log file name (``IngestError`` when unknown)."""
    suffix = path.suffix.lower()
    inner = Path(path.stem).suffix.lower() if suffix == ".gz" else suffix
    cls = FORMATS.get(inner)
    if cls is None:
        raise IngestError(f"{path}: unknown log format '{suffix}'; use {FORMAT_HINT}")
    if suffix == ".gz" and not issubclass(cls, TextLog):
        return PythonCanLog
    return cls


def open_log(path: str | os.PathLike) -> LogFormat:
    """A reader for one log, after the checks that need no parsing."""
    path = Path(path)
    if not path.exists():
        raise IngestError(f"{path}: log file not found")
    if path.is_dir():
        raise IngestError(f"{path}: is a folder; give the log files in it")
    cls = log_format(path)
    if path.stat().st_size == 0:
        raise IngestError(f"{path}: log file is empty")
    if path.suffix.lower() == ".gz":
        with open(path, "rb") as f:
            if f.read(2) != b"\x1f\x8b":
                raise IngestError(f"{path}: not a gzip file although named .gz; check the "
                                  "file type")
    if cls is CsvLog:
        _check_can_csv_header(path)
    return cls(path)


def _check_can_csv_header(path: Path) -> None:
    """A .csv must be python-can's CSV log (header ``timestamp,arbitration_id,…``)."""
    with open(path, "rb") as f:
        head = f.readline(4096).decode("utf-8", "replace").strip().lower()
    cols = [c.strip() for c in head.split(",")]
    if cols[:2] == ["timestamp", "arbitration_id"]:
        return
    if "time_s" in cols and "unit_id" in cols:
        raise IngestError(f"{path}: this is a samples table (columns time_s, unit_id, …), not a "
                          "CAN log; use it directly (thermocal fit, or put it under data/raw/)")
    raise IngestError(f"{path}: not a python-can CSV log (header {head[:60]!r}, expected "
                      "'timestamp,arbitration_id,extended,remote,error,dlc,data')")


# =========================================================================== recordings
def _recordings(log: LogFormat) -> Iterator[tuple[int, object, int]]:
    """``(recording index, message, where)``: a new recording where time jumps back
    by more than JUMP_BACK_S for good; a frame out of line with both neighbours
    (its time differs from the frames before and after, which agree) is damaged."""
    rec, prev, held = 0, None, None         # prev: newest time of this recording
    for item in _checked(log):
        if held is not None:
            keep, rec, prev = _place(log, held, item, rec, prev)
            if keep:
                yield rec, *held
        held = item
    if held is not None:
        keep, rec, prev = _place(log, held, None, rec, prev)
        if keep:
            yield rec, *held


def _place(log: LogFormat, item, nxt, rec: int, prev):
    (msg, where), t = item, item[0].timestamp
    if prev is None:
        return True, rec, t
    if abs(t - prev) <= JUMP_BACK_S:
        return True, rec, max(prev, t)
    if nxt is not None and abs(nxt[0].timestamp - prev) <= JUMP_BACK_S:
        log._damage(where, where, 1, f"time stamp {t:.6f} out of line with its neighbours")
        return False, rec, prev
    return True, rec + (t < prev), t        # back: a new recording; forward: a pause


def _checked(log: LogFormat):
    """The reader's frames; each damaged range gets the times of the frames
    around it (to estimate what a binary range lost) and the log its frame rate."""
    done, first, last, count = 0, None, None, 0
    for msg, where in log.messages():
        for d in log.damaged[done:]:
            d.setdefault("t_before", last)
            d.setdefault("t_after", msg.timestamp)
        done = len(log.damaged)
        if first is None:
            first = msg.timestamp
        last = msg.timestamp
        count += 1
        yield msg, where
    for d in log.damaged[done:]:
        d.setdefault("t_before", last)
        d.setdefault("t_after", None)
    log.rate = count / (last - first) if count > 1 and last > first else None


def read_log(path: str | os.PathLike, rig=None, dbc=None, codec: CanCodec | None = None
             ) -> tuple[list[dict[str, pd.DataFrame]], dict]:
    """Per-unit samples of each recording in one log, and the log's report."""
    log = open_log(path)
    path = log.path
    cfg = load_rig(rig) if rig is not None else None
    codec = codec or CanCodec(dbc or (cfg.dbc if cfg else None))

    def assembler():
        return SampleAssembler(codec, cfg.units if cfg else None,
                               cfg.channels if cfg else ("gyro", "accel", "mag", "temp"),
                               holdback_s=cfg.holdback_s if cfg else 0.1)

    def rows(i: int, final: bool = False):      # DBC rows and DroneCAN rows, one time base
        return dcs[i].rows_beside(msgs, asms[i].emit(final=final), asms[i].t0, final)

    report: dict = {"log": str(path), "format": log.name, "bytes": path.stat().st_size,
                    "frames": 0, "error_frames": 0, "foreign_frames": 0}
    recs: list[dict] = []
    asms: list[SampleAssembler] = []
    dcs: list = []                              # DroneCAN nodes in the log (passive decoder)
    parts: list[dict[str, list[pd.DataFrame]]] = []
    msgs: list = []
    cur = -1

    def flush():
        if msgs:
            asms[cur].feed(messages_to_arrays(msgs))
            _collect(parts[cur], rows(cur))
            recs[cur]["frames"] += len(msgs)
            msgs.clear()

    try:
        for rec, msg, where in _recordings(log):
            if rec != cur:
                flush()
                if cur >= 0:
                    _collect(parts[cur], rows(cur, final=True))
                cur = rec
                asms.append(assembler())
                dcs.append(dronecan_decoder(cfg))
                parts.append({})
                recs.append({"first": f"{log.unit} {where}", "frames": 0,
                             "start_time": msg.timestamp})
            recs[cur]["last"] = f"{log.unit} {where}"
            recs[cur]["end_time"] = msg.timestamp
            msgs.append(msg)
            if len(msgs) >= BATCH_FRAMES:
                flush()
    except IngestError:
        raise
    except Exception as exc:  # a reader failing in a way not caught inside: keep what was read
        log.truncated = f"reading stopped: {_first_line(exc)}"
    flush()
    if cur >= 0:
        _collect(parts[cur], rows(cur, final=True))
    report["frames"] = sum(r["frames"] for r in recs)
    if report["frames"] == 0:
        why = (f"; {len(log.damaged)} damaged range(s), the first: {log.damaged[0]['why']}"
               if log.damaged else "")
        raise IngestError(f"{path}: no CAN frames in this file (not a {log.name} log?{why}); "
                          "check the file type")
    report["damaged"] = _damage_list(log)
    report["frames_lost"] = sum(d["frames_lost"] or 0 for d in report["damaged"])
    report["truncated"] = log.truncated
    if log.name == "blf":
        _check_blf_header(log, report)
    report["complete"] = not report["damaged"] and not report["truncated"]
    report["reason"] = damage_summary(report) or None
    tables_per_rec = []
    for i, (asm, p) in enumerate(zip(asms, parts)):
        report["error_frames"] += asm.error_frames
        report["foreign_frames"] += asm.foreign_frames
        recs[i]["units"] = {u.unit_id: u.summary() for u in asm.units.values()}
        if dcs[i].nodes:
            recs[i]["units"].update(dcs[i].unit_summaries())
            recs[i]["dronecan"] = dcs[i].summary()
        tables = {uid: validate_samples(pd.concat(chunks, ignore_index=True),
                                        f"{path} unit {uid}") for uid, chunks in p.items()}
        tables_per_rec.append(tables)
    report["recordings"] = recs
    report["units"] = recs[0]["units"] if len(recs) == 1 else {}
    if len(recs) == 1 and "dronecan" in recs[0]:
        report["dronecan"] = recs[0]["dronecan"]
    if not any(tables_per_rec):
        report["note"] = "no thermocal unit telemetry in this log (check the DBC / node ids)"
    return tables_per_rec, report


def _check_blf_header(log: BlfLog, report: dict) -> None:
    hsize = getattr(log, "header_file_size", 0)
    if report["truncated"]:
        return
    if hsize <= BLF_HEADER_SIZE:
        report["truncated"] = "BLF header never finalised (the writer did not stop cleanly)"
    elif report["bytes"] < hsize:
        report["truncated"] = f"file truncated: the header says {hsize} bytes"


def _damage_list(log: LogFormat) -> list[dict]:
    """The damaged ranges for the report, in file order, with the frames lost
    (counted for text lines; estimated from the time gap and frame rate for bytes)."""
    out = []
    rate = getattr(log, "rate", None)
    for d in sorted(log.damaged, key=lambda d: d["first"]):
        r = {log.unit + "s": [d["first"], d["last"]], "frames_lost": d["lost"], "why": d["why"]}
        before, after = d.get("t_before"), d.get("t_after")
        if before is not None and after is not None:
            r["time_gap_s"] = round(after - before, 6)
        if d["lost"] is None:
            if rate and before is not None and after is not None and after >= before:
                r["frames_lost"] = max(0, round((after - before) * rate) - 1)
                r["estimated"] = True
        out.append(r)
    return out


def damage_summary(report: dict) -> str:
    """One line: every damaged range (the first few), frames lost, truncation, recordings."""
    bits = []
    dmg = report.get("damaged") or []
    if dmg:
        key = next(k for k in dmg[0] if k in ("lines", "bytes", "frames"))
        rngs = [f"{d[key][0]}" if d[key][0] == d[key][1] else f"{d[key][0]}-{d[key][1]}"
                for d in dmg[:SHOWN_RANGES]]
        more = f" and {len(dmg) - SHOWN_RANGES} more" if len(dmg) > SHOWN_RANGES else ""
        lost = report.get("frames_lost", 0)
        est = "~" if any(d.get("estimated") for d in dmg) else ""
        bits.append(f"damaged {key} {', '.join(rngs)}{more} skipped ({est}{lost} frame(s) lost)")
    if report.get("truncated"):
        bits.append(report["truncated"])
    return "; ".join(bits)


def ingest_log(path: str | os.PathLike, rig=None, dbc=None,
               codec: CanCodec | None = None) -> tuple[dict[str, pd.DataFrame], dict]:
    """Per-unit samples of a log holding one recording, and its report."""
    parts, report = read_log(path, rig, dbc, codec)
    if len(parts) > 1:
        raise IngestError(f"{path}: holds {len(parts)} recordings (the time jumps back); "
                          "use read_log() or `thermocal ingest`, which keeps them apart")
    return (parts[0] if parts else {}), report


def _collect(parts: dict, rows: pd.DataFrame | None) -> None:
    if rows is None:
        return
    for uid, part in rows.groupby("unit_id", sort=False):
        parts.setdefault(str(uid), []).append(part)


def _first_line(exc: BaseException) -> str:
    s = str(exc).strip()
    return f"{type(exc).__name__}: {s.splitlines()[0]}" if s else type(exc).__name__


# =========================================================================== ingest
def resolve_inputs(paths) -> list[Path]:
    """Log paths with unexpanded wildcards expanded; every one must exist and
    have a known format, and no two may share a name — checked before anything
    is written."""
    out = expand_inputs(paths)
    for p in out:
        open_log(p)
    return out


def expand_inputs(paths) -> list[Path]:
    """Input paths of any kind (CAN, flight log, outside format) with unexpanded
    wildcards expanded; every one must exist, and no two may be written to the same
    ``-o/<name>`` folder."""
    out: list[Path] = []
    for p in paths:
        s = str(p)
        if not os.path.exists(s) and glob.has_magic(s):
            hits = sorted(glob.glob(s))
            if not hits:
                raise IngestError(f"{s}: not found (no file matches this pattern)")
            out.extend(Path(h) for h in hits)
        else:
            out.append(Path(s))
    if not out:
        raise IngestError("ingest: no log files given")
    for p in out:
        if not p.exists():
            raise IngestError(f"{p}: log file not found")
    stems = [_stem(p) for p in out]
    dup = next((s for s in stems if stems.count(s) > 1), None)
    if dup:
        raise IngestError(f"ingest: two logs are named '{dup}'; rename one or ingest them "
                          "into separate -o folders")
    return out


def _stem(p: Path) -> str:
    return Path(p.stem).stem if p.suffix.lower() == ".gz" else p.stem


def _first_frame(path: Path) -> None:
    """A log must hold at least one CAN frame (checked before anything is written)."""
    log = open_log(path)
    gen = log.messages()
    try:
        next(gen, None) or _no_frames(log)
    except IngestError:
        raise
    except Exception as exc:
        raise IngestError(f"{path}: not a readable {log.name} log ({_first_line(exc)}); "
                          "check the file type") from None
    finally:
        gen.close()


def _no_frames(log: LogFormat):
    raise IngestError(f"{log.path}: no CAN frames in this file (not a {log.name} log?); "
                      "check the file type")


def ingest(paths, out_dir: str | os.PathLike, rig=None, dbc=None) -> list[dict]:
    """Ingest logs into ``out_dir/<log stem>/<unit_id>.parquet`` with an
    ``ingest.json`` report beside them; a log holding several recordings gives
    ``<log stem>``, ``<log stem>-2``, ...  Returns one report per recording."""
    out_dir = Path(out_dir)
    paths = resolve_inputs(paths)
    cfg = load_rig(rig) if rig is not None else None
    codec = CanCodec(dbc or (cfg.dbc if cfg else None))
    dronecan_decoder(cfg)                   # the rig's dronecan section, checked up front
    for p in paths:
        _first_frame(p)
    reports = []
    for p in paths:
        parts, report = read_log(p, cfg, codec=codec)
        for i, tables in enumerate(parts):
            name = _stem(p) if i == 0 else f"{_stem(p)}-{i + 1}"
            rep = dict(report, recording=i + 1, of=len(parts), folder=str(out_dir / name),
                       units=report["recordings"][i]["units"])
            if "dronecan" in report["recordings"][i]:        # DroneCAN nodes of this recording
                rep["dronecan"] = report["recordings"][i]["dronecan"]
            if len(parts) > 1:
                rep["note_recordings"] = (f"{p.name} holds {len(parts)} recordings (the time "
                                          "jumps back); each has its own folder")
            _write_recording(out_dir / name, tables, rep)
            reports.append(rep)
    return reports


def _write_recording(dest: Path, tables: dict, report: dict) -> None:
    """Unit tables and ingest.json; a new folder appears only when complete."""
    fresh = not dest.exists()
    work = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=_mkdir(dest.parent))
                ) if fresh else dest
    try:
        report["samples"] = {}
        for uid, df in tables.items():
            u = (report.get("units") or {}).get(uid, {})   # residual timing error, DroneCAN id
            meta = {k: u[k] for k in ("slow_channel_timing", "dronecan") if u.get(k)}
            write_samples(df, work / f"{_safe_name(uid)}.parquet", metadata=meta or None)
            report["samples"][uid] = str(dest / f"{_safe_name(uid)}.parquet")
        write_json_atomic(work / "ingest.json", report)
        if fresh:
            os.chmod(work, 0o777 & ~_umask())
            os.rename(work, dest)
    except BaseException:
        if fresh:
            shutil.rmtree(work, ignore_errors=True)
        raise


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m
