"""The gyro bias(T) fit (``fit_bias_vs_temperature``) per unit: CPU time, one core, old and new code in one process.

Per simulator seed, the default recording (3000 s at 50 Hz = 150,000 samples,
dryer → freezer) swinging, the same unit still, and (``--motion lag``) a unit whose
temperature reading lags by 10–45 s and reads whole degrees (the lag search picks a
lag and it is applied; the de-quantisation runs); each written and read back as
``fit_unit`` reads it, and the gyro fit called on exactly what ``fit_unit`` hands it
(its static mask and settings), inside ``models.time_memo`` with the median time step
already found (as ``fit_unit``'s static detection finds it).  ``--repeat`` calls per
unit and version, median per unit; CPU time is ``time.process_time``, BLAS on one
thread, freed memory kept for reuse as the CLI and the pool's workers run.  Also
``polyval`` of 150,000 values (3 axes, cubic), the same way.

``--before REV``: the ``models`` package as it was at git revision REV is loaded beside
this one (as ``_models_before``, from ``git archive``) and timed in the same process,
the two versions interleaved call by call, so both see the same machine load; every
result is compared: the largest relative change of any number of ``ThermalFit.to_dict()``
(0 = bit for bit; every text, flag and count must be equal, and the decisions — the
order chosen, the lag, the QC verdict — too; the exit status is 1 when one differs or a
number moved by more than 1e-9) and polyval's values.

    .venv/bin/python bench/bench_gyro.py [--units 3] [--seed 0] [--repeat 9]
        [--motion swing still lag] [--before 1f6c6c4]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench_detect import _cpu  # noqa: E402  (bench/ is the script's folder)

ROOT = Path(__file__).resolve().parents[1]


def _motion(name: str, seed: int):
    """The simulator's configuration of a sweep: swing, still, or lag (lagging,
    whole-degree temperature readings, as bench/bench_thermal.py's units)."""
    if name == "swing":
        return None
    if name == "still":
        return {"motion": {"mode": "still"}}
    rng = np.random.default_rng(seed)
    return {"thermal": {"sensor_lag_s": float(rng.uniform(10, 45)), "quantum_c": 1.0,
                        "self_heat_c": 3.0, "sensor_noise_c": 0.05}}


def _models_at(rev: str, tmp: Path):
    """thermocal's ``models`` package at git revision ``rev``, importable as ``_models_before``
    (its modules import each other relatively)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "models"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    (tmp / "models").rename(tmp / "_models_before")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("_models_before")


def _gyro_inputs(path: Path):
    """(args, kwargs) ``fit_unit`` hands ``fit_bias_vs_temperature`` for this recording."""
    from thermocal.acquisition.samples import read_samples
    from thermocal.models import calibration
    from thermocal.pipeline.config import load_params

    seen = {}
    real = calibration.fit_bias_vs_temperature

    def spy(*a, **k):
        seen["call"] = (a, k)
        return real(*a, **k)
    calibration.fit_bias_vs_temperature = spy
    try:
        calibration.fit_unit(read_samples(path), load_params(None))
    finally:
        calibration.fit_bias_vs_temperature = real
    return seen["call"]


def _largest_change(a, b) -> float:
    """The largest relative change of any number between two results (0: identical);
    inf when anything that is not a float differs (a text, a flag, a count, a key)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return max([_largest_change(a[k], b[k]) for k in a] or [0.0]) if a.keys() == b.keys() \
            else float("inf")
    if isinstance(a, list) and isinstance(b, list):
        return max([_largest_change(x, y) for x, y in zip(a, b)] or [0.0]) \
            if len(a) == len(b) else float("inf")
    if isinstance(a, float) and isinstance(b, float) and a != b:
        return abs(a - b) / max(abs(a), abs(b)) if np.isfinite(a - b) else float("inf")
    return 0.0 if a == b else float("inf")


def _decisions(fit: dict) -> tuple:
    """What the fit decided: the order, the lag applied, the QC verdict, hysteresis."""
    return (fit["model"]["order"], fit["temperature"]["lag_tau_s"],
            fit["temperature"]["quantum_c"], fit["qc"].get("pass"),
            fit["hysteresis"].get("available"), fit["hysteresis"]["lag"].get("used"))


def _runner(models, thermal):
    def run(a, k):
        with models.time_memo():
            models.median_dt(k["time_s"])
            return thermal.fit_bias_vs_temperature(*a, **k)
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", metavar="REV", help="also time the models package at REV")
    ap.add_argument("--motion", nargs="+", default=["swing", "still", "lag"],
                    choices=["swing", "still", "lag"])
    for opt, default, what in (("--units", 3, "seeds per sweep"), ("--seed", 0, "first seed"),
                               ("--repeat", 9, "calls per unit and version (median)")):
        ap.add_argument(opt, type=int, default=default, help=what)
    args = ap.parse_args(argv)

    from thermocal.pipeline.process import keep_freed_memory
    keep_freed_memory()
    from thermocal import models
    from thermocal.acquisition.samples import write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit
    from thermocal.models import thermal

    tmp = Path(tempfile.mkdtemp(prefix="thermocal-bench-gyro-"))
    try:
        fits = {"after": _runner(models, thermal)}
        polyvals = {"after": models.polyval}
        if args.before:
            old = _models_at(args.before, tmp)
            old_thermal = importlib.import_module("_models_before.thermal")
            fits = {"before": _runner(old, old_thermal), **fits}
            polyvals = {"before": old.polyval, **polyvals}
        rows = []
        for motion in args.motion:
            per = {v: [] for v in fits}
            change, same = 0.0, True
            for s in range(args.seed, args.seed + args.units):
                sim, _ = simulate_unit(_motion(motion, s), seed=s)
                path = write_samples(sim, tmp / f"{motion}{s}.parquet")
                del sim
                a, k = _gyro_inputs(path)
                results = {v: fn(a, k).to_dict() for v, fn in fits.items()}    # warm-up
                change = max([change] + [_largest_change(r, results["after"])
                                         for r in results.values()])
                same &= all(_decisions(r) == _decisions(results["after"])
                            for r in results.values())
                times = {v: [] for v in fits}
                for _ in range(args.repeat):
                    for v, fn in fits.items():                # interleaved call by call
                        times[v].append(_cpu(fn, a, k)[0])
                for v in fits:
                    per[v].append(float(np.median(times[v])))
            rows.append((motion, len(a[0]), per, (change, same)))
        rng = np.random.default_rng(args.seed)
        c, dT = rng.normal(size=(3, 4)), rng.uniform(-40.0, 40.0, 150_000)
        pv = {v: [] for v in polyvals}
        same_pv = (0.0 if all(np.array_equal(f(c, dT), models.polyval(c, dT))
                              for f in polyvals.values()) else float("inf"), True)
        for _ in range(10 * args.repeat):
            for v, f in polyvals.items():
                pv[v].append(_cpu(f, c, dT)[0])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"fit_bias_vs_temperature CPU time per unit (time.process_time, one thread; "
          f"{args.units} seeds from {args.seed}, median of {args.repeat} calls each; load "
          f"average {os.getloadavg()[0]:.1f})")
    rows.append(("polyval 150,000 × 3, cubic", 150_000,
                 {v: [float(np.median(x))] for v, x in pv.items()}, same_pv))
    _table(rows, list(fits))
    return 0 if all(r[3][1] and r[3][0] <= 1e-9 for r in rows) else 1


def _table(rows, versions) -> None:
    """One line per sweep: each version's median over the units (and the worst unit),
    after / before and whether the results were equal."""
    both = len(versions) == 2
    print("| sweep | samples | " + " | ".join(f"{v} [ms] (worst)" for v in versions) +
          (" | after / before | largest relative change | same decisions |" if both else " |"))
    print("|---" * (2 + len(versions) + 3 * both) + "|")
    for name, n, per, (change, same) in rows:
        ms = [f"{1e3 * np.median(per[v]):.2f} ({1e3 * max(per[v]):.2f})" for v in versions]
        if both:
            ms += [f"{np.median(per['after']) / np.median(per['before']):.2f}",
                   f"{change:.1e}" if change else "0 (identical)", "yes" if same else "NO"]
        print(f"| {name} | {n} | " + " | ".join(ms) + " |")


if __name__ == "__main__":
    sys.exit(main())
