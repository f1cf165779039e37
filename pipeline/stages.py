"""Batch stage: every unit under a recordings folder → calibrations, tables, reports.

``thermocal calibrate data/raw -o out`` writes ``out/cal/<unit>.json``,
``out/tables/<unit>.csv``, ``out/reports/<unit>.html`` and ``out/metrics.json``.
A unit whose calibration is newer than its recordings and params is skipped
(so adding one unit's recording recomputes only that unit).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from acquisition.samples import atomic_output, write_json_atomic

from .commands import fit_files, load_calibration, unit_recordings, write_calibration
from .config import file_sha256, load_params

log = logging.getLogger("thermocal")


def compensation_table(cal, step_c: float = 1.0) -> pd.DataFrame:
    """Bias per sensor axis on a temperature grid over the validity range."""
    lo, hi = cal.temp_range_c or (cal.t_ref_c, cal.t_ref_c)
    grid = np.arange(np.floor(lo), np.ceil(hi) + step_c / 2, step_c)
    table = pd.DataFrame({"temp_c": grid})
    if cal.gyro is not None:
        b = cal.gyro.model.evaluate(grid, clamp=True)
        for k, a in enumerate("xyz"):
            table[f"gyro_bias_{a}_rads"] = b[:, k]
    for sensor, unit in (("accel", "ms2"), ("mag", "uT")):
        model = getattr(cal, sensor)
        fn = getattr(model, "bias_at", None) if model is not None else None
        if fn is not None:
            b = np.asarray(fn(grid))
            for k, a in enumerate("xyz"):
                table[f"{sensor}_bias_{a}_{unit}"] = b[:, k]
    return table


def unit_metrics(cal) -> dict:
    m = {"pass": bool(cal.qc.get("pass", True)), "reasons": list(cal.qc.get("reasons", []))}
    if cal.gyro is not None:
        m["gyro_order"] = int(cal.gyro.model.order)
    if cal.temp_range_c:
        m["temp_min_c"], m["temp_max_c"] = cal.temp_range_c
    if cal.mag is not None:
        m["mag_method"] = cal.mag.method
        m["mag_field_ut"] = float(cal.mag.field_ut)
    return m


def calibrate_dir(raw_dir: Path, out: Path, params: dict, params_path: Path | None,
                  force: bool = False) -> dict:
    from reports.unit_report import write_unit_report

    units = unit_recordings(raw_dir)
    metrics, failed = {}, {}
    for unit, paths in units.items():
        cal_path = out / "cal" / f"{unit}.json"
        stamp = [*paths] + ([params_path] if params_path else [])
        fresh = (cal_path.exists() and not force and
                 cal_path.stat().st_mtime >= max(p.stat().st_mtime for p in stamp))
        try:
            if fresh:
                cal = load_calibration(cal_path)
                log.info("%s: up to date", unit)
            else:
                cal = fit_files(paths, params)
                write_calibration(cal, cal_path)
                table = compensation_table(cal, float(params["tables"]["grid_step_c"]))
                with atomic_output(out / "tables" / f"{unit}.csv") as tmp:
                    table.to_csv(tmp, index=False)
                write_unit_report(cal.to_dict(), out / "reports" / f"{unit}.html")
            metrics[unit] = unit_metrics(cal)
        except ValueError as exc:
            failed[unit] = str(exc)
            metrics[unit] = {"pass": False, "reasons": [f"fit failed: {exc}"]}
            log.warning("%s: %s", unit, exc)
    summary = {"n_units": len(units), "n_pass": sum(m["pass"] for m in metrics.values()),
               "units": metrics}
    write_json_atomic(out / "metrics.json", summary)
    return {"summary": summary, "failed": failed}


def cmd_calibrate(args) -> int:
    params_path = Path(args.params) if args.params else None
    params = load_params(params_path)
    res = calibrate_dir(Path(args.raw), Path(args.out), params, params_path, force=args.force)
    s = res["summary"]
    print(f"{args.out}: {s['n_units']} units, {s['n_pass']} pass")
    for unit, why in res["failed"].items():
        print(f"error: unit {unit}: {why}")
    return 1 if res["failed"] else 0


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       help="calibrate every unit under a recordings folder",
                       description="Fit every unit under RAW (RAW/<unit>/*.parquet or "
                       "RAW/<unit>.parquet); write OUT/cal, OUT/tables, OUT/reports and "
                       "OUT/metrics.json. Units already up to date are skipped.")
    p.add_argument("raw", help="recordings folder")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--params", default=None, help="params.yaml")
    p.add_argument("--force", action="store_true", help="refit units that are up to date")
    p.set_defaults(func=cmd_calibrate)
