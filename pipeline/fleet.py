"""Fleet parameter store and drift studies.

Store
-----
A Parquet dataset, hive-partitioned by calibration month (``month=YYYY-MM``, the
``date`` column kept in the rows) or by batch (``batch=<name>``), one row per unit
and calibration run::

    <root>/month=2026-12/part-<hash>.parquet

Stores written before the month folders (``date=YYYY-MM-DD/`` day folders, the
``date`` column in the folder name only) are read and added to as they are;
``thermocal fleet compact STORE`` moves their rows into month folders in one step
(:meth:`FleetStore.compact`).

Row key: ``(unit_id, run_id)``.  ``run_id`` is a hash of the unit id, the
SHA-256 of every input recording, the fit parameters and the software
version, so re-running the same inputs adds no row (idempotent); changed data,
settings or software make a new run.  Columns (stable names, see
:func:`flatten_calibration`): identity and provenance, QC metrics, pass/fail
and reasons, every coefficient flattened (polynomials padded to cubic so the
columns do not depend on the order chosen), standard errors where the models
give them, and ``calibration_json`` (the whole calibration, for cross-apply).

Drift
-----
:func:`drift_unit` compares a unit's runs in time order: each parameter's
values, their 1σ, first→last change, its σ and z = change/σ, the largest
step; and the cross-apply test — run A's calibration applied to run B's
recordings against B's own calibration — giving the heading and bias errors
the drift would have caused in service.

Commands: ``thermocal fleet add|show|export|compact`` and ``thermocal drift``.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from thermocal.acquisition.samples import atomic_output, write_json_atomic
from thermocal.models import qc_passed
from thermocal.models.constants import AXES, GRAVITY, RAD2DEG, SENSORS

from .digest import LEGACY, file_matches, input_digest, is_sha256, shown_digest

log = logging.getLogger("thermocal")

MAT = ("xx", "xy", "xz", "yx", "yy", "yz", "zx", "zy", "zz")
N_POLY = 4   # bias polynomials padded to c0..c3
KEY = ("unit_id", "run_id")
FIT_SECTIONS = ("fit", "segmentation", "thermal", "accel", "mag")   # what a run depends on
DRIFT_FORMAT = "thermocal.drift"
FLEET_DRIFT_FORMAT = "thermocal.fleet-drift"


# ============================================================================ rows
def _canon(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def run_id_of(cal_dict: dict) -> str:
    """Stable id of a calibration run: unit, input digests, fit settings, software version."""
    prov = cal_dict.get("provenance") or {}
    inputs = sorted(str(input_digest(i)) for i in prov.get("inputs") or [])
    if inputs:
        params = prov.get("params") or {}
        basis = {"unit": cal_dict.get("unit_id"), "inputs": inputs,
                 "params": {k: params.get(k) for k in FIT_SECTIONS},
                 "software": prov.get("software_version")}
        if prov.get("onboard"):     # a field calibration: the unit's record makes the run
            basis["onboard"] = prov["onboard"].get("sha256")
    else:  # no provenance: the calibration content itself (minus creation time)
        basis = {k: v for k, v in cal_dict.items() if k != "provenance"}
    return hashlib.sha256(_canon(basis).encode()).hexdigest()[:16]


def _inputs_digests(inputs: list[dict]) -> dict:
    """A run's input digests column: ``inputs_digest`` (comma-separated, each with its
    algorithm, :mod:`.digest`).  A run whose inputs were all hashed by SHA-256 (by a release
    before the digests named their algorithm) keeps that release's ``inputs_sha256``
    column as it was (bare hex), so its stored row is unchanged and not rewritten."""
    digests = [input_digest(i) for i in inputs]
    if all(d is None or is_sha256(d) for d in digests):
        return {"inputs_sha256": ",".join(str(i.get(LEGACY)) for i in inputs)}
    return {"inputs_digest": ",".join(shown_digest(d) for d in digests)}


def _get(d, *path, default=None):
    for p in path:
        if not isinstance(d, dict) or p not in d or d[p] is None:
            return default
        d = d[p]
    return d


def _poly_cols(row: dict, prefix: str, coeffs, se=None, first: int = 0, n: int = N_POLY):
    c = np.asarray(coeffs, float) if coeffs is not None else np.full((3, 0), np.nan)
    s = np.asarray(se, float) if se is not None else None
    width = max(n, c.shape[1] + first)
    for k in range(first, width):
        for i, a in enumerate(AXES):
            j = k - first
            row[f"{prefix}_c{k}_{a}"] = float(c[i, j]) if j < c.shape[1] else 0.0
            if s is not None and s.ndim == 2:
                row[f"{prefix}_se_c{k}_{a}"] = float(s[i, j]) if j < s.shape[1] else 0.0


def _mat_cols(row: dict, prefix: str, m, se=None):
    m = np.asarray(m, float).reshape(3, 3)
    s = np.asarray(se, float).reshape(3, 3) if se is not None else None
    for i, name in enumerate(MAT):
        row[f"{prefix}_{name}"] = float(m.flat[i])
        if s is not None:
            row[f"{prefix}_se_{name}"] = float(s.flat[i])


_qc_pass = qc_passed


def flatten_calibration(cal: dict, metrics: dict | None = None, *, batch: str = "",
                        run: dict | None = None) -> dict:
    """One store row from a calibration dict (and optional validation metrics).

    Column names: ``gyro_bias_c{k}_{axis}`` (rad/s/°C^k), ``accel_bias_c{k}_{axis}``
    (m/s²/°C^k), ``accel_scale_c{k}_{axis}`` (k ≥ 1, 1/°C^k), ``accel_m_{ij}``,
    ``mag_offset_c{k}_{axis}`` (µT/°C^k), ``mag_m_{ij}``, ``mag_sens_tc_per_c``,
    ``*_se_*`` the standard errors; QC: ``temp_*``, ``gyro_resid_rms_{axis}``,
    ``accel_gravity_resid_rms``, ``mag_residual_rms_ut``, ``mag_field_ut``,
    ``mag_dip_deg``, ``mag_coverage``; validation metrics as ``val_<name>``.
    ``run`` ({"name", "recorded_utc"}): the recording folder this run came from and
    when it was recorded (``run_name``, ``recorded_utc``; a retest is its own row).
    """
    prov = cal.get("provenance") or {}
    created = prov.get("created_utc") or datetime.now(timezone.utc).isoformat(timespec="microseconds")
    metrics = metrics or {}
    reasons = list(metrics.get("reasons", (cal.get("qc") or {}).get("reasons", [])))
    passed = bool(metrics.get("pass", _qc_pass(cal.get("qc"))))
    tr = cal.get("temp_range_c") or [None, None]
    row: dict[str, Any] = {
        "unit_id": str(cal["unit_id"]), "run_id": run_id_of(cal),
        "time_utc": str(created), "date": str(created)[:10], "batch": str(batch or ""),
        "software_version": str(prov.get("software_version") or ""),
        "inputs": _canon([i.get("path") for i in prov.get("inputs") or []]),
        **_inputs_digests(prov.get("inputs") or []),
        "run_name": str((run or {}).get("name") or ""),
        "recorded_utc": str((run or {}).get("recorded_utc") or created),
        "t_ref_c": float(cal.get("t_ref_c", float("nan"))),
        "temp_min_c": float(tr[0]) if tr[0] is not None else float("nan"),
        "temp_max_c": float(tr[1]) if tr[1] is not None else float("nan"),
        "n_samples": int(_get(cal, "static", "n_samples", default=0)),
        "n_static": int(_get(cal, "static", "n_static", default=0)),
        "pass": passed, "reasons": "; ".join(reasons), "n_reasons": len(reasons),
        "sensors": ",".join(s for s in ("gyro", "accel", "mag") if cal.get(s)),
        "source": str(prov.get("source") or "factory"),    # "onboard": the unit's own fit
    }
    row["temp_span_c"] = row["temp_max_c"] - row["temp_min_c"]
    g = cal.get("gyro")
    if g:
        m = g["model"]
        row["gyro_order"] = int(m["order"])
        _poly_cols(row, "gyro_bias", m["coeffs"], _get(m, "stats", "coeff_se"))
        for i, a in enumerate(AXES):
            rr = _get(m, "stats", "residual_rms")
            row[f"gyro_resid_rms_{a}"] = float(rr[i]) if rr and rr[i] is not None else float("nan")
        row["gyro_pass"] = _qc_pass(g.get("qc"))
    a = cal.get("accel")
    if a:
        st = a.get("stats") or {}
        row["accel_method"] = str(a.get("method"))
        _poly_cols(row, "accel_bias", a["bias_coeffs"], st.get("bias_coeff_se"))
        sc = np.asarray(a.get("scale_coeffs") or [[]] * 3, float).reshape(3, -1)
        _poly_cols(row, "accel_scale", sc, st.get("scale_coeff_se"), first=1, n=N_POLY - 1)
        _mat_cols(row, "accel_m", a["matrix"], st.get("matrix_se"))
        row["accel_gravity_resid_rms"] = float(st.get("gravity_residual_rms", float("nan")))
        row["accel_pass"] = _qc_pass(a.get("qc"))
    mg = cal.get("mag")
    if mg:
        st = mg.get("stats") or {}
        ps = st.get("param_std") or {}      # the magnetic fit's 1σ (JᵀJ)⁻¹σ², names h{k}_{ax}, A{ij}
        k_off = len(mg["offset_poly"][0])
        se = None
        if any(f"h0_{a}" in ps for a in AXES):
            se = [[ps.get(f"h{k}_{a}", float("nan")) for k in range(k_off)] for a in AXES]
        else:  # approximate: residual / sqrt(points) per axis, constant term only
            n = max(int(st.get("n_points") or 0), 1)
            r = mg.get("residual_rms_ut")
            if r is not None and np.isfinite(r):
                se = [[float(r) * math.sqrt(3.0 / n)] + [float("nan")] * (k_off - 1)] * 3
        mse = None
        if all(f"A{i}{j}" in ps for i in range(3) for j in range(3)):
            mse = [[ps[f"A{i}{j}"] for j in range(3)] for i in range(3)]
        row["mag_method"] = str(mg.get("method"))
        _poly_cols(row, "mag_offset", mg["offset_poly"], se)
        _mat_cols(row, "mag_m", mg["matrix"], mse)
        row["mag_sens_tc_per_c"] = float(mg.get("sens_tc_per_c") or 0.0)
        for k in ("field_ut", "dip_deg", "residual_rms_ut"):
            v = mg.get(k)
            row[f"mag_{k}"] = float(v) if v is not None else float("nan")
        row["mag_coverage"] = float(_get(mg, "coverage", "field_direction_fraction",
                                         default=float("nan")))
        row["mag_heading_sigma_deg"] = float(st.get("heading_sigma_est_deg", float("nan")))
        row["mag_axis_map"] = str(mg.get("axis_map") or "")
        row["mag_pass"] = _qc_pass(mg.get("qc"))
    for k, v in metrics.items():
        if k in ("pass", "reasons"):
            continue
        if isinstance(v, (bool, np.bool_)):
            row[f"val_{k}"] = bool(v)
        elif isinstance(v, (int, float, np.integer, np.floating)) and v is not None:
            row[f"val_{k}"] = float(v)
        elif isinstance(v, str):
            row[f"val_{k}"] = v
    row["calibration_json"] = json.dumps(cal, separators=(",", ":"), allow_nan=True)
    row["content_sha256"] = hashlib.sha256(_canon(row).encode()).hexdigest()
    return row


def run_row(cal: dict, metrics: dict | None, *, run: str, recorded_utc, batch: str = "") -> dict:
    """The store row of one run of a project (the fleet stage's): its calibration file's
    contents, its validate metrics (``out/validate/<run>.json``, None without), its run
    name and when it was recorded (the ingest manifest's ``recorded_utc``)."""
    flat = None
    if metrics:
        flat = {"pass": metrics.get("pass"), "reasons": metrics.get("reasons", [])}
        for where in ("self", "validation"):
            for k, v in (metrics.get(where) or {}).items():
                flat[f"{where}_{k}" if where == "self" else k] = v
    return flatten_calibration(cal, flat, batch=batch,
                               run={"name": run, "recorded_utc": recorded_utc})


# ============================================================================ store
@contextlib.contextmanager
def _exclusive(fh):
    """An exclusive lock on an open file: fcntl on POSIX, msvcrt on Windows (imported here,
    so the CLI starts on either)."""
    try:
        import fcntl
    except ImportError:                      # Windows
        import msvcrt

        fh.seek(0)
        while True:
            try:
                msvcrt.locking(fh.fileno(), msvcrt.LK_LOCK, 1)   # retries for ~10 s, then raises
                break
            except OSError:
                continue
        try:
            yield
        finally:
            fh.seek(0)
            msvcrt.locking(fh.fileno(), msvcrt.LK_UNLCK, 1)
        return
    fcntl.flock(fh, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)


N_BUCKETS = 256          # key index shards: one is read and rewritten per unit added
COMPACT_FILES = 8        # a partition with more part files than this is compacted ...
TIER_BYTES = 1 << 20     # ... merging its smallest size tier (files < 1 MB, < 4 MB, < 16 MB, ...)
TIER_FACTOR = 4
MERGE_MAX_BYTES = 512 << 20   # part files this large are never merged again
INDEX_COLS = ("unit_id", "run_id", "content_sha256", "part")
LAYOUT_KEYS = ("month",)      # folder keys that are not a column of their own (date is stored)


def _bucket(unit_id: str) -> int:
    return int(hashlib.sha1(str(unit_id).encode()).hexdigest()[:8], 16) % N_BUCKETS


ROW_GROUP = 2048         # rows per Parquet row group (sorted by unit: one unit reads one);
# larger groups scan faster (export: 8 ms CPU per 1,000 rows at 1,024, 6 at 2,048, 4.6 at
# 4,096) but make reading one unit's calibration_json slower (65, 110, 235 ms)


def _read_table(f: Path, columns: list[str] | None = None, unit: str | None = None,
                exclude: tuple[str, ...] = ()):
    """One Parquet file of the store as an Arrow table (``unit``: only that unit's rows,
    reading only the row groups whose unit_id range holds it); a damaged file is named
    (ValueError), not a traceback."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(f)
        names = pf.schema_arrow.names
        cols = None if columns is None else [c for c in columns if c in names]
        if exclude:
            cols = [c for c in (names if cols is None else cols) if c not in exclude]
        if unit is None:
            return pf.read(columns=cols)
        j = names.index("unit_id")
        groups = []
        for g in range(pf.metadata.num_row_groups):
            st = pf.metadata.row_group(g).column(j).statistics
            if st is None or not st.has_min_max or st.min <= unit <= st.max:
                groups.append(g)
        t = pf.read_row_groups(groups, columns=cols if cols is None or "unit_id" in cols
                               else [*cols, "unit_id"])
        t = t.filter(pc.equal(t["unit_id"], unit))
        return t if cols is None or "unit_id" in cols else t.drop(["unit_id"])
    except FileNotFoundError:
        raise                  # merged away by a writer while being read: the caller re-lists
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types; name the file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ValueError(f"{f}: fleet store file unreadable ({first}); move it out of the "
                         "store (its rows are lost from the store only) and re-run") from None


def _with_partition_column(t, f: Path, columns: list[str] | None = None):
    """``t`` (read from part file ``f``) with its folder's partition column restored
    (``batch=lot7`` → a ``batch`` column; old stores' ``date=2026-12-12`` → ``date``)."""
    import pyarrow as pa

    key, _, val = f.parent.name.partition("=")
    if key in LAYOUT_KEYS or key in t.column_names or (columns is not None and key not in columns):
        return t
    return t.append_column(key, pa.array([val] * t.num_rows, pa.string()))


def _read_part(f: Path, columns: list[str] | None = None) -> pd.DataFrame:
    """One Parquet file of the store as a frame (see :func:`_read_table`)."""
    return _read_table(f, columns).to_pandas()


def _write_part(df, path: Path) -> None:
    """A part file (frame or Arrow table), rows sorted by unit and then by time (a stable
    sort: runs made within one second keep the order they were added in), row groups of
    ROW_GROUP rows, zstd, written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = (df if isinstance(df, pa.Table) else
             pa.Table.from_pandas(df.reset_index(drop=True), preserve_index=False))
    if "unit_id" in table.column_names:
        then = "time_utc" if "time_utc" in table.column_names else "run_id"
        table = table.sort_by([("unit_id", "ascending"), (then, "ascending")])
    with atomic_output(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=ROW_GROUP)


def _part_files(pdir: Path) -> list[Path]:
    return sorted(f for f in pdir.glob("*.parquet") if not f.name.startswith("."))


def _unique_keys(t):
    """``t`` without repeated (unit_id, run_id) rows (the first kept)."""
    import pyarrow as pa

    keys = pd.DataFrame({k: t[k].to_numpy(zero_copy_only=False) for k in KEY})
    first = np.flatnonzero(~keys.duplicated(keep="first").to_numpy())
    return t.take(pa.array(first)) if len(first) < t.num_rows else t


def _part_name(t) -> str:
    """part-<hash of the rows' content hashes>.parquet (same rows, same name)."""
    col = t["content_sha256"]
    h = hashlib.sha256("".join(sorted(map(str, col if isinstance(col, pd.Series)
                                          else col.to_pylist()))).encode())
    return f"part-{h.hexdigest()[:16]}.parquet"


def _size_tier(n_bytes: int) -> int:
    tier, limit = 0, TIER_BYTES
    while n_bytes >= limit:
        tier, limit = tier + 1, limit * TIER_FACTOR
    return tier


def _retrying(read):
    """``read()``, again (up to 3 times) if a writer's compaction removed a file it listed."""
    for attempt in range(3):
        try:
            return read()
        except FileNotFoundError:
            if attempt == 2:
                raise


class FleetStore:
    """The Parquet dataset under ``root`` (see the module docstring).

    Beside the data, ``_index/`` holds the key index: (unit_id, run_id,
    content_sha256, partition folder) in ``N_BUCKETS`` shards by unit id, so that
    adding a unit or reading one unit's runs touches one shard and that unit's
    partitions, not the whole store.  The index is derived data: it is rebuilt
    from the part files when missing or out of date (``_index/meta.json`` records
    the part files it was built from and the shards that hold keys; an empty shard
    has no file).  A partition with more than
    ``COMPACT_FILES`` part files has its small ones merged into one (written,
    then the merged files removed), so the file count stays bounded when units
    are added one at a time.
    """

    def __init__(self, root: str | Path, partition: str = "date"):
        if partition not in ("date", "batch"):
            raise ValueError(f"fleet.partition: '{partition}' unknown; use 'date' or 'batch'")
        self.root = Path(root)
        self.partition = partition
        self.last_replaced = 0

    # ---------------------------------------------------------------- reading
    def files(self) -> list[Path]:
        if not self.root.exists():
            return []
        return sorted(p for p in self.root.glob("*=*/*.parquet") if not p.name.startswith("."))

    def _frames(self, files, columns=None, unit: str | None = None,
                exclude: tuple[str, ...] = ()) -> pd.DataFrame:
        import pyarrow as pa

        tables = [_with_partition_column(_read_table(f, columns, unit, exclude), f, columns)
                  for f in files]
        if not tables:
            return pd.DataFrame(columns=list(KEY))
        df = pa.concat_tables(tables, promote_options="default").to_pandas()
        df = df.drop_duplicates(subset=[c for c in KEY if c in df.columns], keep="first")
        if {"time_utc", "unit_id"} <= set(df.columns):
            df = df.sort_values([c for c in ("time_utc", "unit_id", "run_id")
                                 if c in df.columns], kind="stable")
        df = df.reset_index(drop=True)
        if columns:
            df = df[[c for c in columns if c in df.columns]]
        return df

    def read(self, columns: list[str] | None = None, *,
             exclude: tuple[str, ...] = ()) -> pd.DataFrame:
        """All rows (partition column restored), sorted by time, unit.

        ``columns``: read only these (and the key); ``exclude``: read all but these
        (e.g. ``calibration_json``, the bulk of the store).
        """
        if exclude and columns is None:
            return _retrying(lambda: self._frames(self.files(), exclude=tuple(exclude)))
        if columns is not None:
            columns = _with_key(columns)
        return _retrying(lambda: self._frames(self.files(), columns))

    def unit_runs(self, unit_id: str, columns: list[str] | None = None, *,
                  exclude: tuple[str, ...] = ()) -> pd.DataFrame:
        """Every stored run of one unit (all columns, or ``columns``, or all but
        ``exclude``), found through the key index."""
        if not self._index_current():
            with self._lock():
                self._ensure_index()
        idx = self._index_bucket(_bucket(unit_id))
        parts = sorted({p for u, p in zip(idx["unit_id"], idx["part"]) if u == str(unit_id)})
        df = _retrying(lambda: self._frames(
            [f for part in parts for f in _part_files(self.root / part)],
            _with_key(columns) if columns else None,
            unit=str(unit_id), exclude=tuple(exclude)))
        return df[[c for c in columns if c in df.columns]] if columns else df

    def n_units(self) -> int:
        """Distinct unit ids stored (from the key index)."""
        if not self._index_current():
            with self._lock():
                self._ensure_index()
        return sum(len(set(self._index_bucket(b)["unit_id"])) for b in range(N_BUCKETS))

    # ---------------------------------------------------------------- key index
    @property
    def _index_dir(self) -> Path:
        return self.root / "_index"

    def _index_path(self, b: int) -> Path:
        return self._index_dir / f"b{b:03d}.keys"      # Parquet inside; not a data file

    def _file_list(self) -> list[list]:
        """[relative path, size, mtime_ns] of every part file: a part file changed or
        replaced by anything but this class makes the index stale (rebuilt, reading it)."""
        out = []
        for f in self.files():
            st = f.stat()
            out.append([str(f.relative_to(self.root)), st.st_size, st.st_mtime_ns])
        return out

    def _index_bucket(self, b: int) -> dict[str, list[str]]:
        """One shard of the key index: {column: values} (INDEX_COLS; none when empty)."""
        p = self._index_path(b)
        if not p.exists():
            return {c: [] for c in INDEX_COLS}
        t = _read_table(p)
        return {c: [str(v) for v in t[c].to_pylist()] for c in INDEX_COLS}

    def _index_current(self, files: list[str] | None = None) -> bool:
        try:
            m = json.loads((self._index_dir / "meta.json").read_text())
        except (OSError, ValueError):
            return False
        files = self._file_list() if files is None else files
        if m.get("files") != files or m.get("n_buckets") != N_BUCKETS:
            return False
        have = set(os.listdir(self._index_dir))       # one call, not N_BUCKETS stats
        # the shards holding keys (an index written before that list: all of them)
        return all(self._index_path(b).name in have for b in m.get("buckets", range(N_BUCKETS)))

    def _ensure_index(self) -> None:
        """Rebuild the key index when it is missing or not made from the current files."""
        files = self._file_list()
        if self._index_current(files):
            return
        rows = []
        for f in self.files():
            k = _read_part(f, columns=[*KEY, "content_sha256"])
            k["part"] = f.parent.name
            rows.append(k)
        df = (pd.concat(rows, ignore_index=True) if rows else
              pd.DataFrame({c: pd.Series(dtype=str) for c in INDEX_COLS}))
        df = df.astype(str).drop_duplicates(subset=list(KEY), keep="first")
        self._index_dir.mkdir(parents=True, exist_ok=True)
        full = set()
        if len(df):
            for k, grp in df.groupby(df["unit_id"].map(_bucket), sort=True):
                self._write_bucket(int(k), {c: grp[c].tolist() for c in INDEX_COLS})
                full.add(int(k))
        for k in range(N_BUCKETS):           # an empty shard is no file (a new store: none)
            if k not in full:
                self._index_path(k).unlink(missing_ok=True)
        self._write_meta(files)

    def _write_bucket(self, b: int, cols: dict[str, list[str]]) -> None:
        """One shard of the key index ({column: str values}), a small Parquet file (a few
        hundred bytes a key: uncompressed, no dictionary or statistics to build)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        t = pa.table({c: pa.array(cols[c], pa.string()) for c in INDEX_COLS})
        with atomic_output(self._index_path(b)) as tmp:
            pq.write_table(t, tmp, compression="none", use_dictionary=False,
                           write_statistics=False)

    def _write_meta(self, files: list[list]) -> None:
        have = set(os.listdir(self._index_dir))
        write_json_atomic(self._index_dir / "meta.json",
                          {"n_buckets": N_BUCKETS, "files": files,
                           "buckets": [b for b in range(N_BUCKETS)
                                       if self._index_path(b).name in have]})

    # ---------------------------------------------------------------- writing
    @contextlib.contextmanager
    def _lock(self):
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".lock", "w") as fh, _exclusive(fh):
            yield

    def append(self, rows: Iterable[dict]) -> int:
        """Add rows whose (unit_id, run_id) is not stored yet; returns how many were added.

        A stored run whose content changed (e.g. re-validated with other acceptance
        limits) is replaced in place, not duplicated; an identical one is left alone.
        """
        rows = list(rows)
        self.last_replaced = 0
        if not rows:
            return 0
        with self._lock():
            self._ensure_index()
            files = self._file_list()
            buckets: dict[int, dict[str, list[str]]] = {}
            for r in rows:
                b = _bucket(str(r["unit_id"]))
                if b not in buckets:
                    buckets[b] = self._index_bucket(b)
            have = {}
            for idx in buckets.values():
                for u, r, c, part in zip(idx["unit_id"], idx["run_id"], idx["content_sha256"],
                                         idx["part"]):
                    have.setdefault((u, r), (c, part))
            new, seen, replace = [], set(), {}
            for r in rows:
                k = (str(r["unit_id"]), str(r["run_id"]))
                if k in seen:
                    continue
                seen.add(k)
                if k in have:
                    if have[k][0] == str(r.get("content_sha256")):
                        continue
                    replace.setdefault(have[k][1], set()).add(k)
                new.append(r)
            self.last_replaced = sum(len(k) for k in replace.values())
            if not new:
                return 0
            for part, ks in replace.items():   # drop the outdated versions of replaced runs
                for f in _part_files(self.root / part):
                    k = _read_part(f, columns=list(KEY))
                    keep = [(str(u), str(r)) not in ks for u, r in zip(k["unit_id"], k["run_id"])]
                    if all(keep):
                        continue
                    if any(keep):
                        _write_part(_read_part(f)[keep], f)
                    else:
                        f.unlink()
            df = pd.DataFrame(new)
            written = set()
            df["_part"] = [self._folder(v) for v in df[self.partition]]
            drop = ["_part", *(["batch"] if self.partition == "batch" else [])]
            for pdir, grp in df.groupby("_part", sort=True):
                path = self.root / pdir / _part_name(grp)
                _write_part(grp.drop(columns=drop), path)
                written.add(pdir)
            # key index: the new keys first, then the shard's other keys (a replaced key
            # keeps its row, with the new hash)
            add: dict[int, dict[str, list[str]]] = {}
            for r, pdir in zip(new, df["_part"]):
                cols = add.setdefault(_bucket(str(r["unit_id"])), {c: [] for c in INDEX_COLS})
                for c, v in zip(INDEX_COLS, (r["unit_id"], r["run_id"], r["content_sha256"],
                                             pdir)):
                    cols[c].append(str(v))
            for b, cols in sorted(add.items()):
                old, taken = buckets[b], set(zip(cols["unit_id"], cols["run_id"]))
                for i, k in enumerate(zip(old["unit_id"], old["run_id"])):
                    if k not in taken:
                        taken.add(k)
                        for c in INDEX_COLS:
                            cols[c].append(old[c][i])
                self._write_bucket(b, cols)
            for pdir in written:
                self._compact(self.root / pdir)
            self._write_meta(self._file_list() if (replace or written) else files)
            return len(new) - sum(len(k) for k in replace.values())

    def _folder(self, value) -> str:
        """The partition folder of a row: ``month=YYYY-MM`` of its date, or ``batch=NAME``."""
        v = str(value or "")
        if self.partition == "date":
            return f"month={_safe(v[:7] or 'none')}"
        return f"batch={_safe(v or 'none')}"

    def _compact(self, pdir: Path) -> None:
        """Keep a partition's file count bounded (size-tiered, as a log-structured store):
        with more than COMPACT_FILES part files, merge the lowest size tier that holds two
        or more (tiers: < 1 MB, < 4 MB, < 16 MB, ...) with the files below it.  Each row is
        rewritten about log4(partition / 1 MB) times over the partition's life."""
        files = _part_files(pdir)
        if len(files) <= COMPACT_FILES:
            return
        tiers: dict[int, list[Path]] = {}
        for f in files:
            n = f.stat().st_size
            if n < MERGE_MAX_BYTES:
                tiers.setdefault(_size_tier(n), []).append(f)
        for t in sorted(tiers):
            if len(tiers[t]) >= 2:
                self._merge(pdir, [f for k in sorted(tiers) if k <= t for f in tiers[k]])
                return

    def _merge(self, pdir: Path, files: list[Path]) -> Path:
        """Rows of ``files`` (each key once) as one part file in ``pdir``: written first,
        then the merged files removed (the store's own files only)."""
        import pyarrow as pa

        t = _unique_keys(pa.concat_tables([_with_partition_column(_read_table(f), f)
                                           for f in files], promote_options="default"))
        if pdir.name.startswith("batch=") and "batch" in t.column_names:
            t = t.drop(["batch"])        # kept in the folder name, as append writes it
        path = pdir / _part_name(t)
        _write_part(t, path)
        for f in files:
            if f != path:
                f.unlink()
        return path

    def compact(self) -> dict:
        """One step for old stores and for fast scans, under the store's lock: the rows of
        old day folders (``date=YYYY-MM-DD/``) move into their month folders, then every
        partition's part files are merged into one (row groups of ROW_GROUP, sorted by
        unit).  Safe to interrupt: merged files are written before their sources are
        removed, readers skip repeated keys, and running it again finishes the job."""
        with self._lock():
            before = len(self.files())
            moved = 0
            for day in sorted(d for d in self.root.glob("date=*") if d.is_dir()):
                files = _part_files(day)
                if files:
                    month = self.root / f"month={_safe(day.name.partition('=')[2][:7])}"
                    moved += _read_table(self._merge(month, files), columns=["unit_id"]).num_rows
                with contextlib.suppress(OSError):
                    day.rmdir()                     # empty now (made by the store)
            for pdir in sorted(d for d in self.root.glob("*=*") if d.is_dir()):
                files = [f for f in _part_files(pdir) if f.stat().st_size < MERGE_MAX_BYTES]
                if len(files) >= 2:
                    self._merge(pdir, files)
            self._ensure_index()                    # rows moved folders: rebuilt
            return {"files_before": before, "files_after": len(self.files()),
                    "rows_moved": moved}

    def export_csv(self, path: str | Path, *, with_calibration: bool = False) -> int:
        """Write every row to CSV (for a factory database); returns the row count.

        Arrow from the part files to the CSV writer (no pandas frame of the whole
        store); rows sorted by time, unit; ``calibration_json`` only when asked.
        """
        import pyarrow as pa
        import pyarrow.csv as pacsv

        exclude = () if with_calibration else ("calibration_json",)
        tables = _retrying(lambda: [_with_partition_column(_read_table(f, exclude=exclude), f)
                                    for f in self.files()])
        if not tables:
            with atomic_output(path) as tmp:
                Path(tmp).write_text(",".join(KEY) + "\n")
            return 0
        t = _unique_keys(pa.concat_tables(tables, promote_options="default"))
        t = t.sort_by([(c, "ascending") for c in ("time_utc", "unit_id", "run_id")
                       if c in t.column_names])
        front = [c for c in ("unit_id", "run_id", "time_utc", "date", "batch",
                             "software_version", "pass", "reasons") if c in t.column_names]
        t = t.select(front + [c for c in t.column_names if c not in front])
        with atomic_output(path) as tmp:
            pacsv.write_csv(t, tmp)
        return t.num_rows

    def latest(self, columns: list[str] | None = None) -> pd.DataFrame:
        """The run each unit is judged by (:func:`judged_run`: its latest passing run, else
        its latest run), one row per unit, by unit id.

        Runs are ordered by ``recorded_utc`` (when the recording was made; rows
        without it by ``time_utc``), the rule the exports follow too.  ``columns``:
        read only these (plus what the rule needs), e.g. not ``calibration_json``.
        """
        df = (self.read([*columns, "pass", "recorded_utc", "run_name"]) if columns
              else self.read())
        if df.empty:
            return df
        df = in_run_order(df)
        passed = (df["pass"].astype(bool).tolist() if "pass" in df.columns
                  else [True] * len(df))
        runs: dict[str, list[dict]] = {}
        for at, (unit, ok) in enumerate(zip(df["unit_id"].tolist(), passed)):
            runs.setdefault(unit, []).append({"pass": ok, "at": at})
        return df.iloc[[judged_run(r)["at"] for _, r in sorted(runs.items())]] \
            .reset_index(drop=True)


def judged_run(runs: list) -> dict | None:
    """The one rule for the run a unit is judged by — the run its exports are made from
    (``stages``), the fleet report's and summary's (:meth:`FleetStore.latest`): its latest
    passing run, else its latest run (``runs``: oldest first, :func:`run_order`, each
    with ``pass``); None without runs."""
    passing = [r for r in runs if r["pass"]]
    return passing[-1] if passing else (runs[-1] if runs else None)


def run_order(recorded, name, fitted, run_id) -> tuple:
    """The order of a unit's runs, oldest first — the one rule for the stages' exports
    (``stages.runs_by_unit``) and the fleet store (``latest``, drift): by when the
    recording was made (without a recording time: when it was fitted), then run name,
    then fitting time and run id (the same recording fitted again, added by separate
    ``fleet add`` calls).  Never by file or completion order: runs are fitted in
    parallel and come in any order.  Values, or columns (:func:`in_run_order`)."""
    return recorded, name, fitted, run_id


def in_run_order(df: pd.DataFrame) -> pd.DataFrame:
    """Store rows in :func:`run_order` (``recorded_utc``, ``run_name``, ``time_utc``,
    ``run_id``; a column the rows lack is left out)."""
    fitted = df["time_utc"].astype(str)
    rec = fitted
    if "recorded_utc" in df.columns:
        r = df["recorded_utc"].astype(str)
        rec = r.where(df["recorded_utc"].notna() & (r != "") & (r != "nan"), fitted)
    keys = run_order(rec, df.get("run_name"), df["time_utc"], df.get("run_id"))
    cols = {f"_order{i}": k for i, k in enumerate(keys) if k is not None}
    return df.assign(**cols).sort_values(list(cols), kind="stable").drop(columns=list(cols))


def _with_key(columns: list[str]) -> list[str]:
    """``columns`` with the key and time in front (what ordering and filters need)."""
    return list(dict.fromkeys([*KEY, "time_utc", *columns]))


def _safe(v: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in v)


def fleet_summary(store: FleetStore) -> dict:
    """Yield and key numbers of the newest run per unit (DVC metrics)."""
    df = store.latest(columns=["pass", "reasons", "val_heading_rms_deg",
                               "val_gyro_resid_rms_dps", "mag_residual_rms_ut",
                               "accel_gravity_resid_rms"])
    if df.empty:
        return {"n_units": 0, "n_pass": 0, "yield": None, "n_runs": 0}
    allrows = store.read(columns=list(KEY))
    out = {"n_units": int(len(df)), "n_pass": int(df["pass"].astype(bool).sum()),
           "n_runs": int(len(allrows))}
    out["yield"] = out["n_pass"] / out["n_units"]
    for col in ("val_heading_rms_deg", "val_gyro_resid_rms_dps", "mag_residual_rms_ut",
                "accel_gravity_resid_rms"):
        if col in df.columns:
            v = pd.to_numeric(df[col], errors="coerce").dropna()
            if len(v):
                out[f"{col}_median"] = float(v.median())
                out[f"{col}_max"] = float(v.max())
    out["failed"] = ({str(u): str(r) for u, p, r in zip(df["unit_id"], df["pass"],
                                                          df["reasons"]) if not bool(p)}
                     if "pass" in df.columns else {})
    return out


# ============================================================================ drift
# parameters followed across runs: (column pattern, group, unit, display factor, display unit)
DRIFT_GROUPS = (
    ("gyro_bias_c0_", "gyro", "°/s", RAD2DEG),
    ("gyro_bias_c1_", "gyro", "°/s/°C", RAD2DEG),
    ("accel_bias_c0_", "accel", "mg", 1000.0 / GRAVITY),
    ("accel_bias_c1_", "accel", "mg/°C", 1000.0 / GRAVITY),
    ("accel_m_", "accel", "1", 1.0),
    ("mag_offset_c0_", "mag", "µT", 1.0),
    ("mag_offset_c1_", "mag", "µT/°C", 1.0),
    ("mag_m_", "mag", "1", 1.0),
    ("mag_field_ut", "mag", "µT", 1.0),
    ("mag_dip_deg", "mag", "°", 1.0),
)


def _param_columns(df: pd.DataFrame) -> list[tuple[str, str, str, float]]:
    out = []
    for prefix, group, unit, f in DRIFT_GROUPS:
        for c in df.columns:
            if c.startswith(prefix) and "_se_" not in c and (c == prefix or c[len(prefix):]
                                                            .replace("_", "").isalnum()):
                if prefix.endswith("_m_") and not c[len(prefix):] in MAT:
                    continue
                if pd.to_numeric(df[c], errors="coerce").notna().any():
                    out.append((c, group, unit, f))
    return out


def _se_column(col: str) -> str | None:
    for mid in ("_c0_", "_c1_", "_c2_", "_c3_"):
        if mid in col:
            head, tail = col.split(mid, 1)
            return f"{head}_se{mid}{tail}"
    for prefix in ("accel_m_", "mag_m_"):
        if col.startswith(prefix):
            return prefix + "se_" + col[len(prefix):]
    return None


def _f(v):
    v = float(v) if v is not None else float("nan")
    return v if math.isfinite(v) else None


def parameter_drift(runs: pd.DataFrame) -> list[dict]:
    """Per parameter: values and σ per run, first→last change, σ of it, z, largest step."""
    out = []
    for col, group, unit, f in _param_columns(runs):
        v = pd.to_numeric(runs[col], errors="coerce").to_numpy(float) * f
        sec = _se_column(col)
        s = (pd.to_numeric(runs[sec], errors="coerce").to_numpy(float) * f
             if sec and sec in runs.columns else np.full(len(v), np.nan))
        change = v[-1] - v[0]
        sig = math.sqrt(s[0] ** 2 + s[-1] ** 2) if np.isfinite(s[[0, -1]]).all() else float("nan")
        steps = np.diff(v)
        out.append({
            "name": col, "group": group, "unit": unit, "label": col.replace("_", " "),
            "values": [_f(x) for x in v], "sigma": [_f(x) for x in s],
            "first": _f(v[0]), "last": _f(v[-1]), "change": _f(change),
            "change_sigma": _f(sig), "z": _f(change / sig) if sig and sig > 0 else None,
            "max_step": _f(steps[np.nanargmax(np.abs(steps))]) if len(steps) and
            np.isfinite(steps).any() else None})
    return out


def _resolve(path: str, sha: str | None, bases: list[Path]) -> Path | None:
    """The file recorded as ``path`` with content digest ``sha``: as is, or under one of
    ``bases``.  A file at that path whose digest differs (a newer run's recording) is not
    used."""
    p = Path(path)
    cands = [p] if p.is_absolute() else [b / p for b in bases]
    if p.is_absolute():
        cands += [b / p.name for b in bases]
    for c in cands:
        if c.is_file() and (not sha or file_matches(c, sha)):
            return c
    return None


def _present(row, column: str) -> str | None:
    """A text column's value in a store row (None: absent, empty or NaN in a mixed store)."""
    v = row.get(column)
    return v if isinstance(v, str) and v else None


def _load_run_data(row, bases: list[Path]):
    from .commands import read_recordings

    paths = json.loads(row["inputs"]) if isinstance(row.get("inputs"), str) else []
    # the digests (a store written before the digests carried their algorithm: SHA-256)
    shas = str(_present(row, "inputs_digest") or _present(row, "inputs_sha256") or "").split(",")
    shas = shas if len(shas) == len(paths) else [None] * len(paths)
    found = [_resolve(p, s, bases) for p, s in zip(paths, shas)]
    if not paths or any(f is None for f in found):
        return None
    return read_recordings(found)


def _static_mask(df: pd.DataFrame, cal) -> np.ndarray:
    """Static samples of a recording (the models' detector, thresholds from the data)."""
    from thermocal.models.calibration import static_samples

    seg = ((cal.provenance or {}).get("params") or {}).get("segmentation") if cal else None
    try:
        return static_samples(df, seg).mask
    except ValueError:
        return np.ones(len(df), bool)


def cross_apply_errors(cal_a, cal_b, data_b: pd.DataFrame, static: np.ndarray | None = None,
                       max_pitch_deg: float = 60.0) -> dict:
    """Errors of calibration A on run B's data, against B's own calibration.

    heading (tilt-compensated, static samples, |pitch| < max_pitch_deg): RMS and
    max of the difference; gyro bias: RMS/max of |ω_A − ω_B| (°/s); accel:
    RMS/max |f_A − f_B| (mg); mag: RMS |B_A − B_B| (µT).
    """
    from thermocal.models.calibration import apply_calibration
    from thermocal.models.heading import pitch_deg, tilt_compensated_heading

    out_a, _ = apply_calibration(cal_a, data_b)
    out_b, _ = apply_calibration(cal_b, data_b)
    st = np.ones(len(data_b), bool) if static is None else np.asarray(static, bool)
    res: dict[str, Any] = {"n_static": int(st.sum())}
    cols = SENSORS

    def diff(s):
        return out_a[cols[s]].to_numpy(float)[st] - out_b[cols[s]].to_numpy(float)[st]

    if cal_a.gyro is not None and cal_b.gyro is not None:
        d = np.linalg.norm(diff("gyro"), axis=1) * RAD2DEG
        res["gyro_bias_rms_dps"] = float(np.sqrt(np.mean(d ** 2)))
        res["gyro_bias_max_dps"] = float(np.max(d))
    if cal_a.accel is not None and cal_b.accel is not None:
        d = np.linalg.norm(diff("accel"), axis=1) * 1000.0 / GRAVITY
        res["accel_bias_rms_mg"] = float(np.sqrt(np.mean(d ** 2)))
        res["accel_bias_max_mg"] = float(np.max(d))
    if all(c.mag is not None and c.accel is not None for c in (cal_a, cal_b)):
        d = np.linalg.norm(diff("mag"), axis=1)
        res["mag_error_rms_ut"] = float(np.sqrt(np.mean(d ** 2)))
        fa, fb = out_a[cols["accel"]].to_numpy(float)[st], out_b[cols["accel"]].to_numpy(float)[st]
        level = np.abs(pitch_deg(fb)) < max_pitch_deg
        ha = tilt_compensated_heading(fa[level], out_a[cols["mag"]].to_numpy(float)[st][level])
        hb = tilt_compensated_heading(fb[level], out_b[cols["mag"]].to_numpy(float)[st][level])
        e = (ha - hb + 180.0) % 360.0 - 180.0
        if len(e):
            res["heading_rms_deg"] = float(np.sqrt(np.mean(e ** 2)))
            res["heading_max_deg"] = float(np.max(np.abs(e)))
    return res


def drift_unit(runs: pd.DataFrame, *, cross_apply: bool = True,
               bases: list[Path] | None = None) -> dict:
    """Drift study of one unit's runs (rows of the store, any order)."""
    from thermocal.models.calibration import Calibration

    runs = in_run_order(runs).reset_index(drop=True)
    uid = str(runs["unit_id"].iloc[0])
    doc: dict[str, Any] = {
        "format": DRIFT_FORMAT, "version": 1, "unit_id": uid,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "runs": [{"run_id": str(r["run_id"]), "time": str(r["time_utc"]),
                  "pass": bool(r["pass"]), "source": (r.get("source") if isinstance(r.get("source"), str)
                                                       and r.get("source") else "factory"),
                  "reasons": [x for x in str(r.get("reasons") or "").split("; ") if x],
                  "software_version": str(r.get("software_version") or "")}
                 for _, r in runs.iterrows()],
        "parameters": parameter_drift(runs) if len(runs) >= 2 else [],
        "cross_apply": [],
    }
    try:
        from . import config
        doc["software_version"] = config.software_version()
    except Exception:  # noqa: BLE001
        doc["software_version"] = ""
    notes = []
    if cross_apply and len(runs) >= 2:
        cals = [Calibration.from_dict(json.loads(r["calibration_json"]))
                for _, r in runs.iterrows()]
        bases = bases or [Path.cwd()]
        for j, (_, rb) in enumerate(runs.iterrows()):
            data = _load_run_data(rb, bases)
            if data is None:
                notes.append(f"run {rb['run_id']}: recordings not found with their SHA-256 "
                             f"({', '.join(json.loads(rb['inputs']) or ['none stored'])}); "
                             "pass --base FOLDER where they are kept")
                continue
            static = _static_mask(data, cals[j])
            for i in range(len(runs)):
                if i == j:
                    continue
                e = cross_apply_errors(cals[i], cals[j], data, static)
                doc["cross_apply"].append({"cal_run": doc["runs"][i]["run_id"],
                                           "data_run": doc["runs"][j]["run_id"], **e})
    elif len(runs) < 2:
        notes.append("fewer than two runs: nothing to compare")
    if notes:
        doc["cross_apply_note"] = "; ".join(notes)
    zs = [abs(p["z"]) for p in doc["parameters"] if p.get("z") is not None]
    worst = max(doc["parameters"], key=lambda p: abs(p["z"] or 0), default=None)
    ca = doc["cross_apply"]
    doc["summary"] = {
        "n_runs": len(runs),
        "max_abs_z": max(zs) if zs else None,
        "most_significant": worst["name"] if worst and worst.get("z") is not None else None,
        "cross_apply_heading_rms_max_deg": max((r["heading_rms_deg"] for r in ca
                                                if "heading_rms_deg" in r), default=None),
        "cross_apply_gyro_bias_rms_max_dps": max((r["gyro_bias_rms_dps"] for r in ca
                                                  if "gyro_bias_rms_dps" in r), default=None),
    }
    return doc


def drift_study(store: FleetStore, unit: str | None = None, *, cross_apply: bool = True,
                bases: list[Path] | None = None) -> dict:
    """Drift of one unit (its drift doc) or of every unit with ≥ 2 runs (fleet doc)."""
    if unit is not None:
        runs = store.unit_runs(str(unit), exclude=() if cross_apply else ("calibration_json",))
        if runs.empty:
            if not store.files():
                raise ValueError(f"{store.root}: fleet store is empty; run 'thermocal fleet "
                                 "add' or the DVC fleet stage first")
            raise ValueError(f"{store.root}: unit {unit} not in the fleet store "
                             f"({store.n_units()} units stored)")
        return drift_unit(runs, cross_apply=cross_apply, bases=bases)
    df = store.read()
    if df.empty:
        raise ValueError(f"{store.root}: fleet store is empty; run 'thermocal fleet add' or the "
                         "DVC fleet stage first")
    units = []
    for uid, runs in df.groupby("unit_id", sort=True):
        if len(runs) >= 2:
            units.append(drift_unit(runs, cross_apply=cross_apply, bases=bases))
    return {"format": FLEET_DRIFT_FORMAT, "version": 1,
            "n_units": int(df["unit_id"].nunique()), "n_units_with_runs": len(units),
            "units": units}


# ============================================================================ CLI
def _store_from(args) -> FleetStore:
    return FleetStore(args.store, getattr(args, "partition", "date") or "date")


def _stored_run(store: FleetStore, unit_id: str, run_id: str) -> dict | None:
    """{"name", "recorded_utc"} of a run already in the store (None if it is not),
    found through the key index (only the unit's own part files are read)."""
    if not store.root.exists():
        return None
    df = store.unit_runs(unit_id, columns=[*KEY, "run_name", "recorded_utc"])
    df = df[df["run_id"].astype(str) == run_id]
    if df.empty:
        return None
    r = df.iloc[0]
    return {"name": r.get("run_name") or "", "recorded_utc": r.get("recorded_utc") or ""}


def cmd_fleet_add(args) -> int:
    store = _store_from(args)
    rows, kept = [], 0
    for p in args.calibrations:
        p = Path(p)
        try:
            cal = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(f"{p}: calibration file not found") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{p}: not valid JSON ({exc})") from None
        from .calfile import validate_calibration

        validate_calibration(cal, str(p))
        metrics = None
        if args.metrics:
            mp = Path(args.metrics) / f"{cal['unit_id']}.json"
            if mp.exists():
                metrics = json.loads(mp.read_text())
        # a run already stored (e.g. by the fleet stage) keeps its verdict, validation
        # metrics and recording (run name, recorded_utc) unless --metrics gives new ones:
        # the calibration file alone holds only the fit's QC
        run = _stored_run(store, str(cal["unit_id"]), run_id_of(cal))
        if run is not None and metrics is None:
            kept += 1
            continue
        rows.append(flatten_calibration(cal, metrics, batch=args.batch or "", run=run or None))
    n = store.append(rows)
    print(f"{store.root}: {n} new row(s), {store.last_replaced} updated, "
          f"{len(rows) - n - store.last_replaced + kept} already stored"
          + (f" ({kept} kept as stored: give --metrics to replace their validation)"
             if kept else ""))
    return 0


def _existing_store(args) -> FleetStore:
    if not Path(args.store).is_dir():
        raise ValueError(f"{args.store}: fleet store not found (a folder made by 'thermocal "
                         "fleet add' or the DVC fleet stage); check the path")
    return _store_from(args)


SHOW_COLS = ("unit_id", "run_id", "time_utc", "pass", "gyro_order", "mag_field_ut",
             "val_heading_rms_deg", "reasons")


def cmd_fleet_show(args) -> int:
    store = _existing_store(args)
    if getattr(args, "unit", None):
        df = store.unit_runs(args.unit, columns=list(SHOW_COLS))
        if df.empty:
            raise ValueError(f"{args.store}: unit {args.unit} not in the fleet store "
                             f"({store.n_units()} units stored)")
    else:
        df = store.read(columns=list(SHOW_COLS))
    if df.empty:
        print(f"{args.store}: empty")
        return 0
    cols = [c for c in SHOW_COLS if c in df.columns]
    with pd.option_context("display.width", 160, "display.max_rows", 500):
        print(df[cols].to_string(index=False))
    return 0


def cmd_fleet_export(args) -> int:
    from .safety import refuse_output_over_input

    store = _existing_store(args)
    refuse_output_over_input([args.output], store.files())
    n = store.export_csv(args.output, with_calibration=args.with_calibration)
    print(f"{args.output}: {n} rows")
    return 0


def cmd_fleet_compact(args) -> int:
    r = _existing_store(args).compact()
    moved = (f"; {r['rows_moved']} rows moved from day folders into month folders"
             if r["rows_moved"] else "")
    print(f"{args.store}: {r['files_before']} part files → {r['files_after']}{moved}")
    return 0


def _print_drift(doc: dict) -> None:
    s = doc["summary"]
    z = "–" if s["max_abs_z"] is None else f"{s['max_abs_z']:.1f}"
    which = f" ({s['most_significant']})" if s["most_significant"] else ""
    print(f"unit {doc['unit_id']}: {s['n_runs']} runs; largest |change/σ| {z}{which}")
    big = sorted((p for p in doc["parameters"] if p.get("z") is not None),
                 key=lambda p: -abs(p["z"]))[:6]
    for p in big:
        print(f"  {p['name']:<22} {p['first']:>12.5g} → {p['last']:<12.5g} {p['unit']:<7} "
              f"change {p['change']:+.3g} ± {p['change_sigma']:.2g} (z {p['z']:+.1f})")
    for r in doc["cross_apply"]:
        h, g = r.get("heading_rms_deg"), r.get("gyro_bias_rms_dps")
        hs = "–" if h is None else f"{h:.3f}°"
        gs = "–" if g is None else f"{g:.4f}°/s"
        print(f"  cal {r['cal_run']} on data {r['data_run']}: heading RMS {hs}, "
              f"gyro bias RMS {gs}")
    if doc.get("cross_apply_note"):
        print(f"  note: {doc['cross_apply_note']}")


def cmd_drift(args) -> int:
    from .safety import refuse_output_over_input

    store = _store_from(args)
    refuse_output_over_input([args.output, args.report], store.files())
    bases = [Path(b) for b in (args.base or [])] + [Path.cwd(), store.root.parent]
    doc = drift_study(store, args.unit, cross_apply=not args.no_cross_apply, bases=bases)
    if args.output:
        write_json_atomic(args.output, json.loads(json.dumps(doc, default=_f)))
    docs = [doc] if doc["format"] == DRIFT_FORMAT else doc["units"]
    if not docs:
        print(f"{args.store}: no unit has two or more runs yet")
    for d in docs:
        _print_drift(d)
    if args.report:
        if doc["format"] != DRIFT_FORMAT:
            raise ValueError("--report draws one unit: pass --unit UNIT")
        try:
            from thermocal.reports.drift_report import write_drift_report
        except ImportError:
            print("warning: reports.drift_report not available; no HTML written",
                  file=sys.stderr)
        else:   # the study has the report's shape (reports/drift_report.py)
            write_drift_report({**json.loads(json.dumps(doc, default=_f)),
                                "format": "thermocal.report.drift"}, args.report)
            print(f"{args.report}: drift report")
    return 0
