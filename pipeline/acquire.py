"""``thermocal acquire`` (record a CAN rig) and ``thermocal ingest`` (CAN logs -> samples).

    thermocal acquire --rig RIG.yaml -o DIR [--duration S] [--simulate N] [--speed X]
    thermocal acquire --recover -o DIR          # merge the chunks of a crashed recording
    thermocal ingest LOG... -o DIR [--rig RIG.yaml] [--dbc FILE]

``acquire`` records until ``--duration`` seconds have passed, the simulated
units have finished, or Ctrl-C / SIGTERM (all stop cleanly and merge the
samples).  See ``acquisition/recorder.py`` for the output folder layout and
``docs/rig-example.yaml`` for the rig file.
"""
from __future__ import annotations

import signal
import sys
from pathlib import Path
import threading


def add_parser(sub) -> None:
    p = sub.add_parser("acquire", help="record units over CAN (any python-can interface)",
                       description="Record thermocal units from the CAN interface of a rig file: "
                                   "raw frames to BLF/ASC and per-unit samples tables.")
    p.add_argument("--rig", help="rig YAML (interface, channel, units, ...)")
    p.add_argument("-o", "--out", required=True, help="output folder (must be new or empty)")
    p.add_argument("--recover", action="store_true",
                   help="do not record: merge the chunks of a crashed recording in -o into "
                        "samples/")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds (default: until the simulated units finish "
                        "or Ctrl-C)")
    p.add_argument("--simulate", type=int, default=None, metavar="N",
                   help="start N simulated units in-process (virtual interface only)")
    p.add_argument("--speed", type=float, default=None,
                   help="simulated time per wall second for --simulate (default 1)")
    p.add_argument("--simulate-dronecan", type=int, default=None, metavar="N",
                   help="also start N simulated DroneCAN nodes (node ids 10, 11, ...; they "
                        "answer GetNodeInfo) on the virtual bus (docs/flight-controller-logs.md)")
    p.set_defaults(func=run_acquire)

    q = sub.add_parser("ingest", help="turn CAN logs (BLF, ASC, candump .log, CSV) and flight-"
                       "controller logs (PX4 .ulg, ArduPilot .bin) into samples",
                       description="Decode recorded CAN logs and flight-controller logs into "
                                   "per-unit samples tables DIR/<log name>/<unit_id>.parquet with "
                                   "an ingest.json report (docs/flight-controller-logs.md).")
    q.add_argument("logs", nargs="+", metavar="LOG", help=".blf, .asc, .log (candump) or .csv "
                   "(python-can), optionally .gz; .ulg (PX4 ULog), .bin (ArduPilot DataFlash)")
    q.add_argument("-o", "--out", required=True, help="output folder")
    q.add_argument("--rig", default=None, help="rig YAML for the node id -> unit id map")
    q.add_argument("--dbc", default=None, help="DBC file (default: the packaged thermocal.dbc)")
    q.add_argument("--sensor", metavar="FILE", default=None,
                   help="sensor description for outside-format recordings (x y z text, "
                        "ax..mz CSV, MotionCal Raw: logs; docs/field-calibration.md)")
    f = q.add_argument_group("flight-controller logs (.ulg, .bin)")
    f.add_argument("--instance", action="append", default=None, metavar="SENSOR=N,...",
                   help="sensor instances of one unit, e.g. accel=0,gyro=0,mag=1 (repeat for "
                        "more units of one log; default: instance 0 of each, with a warning "
                        "listing the others)")
    f.add_argument("--temp-from", choices=("gyro", "accel", "mag"), default=None,
                   help="whose temperature becomes temp_c (default: gyro, else accel, else mag)")
    f.add_argument("--time-base", choices=("gyro", "accel", "mag"), default=None,
                   help="sensor whose timestamps the others are interpolated onto (default: "
                        "the fastest)")
    f.add_argument("--unit-id", default=None, help="unit id of the samples (default: the "
                   "board id in the log, else the log's name)")
    f.add_argument("--allow-corrected", action="store_true",
                   help="ingest a log that has only corrected (calibrated/compensated) data")
    q.set_defaults(func=run_ingest)


def _unit_lines(units: dict) -> list[str]:
    lines = []
    for uid, u in sorted(units.items()):
        flags = " SILENT" if u.get("silent") else ""
        lines.append(f"  {uid:<12} node {u['node']:>2}  rows {u['rows']:>8}  gaps {u['gaps']:>4}  "
                     f"lost {u['lost_frames']:>5}  temp {u['temp_c']} degC{flags}")
    return lines


def _progress(summary: dict) -> None:
    units = summary["units"].values()
    silent = [u["unit_id"] for u in units if u["silent"]]
    print(f"t {summary['time_s']:9.1f} s  frames {summary['frames']:>9}  rows "
          f"{sum(u['rows'] for u in units):>9}  lost {sum(u['lost_frames'] for u in units):>5}  "
          f"error frames {summary['error_frames']}"
          + (f"  SILENT: {', '.join(silent)}" if silent else ""), file=sys.stderr, flush=True)


def _check_flags(args) -> None:
    """acquire's numeric flags, checked before anything is opened or created."""
    import math

    from thermocal.acquisition.can_codec import MAX_NODES
    from thermocal.acquisition.recorder import RecorderError

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise RecorderError(f"acquire: --duration {args.duration:g} must be a number of seconds "
                            "> 0 (leave it out to record until the units finish or Ctrl-C)")
    if args.speed is not None and not (args.speed > 0):          # inf: as fast as possible
        raise RecorderError(f"acquire: --speed {args.speed:g} must be > 0 (simulated seconds per "
                            "wall second; 1 = real time)")
    if args.simulate is not None and not 1 <= args.simulate <= MAX_NODES:
        raise RecorderError(f"acquire: --simulate {args.simulate} must be 1..{MAX_NODES} (units "
                            f"on one bus, node ids 0..{MAX_NODES - 1})")
    if args.simulate_dronecan is not None and not 1 <= args.simulate_dronecan <= 32:
        raise RecorderError(f"acquire: --simulate-dronecan {args.simulate_dronecan} must be "
                            "1..32 (simulated DroneCAN nodes, node ids 10 and up)")


def run_acquire(args) -> int:
    """Exit 0: recorded; 1: the recording stopped on an error or got no frames at all
    (what was recorded is kept); 2: bad input, nothing created."""
    from thermocal.acquisition.recorder import RecorderError, check_new_output, load_rig, record

    from .safety import refuse_output_over_input

    if args.recover:
        return _recover(args.out)
    if not args.rig:
        raise RecorderError("acquire: --rig RIG.yaml is required (see docs/rig-example.yaml)")
    refuse_output_over_input([args.out], [args.rig])
    _check_flags(args)
    rig = load_rig(args.rig)
    if args.simulate is not None or args.speed is not None or args.simulate_dronecan:
        if rig.interface != "virtual":
            raise RecorderError(f"{args.rig}: --simulate needs interface: virtual, the rig has "
                                f"{rig.interface!r}")
        sim = dict(rig.simulate or {})
        if args.simulate is not None:
            sim["units"] = args.simulate
        if args.simulate_dronecan is not None:
            sim["dronecan_nodes"] = args.simulate_dronecan
        if args.speed is not None:
            sim["speed"] = args.speed
        if args.duration is not None:
            sim.setdefault("duration_s", args.duration * float(sim.get("speed", 1.0)))
        rig.simulate = sim
    check_new_output(args.out)
    bus_factory = None
    if rig.simulate is not None:        # in-process simulated units on the virtual bus
        from thermocal.acquisition.sim.can_node import SimulatedRig

        bus_factory = SimulatedRig(rig)
    stop = threading.Event()

    def _on_signal(signum, frame):
        stop.set()

    try:
        old = signal.signal(signal.SIGTERM, _on_signal)
    except ValueError:            # not the main thread (e.g. called from a runner)
        old = None
    print(f"recording {rig.interface}:{rig.channel} into {args.out}", file=sys.stderr)
    try:
        summary = record(rig, args.out, args.duration, stop, progress=_progress,
                         bus_factory=bus_factory)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    print(f"recorded {summary['frames']} frames ({summary['error_frames']} error frames, "
          f"{summary['bus_reopens']} bus reopens) into {summary['output']}")
    dronecan = summary.get("dronecan") or {}
    units = {**summary["units"], **dronecan.get("units", {})}     # DBC units, DroneCAN nodes
    print("\n".join(_unit_lines(units)))
    for w in dronecan.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    if summary["error"]:
        print(f"error: {summary['error']}", file=sys.stderr)
        return 1
    if not summary["frames"] or not any(u["rows"] for u in units.values()):
        print(f"error: no frames received from {', '.join(sorted(units)) or 'any unit'} on "
              f"{rig.interface}:{rig.channel} in {summary.get('wall_s', 0):.1f} s; check the "
              f"interface, channel, bitrate and wiring (the empty recording is kept in "
              f"{summary['output']})", file=sys.stderr)
        return 1
    silent = sorted(u for u, d in units.items() if not d["rows"])
    if silent:
        print(f"warning: no samples from {', '.join(silent)}", file=sys.stderr)
    return 0


def _recover(out) -> int:
    """``acquire --recover``: merge the chunks of a killed run and mark its records interrupted."""
    from thermocal.acquisition.recorder import finalize_recording, mark_interrupted, read_recording
    from thermocal.acquisition.sweep import mark_run_interrupted

    data = read_recording(out)
    paths = finalize_recording(out)
    for uid, df in sorted(data.items()):
        print(f"  {uid:<12} rows {len(df):>8}  last time_s {df['time_s'].iloc[-1]:.3f}")
    print(f"recovered {len(paths)} unit(s) into {out}/samples" if paths else
          f"{out}: nothing to recover (no chunks left)")
    last = mark_interrupted(out, data)
    for line in filter(None, [mark_run_interrupted(out, last)]):
        print(line)
    return 0


def run_ingest(args) -> int:
    """Exit 0: every log complete; 1: written, but a log was damaged or held no unit
    telemetry (see ingest.json); 2: bad input, nothing written."""
    from thermocal.acquisition.formats import is_field_recording
    from thermocal.acquisition.ingest import expand_inputs
    from thermocal.acquisition.logs import is_flight_log

    args.logs = [str(p) for p in expand_inputs(args.logs)]   # all found before any is read
    _refuse_ingest_over_input(args)
    from .commands import sensor_arg

    sensor = sensor_arg(args)
    field = [p for p in args.logs if is_field_recording(p, sensor)]
    if field:
        run_field_ingest(field, args, sensor)
    flight = [p for p in args.logs if is_flight_log(p) and p not in field]
    bad = run_flight_ingest(flight, args) if flight else 0
    can_logs = [p for p in args.logs if not is_flight_log(p) and p not in field]
    if not can_logs and field and not flight:
        return 0
    if not can_logs:
        return 1 if bad else 0
    from thermocal.acquisition.ingest import ingest

    reports = ingest(can_logs, args.out, rig=args.rig, dbc=args.dbc)
    for r in reports:
        frames = r["recordings"][r["recording"] - 1]["frames"]
        part = f" recording {r['recording']} of {r['of']}" if r["of"] > 1 else ""
        state = "complete" if r["complete"] else "DAMAGED"
        print(f"{r['log']}{part}: {frames} frames, {len(r['samples'])} units, {state} "
              f"-> {r['folder']}")
        print("\n".join(_unit_lines(r["units"])))
        for w in (r.get("dronecan") or {}).get("warnings", []):
            print(f"  warning: {w}", file=sys.stderr)
        if not r["samples"]:
            print(f"  note: {r.get('note') or 'no unit telemetry'}")
            bad += 1
        if r["reason"] and r["recording"] == r["of"]:
            print(f"{r['log']}: {r['reason']}", file=sys.stderr)
        bad += not r["complete"]
    if bad:
        print(f"warning: {bad} recording(s) damaged or empty; what was readable was kept "
              "(details in ingest.json)", file=sys.stderr)
    return 1 if bad else 0
def _refuse_ingest_over_input(args) -> None:
    """-o (or the per-log folder ``-o/<log stem>`` ingest writes) must not be an input file."""
    from .safety import refuse_output_over_input

    out = Path(args.out)
    stems = {Path(Path(p).stem).stem if str(p).lower().endswith(".gz") else Path(p).stem
             for p in args.logs}
    refuse_output_over_input([out, *(out / s for s in sorted(stems))],
                             [*args.logs, args.rig, args.dbc, getattr(args, "sensor", None)])


def run_field_ingest(paths, args, sensor=None) -> None:
    """Outside-format field recordings (x y z text, ax..mz CSV, MotionCal, shot JSON) and
    maker tables mapped by ``--sensor``."""
    from thermocal.acquisition.formats import ingest_field_recording

    for p in paths:
        r = ingest_field_recording(p, args.out, sensor)
        print(f"{r['log']}: {r['format']}, {r['rows']} rows, unit {r['unit_id']} -> "
              f"{Path(args.out) / Path(p).stem}")
        for n in r["reader"].get("notes") or []:
            print(f"  note: {n}", file=sys.stderr)


def run_flight_ingest(paths, args) -> int:
    """Ingest PX4 / ArduPilot logs; prints one block per log, returns the damaged count."""
    from thermocal.acquisition.logs import ingest_flight_log, parse_instances

    sets = [parse_instances(t) for t in args.instance] if args.instance else None
    if args.unit_id is not None and not args.unit_id.strip():   # was: the board id, silently
        raise ValueError("--unit-id '': empty; give the unit's serial, or leave --unit-id out "
                         "to use the board id in the log")
    bad = 0
    for p in paths:
        r = ingest_flight_log(p, args.out, sets, args.temp_from, args.unit_id, args.time_base,
                              args.allow_corrected)
        fw = r["firmware"].get("px4_version") or r["firmware"].get("version") or "?"
        state = "complete" if r["complete"] else f"STOPPED at {r['stopped_at']}: {r['reason']}"
        print(f"{r['log']}: {r['autopilot']} {fw}, {len(r['samples'])} unit(s), {state}")
        for uid, u in r["units"].items():
            sens = ", ".join(f"{s}[{i}] id {u['device_ids'].get(s)}"
                             for s, i in u["instances"].items())
            print(f"  {uid:<14} rows {u['rows']:>8}  {sens}  temp_c from "
                  f"{u['temperature']['source']}")
            for n in u["temperature"]["notes"] + u["warnings"]:
                print(f"  warning: {n}", file=sys.stderr)
            if u["corrected"]:
                print(f"  warning: {', '.join(u['corrected'])} data is CORRECTED (calibration "
                      "already applied on board)", file=sys.stderr)
        bad += not r["complete"]
    if bad:
        print(f"warning: {bad} flight log(s) were damaged; what was readable was kept",
              file=sys.stderr)
    return bad
