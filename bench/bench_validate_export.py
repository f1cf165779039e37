"""Validate and export per unit: CPU time on one core, old and new code in one process.

The two steps as ``thermocal calibrate``'s one pass runs them on each unit
(``pipeline/onepass.py``): ``validate_samples`` on the samples ingest read and the
fit's static holds (``report.units: none``, as ``bench/bench_fleet.py`` runs it), and
the export of a unit's only run (``run_info`` + the export job: read the
calibration — once for both where the pass hands it over —, compute every file,
write them).  The units are the ones
``bench_fleet.py`` simulates (150,000 samples each, seeds 1000, 1001, …), fitted once
(ingest + fit of ``calibrate``) before the timings.  CPU time is
``time.process_time`` (user + system), BLAS on one thread; each step is timed
``--repeat`` times per unit and version and the minimum kept (the machine is shared).

``--before REV``: the package as it was at git revision REV (``git archive``) is
loaded beside this one as ``thermocal_before`` (its ``thermocal.`` imports renamed)
and run on the same units and the same calibrations, the two versions interleaved
step by step so both see the same load, each writing its own output folder; every
file the two wrote is then compared byte for byte (``same`` or the differing files).

The real recordings (``/work/shared/data/real``, found as the tests find them) are
exported too, row ``export-real`` (CPU per calibration): each of the 7 SAP6 runs and
``mag_counts/mag_out.txt`` fitted on its own (``thermocal fit``; mag_out fails its
acceptance and is exported with ``allow_fail``), the six-position session
(gyro + accel) and the session with SAP6 BB's magnetometer beside it (gyro + accel +
mag) — fitted once with this version's code, exported by each version
(``export_unit``) and compared byte for byte as the simulated units are.  They are
validated too, row ``validate-real`` (CPU per run): the 7 SAP6 runs and mag_out as
``thermocal ingest`` turns them into samples, and the six-position session, each
ingested and fitted as ``calibrate`` does it (this version), validated by each version
as the simulated units are.

Each export replaces the files the last call wrote (their rename over an existing
file costs ext4 here about 0.15 ms of system time, ~1.3 ms for a unit's 9 files; a
new file's creation costs about as much).  ``--steps export`` times the export only.

    .venv/bin/python bench/bench_validate_export.py [--units 3] [--repeat 7]
        [--before 1f6c6c4] [--keep DIR] [--no-real] [--steps validate export]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import filecmp  # noqa: E402
import importlib  # noqa: E402
import io  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
STEPS = ("validate", "export")
_IMPORT = re.compile(r"\bthermocal(?=\.(?:models|pipeline|acquisition|reports)\b)")


def package_at(rev: str, tmp: Path) -> str:
    """The package at git revision ``rev`` importable as ``thermocal_before``."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                          capture_output=True).stdout
    dest = tmp / "before" / "thermocal_before"
    dest.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    for py in dest.rglob("*.py"):
        text = py.read_text(encoding="utf-8")
        new = _IMPORT.sub("thermocal_before", text)
        if new != text:
            py.write_text(new, encoding="utf-8")
    sys.path.insert(0, str(dest.parent))
    return "thermocal_before"


def simulate(raw: Path, n: int) -> None:
    from thermocal.acquisition.samples import write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit

    for k in range(n):
        uid = f"B{k + 1:04d}"
        if not (raw / uid / "sweep.parquet").exists():
            df, _ = simulate_unit({"unit_id": uid}, seed=1000 + k)
            write_samples(df, raw / uid / "sweep.parquet")


def fitted(raw: Path, out: Path, params: dict) -> None:
    """ingest + fit of every unit under ``raw`` into ``out`` (this version's code)."""
    from thermocal.pipeline.onepass import calibrate_project
    from thermocal.pipeline.stages import Layout

    lay = Layout(raw, raw.parent / "validation", out)
    with contextlib.redirect_stdout(io.StringIO()):
        res = calibrate_project(lay, params, {"workers": 1, "scheduler": None},
                                stages=("ingest", "fit"))
    if res["fit"]["failed"] or res["ingest"]["failed"]:
        raise SystemExit(f"fit failed: {res['fit']['failed'] or res['ingest']['failed']}")


def steps(pkg: str, raw: Path, fit_out: Path, out: Path, params: dict) -> dict:
    """{unit: {step: callable}} of package ``pkg`` writing under ``out``."""
    S = importlib.import_module(f"{pkg}.pipeline.stages")
    V = importlib.import_module(f"{pkg}.pipeline.validation")
    C = importlib.import_module(f"{pkg}.pipeline.config")
    E = importlib.import_module(f"{pkg}.pipeline.engine")
    O = importlib.import_module(f"{pkg}.pipeline.onepass")
    read_doc = getattr(S, "calibration_doc", None) or getattr(O, "_calibration_doc", None)
    hand_over = read_doc is not None          # the pass reads the calibration once
    # the content digest (pipeline/digest.py; a revision before it: config.file_sha256)
    hash_file = getattr(C, "file_sha256", None) or importlib.import_module(
        f"{pkg}.pipeline.digest").file_digest
    shutil.copytree(fit_out, out)
    lay = E.Layout(raw, raw.parent / "validation", out)
    units = {}
    for u in sorted(p.name for p in raw.iterdir()):
        df = S.read_recordings([S._samples_of(lay.samples / f"{u}.json")], drop_nan=False)
        if "recording" in df.columns:
            del df["recording"]
        static = V.static_mask(df, params)
        sha = hash_file(lay.cal / f"{u}.json")
        w = S.validate_work(lay, params, u, sha, "none", False, hash_file)
        job = {**w.job, "unit": u, "key": w.key}

        def validate(job=job, df=df, static=static):
            S.validate_samples(job, df, static)

        def export(u=u, sha=sha):
            doc = read_doc(lay.cal / f"{u}.json") if hand_over else None
            info = S.run_info(lay, u, doc)
            w = S.export_work(lay, params, u, info, [info], sha)
            S._export_job({**w.job, "unit": u, "key": w.key}, *((doc,) if hand_over else ()))
        units[u] = {"validate": validate, "export": export}
    return units


def real_calibrations(dest: Path) -> list[Path]:
    """The real recordings fitted (this version's code): one calibration file each."""
    import json

    from thermocal.acquisition.samples import write_samples
    from thermocal.pipeline.cli import main as cli

    dest.mkdir(parents=True)
    sap = REAL / "cave_survey_mag_grav" / "SAP6"
    recs = {p.stem: p for p in sorted(sap.glob("*.json"))}
    recs["mag_out"] = REAL / "mag_counts" / "mag_out.txt"
    recs["session"] = write_samples(session_samples(), dest / "session.parquet")
    out = []
    for name, rec in recs.items():
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            rc = cli(["fit", str(rec), "-o", str(dest / f"{name}.json")])
        if rc not in (0, 4):            # 4: fitted, failed acceptance (mag_out)
            raise SystemExit(f"fit {rec}: exit status {rc}")
        out.append(dest / f"{name}.json")
    both = json.loads((dest / "session.json").read_text())   # gyro + accel + mag
    both["mag"] = json.loads((dest / "BB.json").read_text())["mag"]
    both["unit_id"] = "IMUCAL-BB"
    (dest / "session_bb.json").write_text(json.dumps(both, indent=2))
    return out + [dest / "session_bb.json"]


def real_units(raw: Path) -> Path:
    """The real recordings as ``calibrate``'s recordings folder (``raw/<run>/…``): the 7
    SAP6 runs and mag_out through ``thermocal ingest``, the six-position session's
    samples (time from its sample counter at 204.8 Hz, gyro in rad/s)."""
    from thermocal.acquisition.samples import write_samples
    from thermocal.pipeline.cli import main as cli

    files = [str(p) for p in sorted((REAL / "cave_survey_mag_grav" / "SAP6").glob("*.json"))]
    files.append(str(REAL / "mag_counts" / "mag_out.txt"))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = cli(["ingest", *files, "-o", str(raw)])
    if rc:
        raise SystemExit(f"ingest of the real recordings: exit status {rc}")
    write_samples(session_samples(), raw / "IMUCAL" / "session.parquet")
    return raw


def session_samples():
    """The real six-position session as samples: time from its sample counter at
    204.8 Hz, gyro in rad/s, accel in m/s²."""
    import numpy as np
    import pandas as pd

    raw = pd.read_csv(REAL / "imu_six_position" / "session.csv")
    df = pd.DataFrame({"time_s": raw["n_samples"] / 204.8, "unit_id": "IMUCAL"})
    for a in "xyz":
        df[f"gyro_{a}"] = np.radians(raw[f"gyr_{a}"])
    for a in "xyz":
        df[f"accel_{a}"] = raw[f"acc_{a}"]
    return df


def real_exports(pkg: str, cals: list[Path], out: Path, params: dict) -> dict:
    """{calibration: export callable} of package ``pkg`` writing under ``out``."""
    X = importlib.import_module(f"{pkg}.pipeline.exports")
    C = importlib.import_module(f"{pkg}.pipeline.commands")
    jobs = {}
    for p in cals:
        def export(p=p):
            cal = C.load_calibration(p)
            X.export_unit(cal, out / p.stem, params, allow_fail=True, sources=False)
        jobs[p.stem] = export
    return jobs


def differing(a: Path, b: Path) -> list[str]:
    """Files under ``a`` and ``b`` (each version's outputs) that differ or exist in one."""
    names = {p.relative_to(a) for p in a.rglob("*") if p.is_file()} | \
        {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    return sorted(str(n) for n in names if not ((a / n).is_file() and (b / n).is_file()
                                                and filecmp.cmp(a / n, b / n, shallow=False)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=7, help="calls per unit, step and version")
    ap.add_argument("--before", metavar="REV", help="also run the package at git revision REV")
    ap.add_argument("--keep", help="keep the simulated units here (reused when present)")
    ap.add_argument("--steps", nargs="+", choices=STEPS, default=list(STEPS),
                    help="time these steps only (the outputs compared are theirs)")
    ap.add_argument("--no-real", action="store_true",
                    help="skip the real recordings' exports (row export-real)")
    args = ap.parse_args(argv)

    from thermocal.pipeline.config import load_params
    from thermocal.pipeline.process import keep_freed_memory
    keep_freed_memory()
    params = load_params(None)
    params["report"] = {"fleet": False, "units": "none"}     # as bench_fleet.py
    work = Path(args.keep or tempfile.mkdtemp(prefix="thermocal-bench-valexp-"))
    tmp = Path(tempfile.mkdtemp(prefix="thermocal-bench-valexp-out-"))
    try:
        raw = work / "raw"
        simulate(raw, args.units)
        for extra in sorted(raw.iterdir())[args.units:]:
            raise SystemExit(f"{work}: holds more units than --units ({extra.name})")
        fitted(raw, tmp / "fitted", params)
        versions = {"after": steps("thermocal", raw, tmp / "fitted", tmp / "after", params)}
        if args.before:
            pkg = package_at(args.before, tmp)
            versions = {"before": steps(pkg, raw, tmp / "fitted", tmp / "before_out", params),
                        **versions}
        outs = {"after": tmp / "after"}
        if args.before:
            outs = {"before": tmp / "before_out", **outs}
        steps_of = {v: dict(units) for v, units in versions.items()}
        real = [] if args.no_real or not REAL.is_dir() else \
            real_calibrations(tmp / "real-cal")
        for v in versions:
            for name, job in real_exports("thermocal" if v == "after" else pkg, real,
                                          outs[v] / "real", params).items():
                steps_of[v][f"real {name}"] = {"export-real": job}
        if real:
            real_raw = real_units(tmp / "real-raw")
            fitted(real_raw, tmp / "real-fitted", params)
            for v in versions:
                for name, job in steps("thermocal" if v == "after" else pkg, real_raw,
                                       tmp / "real-fitted", outs[v] / "real-validate",
                                       params).items():
                    steps_of[v][f"real-v {name}"] = {"validate-real": job["validate"]}
        best: dict = {}
        for rep in range(args.repeat + 1):          # the first round warms up (compiles)
            for u in steps_of["after"]:
                for s in [s for s in steps_of["after"][u]
                          if s.partition("-")[0] in args.steps]:
                    for v, units in steps_of.items():
                        c0 = time.process_time()
                        units[u][s]()
                        t = time.process_time() - c0
                        if rep:
                            best[v, s, u] = min(best.get((v, s, u), t), t)
        print(f"{args.units} units of 150,000 samples; CPU ms per unit (minimum of "
              f"{args.repeat}); load average {os.getloadavg()[0]:.1f}")
        print(f"{'step':<13}" + "".join(f"{v:>10}" for v in versions)
              + ("  per unit" if len(versions) == 1 else "  ratio  per unit (before / after)"))
        for s in [s for s in STEPS + (("export-real", "validate-real") if real else ())
                  if s.partition("-")[0] in args.steps]:
            us = [u for u in steps_of["after"] if s in steps_of["after"][u]]
            mean = {v: 1e3 * sum(best[v, s, u] for u in us) / len(us) for v in versions}
            per = " ".join(" / ".join(f"{1e3 * best[v, s, u]:.1f}" for v in versions)
                           for u in us)
            ratio = f"  {mean['before'] / mean['after']:5.2f}" if args.before else ""
            print(f"{s:<13}" + "".join(f"{mean[v]:>10.1f}" for v in versions) + ratio
                  + f"  {per}")
        if args.before:
            diff = differing(tmp / "before_out", tmp / "after")
            n = sum(1 for p in (tmp / "after").rglob("*") if p.is_file())
            print(f"outputs ({n} files: validation JSON, plots, metrics, tables, firmware "
                  f"files; {len(real)} real calibrations' exports under real/, the real "
                  "recordings' validation under real-validate/): "
                  + ("the same bytes" if not diff else f"{len(diff)} files differ: "
                     + ", ".join(diff[:10])))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
