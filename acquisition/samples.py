"""The samples table: the data contract between acquisition and the models.

One table per recording, one row per sample.  Parquet is the storage format
(CSV accepted on input).  Units are written into the Parquet schema metadata
under the key ``thermocal.units`` (JSON: column -> unit).

Columns (SI units):

==============  =======  =====  =============================================
column          dtype    unit   meaning
==============  =======  =====  =============================================
time_s          float64  s      monotonic, from recording start
unit_id         string          unit serial
temp_c          float64  °C     the unit's own temperature sensor
gyro_x/y/z      float64  rad/s  angular rate, gyro axes
accel_x/y/z     float64  m/s²   specific force: about +9.81 on the up axis at rest
mag_x/y/z       float64  µT     magnetic flux density, magnetometer axes
chamber_c       float64  °C     optional chamber / reference air temperature
==============  =======  =====  =============================================

A sensor group may be absent; extra columns are carried through.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from thermocal.models import unique_labels
from thermocal.models.constants import GRAVITY, SENSOR_UNITS, SENSORS  # noqa: F401 (re-exported)

SCHEMA_VERSION = 1

COLUMNS: dict[str, tuple[str, str, str]] = {
    "time_s": ("float64", "s", "monotonic, from recording start"),
    "unit_id": ("string", "", "unit serial"),
    "temp_c": ("float64", "degC", "the unit's own temperature sensor"),
    **{c: ("float64", "rad/s", "angular rate") for c in SENSORS["gyro"]},
    **{c: ("float64", "m/s^2", "specific force") for c in SENSORS["accel"]},
    **{c: ("float64", "uT", "magnetic flux density") for c in SENSORS["mag"]},
    "chamber_c": ("float64", "degC", "chamber or reference air temperature"),
}
REQUIRED = ["time_s", "unit_id"]
UNITS_METADATA_KEY = b"thermocal.units"
SENSOR_ATTR = "thermocal.sensor"     # DataFrame.attrs (and source-metadata) key: how outside
                                     # data were read (format, sensor description, scales)
SOURCE_METADATA_KEY = b"thermocal.source"   # JSON: where the samples came from (flight logs)


class SampleError(ValueError):
    """Bad samples input; the message names the file, the column and the fix."""


class NeedsSensorDescription(SampleError):
    """Bad samples input that a sensor description (``--sensor FILE``) would read: maker
    column names, other units, a time base or raw counts; the message says what to write."""


def sensors_present(df: pd.DataFrame) -> list[str]:
    """Sensor groups whose three columns are all present."""
    return [s for s, cols in SENSORS.items() if all(c in df.columns for c in cols)]


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    A failed write never leaves a file under the final name.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:      # name the file asked for, not the temporary one
        raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)   # mkstemp makes 0600; outputs get the usual mode
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def new_folder(dest: str | os.PathLike) -> Iterator[Path]:
    """Yield where to write the files of folder ``dest``: a temporary folder beside it,
    renamed to ``dest`` on success (a new folder appears only when complete, and is
    removed when the run fails or is interrupted), or ``dest`` itself when it exists."""
    dest = Path(dest)
    if dest.exists():
        yield dest
        return
    dest.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    try:
        yield work
        os.chmod(work, 0o777 & ~_UMASK)
        os.rename(work, dest)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise


def read_yaml_file(path: str | os.PathLike, what: str, hint: str = ""):
    """Parsed content of a YAML settings file (rig, profile, params).

    A missing file or a YAML syntax error raises ``ValueError`` naming the file
    (and the line): ``what`` names the kind of file, ``hint`` what to do when it
    is missing.
    """
    import yaml

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: {what} not found" + (f"; {hint}" if hint else ""))
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" at line {line + 1}" if line is not None else ""
        raise ValueError(f"{path}: not valid YAML{where}; fix the {what}") from None


class _Probe(Exception):
    pass


def check_writable(path: str | os.PathLike) -> None:
    """Fail now, with the errors :func:`atomic_output` would give, if ``path`` cannot be
    written (call before long work); leaves nothing behind."""
    try:
        with atomic_output(path):
            raise _Probe
    except _Probe:
        pass


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def to_arrow(df: pd.DataFrame, metadata: dict | None = None):
    """Arrow table with the contract's units (and ``metadata`` as ``thermocal.source``)
    in the schema metadata; the frame's float64 columns in non-nullable fields
    (:func:`_required_floats`)."""
    import pyarrow as pa

    table = pa.Table.from_pandas(df, preserve_index=False)
    table = _required_floats(table, [f.name for f, dtype in zip(table.schema, df.dtypes)
                                     if dtype == np.float64 and pa.types.is_float64(f.type)])
    units = {c: COLUMNS[c][1] for c in df.columns if c in COLUMNS}
    meta = dict(table.schema.metadata or {})
    meta[UNITS_METADATA_KEY] = json.dumps(units).encode()
    meta[b"thermocal.schema_version"] = str(SCHEMA_VERSION).encode()
    if metadata:
        meta[SOURCE_METADATA_KEY] = json.dumps(metadata, allow_nan=False).encode()
    return table.replace_schema_metadata(meta)


def _required_floats(table, names):
    """``table`` with its float64 columns ``names`` in non-nullable (Parquet: required)
    fields, a missing value stored as NaN: ``from_pandas`` makes pandas' NaN a null, read
    back as NaN.  A required column has no definition levels to decode (the read's
    costliest part after the copies, docs/performance.md); the frame read back is the
    same (a NaN is a NaN)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not names:
        return table
    names = set(names)
    cols, fields = [], []
    for field, col in zip(table.schema, table.columns):
        if field.name in names:
            if col.null_count:
                col = pc.fill_null(col, float("nan"))
            field = field.with_nullable(False)
        cols.append(col)
        fields.append(field)
    return pa.Table.from_arrays(cols, schema=pa.schema(fields, metadata=table.schema.metadata))


def write_samples(df: pd.DataFrame, path: str | os.PathLike,
                  metadata: dict | None = None) -> Path:
    """Write a samples table to Parquet atomically, units (and the source ``metadata``,
    see :func:`read_source`) in the schema metadata."""
    # row group by row group: Arrow holds one group at a time, not a copy of the table
    parts = (df.iloc[a:a + ROW_GROUP_ROWS] for a in range(0, max(len(df), 1), ROW_GROUP_ROWS))
    return write_samples_chunks(parts, path, metadata)


def _compression(schema) -> dict[str, str]:
    """Per column: float columns uncompressed, the rest (text) snappy.  Snappy finds
    nothing in sensor noise (0.01 % smaller, and their decode took 1.6 times as long);
    it halves ``time_s`` (its regular steps), but that is 4 % of a samples file and its
    decompression was a fifth of the file's read (docs/performance.md, fifth session)."""
    import pyarrow as pa

    return {f.name: "none" if pa.types.is_float64(f.type) else "snappy" for f in schema}


def write_samples_chunks(frames, path: str | os.PathLike, metadata: dict | None = None) -> Path:
    """:func:`write_samples` of the concatenation of ``frames`` (an iterable of frames with
    the same columns, e.g. ``thermocal.models.calibration.apply_calibration_chunks``),
    each converted and written when it comes, in row groups of ``ROW_GROUP_ROWS``: only
    one frame is in memory at a time.  The schema is the first frame's."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if path.suffix.lower() not in (".parquet", ".pq"):
        raise SampleError(f"{path}: samples are written as Parquet; name the output "
                          f"{path.with_suffix('.parquet').name}")
    with atomic_output(path) as tmp:
        writer = None
        try:
            for part in frames:
                if ("unit_id" in part.columns and
                        pd.api.types.infer_dtype(part["unit_id"], skipna=False) != "string"):
                    part = part.copy(deep=False)          # the caller's frame stays as it is
                    part["unit_id"] = part["unit_id"].astype(str)
                if writer is None:
                    table = to_arrow(part, metadata)
                    # dictionary encoding for text (unit_id) only: tried on float columns it
                    # is given up after the first pages; those files are ~25 % larger and
                    # slower to read
                    text = [f.name for f in table.schema
                            if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
                    writer = pq.ParquetWriter(tmp, table.schema, use_dictionary=text,
                                              compression=_compression(table.schema))
                else:                 # the first frame's types; its float64 fields required
                    nullable = pa.schema([f.with_nullable(True) for f in writer.schema])
                    table = _required_floats(
                        pa.Table.from_pandas(part, schema=nullable, preserve_index=False),
                        [f.name for f in writer.schema if not f.nullable])
                writer.write_table(table, row_group_size=ROW_GROUP_ROWS)
                del table, part
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise SampleError(f"{path}: no samples to write")
    return path


ROW_GROUP_ROWS = 1024 * 1024      # pyarrow's default row group size
RELEASE_DECODE_ROWS = 1 << 19     # longer files give Arrow's decode buffers back after reading


def read_units(path: str | os.PathLike) -> dict[str, str]:
    """Units stored in a Parquet file's schema metadata ({} when absent)."""
    import pyarrow.parquet as pq

    return _units_of(pq.read_schema(path).metadata)


def _units_of(meta: dict | None) -> dict[str, str]:
    raw = (meta or {}).get(UNITS_METADATA_KEY)
    return json.loads(raw) if raw else {}


def _source_of(meta: dict | None) -> dict:
    raw = (meta or {}).get(SOURCE_METADATA_KEY)
    return json.loads(raw) if raw else {}


def read_source(path: str | os.PathLike) -> dict:
    """Source metadata of a Parquet samples file ({} when absent or not Parquet):
    for flight logs the device ids, firmware, calibration parameters, temperature used."""
    import pyarrow.parquet as pq

    if Path(path).suffix.lower() not in (".parquet", ".pq"):
        return {}
    return _source_of(pq.read_schema(path).metadata)


def read_samples(path: str | os.PathLike, *, drop_nan: bool = False,
                 validate: bool = True, sensor=None, fmt: str | None = None) -> pd.DataFrame:
    """Read one recording (Parquet, CSV or an outside format) and check it against the contract.

    ``sensor`` (a :class:`thermocal.acquisition.sensor.SensorDescription`) maps
    the maker's column names and raw counts onto the contract; outside formats
    (``x y z`` text, ``ax,…,mz`` CSV, MotionCal ``Raw:`` logs, shot JSON; see
    :mod:`thermocal.acquisition.formats`) are detected, or named by ``fmt``.
    ``attrs["thermocal.sensor"]`` of the result says what was done.

    Raises :class:`SampleError` with a one-line message naming the file and
    column for: a missing or empty file, a corrupt Parquet file, missing
    required columns, a partial sensor group, non-numeric values, NaN or inf
    rows (unless ``drop_nan``), non-monotonic time, an accelerometer in g,
    implausible temperatures or sample intervals, and maker column names.
    """
    path = Path(path)
    if not path.exists():
        raise SampleError(f"{path}: file not found")
    if path.is_dir():
        raise SampleError(f"{path}: is a folder; pass the samples files in it "
                          f"(e.g. {path}/*.parquet)")
    if not os.access(path, os.R_OK):
        raise SampleError(f"{path}: cannot read the file (permission denied); check its "
                          "permissions")
    if path.stat().st_size == 0:
        raise SampleError(f"{path}: file is empty; record or simulate data first")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            df, meta, known = _read_parquet_frame(path)
            units = _units_of(meta)
            df.attrs = {}
            stored = _source_of(meta).get(SENSOR_ATTR)
            if stored:                    # ingested from an outside format: keep its story
                df.attrs[SENSOR_ATTR] = stored
            if sensor is not None:
                df, known = _apply_sensor(df, sensor, path), {}
        else:
            df, units, known = _read_text_samples(path, sensor, fmt), {}, {}
    except SampleError:
        raise
    except pd.errors.EmptyDataError:
        raise SampleError(f"{path}: file is empty; record or simulate data first") from None
    except Exception as exc:  # pyarrow raises several types for corrupt files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SampleError(f"{path}: cannot read as {suffix[1:]} ({first}); the file is corrupt "
                          "or truncated, re-export it") from None
    if validate:
        attrs = dict(df.attrs)
        df = validate_samples(df, str(path), drop_nan=drop_nan, units=units, copy=False,
                              known=known)
        df.attrs.update(attrs)
    return df


def _read_parquet_frame(path: Path) -> tuple[pd.DataFrame, dict, dict]:
    """The Parquet file as a frame, its schema metadata, and what the decode learnt of the
    sensor groups' values (:func:`_sensor_series`), read in a few decodes: the columns
    outside the sensor groups in one (each float column without nulls is its decoded
    Arrow buffer itself, read-only, as ``to_pandas`` gives it), then each sensor group's
    x, y, z together, interleaved into one (n, 3) array whose strided views are the
    frame's columns (the fit uses that array without a copy:
    ``thermocal.models.calibration.sensor_array``).  The peak is the frame plus one
    sensor group's decode buffers (``pd.read_parquet`` holds the whole Arrow table, its
    decode buffers and a consolidated copy at once).  A dictionary-encoded text column (``unit_id``) is
    built from its dictionary, one Python string per distinct value.  Files with a stored
    pandas index are read whole (the index restored as ``pd.read_parquet`` does)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(path)
    schema = pf.schema_arrow
    meta = dict(schema.metadata or {})
    pandas_meta = json.loads(meta.get(b"pandas", b"{}") or b"{}")
    if any(isinstance(c, str) for c in pandas_meta.get("index_columns", [])):
        table = pf.read()
        return table.to_pandas(split_blocks=True, self_destruct=True), meta, {}
    names = schema.names
    text = [f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
    if text:                      # the footer as read: not parsed again
        pf = pq.ParquetFile(path, read_dictionary=text, metadata=pf.metadata)
    n = pf.metadata.num_rows
    groups = {g: list(cols) for g, cols in SENSORS.items()
              if all(c in names for c in cols)
              and all(pa.types.is_float64(schema.field(c).type) for c in cols)}
    grouped = {c for cols in groups.values() for c in cols}
    ready, known = {}, {}
    for g, cols in [(None, [c for c in names if c not in grouped]), *groups.items()]:
        if not cols:
            continue
        table = pf.read(columns=cols, use_threads=False)
        if g is not None:
            columns, facts = _sensor_series(table, cols, n)
            ready.update(columns)
            if facts is not None:
                known[g] = facts
        else:
            ready.update((c, _column_series(table, c, schema.field(c), text)) for c in cols)
        del table
    frame = {name: ready[name] for name in names}
    del ready
    # the decode buffers go back to the system after a long file; a short file's are kept
    # for the next read (giving them back costs fresh page faults on every file)
    if n > RELEASE_DECODE_ROWS:
        pa.default_memory_pool().release_unused()
    return pd.DataFrame(frame, copy=False), meta, known


def _sensor_series(table, cols, n: int) -> tuple[dict, tuple[bool, float] | None]:
    """A sensor group's three decoded columns as strided views of one (n, 3) array (see
    :func:`_read_parquet_frame`), and (every value finite, largest ``|value|``) as the
    interleave found them (``models.contract.interleave``); a column with nulls (NaN), or
    a group spread over chunks that do not line up, is left to :func:`_column_series` and
    copied (and nothing is known of its values: None)."""
    from thermocal.models.contract import interleave

    chunked = [table.column(c) for c in cols]
    bounds = [[len(ch) for ch in col.chunks] for col in chunked]
    if any(col.null_count for col in chunked) or bounds.count(bounds[0]) != 3:
        return {c: _column_series(table, c, table.schema.field(c), []) for c in cols}, None
    arr = np.empty((n, 3))
    pos, finite, peak = 0, True, 0.0
    for parts in zip(*(col.chunks for col in chunked)):
        ok, top = interleave(*(p.to_numpy() for p in parts), arr, pos)
        finite, peak = finite and ok, max(peak, top)
        pos += len(parts[0])
    return {c: arr[:, i] for i, c in enumerate(cols)}, (finite, peak)


def _column_series(table, name: str, field, text) -> pd.Series | np.ndarray:
    """One column of a decoded Arrow table as an array (a Series when pandas converts it;
    see :func:`_read_parquet_frame`)."""
    import pyarrow as pa

    col = table.column(name)
    if col.num_chunks == 1 and col.null_count == 0:
        chunk = col.chunk(0)
        if pa.types.is_float64(chunk.type):
            return chunk.to_numpy()              # the Arrow buffer, read-only
        if pa.types.is_dictionary(chunk.type) and name in text:
            words = np.empty(len(chunk.dictionary), dtype=object)
            words[:] = chunk.dictionary.to_pylist()
            if len(words) == 1:                  # one unit's file: every row that string
                values = np.empty(len(chunk), dtype=object)
                values[:] = words[0]
                return values
            return words[chunk.indices.to_numpy(zero_copy_only=False)]
    one = table.select([name])
    if pa.types.is_dictionary(col.type):
        one = one.cast(pa.schema([field]))       # back to plain text
    return one.to_pandas(split_blocks=True, self_destruct=True)[name]


def _apply_sensor(df: pd.DataFrame, sensor, path: Path, **kw) -> pd.DataFrame:
    from .sensor import apply_sensor
    return apply_sensor(df, sensor, str(path), **kw)


def _read_text_samples(path: Path, sensor, fmt: str | None) -> pd.DataFrame:
    """A contract CSV (maker names mapped by ``sensor``) or an outside format."""
    from . import formats

    if fmt:
        return formats.read_foreign(path, sensor, formats.by_name(fmt))
    sep, decimal, names = csv_dialect(path)
    mapped = set(getattr(sensor, "columns", {}) or {})
    if not (set(names) & (set(COLUMNS) | mapped)):
        reader = formats.detect(path)
        if reader is not None:
            return formats.read_foreign(path, sensor, reader)
    if path.suffix.lower() not in (".csv", ".txt"):
        raise SampleError(f"{path}: unknown samples format '{path.suffix}'; use .parquet or "
                          ".csv, or one of the outside formats (docs/field-calibration.md)")
    df = pd.read_csv(path, sep=sep, decimal=decimal, header=0, names=list(names),
                     skipinitialspace=True, low_memory=False,
                     dtype={"unit_id": str})   # serials stay text: '007'
    if sensor is not None:
        df = _apply_sensor(df, sensor, path)
    return df


# A unit written after a contract column's name ('gyro_x [rad/s]', 'temp_c (°C)') and the
# spellings of each contract unit it may have.
_HEADER_UNIT = re.compile(r"^(.*?)\s*[\[(]\s*([^\[\]()]*?)\s*[\])]$")
_UNIT_SPELLINGS = {"s": {"s", "sec"}, "degC": {"degc", "°c", "c", "deg c", "celsius", "℃"},
                   "rad/s": {"rad/s", "rad/sec", "rad s-1"},
                   "m/s^2": {"m/s^2", "m/s²", "m/s2", "m s-2", "m/s/s"},
                   "uT": {"ut", "µt", "μt", "microtesla"}}


def csv_dialect(path: Path) -> tuple[str, str, list[str]]:
    """A text table's separator (``,``, ``;`` or tab: the most frequent in the header),
    decimal mark (``,`` when the separator is not a comma and the first data line has
    ``1,5``) and column names: stripped of spaces, a UTF-8 BOM and quotes, and of a
    bracketed unit after a contract column's name (refused when it is not the contract's
    unit: the values would be read as if they were)."""
    import csv

    with open(path, encoding="utf-8-sig", errors="replace", newline="") as fh:
        header, first = fh.readline(), fh.readline()
    sep = max((",", ";", "\t"), key=header.count) if any(
        c in header for c in ",;\t") else ","
    decimal = "," if sep != "," and re.search(r"\d,\d", first) else "."
    names = []
    for raw in next(csv.reader([header.strip("\r\n")], delimiter=sep), []):
        name = raw.strip()
        m = _HEADER_UNIT.match(name)
        if m and m.group(1) in COLUMNS:
            col, unit = m.group(1), m.group(2)
            need = COLUMNS[col][1]
            if need and unit.lower() not in _UNIT_SPELLINGS[need]:
                raise NeedsSensorDescription(f"{path}: column '{name}' is in {unit}, the contract needs "
                                  f"{need} for '{col}'; convert it, or read the file with "
                                  "--sensor FILE giving its scale (docs/field-calibration.md)")
            name = col
        if name in names and name not in COLUMNS:      # as pandas does: 'note', 'note.1'
            name = next(f"{name}.{k}" for k in range(1, len(names) + 2)
                        if f"{name}.{k}" not in names)
        elif name in names:
            raise SampleError(f"{path}: column '{name}' appears twice in the header (columns "
                              f"{names.index(name) + 1} and {len(names) + 1}); rename or remove "
                              "one of them")
        names.append(name)
    return sep, decimal, names


def _checked_unit_ids(ids: pd.Series, source: str) -> pd.Series:
    """The ``unit_id`` column as text; empty ids and control characters refused."""
    from .unit_ids import unit_id_problem

    one = unique_labels(ids.to_numpy())
    if len(one) == 1 and isinstance(one[0], str):     # one unit, every row text: one pass
        why = unit_id_problem(one[0])
        if why:
            raise SampleError(f"{source}: column 'unit_id' value {one[0]!r} at row 0 {why}; "
                              "every row needs the unit's serial")
        return ids
    na = ids.isna().to_numpy()
    if na.any():
        i = int(np.argmax(na))
        raise SampleError(f"{source}: column 'unit_id' is empty in {int(na.sum())} rows (first "
                          f"at row {i}); every row needs the unit's serial")
    ids = ids.astype(str)
    for uid in ids.unique():
        why = unit_id_problem(uid)
        if why:
            i = int(np.argmax((ids == uid).to_numpy()))
            raise SampleError(f"{source}: column 'unit_id' value {uid!r} at row {i} {why}; "
                              "every row needs the unit's serial")
    return ids


def validate_samples(df: pd.DataFrame, source: str = "samples", *, drop_nan: bool = False,
                     units: dict[str, str] | None = None, copy: bool = True,
                     known: dict[str, tuple[bool, float]] | None = None) -> pd.DataFrame:
    """Check a samples frame against the contract; return it with canonical dtypes.

    ``copy=False``: the caller owns ``df`` and it may be changed in place (no second
    copy of a large recording).  ``known``: {sensor group: (every value finite, largest
    |value|)} of ``df``'s columns as the reader found them while decoding them
    (:func:`read_samples`); those values are not read again for the same answers."""
    if len(df) == 0:
        raise SampleError(f"{source}: no rows; record or simulate data first")
    check_lookalike_columns(df, source)
    for col in REQUIRED:
        if col not in df.columns:
            raise SampleError(f"{source}: missing column '{col}' (the samples contract needs "
                              f"{', '.join(REQUIRED)}; see README.md 'The samples table')")
    for group, cols in SENSORS.items():
        have = [c for c in cols if c in df.columns]
        if have and len(have) < 3:
            missing = [c for c in cols if c not in df.columns]
            raise SampleError(f"{source}: sensor '{group}' is incomplete: missing column "
                              f"'{missing[0]}'; provide all of {', '.join(cols)} or none")
    present = sensors_present(df)
    if not present:
        raise SampleError(f"{source}: no sensor columns; expected one of the groups "
                          + "; ".join(", ".join(c) for c in SENSORS.values()))
    if copy:
        df = df.copy()
    ids = _checked_unit_ids(df["unit_id"], source)
    if ids is not df["unit_id"]:          # the same column back: not set again (a copy)
        df["unit_id"] = ids
    del ids
    numeric = ["time_s"] + [c for g in present for c in SENSORS[g]]
    numeric += [c for c in ("temp_c", "chamber_c") if c in df.columns]
    dtypes = df.dtypes
    for col in numeric:
        if not pd.api.types.is_numeric_dtype(dtypes[col]):
            conv = pd.to_numeric(df[col], errors="coerce")
            bad = conv.isna() & df[col].notna()
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise SampleError(f"{source}: column '{col}' has a non-numeric value "
                                  f"{df[col].iloc[i]!r} at row {i}; fix or remove that row")
            df[col] = conv
        if df[col].dtype != np.float64:
            df[col] = df[col].astype("float64")
    # one finiteness pass per column (a sensor's three at once); only columns with NaN or
    # inf are looked at again
    known = known or {}
    finite = _finite_groups(df, [g for g in present if g not in known])
    finite.update(c for g in present if known.get(g, (False,))[0] for c in SENSORS[g])
    unfinite = [c for c in numeric if c not in finite and not _all_finite(df[c].to_numpy())]
    del finite
    n_inf = {}                             # inf is treated like NaN (a missing reading)
    for col in unfinite:                   # column by column: no 2-D copy of the table
        inf = np.isinf(df[col].to_numpy())
        if inf.any():
            n_inf[col] = int(np.count_nonzero(inf))
            df[col] = df[col].mask(inf)
    nan_cols = [c for c in unfinite if df[c].isna().any()]
    if nan_cols:
        mask = df[nan_cols].isna().any(axis=1).to_numpy()
        if not drop_nan:
            i = int(np.argmax(mask))
            col = next(c for c in nan_cols if np.isnan(df[c].iat[i]))
            what = "NaN or inf" if n_inf else "NaN"
            infs = (" (inf: " + ", ".join(f"{k} rows in '{c}'" for c, k in n_inf.items()) + ")"
                    if n_inf else "")
            raise SampleError(f"{source}: {int(mask.sum())} rows have {what} (first at row {i}, "
                              f"column '{col}'){infs}; remove them, or pass --drop-nan "
                              "(fit.drop_nan: true in params.yaml for the pipeline)")
        df = df.loc[~mask].reset_index(drop=True)
        known = {}                          # rows dropped: the peaks are of other rows
        if len(df) == 0:
            raise SampleError(f"{source}: every row has NaN in '{nan_cols[0]}'")
    t = df["time_s"].to_numpy()
    dt = np.diff(t)
    if len(dt) and dt.min() <= 0:
        i = int(np.argmax(dt <= 0)) + 1
        raise SampleError(f"{source}: column 'time_s' is not strictly increasing at row {i} "
                          f"({t[i-1]:.6g} then {t[i]:.6g} s); sort the samples or fix the clock")
    # the median step is inside the plausible range when the smallest and largest are
    lo, hi = RATE_RANGE_HZ
    if len(dt) and not (1.0 / dt.max() >= lo and 1.0 / dt.min() <= hi):
        check_plausible_time(t, source, dt)
    del dt
    if "temp_c" in df.columns:
        check_plausible_temperature(df["temp_c"].to_numpy(), source, "temp_c")
    units = units or {}
    for col, unit in units.items():
        if col in COLUMNS and COLUMNS[col][1] and unit != COLUMNS[col][1]:
            raise SampleError(f"{source}: column '{col}' is stored in '{unit}', the contract "
                              f"needs '{COLUMNS[col][1]}'; convert it")
    if "accel" in present:
        n = len(df)
        # fewer than half the rows at or below 5 and at or above 20 m/s²: the median is
        # inside (5, 20) and both checks pass without sorting; otherwise it is computed
        from thermocal.models.contract import norm_counts

        a = _group_base(df, SENSORS["accel"])       # the (n, 3) array, else column by column
        if 2 * max(norm_counts(a if a is not None else [df[c].to_numpy(np.float64)
                                                          for c in SENSORS["accel"]],
                               5.0, 20.0)) >= n - 2:
            norm = np.zeros(n)              # |a| column by column: no (n, 3) copies
            for c in SENSORS["accel"]:
                x = df[c].to_numpy()
                norm += x * x
            np.sqrt(norm, out=norm)
            _check_accel_median(float(np.median(norm, overwrite_input=True)), n, source)
            del norm
    if "gyro" in present:
        # MEMS gyros saturate near 2000 °/s = 35 rad/s: larger rates mean deg/s.  The 99.9th
        # percentile of |rate| is computed only when the largest |rate| exceeds the limit.
        if "gyro" in known and known["gyro"][0]:   # the reader's peak of these very values
            top = known["gyro"][1]
        else:
            g = _group_base(df, SENSORS["gyro"])     # the (n, 3) array of the columns, if any
            xs = [g.reshape(-1)] if g is not None else [df[c].to_numpy()
                                                        for c in SENSORS["gyro"]]
            top = max(max(float(x.max()), -float(x.min())) for x in xs)
        if top > 35.0:
            rates = np.empty((len(df), 3))
            for i, c in enumerate(SENSORS["gyro"]):
                np.abs(df[c].to_numpy(), out=rates[:, i])
            peak = float(np.percentile(rates, 99.9, overwrite_input=True))
            del rates
            if peak > 35.0:
                raise SampleError(f"{source}: columns gyro_x/y/z reach {peak:.3g} (99.9th "
                                  "percentile); they look like deg/s, the contract needs rad/s "
                                  "(multiply by pi/180)")
    return df


def _group_base(df: pd.DataFrame, cols) -> np.ndarray | None:
    """The C-contiguous (n, 3) float array whose columns ``cols`` are (as
    :func:`read_samples` builds a sensor's columns), or None."""
    from thermocal.models.calibration import sensor_array

    a = sensor_array(df, cols, copy=False)
    return a if a is not None and a.flags.c_contiguous else None


def _all_finite(x: np.ndarray) -> bool:
    """Every value finite: one sum (finite only when every value is: NaN and inf
    propagate), the values looked at only when it is not (or overflowed)."""
    with np.errstate(over="ignore"):
        return bool(np.isfinite(np.add.reduce(x.reshape(-1))) or np.isfinite(x).all())


def _finite_groups(df: pd.DataFrame, present) -> set[str]:
    """Columns of the sensor groups whose (n, 3) array is finite everywhere, each
    contiguous array checked at once (:func:`_all_finite`); a group not in one array is left
    to the column-by-column check."""
    out = set()
    for g in present:
        a = _group_base(df, SENSORS[g])
        if a is not None and _all_finite(a):
            out.update(SENSORS[g])
    return out


def _check_accel_median(med: float, n: int, source: str) -> None:
    """The median |a| of the rows must be about 9.81 m/s², not 1 (g) or anything else."""
    if 0.5 < med < 2.0:
        raise SampleError(f"{source}: columns accel_x/y/z look like g (median |a| = {med:.3f});"
                          f" the contract needs m/s², multiply by {GRAVITY}")
    if not 5.0 < med < 20.0 and n > 100:
        raise SampleError(f"{source}: columns accel_x/y/z have median |a| = {med:.3g}, not "
                          "about 9.81 m/s²; check their unit (the contract needs m/s²)")


# ----------------------------------------------------------------------------- plausibility
TEMP_RANGE_C = (-100.0, 200.0)           # outside: kelvin or °F, not °C
RATE_RANGE_HZ = (0.01, 10_000.0)         # outside: time not in seconds
_LOOKALIKE = {
    "accel": r"(a|acc|accl|accel|accelerometer|acceleration|imuacc)",
    "gyro": r"(g|gyr|gyro|gyroscope|w|omega|rate)",
    "mag": r"(m|mag|magn|magnet|magnetometer|compass|b)",
}
_LOOKALIKE_TEMP = r"(t|temp|temperature|tempc|degc|dietemp|imutemp|tempraw)"
_LOOKALIKE_TIME = r"(t|time|timestamp|ts|times|timems|timeus|ms|millis|micros|us|sec|seconds)"


def _squash(name: str) -> str:
    return "".join(ch for ch in str(name).lower() if ch.isalnum())


def lookalike_mapping(columns) -> dict[str, str]:
    """Columns that look like sensor/time/temperature columns but are not the contract's
    names → the contract name they probably mean (groups the file already has are left)."""
    import re

    cols = [c for c in columns if c not in COLUMNS and c != "recording"]
    out: dict[str, str] = {}
    for group, pat in _LOOKALIKE.items():
        if all(c in columns for c in SENSORS[group]):
            continue
        rx = re.compile(pat + r"(?:sensor)?([xyz])(?:raw|lsb|counts?)?$")
        found = {}
        for c in cols:
            m = rx.fullmatch(_squash(c))
            if m and m.group(2) not in found:
                found[m.group(2)] = c
        if len(found) == 3:
            out.update({found[a]: f"{group}_{a}" for a in "xyz"})
    if "temp_c" not in columns:
        for c in cols:
            if c not in out and re.fullmatch(_LOOKALIKE_TEMP, _squash(c)) and _squash(c) != "t":
                out[c] = "temp_c"
                break
    if "time_s" not in columns:
        for c in cols:
            if c not in out and re.fullmatch(_LOOKALIKE_TIME, _squash(c)):
                out[c] = "time_s"
                break
    return out


def check_lookalike_columns(df: pd.DataFrame, source: str) -> None:
    """Maker column names (``ax``, ``acc_x``, ``temperature``, …) are an error naming the
    mapping to write in a sensor description (``--sensor FILE``)."""
    m = lookalike_mapping(df.columns)
    if not m:
        return
    from .sensor import _named_time_unit

    flow = ", ".join(f"{k}: {v}" for k, v in m.items())
    unit = next((u for k, v in m.items() if v == "time_s" for u in (_named_time_unit(k),) if u),
                None)
    also = f" and 'time_unit: {unit}'" if unit else ""
    raise NeedsSensorDescription(f"{source}: columns {', '.join(m)} look like sensor columns but are not "
                      f"the contract's names; rename them or pass --sensor FILE with "
                      f"'columns: {{{flow}}}'{also} (docs/field-calibration.md)")


def check_plausible_time(t: np.ndarray, source: str, steps: np.ndarray | None = None) -> None:
    """Sample intervals implying > 10 kHz or < 0.01 Hz: time_s is not in seconds.
    ``steps``: ``np.diff(t)`` when the caller has it."""
    if len(t) < 3:
        return
    dt = float(np.median(np.diff(t) if steps is None else steps))
    if not dt > 0:
        return
    rate = 1.0 / dt
    lo, hi = RATE_RANGE_HZ
    if rate < lo:
        raise NeedsSensorDescription(f"{source}: column 'time_s' has a median sample interval of {dt:.4g} "
                          f"s ({rate:.3g} Hz); it looks like milliseconds: the contract needs "
                          "seconds (divide by 1000, or time_unit: ms in --sensor)")
    if rate > hi:
        raise SampleError(f"{source}: column 'time_s' has a median sample interval of {dt:.3g} "
                          f"s ({rate:.3g} Hz, above {hi:g} Hz); check its unit: the contract "
                          "needs seconds")


def check_plausible_temperature(temp: np.ndarray, source: str, col: str = "temp_c") -> None:
    """Temperatures outside −100…200 °C are kelvin or °F, not °C."""
    # NaN-skipping extremes first: inside the range, every finite value is (no copy)
    if temp.size and (np.fmin.reduce(temp) >= TEMP_RANGE_C[0]
                      and np.fmax.reduce(temp) <= TEMP_RANGE_C[1]):
        return
    v = temp[np.isfinite(temp)]
    if not v.size:
        return
    lo, hi = float(np.min(v)), float(np.max(v))
    if lo >= TEMP_RANGE_C[0] and hi <= TEMP_RANGE_C[1]:
        return
    med = float(np.median(v))
    counts = not 0 < med <= 600.0
    guess = ("it looks like kelvin: subtract 273.15" if 150.0 <= med <= 500.0 else
             "it looks like °F: subtract 32 and multiply by 5/9" if not counts else
             "it looks like raw sensor counts: give 'scale.temp: {scale: …, offset_c: …}' "
             "(°C per count, °C at 0) in --sensor FILE")
    raise (NeedsSensorDescription if counts else SampleError)(f"{source}: column '{col}' ranges {lo:.4g}..{hi:.4g}, outside "
                      f"{TEMP_RANGE_C[0]:g}..{TEMP_RANGE_C[1]:g} °C; {guess} "
                      "(the contract needs °C)")
