"""calibrate in one pass per unit on one pool (issue 14 item 2) gives what the stages give
one by one (the stage engine, issue 13 item 5)."""
import json
import os
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.cli import main

SHORT = {"duration_s": 3000.0, "rate_hz": 10.0}
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
STAGES = ("ingest", "fit", "validate", "export", "report", "fleet")
STAMP = re.compile(r"\d{4}-\d\d-\d\dT[\d:.]+(\+00:00|Z)?")
TIMING = re.compile(r"(^|_)(time|seconds|elapsed|cpu|wall)(_|$)|_s$")


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """Runs of four kinds: a Parquet recording, two recordings, a CSV, a second run of a
    unit (other folder name), a recording file with truth, a damaged recording."""
    root = tmp_path_factory.mktemp("onepass")
    raw = root / "raw"
    df, _ = simulate_unit({"unit_id": "P1", **SHORT}, seed=1)
    write_samples(df, raw / "P1" / "sweep.parquet")
    df, _ = simulate_unit({"unit_id": "P1", **SHORT}, seed=2)
    write_samples(df, raw / "P1-second" / "sweep.parquet")
    later = (raw / "P1" / "sweep.parquet").stat().st_mtime + 60   # recorded after P1 (not
    os.utime(raw / "P1-second" / "sweep.parquet", (later, later))  # by fit order)
    df, _ = simulate_unit({"unit_id": "P2", **SHORT}, seed=3)
    write_samples(df.iloc[: len(df) // 2], raw / "P2" / "a.parquet")
    write_samples(df.iloc[len(df) // 2:], raw / "P2" / "b.parquet")
    df, _ = simulate_unit({"unit_id": "P3", **SHORT}, seed=4)
    (raw / "P3").mkdir()
    df.to_csv(raw / "P3" / "rec.csv", index=False)
    df, truth = simulate_unit({"unit_id": "P4", **SHORT}, seed=5)
    write_samples(df, raw / "P4.parquet")
    (raw / "P4.truth.json").write_text(json.dumps(truth))
    (raw / "BAD").mkdir()
    (raw / "BAD" / "x.parquet").write_bytes(b"not parquet")
    (root / "p.yaml").write_text("report: {units: all}\n")
    return root


def _normalised(path: Path, roots) -> str:
    if path.suffix == ".parquet" or path.name == "fleet.csv":
        df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        df = df.drop(columns=[c for c in df.columns if c in ("time_utc", "calibration_json",
                                                              "content_sha256")])
        keys = [c for c in ("unit_id", "run_id") if c in df.columns]
        return (df.sort_values(keys) if keys else df).to_csv(index=False)
    text = path.read_text(errors="replace")
    for r in roots:
        text = text.replace(str(r), "ROOT")
    text = STAMP.sub("T", text)
    if path.suffix != ".json":
        return re.sub(r"\d+\.\d+ s\b", "X s", text)     # timings shown in the reports

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items()
                    if not TIMING.search(k) or k in ("duration_s", "time_s")}
        return [strip(v) for v in x] if isinstance(x, list) else x

    d = strip(json.loads(text))
    if path.name == ".thermocal-state.json":      # keys hash the files (with their times)
        d = {"stage": d["stage"], "units": sorted(d["units"]),
             "last_run": {k: sorted(v) for k, v in d["last_run"].items()}}
    return json.dumps(d, sort_keys=True)


def _files(out: Path) -> dict:
    return {str(p.relative_to(out)): p for p in sorted(out.rglob("*"))
            if p.is_file() and "fleet/" not in str(p.relative_to(out))}


def test_calibrate_in_one_pass_writes_what_the_stages_write(project, capsys, monkeypatch):
    common = ["--params", str(project / "p.yaml"), "--workers", "2",
              "--validation", str(project / "validation")]
    one, staged = project / "one", project / "staged"
    from concurrent import futures

    from thermocal.pipeline import parallel
    pools = []

    class Counted(futures.ProcessPoolExecutor):
        def __init__(self, *a, **k):
            pools.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(parallel, "ProcessPoolExecutor", Counted)
    assert main(["calibrate", str(project / "raw"), "-o", str(one), *common]) == 1
    said = capsys.readouterr().out
    assert len(pools) == 1, "calibrate started more than one process pool"
    lines = []
    for stage in STAGES:
        main(["stage", stage, "--raw", str(project / "raw"), "--out", str(staged), *common,
              "--keep-going"])
        lines += capsys.readouterr().out.splitlines()
    assert "error: unit BAD: ingest:" in said and "1 failed" in said
    a, b = _files(one), _files(staged)
    assert sorted(a) == sorted(b)
    for name in a:
        assert _normalised(a[name], [one]) == _normalised(b[name], [staged]), name
    # the per-stage lines are the stages' own
    for line in said.splitlines():
        if re.match(r"(ingest|fit|validate|export|report): ", line):
            assert line in lines, line
    # nothing changed: every unit up to date, nothing added to the store
    assert main(["calibrate", str(project / "raw"), "-o", str(one), *common]) == 1
    again = capsys.readouterr().out
    for stage, n in (("fit", 5), ("validate", 5), ("export", 4), ("report", 5)):
        assert f"{stage}: 0 computed, {n} up to date" in again, again
    assert "fleet: 0 new row(s)" in again


def test_one_pass_reads_the_samples_once(project, capsys, monkeypatch):
    """Ingest reads (and checks) each recording; the fit and the validation use that
    frame: the samples file is not read again in the pass."""
    from thermocal.pipeline import onepass, stages

    reads = []
    real = stages.read_unit_samples

    def counted(path):
        reads.append(Path(path).name)
        return real(path)

    monkeypatch.setattr(stages, "read_unit_samples", counted)
    monkeypatch.setattr(onepass, "read_unit_samples", counted)
    out = project / "once"
    assert main(["calibrate", str(project / "raw"), "-o", str(out), "--workers", "1",
                 "--params", str(project / "p.yaml")]) == 1
    assert reads == [], reads
    assert sorted(p.stem for p in (out / "cal").glob("[!.]*.json")) == \
        ["P1", "P1-second", "P2", "P3", "P4"]
    # a unit whose calibration is up to date but whose validation is not: read once
    (out / "validate" / "P4.json").unlink()
    assert main(["calibrate", str(project / "raw"), "-o", str(out), "--workers", "1",
                 "--params", str(project / "p.yaml")]) == 1
    assert reads == ["P4.parquet"]
    assert "validate: 1 computed, 4 up to date" in capsys.readouterr().out


@pytest.mark.skipif(not (REAL / "imu_six_position" / "session.csv").exists(),
                    reason="real recordings not found")
def test_real_recording_the_same_error_in_one_pass_and_by_stages(tmp_path, capsys):
    """A real six-position session (no temperature, no magnetometer, no unit id) goes
    through calibrate and the stages with the same outcome and lines."""
    raw = tmp_path / "raw" / "IMU"
    raw.mkdir(parents=True)
    shutil.copy(REAL / "imu_six_position" / "session.csv", raw / "session.csv")
    code = main(["calibrate", str(tmp_path / "raw"), "-o", str(tmp_path / "one"),
                 "--workers", "1"])
    said = capsys.readouterr().out
    codes = []
    for stage in STAGES:
        codes.append(main(["stage", stage, "--raw", str(tmp_path / "raw"), "--out",
                           str(tmp_path / "st"), "--workers", "1", "--keep-going"]))
    staged = capsys.readouterr().out
    errors = [re.sub(r"^error: unit (\S+): \w+: ", r"error: unit \1: ", e) for e in
              said.splitlines() if e.startswith("error:")]
    for e in errors:
        assert e.replace(str(tmp_path / "one"), "OUT") in \
            staged.replace(str(tmp_path / "st"), "OUT"), (e, staged)
    assert code == (1 if errors else 0)


def test_fleet_report_judges_each_unit_by_the_exports_run_not_the_fitting_time(
        project, capsys, monkeypatch):
    """P1 has two runs; the second was recorded later.  The fleet report shows the run
    the exports use (latest passing by recording time), even when the first run's
    calibration was fitted later (fits run in parallel, in any order)."""
    out = project / "judged"
    assert main(["calibrate", str(project / "raw"), "-o", str(out), "--workers", "1",
                 "--params", str(project / "p.yaml"), "--validation",
                 str(project / "validation")]) == 1
    capsys.readouterr()
    first = out / "cal" / "P1.json"
    cal = json.loads(first.read_text())
    cal["provenance"]["created_utc"] = "2099-01-01T00:00:00+00:00"   # fitted "last"
    first.write_text(json.dumps(cal))
    seen = {}
    from thermocal.reports import fleet_report

    monkeypatch.setattr(fleet_report, "write_fleet_report",
                        lambda data, path: seen.update(data))
    main(["stage", "fleet", "--raw", str(project / "raw"), "--out", str(out),
          "--params", str(project / "p.yaml")])
    second = json.loads((out / "cal" / "P1-second.json").read_text())
    bias = next(c for c in seen["coefficients"] if c["name"] == "gyro_bias_x")
    got = bias["values"][bias["unit_ids"].index("P1")]
    from thermocal.models.calibration import Calibration
    from thermocal.pipeline.report_data import key_coefficients

    want = next(c["value"] for c in key_coefficients(Calibration.from_dict(second))
                if c["name"] == "gyro_bias_x")
    assert got == want
    assert "latest passing run by recording time" in seen["run_rule"]


def test_the_pass_makes_the_fleet_rows_the_fleet_stage_makes_from_the_files(project, capsys,
                                                                          monkeypatch):
    """calibrate's workers make each run's fleet-store row where its files were just
    written; the fleet stage stores those rows (it does not read and flatten the files
    again), and they are the rows it makes from the files: ``stage fleet`` afterwards
    finds every row stored with the same content hash (nothing added, nothing updated)."""
    from thermocal.pipeline import fleet

    made = []
    real = fleet.run_row

    def counted(*a, **k):
        made.append(k["run"])
        return real(*a, **k)

    monkeypatch.setattr(fleet, "run_row", counted)
    out = project / "rows"
    common = ["--params", str(project / "p.yaml"), "--workers", "1"]
    assert main(["calibrate", str(project / "raw"), "-o", str(out), *common]) == 1
    runs = ["P1", "P1-second", "P2", "P3", "P4"]
    assert sorted(made) == runs, made          # once each, in the pass
    assert "fleet: 5 new row(s), 0 updated" in capsys.readouterr().out
    assert main(["stage", "fleet", "--raw", str(project / "raw"), "--out", str(out),
                 *common]) == 1                  # BAD's ingest error, said again
    assert "fleet: 0 new row(s), 0 updated" in capsys.readouterr().out
    assert sorted(made) == sorted(runs * 2)    # the stage alone: made from the files


def test_the_fleet_stage_remakes_a_row_whose_files_changed_after_the_pass(project, capsys):
    """A row made in the pass is used only while the calibration, validate and manifest
    files it was made from are the ones there (inode, size, mtime); otherwise the fleet
    stage makes the row from the files."""
    from thermocal.pipeline.config import load_params
    from thermocal.pipeline.engine import Done, Layout
    from thermocal.pipeline.fleet import FleetStore
    from thermocal.pipeline.stages import fleet_row_of, stage_fleet

    out = project / "remade"
    assert main(["calibrate", str(project / "raw"), "-o", str(out), "--workers", "1",
                 "--params", str(project / "p.yaml")]) == 1
    capsys.readouterr()
    lay = Layout(project / "raw", project / "validation", out)
    params = load_params(str(project / "p.yaml"))
    pre = fleet_row_of(lay, params, "P4")
    assert pre["row"]["run_name"] == "P4" and all(pre["stats"].values())
    shutil.rmtree(out / "fleet")
    marked = {**pre, "row": {**pre["row"], "reasons": "made in the pass",
                             "content_sha256": "0" * 64}}
    stage_fleet(lay, params, {}, done=Done(results={"P4": marked}))     # files unchanged
    rows = FleetStore(out / "fleet").read(columns=["reasons"])
    assert rows.loc[rows["unit_id"] == "P4", "reasons"].tolist() == ["made in the pass"]
    v = out / "validate" / "P4.json"                  # rewritten (write, then rename)
    text = v.read_text()
    v.unlink()
    v.write_text(text)
    shutil.rmtree(out / "fleet")
    stage_fleet(lay, params, {}, done=Done(results={"P4": marked}))
    rows = FleetStore(out / "fleet").read(columns=["reasons", "content_sha256"])
    p4 = rows[rows["unit_id"] == "P4"]
    assert p4["content_sha256"].tolist() == [pre["row"]["content_sha256"]]
    assert "made in the pass" not in p4["reasons"].tolist()


def test_the_export_stage_plans_from_the_run_information_the_pass_read(project, capsys,
                                                                        monkeypatch):
    """The pass reads each run's calibration, validate results and manifest for its
    export (run_info); the export stage's planner after it uses that information (the
    files unchanged) instead of reading them again, and reads a run whose files changed
    since."""
    import inspect

    from thermocal.pipeline import stages

    read = []
    real = stages.run_info

    def counted(lay, run, *a, **k):
        if inspect.stack()[2].function == "_plan_export":     # the planner's own reads
            read.append(run)
        return real(lay, run, *a, **k)

    monkeypatch.setattr(stages, "run_info", counted)
    out = project / "planned"
    assert main(["calibrate", str(project / "raw"), "-o", str(out), "--workers", "1",
                 "--params", str(project / "p.yaml")]) == 1
    said = capsys.readouterr().out
    assert "export: 4 computed" in said, said
    assert sorted(set(read) - {"P1", "P1-second"}) == [], read
    from thermocal.pipeline.engine import Layout
    lay = Layout(project / "raw", project / "validation", out)
    p2, p3 = (str(out / "validate" / f"{r}.json") for r in ("P2", "P3"))
    known = {"P2": {"info": {**real(lay, "P2"), "reasons": ["from the pass"]},
                    "stats": stages.stats_of([p2])},                   # unchanged: used
             "P3": {"info": {**real(lay, "P3"), "reasons": ["stale"]},
                    "stats": {p3: [0, 0, 0]}}}                         # changed: read again
    calls = []
    monkeypatch.setattr(stages, "run_info", lambda lay, run, *a: calls.append(run) or
                        real(lay, run, *a))
    units, bad = stages.runs_by_unit(lay, ["P2", "P3"], known=known)
    runs = {r["name"]: r for rs in units.values() for r in rs}
    assert calls == ["P3"] and not bad
    assert runs["P2"]["reasons"] == ["from the pass"] and runs["P3"]["reasons"] != ["stale"]
