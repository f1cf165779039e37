"""What the compiled kernels' first use costs, and that processes compiling at once agree.

One simulated unit (150,000-sample sweep + a validation run, as the demo makes) is
calibrated with ``thermocal calibrate --workers 1`` (ingest, fit, validate, export,
fleet; no unit report) in child processes on one kernel cache folder
(``NUMBA_CACHE_DIR``):

* cold: the folder empty, the child compiles every kernel it meets and writes the cache;
* warm: the same folder, a new output: every kernel is loaded from the cache;
* N at once: N children start together on another empty folder (what the pool's
  workers, the tests' CLI subprocesses or Dask workers do on a fresh clone or
  install); each compiles, all must write the same calibration numbers as the warm run.

CPU is the children's user + system time (``resource.RUSAGE_CHILDREN``), so the
machine's load does not count; wall time is printed for reference only.  cold - warm
is what compiling costs the first process that fits; a fresh clone's ``make test``
pays it about once (its checkout's ``models/__pycache__`` is the cache), plus once
per wheel venv the wheel tests install.

    .venv/bin/python bench/bench_numba_cache.py [--at-once 2]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _numbers(out: Path) -> dict:
    """The calibration file's numbers (no times, paths or dates)."""
    cal = json.loads(next((out / "cal").glob("*.json")).read_text())

    def walk(x):
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x.items()
                    if not k.endswith(("_utc", "_time_s", "_s_cpu")) and k not in ("provenance",)}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x if isinstance(x, (int, float)) and not isinstance(x, bool) else None
    return walk(cal)


def _calibrate(tmp: Path, cache: Path, out: Path, n: int = 1) -> tuple[float, float, list]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1"}
    cmd = [str(Path(sys.executable).with_name("thermocal")), "calibrate", str(tmp / "raw"),
           "--validation", str(tmp / "val"), "--params", str(tmp / "params.yaml"),
           "--workers", "1", "-o"]
    cpu0, t0 = _children_cpu(), time.monotonic()
    procs = [subprocess.Popen(cmd + [f"{out}-{i}"], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(n)]
    for p in procs:
        so, se = p.communicate(timeout=1800)
        if p.returncode != 0:
            sys.exit(f"calibrate failed ({p.returncode}):\n{so[-2000:]}\n{se[-2000:]}")
    return (_children_cpu() - cpu0, time.monotonic() - t0,
            [_numbers(Path(f"{out}-{i}")) for i in range(n)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--at-once", type=int, default=2, help="children compiling at once")
    args = ap.parse_args()
    from thermocal.acquisition.samples import write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit
    from thermocal.pipeline.demo import VALIDATION

    with tempfile.TemporaryDirectory(prefix="bench-numba-") as d:
        tmp = Path(d)
        df, _ = simulate_unit({"unit_id": "B0001"}, seed=7)
        vdf, _ = simulate_unit({"unit_id": "B0001", **VALIDATION}, seed=7, run=1)
        write_samples(df, tmp / "raw" / "B0001" / "sweep.parquet")
        write_samples(vdf, tmp / "val" / "B0001" / "validation.parquet")
        params = yaml.safe_load((ROOT / "params.yaml").read_text())
        params["report"].update(units="none", fleet=False)
        (tmp / "params.yaml").write_text(yaml.safe_dump(params))

        cold = _calibrate(tmp, tmp / "cache", tmp / "cold")
        warm = _calibrate(tmp, tmp / "cache", tmp / "warm")
        kernels = len(list((tmp / "cache").rglob("*.nbi")))
        machine = len(list((tmp / "cache").rglob("*.nbc")))
        many = _calibrate(tmp, tmp / "cache2", tmp / "many", n=args.at_once)
        agree = all(x == warm[2][0] for x in cold[2] + many[2])

    print(f"kernels cached: {kernels} functions, {machine} compiled signatures")
    print(f"{'run':<34}{'CPU s':>8}{'wall s':>9}")
    print(f"{'cold cache (compiles)':<34}{cold[0]:8.2f}{cold[1]:9.1f}")
    print(f"{'warm cache (loads)':<34}{warm[0]:8.2f}{warm[1]:9.1f}")
    print(f"{'compiling costs':<34}{cold[0] - warm[0]:8.2f}")
    print(f"{f'{args.at_once} at once, cold (sum)':<34}{many[0]:8.2f}{many[1]:9.1f}")
    print(f"same calibration numbers in every run: {agree}")
    if not agree:
        sys.exit(1)


if __name__ == "__main__":
    main()
