"""Large inputs: peak memory and time of `thermocal fit`, `apply` and `calibrate` (1 M, 5 M rows).

For each size a simulated recording at 50 Hz (one unit, the default sweep
stretched to the length) is written to Parquet, then the CLI runs as a child
process with ``-v``; its peak resident set size comes from ``os.wait4`` (the
child alone), its CPU time from the same rusage, the wall time beside it (the
machine is shared: the load average is printed).  The reference size is the
samples' numeric columns in memory (rows × 11 float64 columns); the target is
a peak of at most 3× that.

The recording is simulated in a child process of its own: on Linux an exec'd
child's ``ru_maxrss`` starts from its forking parent's resident size, so a bench
that had just simulated 5 M rows in this process reported its own 2.27 GB as
every child's peak (the same figure at the fifth session's start and end code;
read by a parent that had not simulated, the same fit peaked at 1.14 GB).

``calibrate`` runs on a recordings folder holding that one recording (a hard
link) with ``--workers 1``.

    .venv/bin/python bench/bench_memory.py [--rows 1000000 5000000] [--dir /tmp/mem]
        [--commands fit apply calibrate]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from thermocal.acquisition.samples import write_samples  # noqa: E402
from thermocal.acquisition.sim.simulator import simulate_unit  # noqa: E402

RATE_HZ = 50.0
N_NUMERIC = 11       # time, temp, chamber, gyro×3, accel×3, mag×3 (unit_id aside)


def make(path: Path, rows: int) -> Path:
    """Simulate and write the recording in a child process (this one stays small)."""
    subprocess.run([sys.executable, __file__, "--make", str(path), str(rows)], check=True)
    return path


def _simulate(path: Path, rows: int) -> Path:
    df, _ = simulate_unit({"unit_id": "MEM1", "duration_s": rows / RATE_HZ,
                           "rate_hz": RATE_HZ}, seed=1)
    return write_samples(df, path)


def run(args: list[str]) -> tuple[int, float, float, float, str]:
    """(exit status, wall s, CPU s, peak RSS bytes, stderr) of one CLI child process."""
    w0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "thermocal.pipeline.cli", "-v", *args],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return (p.returncode, time.perf_counter() - w0, ru.ru_utime + ru.ru_stime,
            ru.ru_maxrss * 1024.0, err)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[1_000_000, 5_000_000])
    ap.add_argument("--dir", help="work folder (default: a temporary one, removed)")
    ap.add_argument("--show-log", action="store_true", help="print the children's -v lines")
    ap.add_argument("--commands", nargs="+", default=["fit", "apply", "calibrate"],
                    choices=["fit", "apply", "calibrate"])
    a = ap.parse_args(argv)
    tmp = Path(a.dir or tempfile.mkdtemp(prefix="thermocal-mem-"))
    tmp.mkdir(parents=True, exist_ok=True)
    rows_out = []
    try:
        for n in a.rows:
            src = tmp / f"rows{n}.parquet"
            if not src.exists():
                make(src, n)
            ref = n * N_NUMERIC * 8.0
            cal = tmp / f"cal{n}.json"
            raw = tmp / f"raw{n}"
            if "calibrate" in a.commands and not (raw / "MEM1.parquet").exists():
                raw.mkdir(exist_ok=True)
                os.link(src, raw / "MEM1.parquet")
            out_dir = tmp / f"calibrated{n}"
            shutil.rmtree(out_dir, ignore_errors=True)
            for f in (cal, tmp / f"out{n}.parquet"):
                f.unlink(missing_ok=True)
            commands = (("fit", ["fit", str(src), "-o", str(cal)]),
                        ("apply", ["apply", str(cal), str(src), "-o",
                                   str(tmp / f"out{n}.parquet")]),
                        ("calibrate", ["calibrate", str(raw), "-o", str(out_dir),
                                       "--workers", "1"]))
            for name, args in commands:
                if name not in a.commands:
                    continue
                code, wall, cpu, rss, err = run(args)
                if a.show_log:
                    print(err, end="")
                if code != 0:
                    print(f"{name} {n}: exit {code}: {err.strip().splitlines()[-1:]}")
                rows_out.append((name, n, ref, wall, cpu, rss))
    finally:
        if not a.dir:
            shutil.rmtree(tmp, ignore_errors=True)
    la = os.getloadavg()
    print(f"peak memory and time per command (child process; load average {la[0]:.1f} on "
          f"{os.cpu_count()} cores, shared)")
    print("| command | rows | samples in memory [GB] | peak RSS [GB] | peak / samples | "
          "CPU [s] | wall [s] |")
    print("|---|---|---|---|---|---|---|")
    for name, n, ref, wall, cpu, rss in rows_out:
        print(f"| {name} | {n:,} | {ref / 1e9:.2f} | {rss / 1e9:.2f} | {rss / ref:.1f}× | "
              f"{cpu:.1f} | {wall:.1f} |")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--make"]:
        _simulate(Path(sys.argv[2]), int(sys.argv[3]))
        sys.exit(0)
    sys.exit(main())
