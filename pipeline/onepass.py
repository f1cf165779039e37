"""``thermocal calibrate``: every per-unit stage of a run in one worker task, one pool.

``calibrate RAW -o OUT`` gives the same outputs as running the stages one after
the other (``dvc repro``, ``thermocal stage NAME``), but

* one :class:`~thermocal.pipeline.parallel.UnitPool` (process pool or Dask
  client) serves the whole run: worker start-up is paid once, not per stage;
* each run's ingest → fit → validate → export → report runs in ONE worker task
  (:func:`unit_pass`), the samples read once (by ingest, which checks them) and
  handed to the fit and the validation; a step whose outputs are up to date is
  skipped by the same keys the stages use (:mod:`thermocal.pipeline.stages`);
* then every stage runs through the stage engine as usual, told what the pass
  computed (:class:`~thermocal.pipeline.engine.Done`): it records it, redoes
  nothing that is fresh, and does the stage-wide work (pruning, the metrics
  table, the firmware sources) and whatever the pass could not decide alone —
  a unit with several runs is exported from its latest passing run once all
  runs are validated, and a task lost with its worker process is run again
  stage by stage; the fleet stage (store, summary, fleet report) comes last.

A step that fails ends its run's task; the failure is reported once, under its
stage, and the stage engine does not try the unit again in the same run.
"""
from __future__ import annotations

import json
import logging
import time
import traceback
from pathlib import Path

from thermocal.acquisition.unit_ids import unit_filename
from thermocal.models import qc_passed

from .process import LONG_RECORDING_ROWS, release_freed_memory
from .config import load_params, setting
from .digest import cache_entry, file_digest
from .engine import Done, Layout, Options, State, Work
from .parallel import UnitPool, _reason
from .progress import step
from .stages import (_cal_units, _exec, _export_job, _report, _report_job, _sweep_truth,
                     calibration_doc, check_layout, export_work, fit_samples, fit_work,
                     fleet_row_of, ingest_check, ingest_inputs_hashed, ingest_unit, ingest_work,
                     read_manifest, read_unit_samples, recordings_by_unit, report_mode,
                     report_wanted, report_work, run_info, run_stage, stats_of,
                     validate_samples, validate_work, validation_of, validation_recordings)
from .truth import truth_path

log = logging.getLogger("thermocal")

PER_UNIT = ("ingest", "fit", "validate", "export", "report")
STAGES = PER_UNIT + ("fleet",)          # parsers.STAGES too (the CLI's light twin)


class _Failed(Exception):
    def __init__(self, stage: str, reason: str):
        super().__init__(reason)
        self.stage, self.reason = stage, reason


class _Steps:
    """Times one task's steps (wall and CPU) and names the step a failure belongs to."""

    def __init__(self, out: dict):
        self.out = out
        self.long = False       # the run's samples are long (> LONG_RECORDING_ROWS rows)

    def __call__(self, stage: str, func, *a):
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            return func(*a)
        except Exception as exc:  # noqa: BLE001 - becomes this unit's reported reason
            log.debug("unit failed:\n%s", traceback.format_exc())
            raise _Failed(stage, _reason(exc)) from None
        finally:
            t = self.out["times"].setdefault(stage, [0.0, 0.0])
            t[0] += time.perf_counter() - w0
            t[1] += time.process_time() - c0
            if self.long:               # a long recording: its freed blocks go back now
                release_freed_memory()


def _stale(job: dict, stage: str, w: Work) -> bool:
    """Whether a step's outputs must be computed: the worker's :meth:`Options.stale`, by the
    key the planner found recorded (``job["prior"]``)."""
    return (job["force"] or job["prior"].get(stage) != w.key
            or not all(p.exists() for p in w.outputs) or (w.check is not None and not w.check()))


def unit_pass(job: dict) -> dict:
    """One run through ingest → fit → validate → export → report (the stale steps only).

    Returns ``{stage: result}`` for the steps computed, ``failed: (stage, reason)``
    when a step failed (the later steps are then not tried), ``times: {stage: [wall,
    CPU]}``.  Runs in a worker process; the parent records the results.
    """
    out: dict = {"times": {}}
    try:
        _unit_pass(job, out, _Steps(out))
    except _Failed as f:
        out["failed"] = (f.stage, f.reason)
    return out


def _unit_pass(job: dict, out: dict, steps: _Steps) -> None:
    lay = Layout(*job["layout"])
    params, run = job["params"], job["unit"]
    shas = job["shas"]
    files = out["files"] = {"ingest": {}, "fit": {}}     # new digest cache entries

    def sha(p):
        return shas.get(str(p)) or file_digest(p)

    df, man, ingest = None, job["manifest"], job["ingest"]
    if ingest is not None and ingest["key"] is None:     # recordings new or changed: hashed
        ingest, files["ingest"] = steps("ingest", ingest_inputs_hashed, ingest, params)
        man_p = Path(ingest["manifest"])
        if not _stale(job, "ingest", Work(run, ingest["key"], [man_p], {},
                                          check=ingest_check(man_p, man))):
            ingest = None                                 # the same bytes as last ingested
    if ingest is not None:
        man, df = steps("ingest", ingest_unit, ingest)
        out["ingest"] = man
    elif man is None:        # up to date but its manifest unreadable: said as ingest's error
        man = steps("ingest", lambda: json.loads((lay.samples / f"{run}.json").read_text()))

    def samples():
        nonlocal df
        if df is None:
            df = read_unit_samples(man.get("samples") or lay.samples / f"{run}.parquet")
        steps.long = len(df) > LONG_RECORDING_ROWS
        return df

    w = fit_work(lay, params, run, man)
    fitted: dict = {}                          # the fit's static holds, for validate
    if _stale(job, "fit", w):
        out["fit"] = steps("fit", lambda: fit_samples({**w.job, "unit": run, "key": w.key},
                                                      samples(), fitted))
    cal_p = lay.cal / f"{run}.json"
    cal_sha = None if "fit" in out else job["cal_digest"]   # as cached when planned
    if cal_sha is None:
        files["fit"][str(cal_p)] = entry = cache_entry(
            cal_p, None if "fit" in out else job["cal_was"])
        cal_sha = entry[2]
    if "validate" in job["stages"]:
        w = validate_work(lay, params, run, cal_sha, job["mode"], job["figures"], sha, man,
                          [Path(v) for v in job["validation"]])
        if _stale(job, "validate", w):
            static = fitted["static"].mask if "static" in fitted else None
            out["validate"] = steps("validate", lambda: validate_samples(
                {**w.job, "unit": run, "key": w.key}, samples(), static))
    df = fitted = None                         # the samples are not needed any more
    doc = None                                 # (stats, contents) of the calibration file
    if "export" in job["stages"] and job["solo_uid"] is not None:
        doc = _export_solo(job, lay, params, run, cal_sha, out, steps)
    if "report" in job["stages"]:
        _report_one(job, lay, params, run, cal_sha, out, steps)
    if job["fleet"]:
        out["fleet"] = steps("fleet", _fleet_row, lay, params, run, doc)


def _export_solo(job, lay, params, run, cal_sha, out, steps) -> tuple:
    """Export the run when it is its unit's only run (else the export stage chooses);
    the calibration file as read, with its stats (read once for the export, its run's
    information and the fleet row)."""
    cal_p = lay.cal / f"{run}.json"
    doc = steps("export", lambda: (stats_of([str(cal_p)]), calibration_doc(cal_p)))
    seen = stats_of([str(lay.validate / f"{run}.json"), str(lay.samples / f"{run}.json")])
    info = steps("export", run_info, lay, run, doc[1])
    out["run_info"] = {"info": info, "stats": {**doc[0], **seen}}   # for the export stage
    if info["unit_id"] != job["solo_uid"] or not (info["pass"] or job["allow_fail"]):
        return doc  # another unit id than expected, or a withdrawal: the export stage decides
    name = unit_filename(info["unit_id"])
    w = export_work(lay, params, name, info, [info], cal_sha)
    if _stale(job, "export", w):
        out["export"] = (name, steps("export", _export_job, {**w.job, "unit": name,
                                                             "key": w.key}, doc[1]))
    return doc


def _fleet_row(lay, params, run, doc) -> dict | None:
    """The run's fleet-store row (:func:`~.stages.fleet_row_of`); None when it cannot be
    made here — the fleet stage then reads the run's files itself and says what is wrong."""
    try:
        return fleet_row_of(lay, params, run, doc)
    except Exception:  # noqa: BLE001 - said by the fleet stage, which makes the row again
        log.debug("fleet row of %s not made in the pass:\n%s", run, traceback.format_exc())
        return None


def _report_one(job, lay, params, run, cal_sha, out, steps) -> None:
    def wanted():
        if job["mode"] in ("all", "none"):       # the verdicts do not matter
            return report_wanted(job["mode"], True, None)
        if "fit" in out:                          # computed in this task: not read back
            qc_pass = out["fit"]["pass"]
        else:
            qc_pass = qc_passed(json.loads((lay.cal / f"{run}.json").read_text()).get("qc"))
        if "validate" in out:
            val_pass = out["validate"]["metrics"]["pass"]
        else:
            val_pass = (validation_of(lay, run) or {}).get("pass")
        return report_wanted(job["mode"], qc_pass, val_pass)

    if not steps("report", wanted):
        return
    data_p = lay.report_data / f"{run}.json"
    data_sha = None
    if job["figures"] and data_p.exists():
        data_sha = None if "validate" in out else job["data_digest"]   # as cached when planned
        if data_sha is None:
            out["files"]["fit"][str(data_p)] = entry = cache_entry(
                data_p, None if "validate" in out else job["data_was"])
            data_sha = entry[2]
    w = report_work(lay, params, run, cal_sha, data_sha)
    if _stale(job, "report", w):
        out["report"] = steps("report", _report_job, {**w.job, "unit": run, "key": w.key})


# ============================================================================ the parent
def _unit_ids_of_other_runs(lay: Layout, runs: set) -> set:
    """Unit ids of the calibrated runs that are not in this run's recordings."""
    ids = set()
    for run in _cal_units(lay):
        if run not in runs:
            try:
                ids.add(str(json.loads((lay.cal / f"{run}.json").read_text())["unit_id"]))
            except (OSError, ValueError, KeyError, TypeError):
                continue
    return ids


def _cached(state: State, path: Path) -> tuple[str | None, str | None]:
    """(the digest cached for a file when its size and time are those cached, the digest
    cached for its path whatever they are); (None, None) when the file does not exist."""
    try:
        return state.cached_digest(path), state.was(path)
    except FileNotFoundError:
        return None, None


def plan_pass(lay: Layout, params: dict, stages, force: bool, units: dict | None = None,
              fleet: bool = False) -> tuple[list[dict], dict]:
    """The per-run task of every run under RAW (``units``: its recordings, when the caller
    has listed them); (tasks, {stage: digest cache entries}).  Recordings (and calibration
    files, report data) whose digest is not cached are hashed by the run's task (in the
    workers), not here.  ``fleet``: each task makes its run's fleet-store row too (the
    fleet stage follows)."""
    units = recordings_by_unit(lay.raw) if units is None else units
    lay.validation.mkdir(parents=True, exist_ok=True)
    states = {"ingest": State(lay.samples, "ingest"), "fit": State(lay.cal, "fit"),
              "validate": State(lay.validate, "validate"), "export": State(lay.tables, "export"),
              "report": State(lay.reports, "report")}
    n_cals = len(set(_cal_units(lay)) | set(units))
    mode, _ = report_mode(setting(params, "report", "units"), n_cals)
    figures = bool(setting(params, "report", "figures"))
    others = _unit_ids_of_other_runs(lay, set(units))
    mans = {run: read_manifest(lay.samples / f"{run}.json") for run in units}
    guess = {}
    for run, man in mans.items():            # the unit id: as last ingested, else the name
        try:
            guess[run] = str(man["unit_id"])
        except (KeyError, TypeError):
            guess[run] = run
    counts: dict = {}
    for uid in guess.values():
        counts[uid] = counts.get(uid, 0) + 1
    fsha = states["fit"].file_digest
    tasks = []
    opt = Options(force)
    for run, paths in units.items():
        iw = ingest_work(lay, params, states["ingest"], run, paths, hashed=False,
                         manifest=mans[run])
        fresh = iw.key is not None and not opt.stale(states["ingest"], iw)
        val = validation_recordings(lay, run)
        files = val + [t for t in map(truth_path, val) if t.exists()]
        if figures and mode != "none":      # the recordings' truth as listed, and as the
            files += [truth_path(p) for p in paths if truth_path(p).exists()]    # manifest
            files += [Path(t) for t in _sweep_truth(lay, run, mans[run]).values()]  # names it
        uid = guess[run]
        solo = uid not in others and counts[uid] == 1
        cal_digest, cal_was = _cached(states["fit"], lay.cal / f"{run}.json")
        data_digest, data_was = _cached(states["fit"], lay.report_data / f"{run}.json")
        tasks.append({
            "unit": run, "layout": (str(lay.raw), str(lay.validation), str(lay.out)),
            "params": params, "stages": tuple(stages), "force": force, "mode": mode,
            "figures": figures, "shas": {str(f): fsha(f) for f in files},
            "validation": [str(v) for v in val], "manifest": mans[run],
            "ingest": None if fresh else {**iw.job, "unit": run, "key": iw.key},
            "prior": {**{s: states[s].key(run) for s in ("ingest", "fit", "validate", "report")},
                      "export": states["export"].key(unit_filename(uid))},
            "cal_digest": cal_digest, "cal_was": cal_was,       # hashed by the task when
            "data_digest": data_digest, "data_was": data_was,   # not cached (or rewritten)
            "solo_uid": uid if solo else None, "fleet": fleet,
            "allow_fail": bool(setting(params, "tables", "allow_fail"))})
    return tasks, {"ingest": states["ingest"].data["files"],
                   "validate": states["fit"].data["files"]}


def one_pass(lay: Layout, params: dict, ex: dict, stages=PER_UNIT, force: bool = False,
             units: dict | None = None, fleet: bool = False) -> tuple[dict[str, Done], dict]:
    """Run every run's task on the run's pool; ({stage: Done}, {stage: [wall, CPU] summed});
    ``fleet``: the tasks make the runs' fleet-store rows too (``done["fleet"]``)."""
    units = recordings_by_unit(lay.raw) if units is None else units
    tasks, files = plan_pass(lay, params, stages, force, units, fleet)
    done = {s: Done() for s in STAGES}
    done["ingest"].inputs = units           # the ingest stage plans what the pass saw
    # digest cache entries: the recordings' in the ingest state, the calibration and
    # validation files' in the fit state (the one the later stages' planners read)
    done["ingest"].files, done["fit"].files = files["ingest"], files["validate"]
    results, lost = ex["pool"].run(unit_pass, tasks, key=lambda t: t["unit"])
    solo = {t["unit"]: t["solo_uid"] for t in tasks}
    times: dict = {}
    for run, r in results.items():
        for s, entries in r.get("files", {}).items():
            done[s].files.update(entries)
        for s in ("ingest", "fit", "validate", "report"):
            if s in r:
                done[s].results[run] = r[s]
        if r.get("fleet") is not None:
            done["fleet"].results[run] = r["fleet"]
        if "export" in r:
            name, er = r["export"]
            done["export"].results[name] = er
        if "run_info" in r:          # the export stage's planner: each run's information
            if done["export"].inputs is None:
                done["export"].inputs = {}
            done["export"].inputs[run] = r["run_info"]
        if "failed" in r:
            stage, why = r["failed"]
            done[stage].failed[unit_filename(solo[run]) if stage == "export" else run] = why
        for s, (wall, cpu) in r["times"].items():
            t = times.setdefault(s, [0.0, 0.0])
            t[0] += wall
            t[1] += cpu
    for run, why in lost.items():       # the task itself was lost (its worker died):
        log.info("unit %s: %s; its stages run again one by one", run, why)
    return done, times


def calibrate_project(lay: Layout, params: dict, ex: dict, force: bool = False,
                      prune: bool = False, stages=STAGES, report=_report,
                      units: dict | None = None) -> dict:
    """All ``stages`` over the project on one pool; {stage: its result, 'times': …}.
    ``units``: the recordings under RAW (``recordings_by_unit``) when the caller has them."""
    out: dict = {}
    with UnitPool(ex["workers"], ex["scheduler"]) as pool:
        ex = {**ex, "pool": pool}
        per_unit = [s for s in stages if s in PER_UNIT]
        t0 = time.perf_counter()
        with step(f"one pass over the units ({', '.join(per_unit)})"):
            done, times = one_pass(lay, params, ex, per_unit, force, units,
                                   fleet="fleet" in stages)
        if times:
            log.info("per-unit steps (wall / CPU in the workers, summed over units): " +
                     ", ".join(f"{s} {w:.1f} / {c:.1f} s" for s, (w, c) in times.items()))
        out["times"], out["walls"] = times, {"pass": time.perf_counter() - t0}
        for name in stages:
            t0 = time.perf_counter()
            with step(f"stage {name}"):
                out[name] = run_stage(name, lay, params, ex, force, prune, done.get(name))
            out["walls"][name] = time.perf_counter() - t0
            if name != "fleet" and report:
                report(name, out[name], errors=False)   # each unit error is printed once
    return out


def calibrate(args) -> int:
    """``thermocal calibrate RAW -o OUT``."""
    params = load_params(args.params)
    lay = Layout(args.raw, args.validation, args.out)
    check_layout(lay)
    units = recordings_by_unit(lay.raw)   # an empty or missing folder: an error, nothing touched
    res = calibrate_project(lay, params, _exec(params, args), args.force, args.prune,
                            units=units)
    failed: dict[str, str] = {}
    for name in STAGES:
        for u, why in res[name]["failed"].items():
            failed.setdefault(u, why if name == "fleet" else f"{name}: {why}")
    s = json.loads((lay.out / "fleet_summary.json").read_text())
    print(f"{args.out}: {s['n_units']} units, {s['n_pass']} pass")
    for unit, why in (s.get("failed") or {}).items():   # acceptance failures: said, not hidden
        print(f"FAIL: unit {unit}: {why}")
    for unit, why in failed.items():
        print(f"error: unit {unit}: {why}")
    return 1 if failed else 0
