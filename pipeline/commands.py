"""Core commands: ``simulate``, ``fit``, ``apply``, ``calibrate``."""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from thermocal.acquisition.samples import (check_writable, read_samples, read_yaml_file, write_json_atomic,
                                 write_samples, write_samples_chunks)
from thermocal.models import qc_passed, unique_labels
from thermocal.acquisition.unit_ids import unit_filename
from thermocal.models.calibration import Calibration, apply_calibration_chunks, fit_unit

from .config import load_params, merge_params, provenance
from .safety import EXIT_ACCEPTANCE_FAILED, refuse_output_over_input

from .progress import step

log = logging.getLogger("thermocal")
RECORDING_SUFFIXES = (".parquet", ".pq", ".csv")


# ----------------------------------------------------------------------------- helpers
def read_recordings(paths: list[str | Path], *, drop_nan: bool = False, sensor=None,
                    fmt: str | None = None, compact: bool = False, label: bool = True
                    ) -> pd.DataFrame:
    """Read one unit's recordings and concatenate them (adds a ``recording`` column).

    ``sensor``/``fmt``: see :func:`thermocal.acquisition.samples.read_samples`; what
    the sensor description did is kept in ``attrs["thermocal.sensor"]``.  ``compact``:
    the ``recording`` column of a single recording is categorical (one byte a row, not
    a pointer to a string); ``label=False``: a single recording's frame as read, no
    ``recording`` column added."""
    frames = []
    attrs = {}
    for p in paths:
        df = read_samples(p, drop_nan=drop_nan, sensor=sensor, fmt=fmt)
        attrs = attrs or dict(df.attrs)
        if not label and len(paths) == 1:
            pass
        elif compact and len(paths) == 1:
            df["recording"] = pd.Categorical.from_codes(np.zeros(len(df), np.int8),
                                                        [Path(p).name])
        else:
            df["recording"] = Path(p).name
        frames.append(df)
    if not frames:
        raise ValueError("no recordings given; pass one or more samples files")
    # one recording: no concatenated copy of it
    df = frames[0] if len(frames) == 1 else pd.concat(frames, ignore_index=True)
    del frames
    df.attrs = attrs
    units = unique_labels(df["unit_id"].to_numpy())
    if len(units) > 1:
        raise ValueError(f"{', '.join(map(str, paths))}: recordings of {len(units)} units "
                         f"({', '.join(units[:4])}); fit one unit at a time")
    return df


def _print_read_notes(df: pd.DataFrame, source) -> None:
    info = df.attrs.get("thermocal.sensor") or {}
    for note in info.get("notes") or []:
        print(f"note: {source}: {note}", file=sys.stderr)
    if str(info.get("time_base", "")).startswith("sample index"):
        print(f"note: {source}: no time column; time_s is the sample index (give rate_hz in "
              "--sensor for a time base)", file=sys.stderr)


def expected_field_from_args(args, paths) -> dict | None:
    """``--site/--date`` (World Magnetic Model) or ``--field-ut/--dip-deg`` → expected field."""
    from thermocal.models.earth_field import expected_field, given_field, parse_site

    site = getattr(args, "site", None)
    F = getattr(args, "field_ut", None)
    if site and F is not None:
        raise ValueError("--site and --field-ut: give one of them (the model's field or yours)")
    if getattr(args, "dip_deg", None) is not None and F is None:
        raise ValueError("--dip-deg needs --field-ut (with --site the model gives the dip)")
    if getattr(args, "date", None) and not site:
        raise ValueError("--date needs --site (the World Magnetic Model's date)")
    if F is not None:
        return given_field(F, args.dip_deg)
    if not site:
        return None
    date, date_source = args.date, "--date"
    if not date:                     # the recording's date: its file time
        import datetime as dt
        date = dt.datetime.fromtimestamp(Path(paths[0]).stat().st_mtime, dt.timezone.utc).date()
        date_source = f"{Path(paths[0]).name} file date"
    out = expected_field(parse_site(site), date)
    out["date_source"] = date_source
    return out
def load_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: calibration file not found; run 'thermocal fit' first")
    if path.suffix.lower() in RECORDING_SUFFIXES:
        raise ValueError(f"{path}: a samples file where a calibration file (.json from "
                         "'thermocal fit') is expected; check the order of the arguments")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); the file is corrupt") from None
    return calibration_of(data, path)


def calibration_of(data, path: str | Path) -> Calibration:
    """The :class:`Calibration` in the parsed contents ``data`` of the calibration file
    ``path`` (checked as :func:`load_calibration` checks a file it reads)."""
    from .calfile import validate_calibration

    validate_calibration(data, str(path))      # the whole file, once, before any use
    try:
        return Calibration.from_dict(data)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: calibration file is missing {exc}; re-run 'thermocal fit'") \
            from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def fit_files(paths: list[str | Path], params: dict, *, sensor=None, fmt: str | None = None,
              expected: dict | None = None) -> Calibration:
    """Fit one unit from its recordings; provenance filled in."""
    from thermocal.acquisition.logs import recordings_source

    source = recordings_source(paths, bool(params["fit"].get("allow_corrected")))
    with step(f"read {len(paths)} recording(s)"):
        df = read_recordings(paths, drop_nan=bool(params["fit"].get("drop_nan")),
                             sensor=sensor, fmt=fmt, compact=True)
    _print_read_notes(df, ", ".join(map(str, paths)))
    try:
        with step(f"fit {len(df)} samples"):
            cal = fit_unit(df, params, expected_field=expected)
    except ValueError as exc:
        raise ValueError(f"{', '.join(map(str, paths))}: {exc}") from None
    cal.provenance = provenance(paths, params)
    if df.attrs.get("thermocal.sensor"):
        cal.provenance["input"] = df.attrs["thermocal.sensor"]
    if expected:
        cal.provenance["expected_field"] = expected
    if source:
        cal.provenance["source"] = source    # device ids etc. for the autopilot exports
    return cal


def sensor_arg(args):
    """The ``--sensor`` description (a sensor YAML), or None."""
    from thermocal.acquisition.sensor import load_sensor
    return load_sensor(args.sensor) if getattr(args, "sensor", None) else None


def write_calibration(cal: Calibration, path: str | Path) -> None:
    write_json_atomic(path, cal.to_dict())


# ----------------------------------------------------------------------------- commands
def cmd_simulate(args) -> int:
    from thermocal.acquisition.sim.simulator import (HAND_PRESET, sensor_description,
                                                     simulate_fleet)

    cfg = {}
    if args.config:
        cfg = read_yaml_file(args.config, "simulator config") or {}
        if not isinstance(cfg, dict):
            raise ValueError(f"{args.config}: a simulator config must be a YAML mapping")
    if args.motion == "hand" or (cfg.get("motion") or {}).get("mode") == "hand":
        cfg = _merge_preset(HAND_PRESET, cfg)      # short, constant temperature, 10 Hz
    if getattr(args, "mag_axes", None):
        cfg["mag_axes"] = args.mag_axes
    if getattr(args, "sensors", None):
        cfg["sensors"] = [g.strip() for g in args.sensors.split(",") if g.strip()]
        bad = [g for g in cfg["sensors"] if g not in ("gyro", "accel", "mag")]
        if bad or not cfg["sensors"]:
            raise ValueError(f"--sensors {args.sensors}: use a comma list of gyro, accel, mag")
    cfg.setdefault("thermal", {})
    cfg.setdefault("motion", {})
    if args.units < 1:
        raise ValueError(f"--units {args.units}: simulate at least 1 unit")
    for opt, v in (("--rate", args.rate), ("--duration", args.duration)):
        if v is not None and not v > 0:
            raise ValueError(f"{opt} {v:g}: must be > 0")
    if args.duration is not None:
        cfg["duration_s"] = args.duration
    if args.rate is not None:
        cfg["rate_hz"] = args.rate
    if args.profile:
        cfg["thermal"]["profile"] = args.profile
    if args.motion:
        cfg["motion"]["mode"] = args.motion
    if args.quantum is not None:
        cfg["thermal"]["quantum_c"] = args.quantum
    out = Path(args.out)
    if not args.name or unit_filename(args.name) != args.name:
        raise ValueError(f"--name {args.name!r}: give a plain file name (letters, digits, "
                         "'-', '_', '.')")
    for df, truth in simulate_fleet(args.units, cfg, seed=args.seed, prefix=args.prefix,
                                    run=args.run):
        folder = out / unit_filename(truth["unit_id"])     # the id is data, not a path
        write_samples(df, folder / f"{args.name}.parquet")
        write_json_atomic(folder / f"{args.name}.truth.json", truth)
        sd = sensor_description(truth["config"])
        if sd:                        # raw counts: how to read them (--sensor FILE)
            import yaml
            from thermocal.acquisition.samples import write_text_atomic
            write_text_atomic(folder / f"{args.name}.sensor.yaml", yaml.safe_dump(sd))
        print(f"{folder / args.name}.parquet  ({len(df)} samples)")
    return 0


def _merge_preset(preset: dict, cfg: dict) -> dict:
    """``cfg`` over ``preset`` (nested mappings merged, the user's values win)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in preset.items()}
    for k, v in cfg.items():
        out[k] = {**out[k], **v} if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def cmd_fit(args) -> int:
    params = load_params(args.params)
    if args.drop_nan:
        params["fit"]["drop_nan"] = True
    if args.allow_corrected:
        params["fit"]["allow_corrected"] = True
    if args.mag_method:
        params = merge_params({"mag": {"method": args.mag_method}}, "--mag-method", base=params)
    refuse_output_over_input([args.output], args.samples)
    if Path(args.output).suffix.lower() in (".parquet", ".pq", ".csv", ".txt", ".ulg", ".bin"):
        raise ValueError(f"{args.output}: a calibration file is JSON, not "
                         f"{Path(args.output).suffix}; name the output "
                         f"{Path(args.output).with_suffix('.json')} (calibrated samples come "
                         "from 'thermocal apply')")
    sensor = sensor_arg(args)
    expected = expected_field_from_args(args, args.samples)
    check_writable(args.output)          # before the fit, not after it
    cal = fit_files(args.samples, params, sensor=sensor, fmt=args.format, expected=expected)
    with step(f"write {args.output}"):
        write_calibration(cal, args.output)
    ok = qc_passed(cal.qc)
    status = "PASS" if ok else "FAIL: " + "; ".join(cal.qc.get("reasons") or ["QC failed"])
    print(f"{args.output}: unit {cal.unit_id}, sensors {', '.join(cal.sensors)}, {status}")
    if not ok:
        print(f"error: unit {cal.unit_id} failed acceptance; calibration written to "
              f"{args.output} (exit status {EXIT_ACCEPTANCE_FAILED})", file=sys.stderr)
    return 0 if ok else EXIT_ACCEPTANCE_FAILED


def cmd_apply(args) -> int:
    refuse_output_over_input([args.output], [args.calibration, args.samples])
    cal = load_calibration(args.calibration)
    if args.onboard:    # the magnetometer calibration the unit produced on board
        from .onboard import field_calibration, read_onboard_record
        cal = field_calibration(cal, read_onboard_record(args.onboard), args.onboard)
        if args.save_calibration and Path(args.save_calibration).resolve() in {
                Path(p).resolve() for p in (args.calibration, args.onboard, args.samples,
                                            args.output)}:
            raise ValueError(f"--save-calibration {args.save_calibration}: that is an input or "
                             "the output; choose a new file name")
        if args.save_calibration:
            write_calibration(cal, args.save_calibration)
            print(f"{args.save_calibration}: field calibration of {cal.unit_id} (factory "
                  f"{args.calibration} + on-board magnetometer fit {args.onboard})")
    elif args.save_calibration:
        raise ValueError("--save-calibration: only with --onboard (the factory calibration is "
                         f"already {args.calibration})")
    with step(f"read {args.samples}"):
        df = read_samples(args.samples, drop_nan=args.drop_nan, sensor=sensor_arg(args),
                          fmt=args.format)
    _print_read_notes(df, args.samples)
    check_read_like_fit(cal, df, args.samples, args.calibration)
    ids = set(unique_labels(df["unit_id"].to_numpy()))
    if ids != {cal.unit_id} and not args.any_unit:
        raise ValueError(f"{args.samples}: unit {', '.join(sorted(map(str, ids)))} but "
                         f"calibration is for {cal.unit_id}; pass --any-unit to apply it anyway")
    summary, chunks = apply_calibration_chunks(cal, df)
    for s in summary["passed_through"]:
        print(f"warning: {args.calibration} has no {s} calibration; {s} passed through "
              "unchanged", file=sys.stderr)
    if summary.get("n_extrapolated"):
        lo, hi = summary["validity_range_c"]
        print(f"warning: {summary['n_extrapolated']} samples outside the calibrated range "
              f"{lo:.1f}..{hi:.1f} °C were clamped (column temp_extrapolated)", file=sys.stderr)
    # calibrated and written row group by row group: the calibrated copy is never whole
    with step(f"apply to {len(df)} samples"):
        write_samples_chunks(chunks, args.output)
    print(f"{args.output}: {summary['n_samples']} samples, calibrated "
          f"{', '.join(summary['calibrated'])}")
    return 0


def check_read_like_fit(cal, df, samples, calibration) -> None:
    """The samples must be scaled as the fit's recordings were (a raw-count file applied
    without the fit's --sensor would be corrected in the wrong unit, silently)."""
    from thermocal.acquisition.samples import SENSOR_ATTR, SENSORS

    fitted = cal.provenance.get("input") or {}
    was, now = fitted.get("scale") or {}, (df.attrs.get(SENSOR_ATTR) or {}).get("scale") or {}
    for g in sorted(set(was) | set(now)):
        cols = ["temp_c"] if g == "temp" else SENSORS.get(g, [])
        if was.get(g) != now.get(g) and all(c in df.columns for c in cols):
            def say(v):
                return "no scale (values as in the file)" if v is None else f"scale {v}"
            raise ValueError(
                f"{samples}: {g} read with {say(now.get(g))}, but {calibration} was fitted "
                f"from samples read with {say(was.get(g))} (sensor description "
                f"{fitted.get('description', '(none)')}); read them the same way: pass the "
                "fit's --sensor FILE")
