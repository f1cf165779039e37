"""Static detection (``detect_static``) per unit: CPU time, one core, old and new code in one process.

Per simulator seed, the default recording (3000 s at 50 Hz = 150,000 samples,
dryer → freezer) swinging and the same unit still, read back as ``fit_unit`` reads
it (``read_samples`` of the written Parquet file: the gyro and accelerometer are
read-only (n, 3) views); then ``detect_static`` on its time, gyro and accelerometer,
``--repeat`` times per unit, median per unit.  CPU time is ``time.process_time``
(user + system), BLAS on one thread, freed memory kept for reuse as the CLI and the
pool's workers run.

``--before REV``: ``models/segmentation.py`` as it was at git revision REV is loaded
beside this one (as ``thermocal.models._segmentation_before``; it imports the same
helpers from ``thermocal.models``) and timed in the same process, the two versions
interleaved call by call, so both see the same machine load; every result is
compared (mask, segments and the threshold evidence: equal, not just close).

    .venv/bin/python bench/bench_detect.py [--units 3] [--seed 0] [--repeat 7]
        [--motion swing still] [--before 1f6c6c4]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MOTIONS = {"swing": None, "still": {"motion": {"mode": "still"}}}


def _module_at(rev: str, tmp: Path):
    """models/segmentation.py at git revision ``rev`` as a module of thermocal.models."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:models/segmentation.py"],
                         check=True, capture_output=True, text=True).stdout
    path = tmp / "_segmentation_before.py"
    path.write_text(src)
    name = "thermocal.models._segmentation_before"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _cpu(fn, *args) -> tuple[float, object]:
    c0 = time.process_time()
    out = fn(*args)
    return time.process_time() - c0, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=7, help="calls per unit and version (median)")
    ap.add_argument("--motion", nargs="+", default=list(MOTIONS), choices=list(MOTIONS))
    ap.add_argument("--before", metavar="REV", help="also time models/segmentation.py at REV")
    args = ap.parse_args(argv)

    from thermocal.pipeline.process import keep_freed_memory
    keep_freed_memory()
    from thermocal.acquisition.samples import read_samples, write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit
    from thermocal.models import segmentation
    from thermocal.models.calibration import sensor_array

    tmp = Path(tempfile.mkdtemp(prefix="thermocal-bench-detect-"))
    try:
        versions = {"after": segmentation.detect_static}
        if args.before:
            versions = {"before": _module_at(args.before, tmp).detect_static, **versions}
        rows = []
        for motion in args.motion:
            per = {v: [] for v in versions}
            same = True
            for s in range(args.seed, args.seed + args.units):
                sim, _ = simulate_unit(MOTIONS[motion], seed=s)
                df = read_samples(write_samples(sim, tmp / f"{motion}{s}.parquet"))
                del sim
                t = df["time_s"].to_numpy()
                g = sensor_array(df, ["gyro_x", "gyro_y", "gyro_z"])
                a = sensor_array(df, ["accel_x", "accel_y", "accel_z"])
                results = {v: fn(t, g, a) for v, fn in versions.items()}     # warm-up
                ref = results[next(iter(versions))]
                same &= all(np.array_equal(r.mask, ref.mask) and r.to_dict() == ref.to_dict()
                            for r in results.values())
                times = {v: [] for v in versions}
                for _ in range(args.repeat):
                    for v, fn in versions.items():            # interleaved call by call
                        times[v].append(_cpu(fn, t, g, a)[0])
                for v in versions:
                    per[v].append(float(np.median(times[v])))
            rows.append((motion, len(t), per, same))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"detect_static CPU time per unit (time.process_time, one thread; {args.units} "
          f"seeds from {args.seed}, median of {args.repeat} calls each; load average "
          f"{os.getloadavg()[0]:.1f})")
    cols = list(versions)
    head = " | ".join(f"{v} median [ms] | {v} worst [ms]" for v in cols)
    print(f"| sweep | samples | {head} |" + (" after / before | same result |"
                                             if args.before else ""))
    print("|---|---|" + "---|---|" * len(cols) + ("---|---|" if args.before else ""))
    for motion, n, per, same in rows:
        cells = " | ".join(f"{1e3 * np.median(per[v]):.1f} | {1e3 * max(per[v]):.1f}"
                           for v in cols)
        extra = ""
        if args.before:
            extra = (f" {np.median(per['after']) / np.median(per['before']):.2f} |"
                     f" {'yes' if same else 'NO'} |")
        print(f"| {motion} | {n} | {cells} |{extra}")
    return 0 if all(r[3] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
