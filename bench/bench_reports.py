"""Report benchmark: time to gather and render the per-unit, fleet and drift reports.

    .venv/bin/python bench/bench_reports.py [--units N]

One default simulated unit (3000 s at 50 Hz, 150,000 samples: hair dryer then
freezer, swung), a fleet of N short units, and two runs of one unit for drift.
Prints a table of CPU seconds and output sizes.  "report stage, per unit" is
what the pipeline's report stage does for each unit: read the saved report
data (``out/report-data/<unit>.json``) and render the HTML, averaged over
``--repeat`` units; the import of the report modules in a fresh process is
timed on its own row (once per worker process, not per unit).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models.calibration import fit_unit
from thermocal.pipeline.config import load_params
from thermocal.pipeline.report_data import (drift_report_data, fleet_report_data,
                                            read_unit_report_data)
from thermocal.pipeline.unit_diagnostics import unit_report_data
from thermocal.reports.drift_report import write_drift_report
from thermocal.reports.fleet_report import write_fleet_report
from thermocal.reports.unit_report import write_unit_report

SHORT = {"duration_s": 600.0, "rate_hz": 25.0,
         "thermal": {"dryer_s": 200.0, "dryer_tau_s": 50.0, "freezer_tau_s": 200.0}}


def timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def browser_load_s(path: Path) -> float | None:
    exe = shutil.which("chromium")
    if not exe:
        return None
    prof = tempfile.mkdtemp()
    t0 = time.perf_counter()
    subprocess.run([exe, "--no-sandbox", "--headless", "--disable-gpu", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", f"--user-data-dir={prof}", "--dump-dom",
                    path.resolve().as_uri()], capture_output=True, timeout=120)
    shutil.rmtree(prof, ignore_errors=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--units", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=5, help="units rendered by the report-stage "
                    "row (the same saved data, one HTML each)")
    args = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench_reports_"))
    params = load_params(None)
    rows = []
    df, truth = simulate_unit({"unit_id": "B0001"}, seed=1)
    df["recording"] = "sweep.parquet"
    cal = fit_unit(df.drop(columns="recording"), params)
    data, w, c = timed(lambda: unit_report_data(cal, df, params, truth={"sweep.parquet": truth}))
    rows.append(("unit: gather data (150k samples)", w, c, None))
    _, w, c = timed(lambda: write_unit_report(data, out / "unit.html"))
    rows.append(("unit: render HTML", w, c, out / "unit.html"))
    saved = out / "report-data.json"
    saved.write_text(json.dumps(data))

    def stage_units():
        for k in range(args.repeat):
            write_unit_report(read_unit_report_data(saved), out / f"stage{k}.html")

    _, w, c = timed(stage_units)
    rows.append(("unit: report stage, per unit (read+HTML)", w / args.repeat,
                 c / args.repeat, out / "stage0.html"))
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import thermocal.reports.unit_report"], check=True)
    rows.append(("import report modules (fresh process)", time.perf_counter() - t0, None, None))
    _, w, c = timed(lambda: write_unit_report(data, out / "unit2.html", out / "unit.pdf"))
    rows.append(("unit: render HTML + PDF", w, c, out / "unit.pdf"))
    cals = []
    for k in range(args.units):
        d, _ = simulate_unit({"unit_id": f"F{k + 1:04d}", **SHORT}, seed=100 + k)
        cals.append((fit_unit(d, params), None))
    fd, w, c = timed(lambda: fleet_report_data(cals, params))
    rows.append((f"fleet: gather ({args.units} units)", w, c, None))
    _, w, c = timed(lambda: write_fleet_report(fd, out / "fleet.html"))
    rows.append(("fleet: render HTML", w, c, out / "fleet.html"))
    runs, samples = [], {}
    for run in (0, 1):
        d, _ = simulate_unit({"unit_id": "D0001", **SHORT}, seed=5, run=run)
        cl = fit_unit(d, params)
        cl.provenance = {"created_utc": f"2026-01-0{run + 1}T00:00:00Z", "run_id": f"run{run}"}
        runs.append((cl, None))
        samples[f"run{run}"] = d
    dd, w, c = timed(lambda: drift_report_data(runs, samples, params))
    rows.append(("drift: gather (2 runs, cross-apply)", w, c, None))
    _, w, c = timed(lambda: write_drift_report(dd, out / "drift.html"))
    rows.append(("drift: render HTML", w, c, out / "drift.html"))
    print(f"{'step':<40} {'wall s':>7} {'CPU s':>7} {'output':>10}")
    for name, w, c, path in rows:
        size = f"{path.stat().st_size / 1e6:.2f} MB" if path else ""
        cpu = f"{c:7.2f}" if c is not None else f"{'':7}"
        print(f"{name:<40} {w:7.2f} {cpu} {size:>10}")
    t = browser_load_s(out / "unit.html")
    if t is not None:
        print(f"{'chromium: load unit report (headless)':<40} {t:7.2f}")
    shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
