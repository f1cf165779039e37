"""The pipeline stages (``dvc.yaml``): ingest → fit → validate → export → report → fleet.

Each stage is a ``thermocal stage NAME`` command working on a project folder
(defaults: recordings ``data/raw/<unit>/*.parquet|csv``, optional validation
recordings ``data/validation/<unit>/*.parquet`` with simulator truth
``*.truth.json`` beside them, outputs under ``out/``):

=========  =====================================  ==========================================
stage      reads                                  writes
=========  =====================================  ==========================================
ingest     data/raw                               out/samples/<unit>.parquet + .json manifest
fit        out/samples, params                    out/cal/<unit>.json
validate   out/cal, out/samples, data/validation  out/validate/<unit>.json, out/plots/…,
                                                  out/metrics/<unit>.json, out/metrics.json,
                                                  out/report-data/<unit>.json (what the
                                                  report shows, for the units reported)
export     out/cal, params.tables                 out/tables/<unit>.csv|.json, out/firmware/…
report     out/cal, out/report-data               out/reports/<unit>.html (renders only)
fleet      out/cal, out/validate                  out/fleet/ (Parquet store), out/fleet.csv,
                                                  out/fleet_summary.json, out/fleet_report.html
=========  =====================================  ==========================================

Every per-unit stage is a :class:`~thermocal.pipeline.engine.Stage` run by the
stage engine (:mod:`thermocal.pipeline.engine`): its key function (``_plan_*``:
per unit, a key hashing exactly what that unit's output depends on — input files'
content digests (:mod:`thermocal.pipeline.digest`), the params sections used, the
software version — its outputs and its job), its job function (``_*_job``: one
unit) and its outputs (what ``--prune`` removes).  DVC reruns a stage when any of
its dependencies changes (a new unit's recording changes ``data/raw``), but the
outputs are ``persist: true`` and the engine recomputes only the units whose key
changed.  Outputs of units a run did
not see (their recordings moved or deleted, another batch calibrated into the
same folder) are kept: they are removed only with ``--prune``, which lists what
it removes.  A unit that fails keeps its previous outputs (it is retried next
run).  The state's ``last_run`` lists what was computed, skipped, failed and removed.

Unit identity: the unit is the ``unit_id`` in the data; each recording folder
``RAW/<run>/`` (or file ``RAW/<run>.parquet``) is one run of it.  Per-run
outputs (samples, cal, validate, reports) are named after the run; per-unit
outputs (tables, firmware) after the unit id (as a safe file name,
:mod:`thermocal.acquisition.unit_ids`) and made from its latest passing run,
which they name.  See docs/data-safety.md.

Per-unit work runs in parallel (:mod:`thermocal.pipeline.parallel`): all cores by
default, ``--workers N``, or a Dask cluster with ``--scheduler tcp://…``.  A
unit that fails is reported with its reason and skipped; the others
complete.  Each stage exits 1 when a unit failed in it, unless
``--keep-going`` (used in dvc.yaml so the fleet completes); the fleet stage
exits 1 when any unit failed in any stage (``fleet.fail_on_unit_errors``).

``thermocal calibrate RAW -o OUT`` runs the same stages without DVC, each unit's
ingest → fit → validate → export → report in one worker task
(:mod:`thermocal.pipeline.onepass`).
"""
from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from thermocal.acquisition.samples import (NeedsSensorDescription, write_json_atomic,
                                           write_samples, write_text_atomic)
from thermocal.models import QC_PASS, jsonable as _json_safe, qc_passed, unique_labels

from thermocal.acquisition.unit_ids import unit_filename

from . import engine
from .commands import RECORDING_SUFFIXES, calibration_of, load_calibration, read_recordings
from .process import LONG_RECORDING_ROWS, release_freed_memory
from .config import load_params, setting, software_version
from .filetext import json_text
from .digest import cache_entry, input_digest, input_record
from .engine import (STATE_NAME, Done, Layout, Options, Outputs, Plan, Stage, State, Work,
                     absent_units, key_hash, remove_paths, rel_path)
from .validation import (acceptance, bias_curve, bias_plot_csv, heading_curve, heading_plot_csv,
                         residual_metrics, static_mask, static_pass)
from .truth import truth_beside, truth_path
from .safety import refuse_nested_folders

log = logging.getLogger("thermocal")

__all__ = ["Layout", "State", "STAGES_BY_NAME", "run_stage", "report_units", "report_mode",
           "report_wanted", "REPORT_ALL_UP_TO", "recordings_by_unit", "read_unit_samples"]

FIT_SECTIONS = ("fit", "segmentation", "thermal", "accel", "mag")
INGEST_SUFFIXES = (".parquet", ".json")
READ = object()          # an argument not given: the function reads the file itself


# ============================================================================ keys
# What each stage's outputs depend on; the stage planners and calibrate's one pass
# (thermocal.pipeline.onepass) compute them with these functions only.
def ingest_key(inputs: list[dict], params: dict) -> str:
    return key_hash(inputs, params["fit"].get("drop_nan"))


def fit_key(ingested_key: str, params: dict) -> str:
    return key_hash(ingested_key, {s: params.get(s) for s in FIT_SECTIONS}, software_version())


def validate_key(cal_sha: str, validation_shas: list[str], params: dict, mode: str,
                 figures: bool, truth_shas: dict) -> str:
    return key_hash(cal_sha, validation_shas, params.get("acceptance") or {},
                    params.get("segmentation"), software_version(), mode, figures, truth_shas)


def export_key(cal_sha: str, acc: dict, info: dict, params: dict) -> str:
    return key_hash(cal_sha, acc, info, params.get("tables"), software_version())


def report_key(cal_sha: str, data_sha: str | None, params: dict) -> str:
    return key_hash(cal_sha, data_sha, params.get("report") or {}, software_version())


def _exec(params: dict, args) -> dict:
    """Parallel settings: CLI over params.yaml ``parallel`` section."""
    p = dict(params.get("parallel") or {})
    if getattr(args, "workers", None) is not None:
        p["workers"] = args.workers
    if getattr(args, "scheduler", None):
        p["scheduler"] = args.scheduler
    w = p.get("workers")
    return {"workers": None if w in (None, "auto", 0) else int(w),
            "scheduler": p.get("scheduler") or None}

def _report(stage: str, res: dict, errors: bool = True) -> None:
    computed, skipped, failed = res["computed"], res["skipped"], res["failed"]
    print(f"{stage}: {len(computed)} computed, {len(skipped)} up to date"
          + (f", {len(failed)} failed" if failed else ""))
    for line in res.get("notes", []):
        print(f"{stage}: {line}")
    if res.get("removed"):
        print(f"{stage}: removed {', '.join(res['removed'])}")
    if errors:
        for unit, why in failed.items():
            print(f"error: unit {unit}: {why}")

# ============================================================================ ingest
def recordings_by_unit(raw_dir: Path) -> dict[str, list[Path]]:
    """``<raw>/<unit>/<rec>.parquet|csv`` or ``<raw>/<unit>.parquet``; truth files ignored."""
    if not raw_dir.is_dir():
        raise ValueError(f"{raw_dir}: recordings folder not found; put recordings under "
                         f"{raw_dir}/<unit>/*.parquet")
    units: dict[str, list[Path]] = {}
    for p in sorted(raw_dir.rglob("*")):
        if (p.suffix.lower() in RECORDING_SUFFIXES and p.is_file()
                and not p.name.startswith(".")):
            rel = p.relative_to(raw_dir)
            unit = rel.parts[0] if len(rel.parts) > 1 else p.stem
            units.setdefault(unit, []).append(p)
    if not units:   # an empty folder is a mistake, not "every unit disappeared"
        raise ValueError(f"{raw_dir}: no recordings (*.parquet, *.csv) found; put recordings "
                         f"under {raw_dir}/<unit>/ (nothing was changed)"
                         + _convert_hint(raw_dir))
    return units


def _convert_hint(raw_dir: Path) -> str:
    """What to run when the folder holds recordings in other formats (logs, captures)."""
    other = sorted({p.suffix.lower() for p in raw_dir.rglob("*")
                    if p.is_file() and p.suffix and not p.name.startswith(".")})
    if not other:
        return ""
    return (f"; it holds {', '.join('*' + s for s in other[:6])} files: convert them first "
            f"with `thermocal ingest FILE... -o {raw_dir}` (add --sensor S.yaml or --format "
            "for captures in other layouts)")

def _recorded_utc(raw_dir: Path, run: str, paths: list[Path]) -> str:
    """When a run was recorded: its ``run.json`` start time, else the newest file's time."""
    from datetime import datetime, timezone

    rj = raw_dir / run / "run.json"
    if rj.is_file():
        try:
            t = json.loads(rj.read_text()).get("started_utc")
            if t:
                return str(t)
        except (OSError, ValueError, AttributeError):
            pass
    newest = max(p.stat().st_mtime for p in paths)     # sub-second: orders a unit's runs
    return datetime.fromtimestamp(newest, timezone.utc).isoformat(timespec="microseconds")

def ingest_unit(job: dict) -> tuple[dict, pd.DataFrame | None]:
    """Read and check one run's recordings, write its manifest (and combined samples);
    (the manifest, the samples as the fit and validate stages read them from the samples
    table the manifest names — None when they must read that file themselves)."""
    paths = [Path(p) for p in job["paths"]]
    # already a valid Parquet samples table: read in place, no copy (and no 'recording'
    # column added to the frame: the manifest lists it, the stored table has none)
    single = len(paths) == 1 and paths[0].suffix.lower() in (".parquet", ".pq")
    try:
        df = read_recordings(paths, drop_nan=job["drop_nan"], label=not single)
    except NeedsSensorDescription as e:   # calibrate/stage take no --sensor: ingest first
        raise NeedsSensorDescription(
            f"{e}; calibrate reads samples tables only: convert the file first with "
            "`thermocal ingest FILE --sensor S.yaml -o RECORDINGS/<unit>`") from None
    # one unit id in every row (read_recordings refuses more); one file: one recording
    uid = df["unit_id"].iat[0] if len(df) else ""
    recs = recording_stats(df, [paths[0].name] if len(paths) == 1 else None)
    columns, n = list(df.columns), int(len(df))
    if single:
        samples = str(paths[0])
        if Path(job["out"]).exists():
            Path(job["out"]).unlink()
        stored = "recording" in columns      # the table's own column: the stages read it
        if not stored:
            columns.append("recording")
        if stored or job["drop_nan"]:        # rows dropped: not the table as stored
            df = None
    else:        # CSV or several recordings: one combined Parquet (column 'recording')
        write_samples(df, job["out"])
        samples = str(job["out"])
    manifest = {"unit_id": str(uid), "folder_unit": job["unit"], "run": job["unit"],
                "recorded_utc": _recorded_utc(Path(job["raw"]), job["unit"], paths),
                "key": job["key"], "inputs": job["inputs"], "samples": samples,
                "n_samples": n,
                "recordings": recs, "columns": columns}
    write_json_atomic(job["manifest"], manifest)
    return manifest, df


def recording_stats(df: pd.DataFrame, names: list[str] | None = None) -> list[dict]:
    """Per recording (the ``recording`` column, in order of appearance): samples, duration,
    rate, dropped frames, temperature range — from the time and temperature columns only
    (no per-recording copy of the frame).  ``names``: the recordings when the caller
    knows them (one name: every row is of that recording)."""
    if not len(df):
        return []
    t_all = df["time_s"].to_numpy(float)
    temp = df["temp_c"].to_numpy(float) if "temp_c" in df.columns else None
    rec = df["recording"].to_numpy() if names is None or len(names) > 1 else None
    names = unique_labels(rec) if rec is not None else names
    recs = []
    for name in names:
        rows = None if len(names) == 1 else np.flatnonzero(rec == name)
        t = t_all if rows is None else t_all[rows]
        dt = np.diff(t)
        med = float(np.median(dt)) if len(dt) else float("nan")
        dropped = 0
        if med > 0:
            q = dt / med
            np.round(q, out=q)
            dropped = int(np.sum(q) - len(q))       # = sum(round(dt / med) - 1): integers
        T = None if temp is None else (temp if rows is None else temp[rows])
        recs.append({"name": str(name), "n_samples": int(len(t)),
                     "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
                     "rate_hz": 1.0 / med if med > 0 else None,
                     "dropped_frames": dropped,
                     # fmin/fmax skip NaN as pandas' min/max do (NaN only when all are)
                     "temp_min_c": None if T is None else float(np.fmin.reduce(T)),
                     "temp_max_c": None if T is None else float(np.fmax.reduce(T))})
    return recs


def _ingest_job(job: dict) -> dict:
    return ingest_unit(job)[0]


def ingest_work(lay: Layout, params: dict, state: State, unit: str, paths: list[Path],
                hashed: bool = True, manifest=READ) -> Work:
    """One run's ingest: key of its recordings (content digests) and ``fit.drop_nan``.

    ``hashed=False``: a recording whose digest is not cached (new or changed) is not
    read here; its digest and the key are None, for the job to hash (calibrate's
    worker, :func:`ingest_inputs_hashed`; ``was``: the digests cached before for those
    paths).  ``manifest``: the run's manifest when the caller has read it (None:
    absent or unreadable)."""
    digests = [(state.file_digest if hashed else state.cached_digest)(p) for p in paths]
    inputs = [input_record(p, d) if d else {"path": str(p), "digest": None}
              for p, d in zip(paths, digests)]
    key = ingest_key(inputs, params) if all(digests) else None
    out, man = lay.samples / f"{unit}.parquet", lay.samples / f"{unit}.json"
    return Work(unit, key, [man],
                {"paths": [str(p) for p in paths], "inputs": inputs, "out": str(out),
                 "manifest": str(man), "raw": str(lay.raw),
                 "drop_nan": bool(params["fit"].get("drop_nan")),
                 "was": {str(p): state.was(p) for p, d in zip(paths, digests) if not d}},
                check=ingest_check(man, manifest))


def ingest_check(man_path: Path, man=READ) -> Callable[[], bool]:
    """Ingest's freshness condition beside its key: the samples table that the run's
    manifest (``man``: its contents when the caller has read them) names exists."""
    return lambda: _samples_of(man_path, man).exists()


def ingest_inputs_hashed(job: dict, params: dict) -> tuple[dict, dict]:
    """An ingest job whose inputs were not all hashed (``ingest_work(hashed=False)``) with
    their digests and its key; and the new digest cache entries ({path: entry})."""
    entries, inputs = {}, []
    for i in job["inputs"]:
        if not input_digest(i):
            e = entries[i["path"]] = cache_entry(i["path"], job["was"].get(i["path"]))
            i = input_record(i["path"], e[2])
        inputs.append(i)
    return {**job, "inputs": inputs, "key": ingest_key(inputs, params)}, entries


def _plan_ingest(lay: Layout, params: dict, state: State, opt: Options) -> Plan:
    units = recordings_by_unit(lay.raw) if opt.done.inputs is None else opt.done.inputs
    lay.validation.mkdir(parents=True, exist_ok=True)   # optional, but a dvc.yaml dependency
    work = [ingest_work(lay, params, state, unit, paths) for unit, paths in units.items()]
    notes = []
    absent = absent_units(lay.samples, state, set(units), INGEST_SUFFIXES)
    if absent and not opt.prune:
        notes.append(f"{len(absent)} run(s) with outputs in {lay.out} are not in {lay.raw} "
                     f"({', '.join(absent[:8])}{', …' if len(absent) > 8 else ''}); their "
                     "outputs are kept (pass --prune to remove them)")
    return Plan(work, set(units), notes=notes)


def _finish_ingest(lay: Layout, params: dict, results: dict, plan: Plan) -> list[str]:
    return [f"{lay.raw / run}: recordings of unit {m['unit_id']} (the unit_id in the data), "
            f"filed as a run of {m['unit_id']}"
            for run, m in sorted(results.items()) if m["unit_id"] != run]


def _samples_of(manifest: Path, man=READ) -> Path:
    """The samples table a unit's ingest manifest points to (``man``: its contents when the
    caller has read them, None when absent or unreadable)."""
    if man is READ:
        man = read_manifest(manifest)
    return Path(man["samples"]) if man and "samples" in man else manifest.with_suffix(".parquet")


def read_manifest(path: Path) -> dict | None:
    """A run's ingest manifest (None when absent or unreadable)."""
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return man if isinstance(man, dict) else None

def read_unit_samples(path: str | Path) -> pd.DataFrame:
    """One unit's samples (validated at ingest); 'recording' column when several were joined."""
    return pd.read_parquet(path)

def _cal_units(lay: Layout) -> list[str]:
    """Units with a calibration file (the fit stage's outputs)."""
    if not lay.cal.exists():
        return []
    return sorted(p.stem for p in lay.cal.glob("*.json") if not p.name.startswith("."))

def _manifests_of(lay: Layout, run: str) -> dict:
    """The ingest manifest of one run ({} when absent or unreadable)."""
    return read_manifest(lay.samples / f"{run}.json") or {}

def _manifests(lay: Layout) -> dict[str, dict]:
    out = {}
    if lay.samples.exists():
        for p in sorted(lay.samples.glob("*.json")):
            if p.name.startswith("."):
                continue
            try:
                out[p.stem] = json.loads(p.read_text())
            except json.JSONDecodeError:
                continue
    return out

# ============================================================================ fit
def fit_samples(job: dict, df: pd.DataFrame | None = None, detected: dict | None = None
                ) -> dict:
    """Fit one run (its samples ``df``, read from ``job['samples']`` when not given) and
    write its calibration file.  ``detected``: receives the fit's static holds
    (``fit_unit``'s ``detected``), for the validation of the same samples."""
    from thermocal.models.calibration import fit_unit

    from .config import provenance

    if df is None:
        df = read_unit_samples(job["samples"])
    try:
        cal = fit_unit(df, job["params"], detected=detected)
    except ValueError as exc:
        raise ValueError(f"{', '.join(i['path'] for i in job['inputs'])}: {exc}") from None
    prov = provenance([], job["params"])
    prov["inputs"] = job["inputs"]
    cal.provenance = prov
    write_text_atomic(job["out"], json_text(cal.to_dict()) + "\n")   # write_json_atomic's text
    return {"key": job["key"], "pass": qc_passed(cal.qc)}


def _fit_job(job: dict) -> dict:
    return fit_samples(job)


def _require(folder: Path, what: str, stage: str) -> None:
    """A stage run where its input folder does not exist (wrong folder) is an error."""
    if not folder.is_dir():
        raise ValueError(f"{folder}: {what} not found; run 'thermocal stage {stage}' first, "
                         "from the project folder (the one holding dvc.yaml), or pass --out")

def fit_work(lay: Layout, params: dict, unit: str, man: dict) -> Work:
    return Work(unit, fit_key(man["key"], params), [lay.cal / f"{unit}.json"],
                {"samples": man.get("samples") or str(lay.samples / f"{unit}.parquet"),
                 "inputs": man["inputs"], "params": params, "out": str(lay.cal / f"{unit}.json")})


def _plan_fit(lay: Layout, params: dict, state: State, opt: Options) -> Plan:
    _require(lay.samples, "ingested samples", "ingest")
    mans = _manifests(lay)
    return Plan([fit_work(lay, params, unit, man) for unit, man in mans.items()], set(mans))


# ============================================================================ validate
def validate_samples(job: dict, df: pd.DataFrame | None = None, static=None) -> dict:
    """Validate one run's calibration on its samples (``df``, read when not given) and its
    validation recordings; write its metrics, plots and (if reported) report data.
    ``static``: the static mask of ``df`` when the caller has it (the fit's, in
    calibrate's one pass: what :func:`static_mask` would find), else it is detected."""
    cal = load_calibration(job["cal"])
    params = job["params"]
    if df is None:
        df = read_unit_samples(job["samples"])
    metrics: dict[str, Any] = {"unit_id": cal.unit_id}
    st = static_mask(df, params) if static is None else static
    compass = cal.mag is not None and cal.accel is not None
    # the static rows only, calibrated a block at a time (no calibrated copy of the samples)
    sp = static_pass(cal, df, st, compass=compass and not job["validation"])
    metrics["self"] = residual_metrics(cal, sp)
    curve = None
    if job["validation"]:
        vdf = read_recordings(job["validation"])
        truth = truth_beside(Path(job["validation"][0])) if len(job["validation"]) == 1 else None
        vsp = static_pass(cal, vdf, static_mask(vdf, params), compass=compass, truth=truth)
        vdf = None
        metrics["validation"] = residual_metrics(cal, vsp)
        if compass:
            curve, hm = heading_curve(cal, vsp)
            metrics["validation"].update(hm)
        vsp = None
    elif compass:
        curve, _ = heading_curve(cal, sp)
    sp = None
    ok, reasons = acceptance(cal, metrics, params.get("acceptance") or {})
    metrics["pass"], metrics["reasons"] = ok, reasons
    if cal.mag is not None:
        metrics["heading_sigma_est_deg"] = (cal.mag.stats or {}).get("heading_sigma_est_deg")
    if cal.gyro is not None:
        metrics["gyro_order"] = int(cal.gyro.model.order)
    if cal.temp_range_c:
        metrics["temp_span_c"] = float(cal.temp_range_c[1] - cal.temp_range_c[0])
    if job.get("report_data") and report_wanted(job["report_mode"], qc_passed(cal.qc), ok):
        if len(df) > LONG_RECORDING_ROWS:     # the static pass's blocks go back first
            release_freed_memory()
        _save_report_data(job, cal, df, metrics, st)
    bias = bias_curve(cal)
    for a in "xyz":
        write_text_atomic(Path(job["bias_plot"]) / f"{job['unit']}_{a}.csv",
                          bias_plot_csv(bias, a))
    if curve is not None:
        write_text_atomic(job["heading_plot"], heading_plot_csv(curve))
    write_json_atomic(job["out"], _json_safe(metrics))
    return {"key": job["key"], "metrics": metrics}


def _validate_job(job: dict) -> dict:
    return validate_samples(job)


def _save_report_data(job: dict, cal, df: pd.DataFrame, metrics: dict, static=None) -> None:
    """``out/report-data/<unit>.json``: everything the unit report shows, computed once here
    (thermal refits, the magnetic methods and their comparison, mounting test), so the
    report stage only reads and renders."""
    from .unit_diagnostics import save_unit_report_data, unit_report_data

    truth = {name: json.loads(Path(t).read_text()) for name, t in
             (job.get("truth") or {}).items()} or None
    data = unit_report_data(cal, df, job["params"], truth, calibration_file=job["cal"],
                            static=static)
    data["validation"] = _json_safe(metrics)
    save_unit_report_data(job["report_data"], data)

def validation_recordings(lay: Layout, unit: str) -> list[Path]:
    d = lay.validation / unit
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if p.suffix.lower() in RECORDING_SUFFIXES
                  and not p.name.startswith("."))

def metrics_table(lay: Layout, unreadable: list | None = None) -> dict:
    """``out/metrics.json``: fleet counts plus each unit's numeric metrics (dvc metrics show).
    A unit whose validate file is unreadable is left out, its line added to ``unreadable``."""
    units = {}
    for p in sorted(lay.validate.glob("*.json")) if lay.validate.exists() else []:
        if p.name.startswith("."):
            continue
        try:
            m = validation_of(lay, p.stem)
        except ValueError as exc:
            if unreadable is not None:
                unreadable.append(str(exc))
            continue
        if m is None:                     # removed meanwhile
            continue
        flat = {"pass": bool(m.get("pass"))}
        for where in ("self", "validation"):
            for k, v in (m.get(where) or {}).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "n_static":
                    flat[f"{where}_{k}"] = v
        for k in ("gyro_order", "temp_span_c", "heading_sigma_est_deg"):
            if m.get(k) is not None:
                flat[k] = m[k]
        flat["n_reasons"] = len(m.get("reasons") or [])
        units[p.stem] = flat
    return {"n_units": len(units), "n_pass": sum(u["pass"] for u in units.values()),
            "units": units}

def validate_work(lay: Layout, params: dict, unit: str, cal_sha: str, mode: str,
                  figures: bool, sha, man=READ, val: list[Path] | None = None) -> Work:
    """One run's validation; ``sha(path)``: the (cached) content digest of a file; ``man``: the
    run's manifest and ``val``: its validation recordings when the caller has them."""
    cal_p = lay.cal / f"{unit}.json"
    val = validation_recordings(lay, unit) if val is None else val
    truth = [t for t in map(truth_path, val) if t.exists()]
    sweep_truth = _sweep_truth(lay, unit, man) if figures and mode != "none" else {}
    key = validate_key(cal_sha, [sha(v) for v in val + truth], params, mode, figures,
                       {k: sha(Path(v)) for k, v in sweep_truth.items()})
    outs = [lay.validate / f"{unit}.json", lay.plots / "bias" / f"{unit}_x.csv",
            lay.metrics / f"{unit}.json"]
    data_p = lay.report_data / f"{unit}.json"
    if figures and mode == "all":
        outs.append(data_p)
    return Work(unit, key, outs,
                {"cal": str(cal_p), "samples": str(_samples_of(lay.samples / f"{unit}.json", man)),
                 "validation": [str(v) for v in val], "params": params,
                 "out": str(outs[0]), "bias_plot": str(lay.plots / "bias"),
                 "heading_plot": str(lay.plots / "heading" / f"{unit}.csv"),
                 "report_data": str(data_p) if figures and mode != "none" else None,
                 "report_mode": mode, "truth": sweep_truth})


def _plan_validate(lay: Layout, params: dict, state: State, opt: Options) -> Plan:
    _require(lay.cal, "calibrations", "fit")
    cals = _cal_units(lay)
    fstate = State(lay.cal, "fit")
    mode, _ = report_mode(setting(params, "report", "units"), len(cals))
    figures = bool(setting(params, "report", "figures"))
    work = [validate_work(lay, params, unit, fstate.file_digest(lay.cal / f"{unit}.json"), mode,
                          figures, fstate.file_digest) for unit in cals]
    return Plan(work, set(cals))


def _finish_validate(lay: Layout, params: dict, results: dict, plan: Plan) -> list[str]:
    _ensure_plot_dirs(lay)
    unreadable: list[str] = []
    table = metrics_table(lay, unreadable)
    for unit, flat in table["units"].items():
        p = lay.metrics / f"{unit}.json"
        if not p.exists() or json.loads(p.read_text()) != flat:
            write_json_atomic(p, flat)
    write_json_atomic(lay.out / "metrics.json", {k: v for k, v in table.items()
                                                 if k != "units"})
    return unreadable


def _ensure_plot_dirs(lay: Layout) -> None:
    """Declared outputs exist even when no unit produced a file (DVC requires them)."""
    for d in (lay.plots / "bias", lay.plots / "heading", lay.metrics, lay.report_data):
        d.mkdir(parents=True, exist_ok=True)

# ============================================================================ export
def _export_job(job: dict, doc: dict | None = None) -> dict:
    """``doc``: the calibration file's contents when the caller has read them."""
    from .exports import export_unit

    cal = load_calibration(job["cal"]) if doc is None else calibration_of(doc, job["cal"])
    s = export_unit(cal, Path(job["out"]), job["params"], acceptance=job["acceptance"],
                    run=job["run"], allow_fail=job["allow_fail"], sources=False)
    return {"key": job["key"], "summary": s}

def run_info(lay: Layout, run: str, doc: dict | None = None, seen: dict | None = None
             ) -> dict:
    """One run of a unit: its name, unit id, times, pass/fail (validate stage, else fit QC).
    ``doc``: its calibration file's contents when the caller has read them; ``seen``:
    ``{"metrics": validate file contents or None, "manifest": ingest manifest or {}}``
    when the caller has read those (the fleet stage)."""
    from .fleet import run_id_of

    path = lay.cal / f"{run}.json"
    try:
        cal = json.loads(path.read_text(encoding="utf-8")) if doc is None else doc
        uid = str(cal["unit_id"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: unreadable calibration ({type(exc).__name__}: {exc}); "
                         "re-run the fit stage with --force") from None
    prov = cal.get("provenance") or {}
    man = seen["manifest"] if seen is not None else _manifests_of(lay, run)
    qc = cal.get("qc") or {}
    ok, reasons = qc_passed(qc), list(qc.get("reasons") or [])
    m = seen["metrics"] if seen is not None else validation_of(lay, run)
    if m is not None:
        ok, reasons = bool(m.get("pass")), list(m.get("reasons") or [])
    return {"name": run, "unit_id": uid, "run_id": run_id_of(cal),
            "recorded_utc": man.get("recorded_utc") or prov.get("created_utc") or "",
            "fitted_utc": prov.get("created_utc") or "", "pass": ok, "reasons": reasons,
            "cal": str(path)}

def validation_of(lay: Layout, run: str) -> dict | None:
    """A run's validate-stage metrics (``out/validate/<run>.json``), None when the run has
    none.  The one reader of those files, with one rule: a file that cannot be read or is
    not a JSON object raises ``ValueError`` naming it and what to do (its verdict is never
    guessed, e.g. from the fit's QC); each caller decides what that costs (that run only)."""
    vp = lay.validate / f"{run}.json"
    if not vp.exists():
        return None
    try:
        m = json.loads(vp.read_text(encoding="utf-8"))
        if not isinstance(m, dict):
            raise ValueError(f"a JSON {type(m).__name__}, not an object")
    except (OSError, ValueError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ValueError(f"{vp}: unreadable validation results ({why}); re-run the "
                         "validate stage with --force") from None
    return m


def validate_failures(lay: Layout) -> dict[str, str]:
    """{run: why} for the runs whose validation failed in the validate stage's last run
    (an unreadable validation recording, a calibration it refused): their verdict is
    unknown — a validate file left from an earlier run is not it — so they are neither
    exported nor stored, as a run whose validate file cannot be read."""
    if not (lay.validate / STATE_NAME).exists():
        return {}
    return {run: f"validate failed ({why}); its verdict is unknown: fix that and re-run"
            for run, why in State(lay.validate, "validate").failed.items()}


def runs_by_unit(lay: Layout, runs: list[str], docs: dict | None = None,
                 seen: dict | None = None, known: dict | None = None
                 ) -> tuple[dict[str, list[dict]], dict]:
    """{unit_id: its runs, oldest first}, {run: error} for unreadable calibrations;
    ``docs``: {run: calibration file contents} already read; ``seen``: {run: its
    validate metrics and manifest} already read (:func:`run_info`); ``known``: {run:
    {"info": its run_info, "stats": of the files it was made from}} (``calibrate``'s
    pass), each used while those files are unchanged (:func:`stats_of`).

    Oldest first, by :func:`thermocal.pipeline.fleet.run_order`: recording time, run name
    (never by fitting time first: runs are fitted in parallel, in any order)."""
    from .fleet import run_order

    units: dict[str, list[dict]] = {}
    bad = {}
    unjudged = validate_failures(lay)
    for run in runs:
        if run in unjudged:
            bad[run] = unjudged[run]
            continue
        pre = (known or {}).get(run)
        try:
            info = pre["info"] if pre is not None and pre["stats"] == stats_of(pre["stats"]) \
                else run_info(lay, run, (docs or {}).get(run), (seen or {}).get(run))
        except ValueError as exc:
            bad[run] = str(exc)
            continue
        units.setdefault(info["unit_id"], []).append(info)
    for infos in units.values():
        infos.sort(key=lambda r: run_order(r["recorded_utc"], r["name"], r["fitted_utc"],
                                           r["run_id"]))
    return units, bad


def _choice_text(run: dict, runs: list[dict]) -> str:
    if len(runs) == 1:
        return "the unit's only run"
    return (f"latest passing of {len(runs)} runs ({', '.join(r['name'] for r in runs)})"
            if run["pass"] else f"latest of {len(runs)} runs, none passing")

def export_work(lay: Layout, params: dict, name: str, run: dict, runs: list[dict],
                cal_sha: str) -> Work:
    """A unit's exports from its chosen run (``run``, one of its ``runs``)."""
    acc = {"pass": run["pass"], "reasons": run["reasons"]}
    info = {"name": run["name"], "run_id": run["run_id"],
            "recorded_utc": run["recorded_utc"], "choice": _choice_text(run, runs)}
    outs = [lay.tables / f"{name}.csv", lay.tables / f"{name}.json",
            lay.firmware / name / "export.json"]
    return Work(name, export_key(cal_sha, acc, info, params), outs,
                {"cal": run["cal"], "out": str(lay.out), "params": params,
                 "acceptance": acc, "run": info, "allow_fail": not run["pass"]})


def _plan_export(lay: Layout, params: dict, state: State, opt: Options) -> Plan:
    from .fleet import judged_run

    _require(lay.cal, "calibrations", "fit")
    units, bad = runs_by_unit(lay, _cal_units(lay), known=opt.done.inputs)   # the pass's
    fstate = State(lay.cal, "fit")
    allow_fail = bool(setting(params, "tables", "allow_fail"))
    work, notes, withdrawn = [], [], []
    names = {uid: unit_filename(uid) for uid in units}
    for uid, runs in sorted(units.items()):
        name = names[uid]
        run = judged_run(runs)
        if not run["pass"] and not allow_fail:
            last = runs[-1]
            notes.append(f"unit {uid} not exported: no passing run (latest {last['name']}: "
                         f"{'; '.join(last['reasons']) or 'failed'}); tables.allow_fail: "
                         "true exports it marked FAIL")
            old = [p for p in (lay.tables / f"{name}.csv", lay.tables / f"{name}.json",
                               lay.firmware / name) if p.exists()]
            withdrawn += [rel_path(p, lay.out) for p in old]
            remove_paths(old)     # exports of this unit would claim a pass it no longer has
            state.drop(name)
            continue
        w = export_work(lay, params, name, run, runs, fstate.file_digest(Path(run["cal"])))
        if len(runs) > 1 and opt.stale(state, w):
            notes.append(f"unit {uid}: exporting run {run['name']} ({_choice_text(run, runs)})")
        work.append(w)
    return Plan(work, set(names.values()), failed=bad, removed=withdrawn, notes=notes)


def _finish_export(lay: Layout, params: dict, results: dict, plan: Plan) -> list[str]:
    from .exports import copy_c_sources

    copy_c_sources(lay.firmware, only_changed=True)   # once per run, not per unit
    return []


# ============================================================================ report
def _report_job(job: dict) -> dict:
    """Render one unit report from saved results only (nothing is fitted or recomputed)."""
    from thermocal.reports.unit_report import write_unit_report

    if job["figures"]:
        from .report_data import read_unit_report_data

        data = read_unit_report_data(job["data"])
    else:                # summary-only report: from the calibration file
        data = load_calibration(job["cal"]).to_dict()
    pdf = job["out"][:-5] + ".pdf" if job.get("pdf") and job["figures"] else None
    write_unit_report(data, job["out"], pdf) if pdf else write_unit_report(data, job["out"])
    return {"key": job["key"]}

def _sweep_truth(lay: Layout, unit: str, man=READ) -> dict[str, str]:
    """{recording file name: its ``<stem>.truth.json``} for the unit's recordings
    (``man``: the run's manifest when the caller has read it)."""
    if man is READ:
        man = read_manifest(lay.samples / f"{unit}.json")
    if man is None:
        return {}
    out = {}
    for i in man.get("inputs", []):
        p = Path(i["path"])
        t = truth_path(p)
        if t.exists():
            out[p.name] = str(t)
    return out

def report_work(lay: Layout, params: dict, unit: str, cal_sha: str, data_sha) -> Work:
    """One run's report; ``data_sha``: the content digest of its saved report data (None: none used)."""
    figures = bool(setting(params, "report", "figures"))
    out = lay.reports / f"{unit}.html"
    return Work(unit, report_key(cal_sha, data_sha, params), [out],
                {"cal": str(lay.cal / f"{unit}.json"),
                 "data": str(lay.report_data / f"{unit}.json"), "out": str(out),
                 "pdf": bool(setting(params, "report", "pdf")), "figures": figures})


def _plan_report(lay: Layout, params: dict, state: State, opt: Options) -> Plan:
    _require(lay.cal, "calibrations", "fit")
    cals = _cal_units(lay)
    fstate = State(lay.cal, "fit")
    figures = bool(setting(params, "report", "figures"))
    wanted, why = report_units(lay, cals, setting(params, "report", "units"))
    print(f"report: unit reports for {len(wanted)} of {len(cals)} units ({why})")
    work = []
    for unit in cals:
        if unit not in wanted:
            continue
        data_p = lay.report_data / f"{unit}.json"     # saved by the validate stage
        work.append(report_work(lay, params, unit, fstate.file_digest(lay.cal / f"{unit}.json"),
                                fstate.file_digest(data_p) if figures and data_p.exists()
                                else None))
    return Plan(work, set(cals))


REPORT_ALL_UP_TO = 50     # report.units: auto renders every unit's report up to this many


def report_mode(setting, n_units: int) -> tuple[str, str]:
    """``report.units`` resolved for ``n_units`` units: (all | failed | none, the rule)."""
    mode = str(setting or "auto").lower()
    if mode not in ("auto", "all", "failed", "none"):
        raise ValueError(f"report.units: '{setting}' unknown; use all, failed, none or auto")
    rule = f"report.units: {mode}"
    if mode == "auto":
        mode = "all" if n_units <= REPORT_ALL_UP_TO else "failed"
        rule = (f"report.units: auto → {mode}, "
                f"{'at most' if mode == 'all' else 'more than'} {REPORT_ALL_UP_TO} units")
    return mode, rule

def report_wanted(mode: str, qc_pass: bool, validation_pass: bool | None) -> bool:
    """Whether a unit's report is rendered under the resolved ``report.units`` mode."""
    if mode == "all":
        return True
    if mode == "none":
        return False
    return not qc_pass or validation_pass is False

def report_units(lay: Layout, units, setting) -> tuple[set, str]:
    """The units whose report is rendered, and the rule that chose them (for the output).

    ``report.units``: all | failed (calibration QC or validation failed) | none |
    auto (all for at most REPORT_ALL_UP_TO units, failed above).  The validate stage
    saves the report data of exactly these units (same rule, :func:`report_wanted`).
    """
    units = list(units)
    mode, rule = report_mode(setting, len(units))
    if mode != "failed":
        return (set(units) if mode == "all" else set()), rule
    failed = set()
    for u in units:
        try:
            cal = json.loads((lay.cal / f"{u}.json").read_text())
            val = validation_of(lay, u) or {}
        except (OSError, ValueError):
            failed.add(u)                 # unreadable: worth a look
            continue
        if report_wanted(mode, qc_passed(cal.get("qc")), val.get("pass")):
            failed.add(u)
    return failed, rule + " (QC or validation failed)"

# ============================================================================ the stages
def _files(folder, suffix: str, names=None) -> Outputs:
    return Outputs(folder, (suffix,), "files", names)


STAGES_BY_NAME: dict[str, Stage] = {s.name: s for s in (
    Stage("ingest", lambda lay: lay.samples, _plan_ingest, _ingest_job,
          (Outputs(lambda lay: lay.samples, INGEST_SUFFIXES),), _finish_ingest),
    Stage("fit", lambda lay: lay.cal, _plan_fit, _fit_job,
          (Outputs(lambda lay: lay.cal, (".json",)),)),
    Stage("validate", lambda lay: lay.validate, _plan_validate, _validate_job,
          (Outputs(lambda lay: lay.validate, (".json",)),
           _files(lambda lay: lay.plots / "heading", ".csv"),
           _files(lambda lay: lay.metrics, ".json"),
           _files(lambda lay: lay.report_data, ".json"),
           _files(lambda lay: lay.plots / "bias", ".csv",
                  lambda keep: {f"{u}_{a}" for u in keep for a in "xyz"})),
          _finish_validate),
    # exports are light (~50 ms a unit): a pool only pays off for many units
    Stage("export", lambda lay: lay.tables, _plan_export, _export_job,
          (Outputs(lambda lay: lay.tables, (".csv", ".json")),
           Outputs(lambda lay: lay.firmware, (), "dirs")), _finish_export, pool_from=16),
    Stage("report", lambda lay: lay.reports, _plan_report, _report_job,
          (Outputs(lambda lay: lay.reports, (".html", ".pdf")),)),
)}


# ============================================================================ fleet
def stage_fleet(lay: Layout, params: dict, ex: dict, force: bool = False,
                prune: bool = False, done: Done | None = None) -> dict:
    """Append one row per run to the fleet store (never pruned: it is the history).
    ``done``: the rows ``calibrate``'s one pass made in its workers (:func:`fleet_row_of`),
    each used when the files it was made from are still the ones there."""
    from .fleet import FleetStore, fleet_summary, run_row

    _require(lay.cal, "calibrations", "fit")
    fp = params.get("fleet") or {}
    store = FleetStore(Path(fp.get("store") or lay.fleet), setting(params, "fleet", "partition"))
    cals = sorted(p for p in lay.cal.glob("*.json") if not p.name.startswith(".")) \
        if lay.cal.exists() else []
    made = done.results if done is not None else {}
    rows, docs, seen, unreadable = [], {}, {}, {}
    unjudged = validate_failures(lay)
    for p in cals:
        if p.stem in unjudged:      # no row for a run whose validation failed (said below)
            unreadable[p.stem] = f"validate: {unjudged[p.stem]}"
            continue
        pre = made.get(p.stem)
        if pre is not None and pre["stats"] == stats_of(pre["stats"]):
            rows.append(pre["row"])
            continue
        try:            # no row for a run whose verdict cannot be read (said below)
            metrics = validation_of(lay, p.stem)
        except ValueError as exc:
            unreadable[p.stem] = f"validate: {exc}"
            continue
        cal = docs[p.stem] = json.loads(p.read_text())
        man = _manifests_of(lay, p.stem)
        seen[p.stem] = {"metrics": metrics, "manifest": man}
        rows.append(run_row(cal, metrics, run=p.stem, recorded_utc=man.get("recorded_utc"),
                            batch=str(fp.get("batch") or "")))
    store.root.mkdir(parents=True, exist_ok=True)
    added = store.append(rows)
    n = store.export_csv(lay.out / "fleet.csv")
    summary = fleet_summary(store)
    # failures of the last run of every stage
    failed: dict[str, str] = {}
    for stage, folder in (("ingest", lay.samples), ("fit", lay.cal),
                          ("validate", lay.validate), ("export", lay.tables),
                          ("report", lay.reports)):
        for unit, why in State(folder, stage).failed.items():
            failed.setdefault(unit, f"{stage}: {why}")
    for unit, why in unreadable.items():
        failed.setdefault(unit, why)
    summary["unit_errors"] = failed
    summary["n_unit_errors"] = len(failed)
    summary["rows_added"] = added
    summary["rows_updated"] = store.last_replaced
    write_json_atomic(lay.out / "fleet_summary.json", _json_safe(summary))
    _fleet_report(lay, params, [p for p in cals if p.stem not in unreadable], docs, seen)
    print(f"fleet: {added} new row(s), {store.last_replaced} updated in {store.root} "
          f"({n} rows in {lay.out / 'fleet.csv'}); "
          f"{summary['n_pass']}/{summary['n_units']} units pass")
    return {"computed": [], "skipped": [], "failed": failed, "summary": summary}

def stats_of(paths) -> dict:
    """{path: [inode, size, mtime_ns] or None when absent}: a file rewritten since (every
    output is written, then renamed: a new inode) or changed in place shows."""
    out = {}
    for p in paths:
        try:
            st = os.stat(p)
        except FileNotFoundError:
            out[p] = None
            continue
        out[p] = [st.st_ino, st.st_size, st.st_mtime_ns]
    return out


def fleet_row_of(lay: Layout, params: dict, run: str, doc: tuple | None = None) -> dict | None:
    """One run's fleet-store row, made where its files were just written (``calibrate``'s
    pass, in the worker), with the stats of the files it comes from (:func:`stats_of`; the
    fleet stage uses the row only while they are unchanged); None when its calibration or
    validate results cannot be read (the fleet stage says why).  ``doc``: ``(stats, the
    calibration file's contents)`` when the caller has read it (stats taken first)."""
    cal_p, man_p = lay.cal / f"{run}.json", lay.samples / f"{run}.json"
    paths = [str(cal_p), str(lay.validate / f"{run}.json"), str(man_p)]
    stats = stats_of(paths[1:])
    if doc is None:
        doc = (stats_of(paths[:1]), calibration_doc(cal_p))
    stats.update(doc[0])
    try:
        metrics = validation_of(lay, run)
    except ValueError:
        return None
    if doc[1] is None:
        return None
    man = read_manifest(man_p) or {}
    batch = str((params.get("fleet") or {}).get("batch") or "")
    from .fleet import run_row

    return {"row": run_row(doc[1], metrics, run=run, recorded_utc=man.get("recorded_utc"),
                           batch=batch), "stats": {p: stats[p] for p in paths}}


def calibration_doc(path: Path) -> dict | None:
    """A calibration file's contents, None when unreadable (:func:`run_info` says why)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _fleet_report(lay: Layout, params: dict, cals: list[Path], docs: dict | None = None,
                  seen: dict | None = None) -> None:
    """out/fleet_report.html (thermocal.reports.fleet_report); a short placeholder when disabled.
    ``docs``: {run: calibration file contents}, ``seen``: {run: its validate metrics and
    manifest} the fleet stage has read (not read again)."""
    from thermocal.acquisition.samples import write_text_atomic

    path = lay.out / "fleet_report.html"

    def placeholder(why: str) -> None:
        write_text_atomic(path, "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
                          f"<title>thermocal fleet report</title></head><body><p>{why}</p>"
                          "<p>The fleet table is out/fleet.csv.</p></body></html>\n")

    if not setting(params, "report", "fleet"):
        return placeholder("Fleet report disabled (params.yaml report.fleet: false).")
    try:
        from thermocal.reports.fleet_report import write_fleet_report

        from .report_data import fleet_report_data
    except ImportError:
        return placeholder("Fleet report renderer not installed.")
    from thermocal.models.calibration import Calibration

    docs = docs or {}
    units, _ = runs_by_unit(lay, [p.stem for p in cals], docs, seen)   # unreadable: said by export
    from .fleet import judged_run

    judged = [judged_run(runs) for runs in units.values()]
    items = []
    for r in judged:
        doc = docs.get(r["name"])
        cal = Calibration.from_dict(doc if doc is not None else
                                    json.loads(Path(r["cal"]).read_text()))
        # the run's verdict (the validate stage's acceptance, as the summary and exports),
        # not the fit's own QC alone
        cal.qc = {**(cal.qc or {}), QC_PASS: r["pass"], "reasons": list(r["reasons"])}
        items.append((cal, r["cal"]))
    if not items:
        return placeholder("No calibrated units yet.")
    try:
        data = fleet_report_data(items, params, source=str(lay.cal), run_rule=(
            "the run each unit is judged by: its latest passing run by recording time, "
            "else its latest run (as the exports)"))
        write_fleet_report(data, path)
    except Exception as exc:  # noqa: BLE001 - the store and summary are already written
        print(f"warning: fleet report not rendered ({type(exc).__name__}: {exc})",
              file=sys.stderr)
        placeholder(f"Fleet report failed: {type(exc).__name__}: {exc}")

# ============================================================================ CLI
def run_stage(name: str, lay: Layout, params: dict, ex: dict, force: bool = False,
              prune: bool = False, done: Done | None = None) -> dict:
    if name == "fleet":
        return stage_fleet(lay, params, ex, force, prune, done)
    return engine.run(STAGES_BY_NAME[name], lay, params, ex, force, prune, done)


def check_layout(lay: Layout) -> None:
    """Outputs never go into (or around) the recordings: refused before anything is written."""
    refuse_nested_folders(lay.out, {"recordings folder": lay.raw,
                                    "validation folder": lay.validation})

def cmd_stage(args) -> int:
    params = load_params(args.params)
    lay = Layout(args.raw, args.validation, args.out)
    check_layout(lay)
    ex = _exec(params, args)
    res = run_stage(args.stage, lay, params, ex, args.force, args.prune)
    if args.stage != "fleet":
        _report(args.stage, res)
        return 1 if res["failed"] and not args.keep_going else 0
    for unit, why in res["failed"].items():
        print(f"error: unit {unit}: {why}")
    fail = setting(params, "fleet", "fail_on_unit_errors")
    return 1 if res["failed"] and fail and not args.keep_going else 0

def cmd_calibrate(args) -> int:
    from .onepass import calibrate

    return calibrate(args)
