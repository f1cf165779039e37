"""Fleet throughput: the pipeline stages over simulated units of 150,000 samples.

Measures ``thermocal calibrate``'s work (ingest → fit → validate → export → fleet
store; with ``--reports`` the unit reports and the fleet report too) in this
process, as the command runs it (``pipeline.onepass.calibrate_project``): one
pool for the whole run, each unit's per-unit steps in one worker task, then the
stage engine's bookkeeping and the fleet stage.  Printed per run: the wall time,
units/min, CPU per unit (this process and the workers), and the split —
the per-unit steps' CPU summed over the units (in the workers; ``ingest`` includes
hashing a recording not hashed before), ``pass`` the wall time of the one pass,
``stages`` the wall time of the stage engine after it (recording, metrics table,
firmware sources) and ``fleet`` the fleet stage; per unit also the parent's own CPU
(planning, the pool's messages, the stage engine, the fleet stage).

1. units per minute with 1 and 2 worker processes, and the scaling ratio;
2. wall time versus the number of units (10, 50, 200) with 2 workers.

With ``--reports all|failed|auto`` the report stage (per-unit reports chosen by
``report.units``) and the fleet report are run and timed too.

``--before REV``: the package at git revision REV (``git archive``, loaded beside this
one as ``thermocal_before``, as ``bench_validate_export.py`` does) runs every
measurement too, just before this version's (the two interleaved: the machine is
shared), rows marked ``before`` / ``after``; both versions first calibrate 2 units
untimed (each compiles its kernels once).  ``rows`` in the per-unit line: the CPU
of the fleet-store rows made in the workers (this version's pass makes them).

Usage:  .venv/bin/python bench/bench_fleet.py [--units 10 50 200] [--scaling-units 10]
        [--reports none|all|failed|auto] [--before 0fc9cda]
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from thermocal.acquisition.samples import write_samples  # noqa: E402
from thermocal.acquisition.sim.simulator import simulate_unit  # noqa: E402
from thermocal.pipeline.config import load_params  # noqa: E402
from thermocal.pipeline.parallel import limit_blas_threads, run_units  # noqa: E402
from thermocal.pipeline.onepass import calibrate_project  # noqa: E402
from thermocal.pipeline.stages import Layout  # noqa: E402

STAGES = ("ingest", "fit", "validate", "export", "fleet")
SPLIT = ("pass", "stages", "fleet")


def _simulate(job):
    df, _ = simulate_unit({"unit_id": job["uid"]}, seed=job["seed"])
    write_samples(df, Path(job["root"]) / job["uid"] / "sweep.parquet")
    return len(df)


def make_units(root: Path, n: int) -> int:
    jobs = [{"uid": f"B{k + 1:04d}", "seed": 1000 + k, "root": str(root)} for k in range(n)]
    res, failed = run_units(_simulate, jobs, key=lambda j: j["uid"])
    if failed:
        raise SystemExit(f"simulation failed: {failed}")
    return next(iter(res.values()))


def subset(src: Path, dst: Path, n: int) -> None:
    for d in sorted(src.iterdir())[:n]:
        (dst / d.name).mkdir(parents=True, exist_ok=True)
        for f in d.iterdir():
            os.link(f, dst / d.name / f.name)


def run_pipeline(raw: Path, out: Path, workers: int, params: dict,
                 stages: tuple = STAGES, pkg: str = "thermocal") -> dict:
    """``calibrate_project`` of package ``pkg`` (``thermocal`` or ``thermocal_before``)."""
    lay = Layout(raw, raw.parent / "validation", out)
    ex = {"workers": workers, "scheduler": None}
    run = calibrate_project if pkg == "thermocal" else \
        importlib.import_module(f"{pkg}.pipeline.onepass").calibrate_project
    c0, p0 = _cpu(), _cpu(own=True)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):   # the stages' own one-line summaries
        res = run(lay, params, ex, stages=stages)
    times = {"total": time.perf_counter() - t0, "cpu": _cpu() - c0,
             "parent": _cpu(own=True) - p0}
    for name in stages:
        if res[name]["failed"]:
            raise SystemExit(f"{name}: units failed: {res[name]['failed']}")
    for name in stages:                                # CPU of each step in the workers
        times[name] = res["times"].get(name, [0.0, 0.0])[1]
    times["rows"] = res["times"].get("fleet", [0.0, 0.0])[1]   # the store rows (workers)
    times["pass"] = res["walls"]["pass"]
    times["stages"] = sum(w for k, w in res["walls"].items() if k not in ("pass", "fleet"))
    times["fleet"] = res["walls"].get("fleet", 0.0)
    return times


def _per_unit() -> tuple:
    return tuple(s for s in STAGES if s != "fleet")


def _legend() -> str:
    return (f"split: {' '.join(_per_unit())} = CPU s in the workers (sum over units); "
            "pass = wall s of the one pass; stages = wall s of the stage engine after it; "
            "fleet = wall s of the fleet stage")


def _head() -> str:
    return " ".join(f"{s:>8}" for s in _per_unit() + SPLIT)


def _cols(t: dict) -> str:
    return " ".join(f"{t[s]:>8.1f}" for s in _per_unit() + SPLIT)


def _per_unit_ms(t: dict, n: int) -> str:
    """The per-unit steps' CPU per unit (ms), the parent's own CPU per unit (ms: with
    worker processes, what it does beside them), the fleet stage's wall per unit (ms)."""
    return ("per unit: " + ", ".join(f"{s} {1000 * t[s] / n:.0f}" for s in _per_unit())
            + f", rows {1000 * t['rows'] / n:.1f} ms CPU; parent {1000 * t['parent'] / n:.1f}"
            " ms CPU; "
            f"fleet stage {1000 * t['fleet'] / n:.1f} ms wall")


def _cpu(own: bool = False) -> float:
    """CPU seconds of this process and its finished children (the worker processes);
    ``own``: of this process alone."""
    t = os.times()
    return t.user + t.system + (0.0 if own else t.children_user + t.children_system)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, nargs="+", default=[10, 50, 200])
    ap.add_argument("--scaling-units", type=int, default=10)
    ap.add_argument("--keep", help="keep the simulated units in this folder")
    ap.add_argument("--reports", choices=["none", "all", "failed", "auto"], default="none",
                    help="also run the report stage with this report.units (and the fleet "
                    "report); its time is printed as its own column")
    ap.add_argument("--before", metavar="REV",
                    help="also run the package at git revision REV, interleaved")
    args = ap.parse_args()
    limit_blas_threads(1)      # 1 worker = 1 core (workers get the same in their initializer)
    params = load_params(None)
    global STAGES
    if args.reports == "none":
        params["report"] = {"fleet": False, "units": "none"}   # no report data either
    else:
        params["report"] = {**(params.get("report") or {}), "units": args.reports}
        STAGES = ("ingest", "fit", "validate", "export", "report", "fleet")
    work = Path(args.keep or tempfile.mkdtemp(prefix="bench_fleet_"))
    pool = work / "pool"
    n_max = max(args.units + [args.scaling_units])
    have = len(list(pool.glob("*/sweep.parquet"))) if pool.exists() else 0
    if have < n_max:
        t = time.perf_counter()
        n_samples = make_units(pool, n_max)
        print(f"simulated {n_max} units of {n_samples} samples in "
              f"{time.perf_counter() - t:.0f} s (not part of the timings)")
    tmp = Path(tempfile.mkdtemp(prefix="bench_fleet_before_"))
    try:
        versions = {"after": "thermocal"}
        if args.before:
            from bench_validate_export import package_at

            versions = {"before": package_at(args.before, tmp), **versions}
            for v, pkg in versions.items():          # each compiles its kernels, untimed
                d = work / f"warm_{v}"
                shutil.rmtree(d, ignore_errors=True)
                subset(pool, d / "raw", 2)
                run_pipeline(d / "raw", d / "out", 2, params, STAGES, pkg)
                shutil.rmtree(d, ignore_errors=True)
        mark = (lambda v: f" {v}") if args.before else (lambda v: "")
        rows: dict = {v: [] for v in versions}
        print(f"\n## Scaling: {args.scaling_units} units, 150,000 samples each")
        print(f"load average before: {os.getloadavg()[0]:.1f} (2 cores; others share them)")
        print(_legend())
        print(f"{'workers':>7} {'time (s)':>9} {'units/min':>10} {'CPU s/unit':>10} " +
              _head())
        for w in (1, 2):
            for v, pkg in versions.items():
                d = work / f"scale_w{w}"
                shutil.rmtree(d, ignore_errors=True)
                subset(pool, d / "raw", args.scaling_units)
                t = run_pipeline(d / "raw", d / "out", w, params, STAGES, pkg)
                upm = args.scaling_units / t["total"] * 60
                rows[v].append((w, t, upm))
                print(f"{w:>7} {t['total']:>9.1f} {upm:>10.1f} "
                      f"{t['cpu'] / args.scaling_units:>10.2f} " + _cols(t) + mark(v))
                shutil.rmtree(d, ignore_errors=True)
        for v, r in rows.items():
            print(f"scaling ratio (2 workers / 1 worker): {r[1][2] / r[0][2]:.2f}; "
                  f"2 free cores at the measured CPU cost would give "
                  f"{2 * 60 / (r[1][1]['cpu'] / args.scaling_units):.0f} units/min" + mark(v))
        print("\n## Time versus number of units (2 workers)")
        print(f"{'units':>6} {'time (s)':>9} {'s/unit':>7} {'units/min':>10} {'CPU s/unit':>10} "
              f"{'load':>5} " + _head())
        for n in args.units:
            for v, pkg in versions.items():
                d = work / f"n{n}"
                shutil.rmtree(d, ignore_errors=True)
                subset(pool, d / "raw", n)
                load = os.getloadavg()[0]
                t = run_pipeline(d / "raw", d / "out", 2, params, STAGES, pkg)
                print(f"{n:>6} {t['total']:>9.1f} {t['total'] / n:>7.2f} "
                      f"{n / t['total'] * 60:>10.1f} {t['cpu'] / n:>10.2f} {load:>5.1f} "
                      + _cols(t) + mark(v))
                print(f"{'':>6} {_per_unit_ms(t, n)}")
                # re-run: nothing changed, every unit up to date
                if n == args.units[0]:
                    t2 = run_pipeline(d / "raw", d / "out", 2, params, STAGES, pkg)
                    print(f"{'':>6} re-run with nothing changed: {t2['total']:.1f} s"
                          + mark(v))
                shutil.rmtree(d, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
