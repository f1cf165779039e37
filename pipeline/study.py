"""``thermocal study``: accuracy lost by 2-point, 3-point and full-sweep calibration.

On a simulated fleet (default) or on fully swept recorded units (``--samples``),
each unit is fitted from its full sweep; then, leaving each unit out in turn,
a fleet prior is built from the others and the unit is re-fitted from 2 or 3
soak points (with and without the prior).  Errors are measured against the
simulator's truth, or against the unit's own binned data for recorded units.
Writes ``study.csv`` (summary), ``study_units.csv`` (per unit and axis) and
``study.png``.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from thermocal.acquisition.samples import SENSORS, atomic_output, read_samples
from thermocal.acquisition.sim.simulator import simulate_fleet
from thermocal.models import FitError
from thermocal.models.constants import RAD2DEG
from thermocal.models.segmentation import detect_static
from thermocal.models.thermal import few_point_study, fit_bias_vs_temperature

log = logging.getLogger("thermocal")
DEG = RAD2DEG
METHODS = ["full", "3pt+prior", "2pt+prior", "3pt", "2pt", "none"]
# a fleet whose slope/curvature/cubic share a sign and size (as one part number does)
SYSTEMATIC = {"gyro_slope_dps_c": [0.004, 0.012], "gyro_curv_dps_c2": [1e-4, 3e-4],
              "gyro_cubic_dps_c3": [5e-7, 2.5e-6]}


def _fit_unit(df: pd.DataFrame, t_ref_c: float):
    if "temp_c" not in df.columns:
        raise FitError("study: samples have no temp_c column; the study needs swept units")
    if not all(c in df for c in SENSORS["gyro"]):     # e.g. accelerometer + compass shots
        raise FitError("study: samples have no gyro columns (gyro_x/y/z); the study "
                       "compares gyro bias calibrations")
    t = df["time_s"].to_numpy(float)
    g = df[SENSORS["gyro"]].to_numpy(float)
    a = df[SENSORS["accel"]].to_numpy(float) if all(c in df for c in SENSORS["accel"]) else None
    seg = detect_static(t, g, a)
    return fit_bias_vs_temperature(df["temp_c"].to_numpy(float), g, mask=seg.mask, time_s=t,
                                   t_ref_c=t_ref_c, unit="rad/s")


def simulated_fits(n_units: int, seed: int, motion: str, population: str, duration_s: float,
                   rate_hz: float, t_ref_c: float):
    cfg = {"duration_s": duration_s, "rate_hz": rate_hz, "t_ref_c": t_ref_c,
           "thermal": {"sensor_lag_s": 20.0, "quantum_c": 1.0},
           "motion": {"mode": motion}, "spikes": {"rate": 0.001, "size": 10.0}}
    if population == "systematic":
        cfg["errors"] = dict(SYSTEMATIC)
    fits, truths = [], []
    for df, truth in simulate_fleet(n_units, cfg, seed=seed, prefix="STUDY"):
        fits.append(_fit_unit(df, t_ref_c))
        truths.append(truth["errors"]["gyro"]["bias_poly_rads"])
    return fits, truths


def recorded_fits(paths: list[str], t_ref_c: float):
    files = []
    for p in map(Path, paths):
        files += sorted(x for x in p.rglob("*") if x.suffix in (".parquet", ".csv")) \
            if p.is_dir() else [p]
    if not files:
        raise ValueError(f"{', '.join(paths)}: no .parquet/.csv samples files found")
    frames = [read_samples(f) for f in files]
    df = pd.concat(frames, ignore_index=True)
    fits = []
    for uid, part in df.groupby("unit_id", sort=True):
        try:
            fits.append(_fit_unit(part.sort_values("time_s"), t_ref_c))
        except FitError as exc:
            log.warning("unit %s skipped: %s", uid, exc)
    return fits


def write_outputs(out: Path, result: dict, meta: dict) -> pd.DataFrame:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for m in METHODS:
        s = result["summary"][m]
        rows.append({"method": m, "rms_dps": s["rms"] * DEG, "max_dps": s["max"] * DEG,
                     "p95_max_dps": s["p95_max"] * DEG, "x_full": s["x_full"], **meta})
    table = pd.DataFrame(rows)
    with atomic_output(out / "study.csv") as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    units = pd.DataFrame(result["rows"])
    units["rms_dps"] = units.pop("rms") * DEG
    units["max_dps"] = units.pop("max") * DEG
    with atomic_output(out / "study_units.csv") as tmp:
        units.to_csv(tmp, index=False, float_format="%.6g")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.8))
    x = np.arange(len(METHODS))
    ax.bar(x - 0.2, table["rms_dps"], 0.4, label="RMS over range")
    ax.bar(x + 0.2, table["p95_max_dps"], 0.4, label="95th pct of max error")
    ax.set_xticks(x, METHODS)
    ax.set_yscale("log")
    ax.set_ylabel("residual gyro bias [deg/s]")
    ax.set_title(f"few-point calibration, {meta['n_units']} units ({meta['source']})\n"
                 f"2-point soaks {meta['soaks_2']} °C, 3-point soaks {meta['soaks_3']} °C",
                 fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_output(out / "study.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return table


def cmd_study(args) -> int:
    if args.samples:
        fits = recorded_fits(args.samples, args.t_ref_c)
        truths = None
        source = "recorded, bin medians held out"
    else:
        if args.units < 4:
            raise ValueError(f"--units {args.units}: the study needs at least 4 units")
        fits, truths = simulated_fits(args.units, args.seed, args.motion, args.population,
                                      args.duration_s, args.rate_hz, args.t_ref_c)
        source = f"simulated {args.population} fleet, {args.motion} sweep, vs truth"
    result = few_point_study(fits, soaks_2=args.soaks_2, soaks_3=args.soaks_3, truths=truths,
                             prior_order=args.prior_order)
    meta = {"n_units": len(fits), "source": source,
            "soaks_2": " ".join(f"{s:g}" for s in args.soaks_2),
            "soaks_3": " ".join(f"{s:g}" for s in args.soaks_3)}
    table = write_outputs(Path(args.out), result, meta)
    print(f"few-point study: {len(fits)} units, {source}")
    print(f"{'method':<10} {'RMS deg/s':>11} {'p95 max':>10} {'max':>10} {'x full':>7}")
    for _, r in table.iterrows():
        print(f"{r['method']:<10} {r['rms_dps']:>11.5f} {r['p95_max_dps']:>10.5f} "
              f"{r['max_dps']:>10.5f} {r['x_full']:>7.2f}")
    print(f"wrote {Path(args.out) / 'study.csv'}, study_units.csv, study.png")
    return 0
