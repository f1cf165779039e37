"""The fleet stage after calibrate's pass: wall and CPU time, old and new code in one process.

A project of ``--units`` simulated units (150,000 samples each, seeds 1000, 1001, …,
as ``bench_fleet.py``) is calibrated once (ingest → fit → validate → export, 2
workers, this version's code).  Then the fleet stage (``stages.stage_fleet``: store
rows, ``fleet.csv``, ``fleet_summary.json``) runs on a copy of its outputs with a new,
empty store — as ``thermocal calibrate`` of a new project does — and once more on the
store it wrote (every row already stored: a re-run).  This version gets the rows
``calibrate``'s workers make (``stages.fleet_row_of``, made here before the timing:
their CPU is printed as ``rows in the workers``); the one pass hands them over.

``--before REV``: the package at git revision REV (``git archive``, loaded beside this
one as ``thermocal_before``, as ``bench_validate_export.py`` does) runs the same stage
on its own copy, the versions interleaved ``--repeat`` times (the machine is shared:
the minimum is kept).  Then the two stores' rows are compared (every column, rows by
key) and ``fleet.csv`` / ``fleet_summary.json`` byte for byte.

    .venv/bin/python bench/bench_fleet_stage.py [--units 200] [--repeat 3]
        [--before 0fc9cda] [--keep DIR]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import importlib  # noqa: E402
import io  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fleet import make_units  # noqa: E402
from bench_validate_export import package_at  # noqa: E402

CASES = ("new store", "re-run")


def calibrated(root: Path, n: int, params: dict) -> None:
    """``root/out``: ingest → fit → validate → export of ``n`` units (this version's code)."""
    from thermocal.pipeline.onepass import calibrate_project
    from thermocal.pipeline.stages import Layout

    if (root / "out" / "tables").is_dir() and \
            len(list((root / "out" / "cal").glob("[!.]*.json"))) == n:
        return
    make_units(root / "raw", n)
    lay = Layout(root / "raw", root / "validation", root / "out")
    with contextlib.redirect_stdout(io.StringIO()):
        res = calibrate_project(lay, params, {"workers": 2, "scheduler": None},
                                stages=("ingest", "fit", "validate", "export"))
    bad = {s: r["failed"] for s, r in res.items() if isinstance(r, dict) and r.get("failed")}
    if bad:
        raise SystemExit(f"calibration failed: {bad}")


def fleet_stage(pkg: str, root: Path, out: Path, params: dict):
    """A callable running package ``pkg``'s fleet stage on ``out`` (a copy of the project's
    outputs); with this version, the rows its workers would hand over (and their CPU s)."""
    S = importlib.import_module(f"{pkg}.pipeline.stages")
    E = importlib.import_module(f"{pkg}.pipeline.engine")
    shutil.copytree(root / "out", out)
    lay = E.Layout(root / "raw", root / "validation", out)
    kw, rows_cpu = {}, 0.0
    if hasattr(S, "fleet_row_of"):
        c0 = time.process_time()
        rows = {p.stem: S.fleet_row_of(lay, params, p.stem)
                for p in sorted(lay.cal.glob("[!.]*.json"))}
        rows_cpu = time.process_time() - c0
        kw = {"done": E.Done(results={k: v for k, v in rows.items() if v is not None})}

    def run():
        with contextlib.redirect_stdout(io.StringIO()):
            S.stage_fleet(lay, params, {"workers": 1, "scheduler": None}, **kw)
    return run, rows_cpu


def fresh(out: Path) -> None:
    """``out`` without the fleet stage's outputs (a new project's store)."""
    shutil.rmtree(out / "fleet", ignore_errors=True)
    for name in ("fleet.csv", "fleet_summary.json", "fleet_report.html"):
        (out / name).unlink(missing_ok=True)


def store_rows(out: Path):
    from thermocal.pipeline.fleet import FleetStore

    df = FleetStore(out / "fleet").read()
    return df.sort_values(["unit_id", "run_id"]).reset_index(drop=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3, help="runs per case and version")
    ap.add_argument("--before", metavar="REV", help="also run the package at git revision REV")
    ap.add_argument("--keep", help="keep the calibrated project here (reused when present)")
    args = ap.parse_args(argv)

    from thermocal.pipeline.config import load_params
    params = load_params(None)
    params["report"] = {"fleet": False, "units": "none"}     # as bench_fleet.py
    work = Path(args.keep or tempfile.mkdtemp(prefix="thermocal-bench-fleet-stage-"))
    tmp = Path(tempfile.mkdtemp(prefix="thermocal-bench-fleet-stage-out-"))
    try:
        calibrated(work, args.units, params)
        versions = {}
        if args.before:
            versions["before"] = fleet_stage(package_at(args.before, tmp), work,
                                             tmp / "out-before", params)
        versions["after"] = fleet_stage("thermocal", work, tmp / "out-after", params)
        best: dict = {}
        for rep in range(args.repeat):
            for v, (run, _) in versions.items():
                out = tmp / f"out-{v}"
                fresh(out)
                for case in CASES:
                    w0, c0 = time.perf_counter(), time.process_time()
                    run()
                    t = (time.perf_counter() - w0, time.process_time() - c0)
                    best[v, case] = tuple(min(a, b) for a, b in zip(best.get((v, case), t), t))
        print(f"fleet stage of {args.units} units (report.fleet false); wall / CPU s, minimum "
              f"of {args.repeat}; load average {os.getloadavg()[0]:.1f}")
        print(f"{'case':<10}" + "".join(f"{v:>18}" for v in versions))
        for case in CASES:
            print(f"{case:<10}" + "".join(f"{best[v, case][0]:>9.3f} /{best[v, case][1]:>6.3f}"
                                          for v in versions))
        rows_cpu = versions["after"][1]
        print(f"rows in the workers (this version): {rows_cpu:.3f} s CPU, "
              f"{1e3 * rows_cpu / args.units:.2f} ms per unit")
        if args.before:
            a, b = store_rows(tmp / "out-before"), store_rows(tmp / "out-after")
            same_rows = a.shape == b.shape and list(a.columns) == list(b.columns) and \
                a.equals(b)
            files = {n: (tmp / "out-before" / n).read_bytes() ==
                     (tmp / "out-after" / n).read_bytes()
                     for n in ("fleet.csv", "fleet_summary.json")}
            print(f"store rows ({len(b)} x {b.shape[1]} columns): "
                  + ("the same" if same_rows else "DIFFERENT") + "; "
                  + ", ".join(f"{n} {'the same bytes' if ok else 'DIFFERENT'}"
                              for n, ok in files.items()))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
