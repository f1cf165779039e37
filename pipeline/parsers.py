"""Argument parsers of the commands whose implementations are heavy.

``simulate``/``fit``/``apply``, ``study``, ``stage``/``calibrate``, ``fleet``/``drift``, ``fetch``, ``export`` and ``demo`` are
implemented in modules that load numpy, pandas and scipy; their parsers live
here, and each command's ``func`` imports its implementation only when it runs
(:func:`thermocal.pipeline.cli.lazy`), so ``thermocal --help`` and ``thermocal
CMD --help`` stay fast.  This module imports nothing heavy.
"""
from __future__ import annotations

import argparse
import re

from .cli import lazy

STAGES = ("ingest", "fit", "validate", "export", "report", "fleet")   # dvc.yaml's order
URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+://")    # scheme:// (C:\\ is a path)


def local_folder(value: str) -> str:
    """argparse type of the stages' folders: a URL gets one line saying what to do."""
    if URL.match(value):
        raise argparse.ArgumentTypeError(
            f"{value}: a URL; the stages read and write a local or shared file system "
            f"(docs/distributed.md). Copy the recordings first: thermocal fetch {value} "
            "-o FOLDER")
    return value


def _input_args(p) -> None:
    p.add_argument("--sensor", metavar="FILE", help="sensor description (YAML): column names, "
                   "scales of raw counts, time base, axis-map hint (docs/field-calibration.md)")
    # the format names are checked when the command runs (acquisition.formats.by_name):
    # listing them here would import the readers, and pandas, to print help
    p.add_argument("--format", metavar="NAME",
                   help="outside input format (detected when not given; the names are in "
                   "docs/field-calibration.md)")


def core_parsers(sub) -> None:
    f = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser("simulate", formatter_class=f,
                       help="write recordings of simulated units plus their truth",
                       description="Simulate units on the virtual rig: writes "
                       "OUT/<unit>/<name>.parquet (samples) and <name>.truth.json.")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--units", type=int, default=3, help="number of units")
    p.add_argument("--seed", type=int, default=1, help="random seed of the first unit")
    p.add_argument("--prefix", default="SIM", help="unit id prefix")
    p.add_argument("--run", type=int, default=0,
                   help="recording number: another run of the same units (new motion/noise)")
    p.add_argument("--name", default="sweep", help="recording file name (no suffix)")
    p.add_argument("--duration", type=float, help="seconds (default 3000)")
    p.add_argument("--rate", type=float, help="sample rate, Hz (default 50)")
    p.add_argument("--profile", choices=["dryer_freezer", "chamber", "constant"])
    p.add_argument("--motion", choices=["swing", "still", "hand"],
                   help="hand: turned continuously by a person (10 Hz, 30 s, constant "
                   "temperature unless overridden)")
    p.add_argument("--sensors", help="sensor groups to write, e.g. accel,mag or mag")
    p.add_argument("--mag-axes", help="magnetometer axes in body axes, e.g. +X-Y-Z "
                   "(AK09916 in an ICM-20948)")
    p.add_argument("--quantum", type=float, help="temperature reading quantum, °C")
    p.add_argument("--config", help="YAML overriding simulator settings")
    p.set_defaults(func=lazy("thermocal.pipeline.commands:cmd_simulate"))

    p = sub.add_parser("fit", formatter_class=f,
                       help="fit one unit from one or more recordings",
                       description="Fit everything the data supports for one unit and write "
                       "one calibration file (versioned JSON with units and provenance).")
    p.add_argument("samples", nargs="+", help="samples files (.parquet, .csv or an outside format: x y z text, ax..mz CSV, MotionCal Raw: log, shot JSON)")
    p.add_argument("-o", "--output", required=True, help="calibration file to write (.json)")
    p.add_argument("--params", default=None, help="params.yaml (default: built-in settings)")
    p.add_argument("--mag-method", help="magnetic method (docs/magnetic-calibration.md)")
    p.add_argument("--drop-nan", action="store_true", help="drop rows with NaN instead of failing")
    _input_args(p)
    p.add_argument("--site", metavar="LAT,LON[,ALT_M]",
                   help="where the recording was made: the World Magnetic Model's field and "
                   "dip become the expected field (QC an absolute check)")
    p.add_argument("--date", help="date for --site (YYYY-MM-DD or decimal year; default: the "
                   "recording's file date)")
    p.add_argument("--field-ut", type=float, metavar="F",
                   help="expected local total field in µT instead of --site")
    p.add_argument("--dip-deg", type=float, metavar="D", help="expected dip with --field-ut")
    p.add_argument("--allow-corrected", action="store_true",
                   help="fit samples a flight controller had already corrected (refused "
                        "otherwise; fit.allow_corrected in params.yaml)")
    p.set_defaults(func=lazy("thermocal.pipeline.commands:cmd_fit"))

    p = sub.add_parser("apply", formatter_class=f, help="compensate and calibrate samples",
                       description="Write the samples with each sensor compensated for "
                       "temperature and calibrated into the body (accelerometer) frame.")
    p.add_argument("calibration", help="calibration file from 'thermocal fit'")
    p.add_argument("samples", help="samples file (.parquet, .csv or an outside format)")
    p.add_argument("-o", "--output", required=True, help="output .parquet")
    p.add_argument("--drop-nan", action="store_true", help="drop rows with NaN instead of failing")
    p.add_argument("--any-unit", action="store_true",
                   help="allow applying to samples of another unit id")
    p.add_argument("--onboard", metavar="RECORD",
                   help="magnetometer calibration the unit produced on board (the 132-byte "
                        "tc_fit_record or its JSON, docs/embedded-fit.md), applied on top of "
                        "CALIBRATION, the factory calibration it started from")
    p.add_argument("--save-calibration", metavar="JSON",
                   help="with --onboard: also write that field calibration (for 'thermocal "
                        "fleet add')")
    _input_args(p)
    p.set_defaults(func=lazy("thermocal.pipeline.commands:cmd_apply"))


def study_parser(sub) -> None:
    p = sub.add_parser("study", help="accuracy lost with 2-point, 3-point and full-sweep "
                       "temperature calibration",
                       description="On a simulated fleet (default) or on fully swept recorded units (``--samples``), each unit is fitted from its full sweep; then, leaving each unit out in turn, a fleet prior is built from the others and the unit is re-fitted from 2 or 3 soak points (with and without the prior).  Errors are measured against the simulator's truth, or against the unit's own binned data for recorded units. Writes ``study.csv`` (summary), ``study_units.csv`` (per unit and axis) and ``study.png``. ")
    p.add_argument("--samples", nargs="+", metavar="PATH",
                   help="fully swept units (samples files or folders); default: simulate")
    p.add_argument("--units", type=int, default=20, help="simulated fleet size (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--motion", choices=["swing", "still"], default="still")
    p.add_argument("--population", choices=["systematic", "random"], default="systematic",
                   help="simulated coefficients share sign and size (systematic) or are "
                        "centred on zero (random)")
    p.add_argument("--duration-s", type=float, default=3000.0)
    p.add_argument("--rate-hz", type=float, default=20.0)
    p.add_argument("--t-ref-c", type=float, default=25.0)
    p.add_argument("--soaks-2", type=float, nargs=2, default=[0.0, 50.0], metavar="C")
    p.add_argument("--soaks-3", type=float, nargs=3, default=[0.0, 25.0, 50.0], metavar="C")
    p.add_argument("--prior-order", type=int, default=3, choices=[2, 3])
    p.add_argument("--out", default="study", help="output folder (default ./study)")
    p.set_defaults(func=lazy("thermocal.pipeline.study:cmd_study"))


def _common(p) -> None:
    p.add_argument("--params", default=None, help="params.yaml (default: built-in settings)")
    p.add_argument("--validation", default="data/validation", type=local_folder,
                   help="validation recordings folder (<unit>/*.parquet, optional)")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel worker processes (default: all cores; 1 = in this process)")
    p.add_argument("--scheduler", default=None,
                   help="run per-unit work on this Dask cluster (tcp://host:8786)")
    p.add_argument("--force", action="store_true", help="recompute units that are up to date")
    p.add_argument("--prune", action="store_true",
                   help="remove (and list) outputs of units and runs whose recordings are no "
                   "longer in the recordings folder; without it they are kept")


def stage_parsers(sub) -> None:
    f = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser("stage", formatter_class=f, help="run one pipeline stage (dvc.yaml)",
                       description="Run one stage of the pipeline over every unit; only units "
                       "whose inputs changed are recomputed (docs/pipeline.md).")
    p.add_argument("stage", choices=STAGES)
    p.add_argument("--raw", default="data/raw", type=local_folder,
                   help="recordings folder (<unit>/*.parquet)")
    p.add_argument("--out", default="out", type=local_folder, help="output folder")
    p.add_argument("--keep-going", action="store_true",
                   help="exit 0 even if some units failed (they are reported and skipped)")
    _common(p)
    p.set_defaults(func=lazy("thermocal.pipeline.stages:cmd_stage"))

    p = sub.add_parser("calibrate", formatter_class=f,
                       help="calibrate every unit under a recordings folder (all stages)",
                       description="Run ingest, fit, validate, export, report and fleet over "
                       "RAW (RAW/<unit>/*.parquet or RAW/<unit>.parquet) into OUT, without DVC. "
                       "Units already up to date are skipped; a unit that fails is reported "
                       "and skipped, and the exit status is 1.")
    p.add_argument("raw", type=local_folder, help="recordings folder")
    p.add_argument("-o", "--out", required=True, type=local_folder, help="output folder")
    _common(p)
    p.set_defaults(func=lazy("thermocal.pipeline.stages:cmd_calibrate"))


def fleet_parsers(sub) -> None:
    f = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser("fleet", formatter_class=f, help="fleet parameter store (Parquet)",
                       description="Append calibrations to the fleet parameter store (one row "
                       "per unit and run; re-adding the same run adds nothing), list it, or "
                       "export it to CSV.")
    fs = p.add_subparsers(dest="fleet_command", metavar="ACTION")
    a = fs.add_parser("add", formatter_class=f, help="append calibration files")
    a.add_argument("store", help="store folder (Parquet dataset)")
    a.add_argument("calibrations", nargs="+", help="calibration files (thermocal fit)")
    a.add_argument("--metrics", help="folder of <unit>.json validation metrics (validate stage)")
    a.add_argument("--batch", help="batch name stored with the rows")
    a.add_argument("--partition", choices=["date", "batch"], default="date")
    a.set_defaults(func=lazy("thermocal.pipeline.fleet:cmd_fleet_add"))
    s = fs.add_parser("show", help="list the stored runs (of every unit, or of one)")
    s.add_argument("store")
    s.add_argument("unit", nargs="?", help="one unit id: its runs only (found through the "
                   "store's key index)")
    s.set_defaults(func=lazy("thermocal.pipeline.fleet:cmd_fleet_show"))
    e = fs.add_parser("export", formatter_class=f, help="write the store as CSV")
    e.add_argument("store")
    e.add_argument("-o", "--output", required=True, help="CSV file")
    e.add_argument("--with-calibration", action="store_true",
                   help="include the calibration_json column")
    e.set_defaults(func=lazy("thermocal.pipeline.fleet:cmd_fleet_export"))
    c = fs.add_parser("compact", help="merge the store's part files (and move an old store's "
                      "day folders into month folders)",
                      description="Under the store's lock: rows of day folders "
                      "(date=YYYY-MM-DD, stores written before month folders) move into "
                      "month=YYYY-MM folders, then each partition's part files are merged "
                      "into one, so that export and the fleet report read few large files. "
                      "Nothing is lost if it is interrupted; run it again to finish.")
    c.add_argument("store")
    c.set_defaults(func=lazy("thermocal.pipeline.fleet:cmd_fleet_compact"))
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    d = sub.add_parser("drift", formatter_class=f,
                       help="drift of a unit (or the fleet) over its calibration runs",
                       description="Parameter changes between a unit's runs with their "
                       "uncertainty, and the cross-apply test: run A's calibration applied "
                       "to run B's recordings, giving the heading and bias error the drift "
                       "would have caused.")
    d.add_argument("store", help="fleet store folder")
    d.add_argument("--unit", help="one unit id (default: every unit with two or more runs)")
    d.add_argument("-o", "--output", help="write the study as JSON")
    d.add_argument("--report", help="write the drift report HTML (one unit)")
    d.add_argument("--no-cross-apply", action="store_true",
                   help="skip the cross-apply test (no recordings needed)")
    d.add_argument("--base", action="append",
                   help="folder relative recording paths are resolved against (repeatable)")
    d.set_defaults(func=lazy("thermocal.pipeline.fleet:cmd_drift"))


def export_parser(sub) -> None:
    p = sub.add_parser("export", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       help="compensation tables and firmware exports of calibration files",
                       description="Write OUT/tables/<unit>.csv|.json (bias and scale on a "
                       "temperature grid fine enough for linear interpolation, with the "
                       "polynomial coefficients) and OUT/firmware/<unit>/ (C header, PX4 "
                       ".params, ArduPilot .parm, test vectors) plus the reference C sources.")
    p.add_argument("calibrations", nargs="+", help="calibration files (thermocal fit)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--params", default=None, help="params.yaml (tables section)")
    p.add_argument("--grid-step", type=float, default=None,
                   help="coarsest table step, °C (refined to meet tables.interp_tolerance)")
    p.add_argument("--device-id", default=None, metavar="gyro=ID,accel=ID,mag=ID",
                   help="the vehicle's sensor device ids for the PX4/ArduPilot files (default: "
                        "the ids of the flight-controller log the calibration was fitted from)")
    p.add_argument("--no-device-id", action="store_true",
                   help="write the autopilot files without device ids (the firmware applies "
                        "none of it until the ids are set; the files say so)")
    p.add_argument("--allow-fail", action="store_true",
                   help="export a unit that failed acceptance; every file then says FAIL "
                   "and why in its header")
    p.set_defaults(func=lazy("thermocal.pipeline.exports:cmd_export"))


def fetch_parser(sub) -> None:
    p = sub.add_parser("fetch", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       help="copy recordings from an fsspec URL (s3://, gs://, https://, "
                       "file://, memory://) into a local folder",
                       description="Copy every file under URL into FOLDER with the same "
                       "relative paths (URL/<unit>/<recording> → FOLDER/<unit>/<recording>), "
                       "for 'thermocal calibrate FOLDER'. Files already there with the same "
                       "SHA-256 are skipped; a file with other content is never replaced "
                       "(the fetch refuses before writing anything). s3:// needs s3fs, "
                       "gs:// gcsfs, az:// adlfs installed (docs/distributed.md).")
    p.add_argument("url", help="fsspec URL of the recordings folder")
    p.add_argument("-o", "--output", required=True, help="local folder")
    p.set_defaults(func=lazy("thermocal.pipeline.fetch:cmd_fetch"))


def demo_parser(sub) -> None:
    p = sub.add_parser("demo", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       help="run the main job end to end on the virtual rig",
                       description="Record simulated units in a chamber sweep on the virtual "
                       "rig (simulated Modbus chamber, virtual CAN bus, the real recorder and "
                       "sweep runner), run the DVC pipeline, print where the outputs are and "
                       "heading/gyro error before and after calibration.")
    p.add_argument("--out", default="demo", help="working folder")
    p.add_argument("--units", type=int, default=3)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--quick", action="store_true",
                   help="short sweep profile and summary-only reports (a smoke test)")
    p.set_defaults(func=lazy("thermocal.pipeline.demo:cmd_demo"))


def add_parser(sub) -> None:
    """The commands, in the order ``thermocal --help`` lists them."""
    for add in (core_parsers, study_parser, stage_parsers, fleet_parsers, fetch_parser,
                export_parser, demo_parser):
        add(sub)
