"""Readers for common outside recording formats, one module per format.

Every reader module has the same interface:

``NAME``                 short name (``--format`` value, ``ingest.json``)
``DESCRIPTION``          one line: who writes it
``sniff(path, head)``    True when the file (``head``: its first ~4 KB as text) is this format
``read(path)``           → :class:`RawRead` (contract-named columns in the file's own units,
                         the format's known scales, its sample rate if it has one)

:func:`detect` picks the reader; :func:`read_foreign` reads, applies the sensor
description (:func:`thermocal.acquisition.sensor.apply_sensor`) and returns a
frame for :func:`thermocal.acquisition.samples.validate_samples`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from ..samples import SampleError


@dataclass
class RawRead:
    df: pd.DataFrame                         # contract column names, file units
    default_scale: dict = field(default_factory=dict)
    rate_hz: float | None = None
    notes: list = field(default_factory=list)
    shots: bool = False                      # every row is an averaged static shot


def readers():
    from . import imu_csv, motioncal, shots_json, xyz_text
    return [motioncal, shots_json, imu_csv, xyz_text]


def head_text(path: Path, n: int = 4096) -> str:
    with open(path, "rb") as fh:
        return fh.read(n).decode("utf-8", errors="replace")


def detect(path: str | Path):
    """The reader module for ``path``, or None when it is none of the outside formats."""
    path = Path(path)
    head = head_text(path)
    for r in readers():
        if r.sniff(path, head):
            return r
    return None


def by_name(name: str):
    for r in readers():
        if r.NAME == name:
            return r
    raise SampleError(f"--format {name}: unknown; use one of "
                      f"{', '.join(r.NAME for r in readers())}")


def read_foreign(path: str | Path, sensor=None, reader=None) -> pd.DataFrame:
    """Read ``path`` with ``reader`` (detected when None) into contract columns."""
    from ..sensor import apply_sensor

    path = Path(path)
    reader = reader or detect(path)
    if reader is None:
        raise SampleError(f"{path}: not a samples table nor a known outside format "
                          f"({', '.join(r.NAME for r in readers())})")
    raw = reader.read(path)
    df = apply_sensor(raw.df, sensor, str(path), raw.default_scale, raw.rate_hz)
    info = df.attrs["thermocal.sensor"]
    info["format"] = reader.NAME
    info["notes"] = list(raw.notes)
    info["shots"] = bool(info.get("shots") or raw.shots)
    return df


def is_field_recording(path: str | Path, sensor=None) -> bool:
    """True when ``path`` is one of the outside formats, or a table whose header has a
    column the sensor description ``sensor`` maps (not a CAN or flight log)."""
    p = Path(path)
    if not p.is_file() or p.suffix.lower() in (".parquet", ".pq", ".blf", ".asc", ".ulg",
                                                ".bin", ".gz", ".trc", ".mf4"):
        return False
    try:
        return detect(p) is not None or _mapped_table(p, sensor)
    except (OSError, SampleError):
        return False


def _mapped_table(path: Path, sensor) -> bool:
    """A .csv/.txt table with a column that ``sensor`` maps (a maker's names)."""
    from ..samples import csv_dialect

    mapped = set(getattr(sensor, "columns", None) or {})
    return bool(mapped) and path.suffix.lower() in (".csv", ".txt") and bool(
        mapped & set(csv_dialect(path)[2]))


def ingest_field_recording(path: str | Path, out_dir: str | Path, sensor=None) -> dict:
    """An outside-format recording → ``out_dir/<stem>/<unit_id>.parquet`` (contract units,
    the sensor description applied and recorded in the Parquet metadata) + ``ingest.json``.

    The folder appears only when complete; an existing folder is refused (nothing is
    replaced)."""
    import json

    from ..samples import SENSOR_ATTR, new_folder, validate_samples, write_samples

    path, out_dir = Path(path), Path(out_dir)
    dest = out_dir / path.stem
    if dest.exists():
        raise SampleError(f"{dest}: already exists; choose another -o folder or move it away")
    if detect(path) is None and _mapped_table(path, sensor):   # a maker's mapped table
        from ..samples import read_samples

        df = read_samples(path, sensor=sensor, validate=False)
        df.attrs[SENSOR_ATTR].update(format="csv", notes=[])
    else:
        df = read_foreign(path, sensor)
    info = dict(df.attrs[SENSOR_ATTR])
    df = validate_samples(df, str(path))
    uid = str(df["unit_id"].iloc[0])
    from ..recorder import _safe_name
    with new_folder(dest) as work:       # the folder appears only when complete
        target = work / f"{_safe_name(uid)}.parquet"
        write_samples(df, target, metadata={SENSOR_ATTR: info, "log": str(path)})
        report = {"log": str(path), "format": info["format"], "rows": int(len(df)),
                  "unit_id": uid, "reader": info, "complete": True,
                  "samples": {uid: str(dest / target.name)}}
        (work / "ingest.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    return report
