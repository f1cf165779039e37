"""Fleet store at scale: 100,000 units × 3 runs, generated from realistic parameter rows.

The rows are not fitted one by one (that would take hours): a few simulated
units are fitted for real (``fit_files``) and flattened (``flatten_calibration``)
as templates; each generated row is a template with every number of the
flattened parameters and of its ``calibration_json`` perturbed (relative
noise 2 %, fresh 17-digit values, so the compressed size on disk is that of
real calibrations), its own unit id, run id, time and about 5 % failed units
with reasons.  Runs 1, 2, 3 of each unit fall in consecutive thirds of a
year, so the date partitions hold about 820 rows each.

Then, on the full store:

* add one new unit (``FleetStore.append`` of one row), median and worst of 20;
* ``thermocal fleet add STORE CAL.json`` of a new unit (in-process CLI call), median of 5;
* ``thermocal fleet show STORE UNIT`` (in-process CLI call), median of 5;
* drift of one unit (``thermocal drift STORE --unit U --no-cross-apply``), median of 5;
* ``thermocal fleet export STORE -o fleet.csv``;
* the fleet report from the store (``thermocal report fleet --store STORE``);
* ``thermocal fleet compact STORE`` (every partition's part files merged into one),
  then the export again;
* two writers adding 25 units each at once (two processes, one unit at a
  time): nothing lost, no duplicate key;
* the store's size on disk.

Wall times are printed with the machine's load average (the machine is shared);
CPU time of this process beside them.

    .venv/bin/python bench/bench_store.py [--units 100000] [--runs 3] [--dir /tmp/store]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import multiprocessing as mp
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from thermocal.acquisition.samples import write_samples  # noqa: E402
from thermocal.acquisition.sim.simulator import simulate_unit  # noqa: E402
from thermocal.pipeline.cli import main as cli  # noqa: E402
from thermocal.pipeline.commands import fit_files  # noqa: E402
from thermocal.pipeline.config import load_params  # noqa: E402
from thermocal.pipeline.fleet import FleetStore, flatten_calibration  # noqa: E402

NUM = re.compile(r"-?\d+\.\d+(?:[eE][-+]?\d+)?")
FAIL_REASONS = ("gyro: axis x: residual RMS {:.3g} rad/s exceeds limit 0.0005",
                "accel: gravity residual rms {:.3g} m/s² exceeds limit 0.02",
                "mag: heading sigma {:.3g} deg exceeds limit 1")


def templates(tmp: Path, n: int = 4) -> list[dict]:
    """Real store rows: simulated units fitted and flattened."""
    params = load_params(None)
    rows = []
    for k in range(n):
        df, _ = simulate_unit({"unit_id": f"T{k}", "duration_s": 3000.0, "rate_hz": 10.0},
                              seed=500 + k)
        p = write_samples(df, tmp / f"T{k}" / "sweep.parquet")
        rows.append(flatten_calibration(fit_files([p], params).to_dict()))
    return rows


class Generator:
    """Rows from templates: numbers perturbed, ids, times and failures made up."""

    def __init__(self, tmpl: list[dict], seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.t = []
        for row in tmpl:
            num = {k: v for k, v in row.items() if isinstance(v, float) and np.isfinite(v)
                   and not k.startswith(("temp_", "t_ref"))}
            js = row["calibration_json"]
            parts = NUM.split(js)
            vals = np.array([float(x) for x in NUM.findall(js)])
            self.t.append((row, list(num), np.array(list(num.values())), parts, vals))

    def row(self, i: int, run: int, n_units: int) -> dict:
        row, keys, v, parts, jv = self.t[i % len(self.t)]
        r = dict(row)
        uid = f"FU{i:06d}"
        pv = v * (1 + 0.02 * self.rng.standard_normal(len(v)))
        r.update(zip(keys, pv.tolist()))
        jn = (jv * (1 + 0.02 * self.rng.standard_normal(len(jv)))).tolist()
        out = [parts[0]]
        for x, p in zip(jn, parts[1:]):
            out.append(repr(x))
            out.append(p)
        r["calibration_json"] = "".join(out).replace(f'"{row["unit_id"]}"', f'"{uid}"')
        day = int((run + i / n_units) * 121.0)                  # runs in thirds of a year
        t = np.datetime64("2026-01-01") + np.timedelta64(day, "D")
        r["time_utc"] = f"{t}T{8 + i % 10:02d}:{i % 60:02d}:00+00:00"
        r["date"] = str(t)
        r["unit_id"], r["run_id"] = uid, f"{self.rng.integers(1 << 62):016x}"
        bad = self.rng.random() < 0.05
        r["pass"] = not bad
        r["reasons"] = FAIL_REASONS[i % 3].format(self.rng.random()) if bad else ""
        r["n_reasons"] = int(bad)
        r["content_sha256"] = f"{self.rng.integers(1 << 62):016x}{i:048x}"
        return r


def build(store: FleetStore, gen: Generator, n_units: int, n_runs: int,
          batch: int = 5000) -> float:
    t0 = time.perf_counter()
    for run in range(n_runs):
        for a in range(0, n_units, batch):
            store.append([gen.row(i, run, n_units) for i in range(a, min(n_units, a + batch))])
        print(f"  run {run + 1}/{n_runs}: {store.root} built up to {(run + 1) * n_units} rows "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return time.perf_counter() - t0


def timed(fn, n: int = 1):
    """(median wall s, max wall s, median CPU s) of n calls; output swallowed."""
    walls, cpus = [], []
    for _ in range(n):
        w, c = time.perf_counter(), time.process_time()
        with contextlib.redirect_stdout(io.StringIO()):
            fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return float(np.median(walls)), float(np.max(walls)), float(np.median(cpus))


def _writer(root: str, tmpl_json: str, prefix: str, n: int) -> None:
    store = FleetStore(root)
    gen = Generator(json.loads(tmpl_json), seed=hash(prefix) & 0xFFFF)
    for i in range(n):
        r = gen.row(i, 2, n)
        r["unit_id"] = f"{prefix}{i:05d}"
        store.append([r])


def du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=100_000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dir", help="where to build the store (default: a temporary folder, "
                    "removed afterwards)")
    ap.add_argument("--keep", action="store_true", help="keep the store")
    args = ap.parse_args(argv)
    tmp = Path(args.dir or tempfile.mkdtemp(prefix="thermocal-store-"))
    tmp.mkdir(parents=True, exist_ok=True)
    root = tmp / "fleet"
    try:
        print(f"templates: fitting 4 simulated units ...", flush=True)
        tmpl = templates(tmp / "templates")
        gen = Generator(tmpl)
        store = FleetStore(root)
        if not root.exists():
            print(f"building {args.units} units × {args.runs} runs ...", flush=True)
            build_s = build(store, gen, args.units, args.runs)
        else:
            build_s = float("nan")
        n_rows = len(store.read(columns=[]))
        size = du(root)
        unit = f"FU{args.units // 2:06d}"
        results = []

        def add_one(k=[0]):
            k[0] += 1
            r = gen.row(args.units + k[0], 0, args.units)
            store.append([r])
        results.append(("add one unit", *timed(add_one, 20), "≤ 0.05 s"))
        cal_file = tmp / "add.json"

        def fleet_add(k=[0]):         # the CLI: read, check, flatten, look up, append
            k[0] += 1
            cal = json.loads(gen.row(args.units + 100 + k[0], 0, args.units)["calibration_json"])
            cal["unit_id"] = f"FA{k[0]:06d}"
            cal_file.write_text(json.dumps(cal))
            cli(["fleet", "add", str(root), str(cal_file)])
        results.append(("fleet add CAL.json (one new unit, CLI)", *timed(fleet_add, 5), ""))
        results.append((f"fleet show STORE {unit}",
                        *timed(lambda: cli(["fleet", "show", str(root), unit]), 5), "≤ 0.5 s"))
        results.append((f"drift --unit {unit} (no cross-apply: no recordings)",
                        *timed(lambda: cli(["drift", str(root), "--unit", unit,
                                            "--no-cross-apply"]), 5), "≤ 0.5 s"))
        csv = tmp / "fleet.csv"
        results.append(("fleet export -o fleet.csv",
                        *timed(lambda: cli(["fleet", "export", str(root), "-o", str(csv)])),
                        "≤ 10 s"))
        html = tmp / "fleet_report.html"
        results.append(("report fleet --store STORE",
                        *timed(lambda: cli(["report", "fleet", "--store", str(root), "-o",
                                            str(html)])), "≤ 60 s"))
        n_files = len(store.files())
        results.append(("fleet compact STORE", *timed(lambda: cli(["fleet", "compact",
                                                                   str(root)])), ""))
        results.append((f"fleet export after compact ({n_files} → {len(store.files())} files)",
                        *timed(lambda: cli(["fleet", "export", str(root), "-o", str(csv)])),
                        "≤ 10 s"))
        # two writers at once
        before = len(store.read(columns=[]))
        ctx = mp.get_context("spawn")
        tj = json.dumps(tmpl)
        w0 = time.perf_counter()
        procs = [ctx.Process(target=_writer, args=(str(root), tj, p, 25)) for p in ("WA", "WB")]
        for p in procs:
            p.start()
        for p in procs:
            p.join(600)
        conc_s = time.perf_counter() - w0
        df = store.read(columns=[])
        lost = before + 50 - len(df)
        dup = int(df.duplicated(["unit_id", "run_id"]).sum())
        load = os.getloadavg()
        print(f"\nFleet store: {args.units} units × {args.runs} runs = {n_rows} rows, "
              f"{n_files} part files, {size / 1e6:.0f} MB on disk "
              f"({size / max(n_rows, 1) / 1e3:.1f} kB per row, calibration_json included); "
              f"built in {build_s:.0f} s; load average {load[0]:.1f} / {load[1]:.1f} "
              f"(2 cores, shared)")
        print("| operation | wall median [s] | wall worst [s] | CPU median [s] | target |")
        print("|---|---|---|---|---|")
        for name, w, wmax, c, target in results:
            print(f"| {name} | {w:.3f} | {wmax:.3f} | {c:.3f} | {target} |")
        print(f"| two writers × 25 units at once | {conc_s:.1f} | | | lost {lost}, "
              f"duplicates {dup} (must be 0, 0) |")
        print(f"export: {csv.stat().st_size / 1e6:.0f} MB CSV; report: "
              f"{html.stat().st_size / 1e6:.1f} MB HTML")
        return 0 if lost == 0 and dup == 0 else 1
    finally:
        if not args.keep and not args.dir:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
