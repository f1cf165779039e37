"""Throughput of ``thermocal calibrate --scheduler`` on a real Dask cluster: 1 vs 2 workers.

For each worker count a fresh ``dask scheduler`` and that many ``dask worker``
processes (one thread each) are started on 127.0.0.1, and ``thermocal calibrate
RAW -o OUT --scheduler tcp://127.0.0.1:PORT`` (reports off, as in production
re-processing) runs over the same simulated units of 150,000 samples.  Printed:
wall time, units per minute, the CPU time of the calling process and of the
workers (psutil, the worker processes and their children), and the load average
(the machine is shared: CPU per unit is the figure to compare across loads).

    .venv/bin/python bench/bench_dask.py [--units 8] [--workers 1 2] [--dir /tmp/d]
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_fleet import make_units  # noqa: E402
from dask_cluster import DASK, local_cluster  # noqa: E402


def _cpu_tree(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            p = psutil.Process(pid)
            for q in [p, *p.children(recursive=True)]:
                t = q.cpu_times()
                total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def _children_cpu() -> float:
    t = psutil.Process().cpu_times()
    return t.children_user + t.children_system


def run(raw: Path, tmp: Path, n_workers: int, params: Path) -> dict:
    with local_cluster(n_workers, tmp / f"logs-{n_workers}") as (addr, procs):
        workers = [p.pid for p in procs[1:]]
        cpu0 = _cpu_tree(workers)
        out = tmp / f"out-{n_workers}"
        shutil.rmtree(out, ignore_errors=True)   # made by this bench: every unit computed
        c0 = _children_cpu()
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "thermocal.pipeline.cli", "calibrate",
                              str(raw), "-o", str(out), "--params", str(params),
                              "--validation", str(tmp / "no-validation"), "--scheduler", addr],
                             capture_output=True, text=True, timeout=3600)
        wall = time.perf_counter() - t0
        ccpu = _children_cpu() - c0              # the calibrate process (reaped by run)
        wcpu = _cpu_tree(workers) - cpu0
        if res.returncode != 0:
            raise SystemExit(f"calibrate failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
        return {"wall": wall, "worker_cpu": wcpu, "client_cpu": ccpu,
                "load": os.getloadavg()[0], "last": res.stdout.strip().splitlines()[-1]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=8)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dir", help="work folder (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    if not DASK.exists():
        raise SystemExit(f"{DASK}: dask command-line tools not installed "
                         "(pip install 'dask[distributed]')")
    tmp = Path(args.dir or tempfile.mkdtemp(prefix="thermocal-dask-"))
    try:
        raw = tmp / "raw"
        if not raw.exists():
            print(f"simulating {args.units} units of 150,000 samples ...", flush=True)
            make_units(raw, args.units)
        args.units = sum(1 for d in raw.iterdir() if d.is_dir())   # a kept folder's count
        params = tmp / "params.yaml"
        params.write_text("report: {fleet: false, units: none}\n")
        rows = []
        for n in args.workers:
            r = run(raw, tmp, n, params)
            rows.append((n, r))
            print(f"  {n} worker(s): {r['wall']:.1f} s — {r['last']}", flush=True)
        print(f"\n{args.units} units of 150,000 samples, calibrate --scheduler (reports off); "
              "2 cores shared")
        print("| dask workers | wall [s] | units/min | workers' CPU [s] | CPU s/unit "
              "(workers) | calling process CPU [s] | load average | speed-up |")
        print("|---|---|---|---|---|---|---|---|")
        base = rows[0][1]["wall"]
        for n, r in rows:
            print(f"| {n} | {r['wall']:.1f} | {60 * args.units / r['wall']:.1f} | "
                  f"{r['worker_cpu']:.1f} | {r['worker_cpu'] / args.units:.2f} | "
                  f"{r['client_cpu']:.1f} | {r['load']:.1f} | {base / r['wall']:.2f} |")
        return 0
    finally:
        if not args.dir:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
