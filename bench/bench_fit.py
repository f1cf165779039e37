"""Fit time per unit: reading + checking the Parquet samples and ``fit_unit``, CPU time, one core.

Per simulator seed, the default recording (3000 s at 50 Hz = 150,000 samples,
dryer → freezer) swinging, and the same unit still (``{"motion": {"mode":
"still"}}``), written with ``write_samples``; then ``read_samples`` (the Parquet
decode and the samples contract's checks) and ``fit_unit`` with the project's
``params.yaml``, ``--repeat`` times each (median per unit).  The time is CPU time of
the measuring process (``time.process_time``: user + system, so page faults count),
BLAS/OpenMP on one thread and freed memory kept for reuse as the CLI and the pool's
workers run (``pipeline.process.keep_freed_memory``); wall time is printed beside it
only for reference (the machine is shared).  A still unit's magnetometer cannot be
calibrated (no rotation): its fit fails QC or is refused (``FitError``, the time up to
the refusal counted and the unit marked).

The split: CPU of each step, exclusive of the steps inside it (the functions are
wrapped with timers while the bench runs), median over the units.

``--before REV``: the same measurement of the code at git revision REV (exported with
``git archive`` into a temporary folder and imported from there, its own writer
writing its own files), run in child processes interleaved with this code's
(before, after, before, after, ...: both see the same machine load).

    .venv/bin/python bench/bench_fit.py [--units 5] [--seed 0] [--repeat 3]
        [--motion swing still] [--params params.yaml] [--before 3560760] [--rounds 2]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

MOTIONS = {"swing": None, "still": {"motion": {"mode": "still"}}}
# (module, attribute, label): the steps timed, in the order printed
STEPS = [
    ("thermocal.acquisition.samples", "_read_parquet_frame", "read: Parquet decode"),
    ("thermocal.acquisition.samples", "validate_samples", "read: contract checks"),
    ("thermocal.models.calibration", "_holds_and_quasi_static", "fit: static holds"),
    ("thermocal.models.thermal", "estimate_lag", "fit: gyro lag search"),
    ("thermocal.models.thermal", "branch_difference", "fit: gyro hysteresis"),
    ("thermocal.models.calibration", "fit_bias_vs_temperature", "fit: gyro bias(T), rest"),
    ("thermocal.models.calibration", "fit_accel", "fit: accelerometer"),
    ("thermocal.models.accel", "AccelCalibration.correct", "fit: accelerometer correction"),
    ("thermocal.models.calibration", "orientation_problem", "fit: orientation check"),
    ("thermocal.models.calibration", "_fit_mag", "fit: magnetometer"),
]
OTHER = {"read": "read: rest", "fit": "fit: rest (unit id, time, QC)"}


def _install_timers(acc: dict) -> None:
    """Wrap each step with a CPU timer that books its time exclusive of inner steps."""
    import importlib

    stack: list[float] = []

    def wrap(fn, label):
        def timed(*a, **k):
            c0 = time.process_time()
            stack.append(0.0)
            try:
                return fn(*a, **k)
            finally:
                spent = time.process_time() - c0
                inner = stack.pop()
                acc[label] = acc.get(label, 0.0) + spent - inner
                if stack:
                    stack[-1] += spent
        return timed

    for mod, attr, label in STEPS:
        owner = importlib.import_module(mod)
        *path, name = attr.split(".")
        for p in path:
            owner = getattr(owner, p, None)
        if owner is not None and hasattr(owner, name):
            setattr(owner, name, wrap(getattr(owner, name), label))


def measure(args) -> dict:
    """This process's measurement: per motion the samples, per-unit medians, outcomes."""
    try:   # the process setup of the CLI and the pool's workers (absent in old code)
        from thermocal.pipeline.process import keep_freed_memory
        keep_freed_memory()
    except ImportError:
        pass
    from thermocal.acquisition.samples import read_samples, write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit
    from thermocal.models import FitError
    from thermocal.models.calibration import fit_unit
    from thermocal.pipeline.config import load_params

    params = load_params(args.params)
    acc: dict[str, float] = {}
    _install_timers(acc)
    out = {}
    tmp = Path(tempfile.mkdtemp(prefix="thermocal-bench-fit-"))
    try:
        for motion in args.motion:
            res = {"n": 0, "read": [], "fit": [], "wall": [], "outcomes": [], "steps": {}}
            for s in range(args.seed, args.seed + args.units):
                sim, _ = simulate_unit(MOTIONS[motion], seed=s)
                path = write_samples(sim, tmp / f"{motion}{s}.parquet")
                del sim
                if s == args.seed:                      # warm-up (imports, caches)
                    try:
                        fit_unit(read_samples(path), params)
                    except FitError:
                        pass
                per = {"read": [], "fit": [], "wall": [], "steps": {}}
                for _ in range(args.repeat):
                    acc.clear()
                    c0 = time.process_time()
                    df = read_samples(path)
                    c1 = time.process_time()
                    w0 = time.perf_counter()
                    try:
                        cal = fit_unit(df, params)
                        outcome = "pass" if cal.qc.get("pass") else "qc-fail"
                    except FitError:
                        outcome = "refused"
                    c2, w1 = time.process_time(), time.perf_counter()
                    del df
                    per["read"].append(c1 - c0)
                    per["fit"].append(c2 - c1)
                    per["wall"].append(w1 - w0)
                    steps = dict(acc)
                    for part, total in (("read", c1 - c0), ("fit", c2 - c1)):
                        inner = sum(v for k, v in acc.items() if k.startswith(part + ":"))
                        steps[OTHER[part]] = total - inner
                    for k, v in steps.items():
                        per["steps"].setdefault(k, []).append(v)
                res["n"] = int(len(read_samples(path)))
                for k in ("read", "fit", "wall"):
                    res[k].append(float(np.median(per[k])))
                for k, v in per["steps"].items():
                    res["steps"].setdefault(k, []).append(float(np.median(v)))
                res["outcomes"].append(outcome)
            out[motion] = res
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _export(rev: str, into: Path) -> Path:
    """The code at git revision ``rev`` as an importable ``thermocal`` package under ``into``."""
    pkg = into / "thermocal"
    pkg.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(pkg)], input=archive, check=True)
    return into


def _child(args, out: Path, pythonpath: Path | None) -> dict:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(out),
           "--units", str(args.units), "--seed", str(args.seed), "--repeat", str(args.repeat),
           "--params", args.params, "--motion", *args.motion]
    subprocess.run(cmd, env=env, check=True)
    return json.loads(out.read_text())


def _merge(runs: list[dict]) -> dict:
    """Several rounds of one version: per unit the smallest of the rounds' medians."""
    out = {}
    for motion in runs[0]:
        rs = [r[motion] for r in runs]
        m = {"n": rs[0]["n"], "outcomes": rs[0]["outcomes"], "steps": {}}
        for k in ("read", "fit", "wall"):
            m[k] = np.min([r[k] for r in rs], axis=0)
        for k in rs[0]["steps"]:
            m["steps"][k] = np.min([r["steps"].get(k, [0.0] * len(rs[0]["read"])) for r in rs],
                                   axis=0)
        out[motion] = m
    return out


def _print_table(title: str, res: dict, units: int, seed: int) -> None:
    print(f"{title}: CPU time per unit (time.process_time, one thread; {units} seeds from "
          f"{seed}; read = read_samples of the Parquet file incl. the contract checks; wall "
          f"time for reference only, the machine is shared, load average "
          f"{os.getloadavg()[0]:.1f})")
    print("| sweep | samples | read CPU median [s] | fit CPU median [s] | fit CPU worst [s] | "
          "read + fit CPU median [s] | fit wall median [s] | outcomes |")
    print("|---|---|---|---|---|---|---|---|")
    for motion, r in res.items():
        rd, cpu, wall, outcomes = (np.asarray(r["read"]), np.asarray(r["fit"]),
                                   np.asarray(r["wall"]), r["outcomes"])
        counts = ", ".join(f"{k} {outcomes.count(k)}" for k in ("pass", "qc-fail", "refused")
                           if outcomes.count(k))
        print(f"| {motion} | {r['n']} | {np.median(rd):.3f} | {np.median(cpu):.3f} | "
              f"{cpu.max():.3f} | {np.median(rd + cpu):.3f} | {np.median(wall):.3f} | "
              f"{counts} |")


def _print_split(versions: dict[str, dict]) -> None:
    """Per step, median over the units [ms], one column per version and sweep."""
    cols = [(v, m) for v, res in versions.items() for m in res]
    print()
    print("Per step (CPU ms per unit, exclusive of inner steps, median over the units):")
    print("| step | " + " | ".join(f"{v} {m}".strip() for v, m in cols) + " |")
    print("|---|" + "---:|" * len(cols))
    labels = [lab for _, _, lab in STEPS[:2]] + [OTHER["read"]] + \
        [lab for _, _, lab in STEPS[2:]] + [OTHER["fit"]]
    for lab in labels:
        vals = []
        for v, m in cols:
            x = versions[v][m]["steps"].get(lab)
            vals.append("—" if x is None else f"{1e3 * float(np.median(x)):.1f}")
        print(f"| {lab} | " + " | ".join(vals) + " |")
    tot = []
    for v, m in cols:
        r = versions[v][m]
        tot.append(f"**{1e3 * float(np.median(np.asarray(r['read']) + np.asarray(r['fit']))):.1f}**")
    print("| **read + fit** | " + " | ".join(tot) + " |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="reads + fits per unit (median)")
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--motion", nargs="+", default=list(MOTIONS), choices=list(MOTIONS))
    ap.add_argument("--before", metavar="REV", help="also measure the code at git revision REV")
    ap.add_argument("--rounds", type=int, default=2,
                    help="with --before: interleaved rounds per version (smallest kept)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        Path(args.child).write_text(json.dumps(measure(args)))
        return 0
    if not args.before:
        res = _merge([measure(args)])
        _print_table("this code", res, args.units, args.seed)
        _print_split({"": res})
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="thermocal-bench-fit-before-"))
    try:
        old_path = _export(args.before, tmp / "code")
        runs: dict[str, list] = {"before": [], "after": []}
        for i in range(max(1, args.rounds)):
            runs["before"].append(_child(args, tmp / f"before{i}.json", old_path))
            runs["after"].append(_child(args, tmp / f"after{i}.json", None))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    versions = {k: _merge(v) for k, v in runs.items()}
    _print_table(f"before ({args.before})", versions["before"], args.units, args.seed)
    print()
    _print_table("after (this code)", versions["after"], args.units, args.seed)
    _print_split(versions)
    return 0


if __name__ == "__main__":
    sys.exit(main())
