"""``thermocal report unit|fleet|drift``: self-contained HTML (and PDF) reports.

    thermocal report unit CAL.json SAMPLES... -o OUT.html [--pdf OUT.pdf]
    thermocal report fleet CAL.json|DIR... | --store STORE -o fleet.html
    thermocal report drift RUN1.json RUN2.json... -o drift.html [--samples RUN=FILE]
    thermocal report drift --store STORE --unit UNIT -o drift.html

The data each report shows is gathered by :mod:`thermocal.pipeline.report_data` (the unit
report's by :mod:`thermocal.pipeline.unit_diagnostics`, as the validate stage does); the
HTML/PDF is drawn by :mod:`reports`.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path



def refuse_output_over_input(outputs, inputs) -> None:
    from .safety import refuse_output_over_input as refuse   # lazy: `--help` stays light
    refuse(outputs, inputs)


def _truth_for(paths: list[str], mode: str) -> dict | None:
    """Simulator truth beside each recording (``<stem>.truth.json``), keyed by file name."""
    from .truth import truth_path

    if mode == "none":
        return None
    out = {}
    for p in map(Path, paths):
        tp = truth_path(p)
        if not tp.exists():
            if mode == "require":
                raise ValueError(f"{tp}: truth file not found (--truth require); pass "
                                 "--truth auto to go without")
            return None
        try:
            out[p.name] = json.loads(tp.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{tp}: not valid JSON ({exc}); regenerate it or pass --truth none") \
                from None
    return out or None


def _params(args) -> dict:
    from .config import load_params

    return load_params(args.params)


def _write_json(args, data: dict) -> None:
    if args.json:
        from thermocal.acquisition.samples import write_json_atomic
        write_json_atomic(args.json, data)


def cmd_unit(args) -> int:
    from thermocal.models import unique_labels
    from thermocal.reports.unit_report import write_unit_report

    from .commands import check_read_like_fit, sensor_arg, load_calibration, read_recordings
    from .unit_diagnostics import unit_report_data

    refuse_output_over_input([args.output, args.pdf, args.json],
                             [args.calibration, *args.samples, args.sensor])
    params = _params(args)
    cal = load_calibration(args.calibration)
    df = read_recordings(args.samples, drop_nan=args.drop_nan, sensor=sensor_arg(args),
                         fmt=args.format)
    check_read_like_fit(cal, df, ", ".join(map(str, args.samples)), args.calibration)
    # the distinct ids as unit_report_data finds them (not a new string per row)
    ids = sorted(str(i) for i in unique_labels(df["unit_id"].to_numpy()))
    if cal.unit_id not in ids:              # name the files (the report data cannot)
        raise ValueError(f"{', '.join(map(str, args.samples))}: recordings of unit "
                         f"{', '.join(ids[:3])}, but {args.calibration} is the calibration of "
                         f"{cal.unit_id}; pass the recordings it was fitted on")
    data = unit_report_data(cal, df, params, truth=_truth_for(args.samples, args.truth),
                            calibration_file=str(args.calibration))
    _write_json(args, data)
    write_unit_report(data, args.output, args.pdf)
    status = "PASS" if data["summary"]["pass"] else "FAIL"
    print(f"{args.output}: unit {cal.unit_id} report ({status})"
          + (f", PDF {args.pdf}" if args.pdf else ""))
    return 0


def calibration_files(items: list[str]) -> list[Path]:
    """Calibration JSON files from files and folders (folders searched recursively)."""
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            for f in sorted(p.rglob("*.json")):
                try:
                    head = json.loads(f.read_text(encoding="utf-8"))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    continue
                if isinstance(head, dict) and head.get("format") == "thermocal.calibration":
                    out.append(f)
        elif p.exists():
            out.append(p)
        else:
            raise ValueError(f"{p}: calibration file or folder not found")
    if not out:
        raise ValueError(f"{', '.join(items)}: no calibration files (format "
                         "thermocal.calibration) found")
    return out


def _store(path: str):
    from .fleet import FleetStore

    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p}: fleet store folder not found (see 'thermocal fleet add')")
    return FleetStore(p)


def _cals_from_store(store) -> list:
    from thermocal.models.calibration import Calibration

    df = store.latest()
    if df.empty or "calibration_json" not in df.columns:
        raise ValueError(f"{store.root}: fleet store is empty; run 'thermocal fleet add' first")
    return [(Calibration.from_dict(json.loads(c)), None) for c in df["calibration_json"]]


def cmd_fleet(args) -> int:
    from thermocal.reports.fleet_report import write_fleet_report

    from .commands import load_calibration
    from .report_data import fleet_report_data

    if not args.calibrations and not args.store:
        raise ValueError("report fleet: give calibration files/folders or --store STORE")
    files = calibration_files(args.calibrations) if args.calibrations else []
    store_files = _store(args.store).files() if args.store else []
    refuse_output_over_input([args.output, args.json], [*files, *store_files])
    source = ", ".join(args.calibrations + ([args.store] if args.store else []))
    if args.store and not args.calibrations:    # the store's flat columns: no JSON parsed
        from .report_data import STORE_REPORT_COLUMNS, fleet_report_data_from_store

        latest = _store(args.store).latest(columns=list(STORE_REPORT_COLUMNS))
        data = fleet_report_data_from_store(latest, _params(args), title=args.title,
                                            source=source)
    else:
        cals = [(load_calibration(f), str(f)) for f in files]
        if args.store:
            cals += _cals_from_store(_store(args.store))
        data = fleet_report_data(cals, _params(args), title=args.title, source=source)
    _write_json(args, data)
    write_fleet_report(data, args.output)
    print(f"{args.output}: {data['n_units']} units, yield {100 * data['yield']:.1f} %, "
          f"{len(data['failed'])} failed")
    return 0


def _drift_doc(items: list[str]) -> dict | None:
    """A drift study document (thermocal drift --output) given instead of calibrations."""
    if len(items) != 1 or not Path(items[0]).is_file():
        return None
    try:
        d = json.loads(Path(items[0]).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return d if isinstance(d, dict) and d.get("format") == "thermocal.drift" else None


def cmd_drift(args) -> int:
    from thermocal.reports.drift_report import write_drift_report

    from .commands import load_calibration, read_recordings
    from .report_data import drift_report_data

    refuse_output_over_input([args.output, args.json], [
        *(f for p in args.calibrations
          for f in (Path(p).rglob("*.json") if Path(p).is_dir() else [p])),
        *(f for item in args.samples or [] for f in item.partition("=")[2].split(",") if f),
        *(_store(args.store).files() if args.store else [])])
    doc = _drift_doc(args.calibrations)
    if args.store:
        from .fleet import drift_study

        if not args.unit:
            raise ValueError("report drift --store: name the unit with --unit UNIT")
        store = _store(args.store)
        bases = [Path(b) for b in (args.base or [])] + [Path.cwd(), store.root.parent]
        doc = drift_study(store, args.unit, cross_apply=not args.no_cross_apply, bases=bases)
    if doc is not None:
        data = drift_report_data(doc)
    else:
        if not args.calibrations:
            raise ValueError("report drift: give a unit's calibration files, a drift document "
                             "or --store STORE --unit UNIT")
        files = calibration_files(args.calibrations)
        cals = [(load_calibration(f), str(f)) for f in files]
        samples = {}
        for item in args.samples or []:
            run, sep, paths = item.partition("=")
            if not sep or not paths:
                raise ValueError(f"--samples {item}: write RUN=FILE[,FILE...] (RUN is the "
                                 "calibration file name without .json)")
            samples[run] = read_recordings(paths.split(","))
        known = {Path(f).stem for f in files} | {str((c.provenance or {}).get("run_id"))
                                                 for c, _ in cals}
        for run in samples:
            if run not in known:
                raise ValueError(f"--samples {run}=…: no calibration of run '{run}' given "
                                 f"(runs: {', '.join(sorted(Path(f).stem for f in files))})")
        data = drift_report_data(cals, samples or None, _params(args))
    _write_json(args, data)
    write_drift_report(data, args.output)
    print(f"{args.output}: unit {data['unit_id']}, {len(data['runs'])} runs")
    return 0


def add_parser(sub) -> None:
    f = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser("report", help="per-unit, fleet and drift reports (self-contained HTML)",
                       description="Write self-contained HTML reports (figures inline, readable "
                       "offline); the per-unit report also as PDF.")
    rs = p.add_subparsers(dest="report", metavar="KIND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    u = rs.add_parser("unit", formatter_class=f, help="one unit's calibration report",
                      description="Summary (pass/fail, reasons, models, validity range), "
                      "bias vs temperature per axis, magnetic figures, acquisition quality.")
    u.add_argument("calibration", help="calibration file from 'thermocal fit'")
    u.add_argument("samples", nargs="+", help="the recordings it was fitted on")
    u.add_argument("-o", "--output", required=True, help="HTML file to write")
    u.add_argument("--pdf", help="also write the report as PDF here")
    u.add_argument("--params", help="params.yaml used for the fit (default: built-in)")
    u.add_argument("--truth", choices=["auto", "none", "require"], default="auto",
                   help="use simulator truth files (<recording>.truth.json) when present")
    u.add_argument("--json", help="also write the report data (JSON) here")
    u.add_argument("--drop-nan", action="store_true", help="drop rows with NaN instead of failing")
    from .parsers import _input_args
    _input_args(u)                     # --sensor/--format: read the recordings as the fit did
    u.set_defaults(func=cmd_unit)

    fl = rs.add_parser("fleet", formatter_class=f, help="fleet report over many units",
                       description="Distributions of key coefficients with limits and outliers, "
                       "yield, and a sortable table of failed units with reasons.")
    fl.add_argument("calibrations", nargs="*", help="calibration files or folders of them")
    fl.add_argument("--store", help="fleet parameter store (newest run of every unit)")
    fl.add_argument("-o", "--output", required=True, help="HTML file to write")
    fl.add_argument("--params", help="params.yaml (acceptance limits)")
    fl.add_argument("--title", default="Fleet report", help="report title")
    fl.add_argument("--json", help="also write the report data (JSON) here")
    fl.set_defaults(func=cmd_fleet)

    d = rs.add_parser("drift", formatter_class=f, help="one unit across its calibration runs",
                      description="Parameter changes across runs with their uncertainty and, "
                      "given each run's recordings, the cross-apply test.")
    d.add_argument("calibrations", nargs="*",
                   help="calibration files of one unit (one per run), or one drift document "
                   "from 'thermocal drift --output'")
    d.add_argument("--store", help="fleet parameter store: study the runs of --unit there")
    d.add_argument("--unit", help="unit id (with --store)")
    d.add_argument("--base", action="append",
                   help="folder the store's recording paths are relative to (repeatable)")
    d.add_argument("--no-cross-apply", action="store_true",
                   help="with --store: skip the cross-apply test")
    d.add_argument("-o", "--output", required=True, help="HTML file to write")
    d.add_argument("--samples", action="append", metavar="RUN=FILE[,FILE]",
                   help="recordings of a run (RUN = calibration file name without .json); "
                   "repeat per run")
    d.add_argument("--params", help="params.yaml")
    d.add_argument("--json", help="also write the report data (JSON) here")
    d.set_defaults(func=cmd_drift)
