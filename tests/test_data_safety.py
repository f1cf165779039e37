"""Never lose or corrupt data (issue 11): outputs over inputs, pruning, unit ids.

Most tests run on a real recording (the six-position IMU session in
shared/data/real, converted to the samples contract) so the checks see data
nobody here made.
"""
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.unit_ids import (check_unit_id, unit_filename, unit_from_filename)
from thermocal.pipeline.cli import main

REAL_ID = "IMU six/pos 1"      # real serials hold '/' and spaces


@pytest.fixture(scope="module")
def real_frame(real_data) -> pd.DataFrame:
    raw = pd.read_csv(real_data / "imu_six_position" / "session.csv")
    df = pd.DataFrame({"time_s": raw["n_samples"] / 204.8, "unit_id": REAL_ID})
    for a in "xyz":
        df[f"gyro_{a}"] = np.radians(raw[f"gyr_{a}"])
    for a in "xyz":
        df[f"accel_{a}"] = raw[f"acc_{a}"]
    return df


def _write(df, path, uid=None) -> Path:
    if uid is not None:
        df = df.assign(unit_id=uid)
    return write_samples(df, path)


def _sha(p) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def _tree(root: Path) -> dict:
    """{relative path: sha256} of every file under root."""
    return {str(p.relative_to(root)): _sha(p) for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture()
def params(tmp_path) -> str:
    p = tmp_path / "p.yaml"
    # the session has no temperature sweep: accept it so units pass
    p.write_text("report: {fleet: false, figures: false}\nacceptance: {min_temp_span_c: 0}\n")
    return str(p)


def _calibrate(raw, out, params, *extra):
    return main(["calibrate", str(raw), "-o", str(out), "--params", params, "--workers", "1",
                 "--validation", str(Path(raw).parent / "no-validation"), *extra])


# ============================================================================ 1 output over input
def _links(tmp_path: Path, target: Path) -> list[Path]:
    sym = tmp_path / f"sym-{target.name}"
    sym.symlink_to(target)
    hard = tmp_path / f"hard-{target.name}"
    os.link(target, hard)
    return [target, sym, hard]


def test_fit_refuses_to_write_over_its_recording(real_frame, tmp_path, capsys):
    rec = _write(real_frame, tmp_path / "rec.parquet")
    before = _sha(rec)
    for out in _links(tmp_path, rec):
        rc = main(["fit", str(rec), "-o", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and "is also an input" in err and str(out) in err, err
        assert _sha(rec) == before


def test_apply_refuses_output_over_samples_or_calibration(real_frame, tmp_path, capsys):
    rec = _write(real_frame, tmp_path / "x.parquet")
    cal = tmp_path / "cal.json"
    assert main(["fit", str(rec), "-o", str(cal)]) == 0
    before = (_sha(rec), _sha(cal))
    for out in _links(tmp_path, rec) + _links(tmp_path, cal):
        rc = main(["apply", str(cal), str(rec), "-o", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and "is also an input" in err, (out, err)
    assert (_sha(rec), _sha(cal)) == before


def test_reports_refuse_output_over_inputs(real_frame, tmp_path, capsys):
    rec = _write(real_frame, tmp_path / "x.parquet")
    cal = tmp_path / "cal.json"
    assert main(["fit", str(rec), "-o", str(cal)]) == 0
    before = (_sha(rec), _sha(cal))
    cases = [["report", "unit", str(cal), str(rec), "-o", str(cal)],
             ["report", "unit", str(cal), str(rec), "-o", str(tmp_path / "r.html"),
              "--json", str(cal)],
             ["report", "unit", str(cal), str(rec), "-o", str(tmp_path / "r.html"),
              "--pdf", str(rec)],
             ["report", "fleet", str(cal), "-o", str(tmp_path / "f.html"), "--json", str(cal)],
             ["report", "drift", str(cal), str(cal), "-o", str(cal)]]
    for argv in cases:
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and "is also an input" in err, (argv, err)
    assert (_sha(rec), _sha(cal)) == before
    assert not (tmp_path / "r.html").exists() and not (tmp_path / "f.html").exists()


def test_export_refuses_to_write_over_the_calibration_it_reads(real_frame, tmp_path, capsys):
    rec = _write(real_frame, tmp_path / "x.parquet", uid="E1")
    cal = tmp_path / "out" / "tables" / "E1.json"       # where export writes E1's table
    cal.parent.mkdir(parents=True)
    assert main(["fit", str(rec), "-o", str(cal)]) == 0
    before = _sha(cal)
    rc = main(["export", str(cal), "-o", str(tmp_path / "out"),
               "--no-device-id"])
    err = capsys.readouterr().err
    assert rc == 2 and "is also an input" in err, err
    assert _sha(cal) == before
    assert not (tmp_path / "out" / "firmware").exists()


@pytest.mark.parametrize("layout", ["same", "out-inside-raw", "raw-inside-out"])
def test_calibrate_refuses_nested_recordings_and_outputs(real_frame, tmp_path, params, capsys,
                                                         layout):
    raw = tmp_path / ("out/raw" if layout == "raw-inside-out" else "raw")
    _write(real_frame, raw / "U1" / "s.parquet", uid="U1")
    out = {"same": raw, "out-inside-raw": raw / "out", "raw-inside-out": tmp_path / "out"}[layout]
    before = _tree(tmp_path)
    rc = _calibrate(raw, out, params)
    err = capsys.readouterr().err
    assert rc == 2 and "output folder" in err and "nothing was written" in err, err
    assert _tree(tmp_path) == before
    assert sorted(p.name for p in raw.iterdir()) == ["U1"]


# ============================================================================ 2 no pruning by default
def test_calibrate_of_an_empty_or_missing_folder_touches_nothing(real_frame, tmp_path, params,
                                                                 capsys):
    raw = tmp_path / "raw"
    _write(real_frame, raw / "U1" / "s.parquet", uid="U1")
    out = tmp_path / "out"
    assert _calibrate(raw, out, params) == 0
    capsys.readouterr()
    before = _tree(out)
    assert any(k.startswith("cal/") for k in before) and any(k.startswith("firmware/U1/")
                                                             for k in before)
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder in (empty, tmp_path / "missing"):
        rc = _calibrate(folder, out, params)
        err = capsys.readouterr().err
        assert rc == 2 and str(folder) in err and "recordings" in err, err
        assert _tree(out) == before
    assert not (tmp_path / "missing").exists()


def test_a_second_batch_keeps_the_first_and_prune_is_explicit(real_frame, tmp_path, params,
                                                              capsys):
    out = tmp_path / "out"
    _write(real_frame, tmp_path / "b1" / "U1" / "s.parquet", uid="U1")
    _write(real_frame, tmp_path / "b2" / "U2" / "s.parquet", uid="U2")
    assert _calibrate(tmp_path / "b1", out, params) == 0
    first = {k: v for k, v in _tree(out).items() if "U1" in k}
    assert {"cal/U1.json", "tables/U1.csv", "firmware/U1/U1_cal.h", "reports/U1.html"} <= set(first)
    assert _calibrate(tmp_path / "b2", out, params) == 0
    text = capsys.readouterr().out
    assert "U1" in text and "--prune" in text          # said once that U1 was kept
    after = _tree(out)
    assert all(after.get(k) == v for k, v in first.items()), "batch 1 outputs changed"
    assert "cal/U2.json" in after and "firmware/U2/U2_cal.h" in after
    s = json.loads((out / "fleet_summary.json").read_text())
    assert s["n_units"] == 2
    # --prune removes what this run did not see and lists it
    assert _calibrate(tmp_path / "b2", out, params, "--prune") == 0
    text = capsys.readouterr().out
    assert "removed" in text and "cal/U1.json" in text and "firmware/U1" in text
    after = _tree(out)
    assert not any("U1" in k for k in after if not k.startswith("fleet")), sorted(after)
    assert "cal/U2.json" in after


def test_stage_fit_from_the_wrong_folder_is_an_error(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for stage in ("ingest", "fit", "validate", "export", "report"):
        rc = main(["stage", stage])
        err = capsys.readouterr().err
        assert rc == 2 and "not found" in err, (stage, err)
    assert list(tmp_path.iterdir()) == []


# ============================================================================ 4 unit ids are data
@pytest.mark.parametrize("uid", ["SIM0001", "SN 12/34", "../../pwned", ".hidden", "a%2Fb",
                                 "..", "ÜNIT-µ", "100%"])
def test_unit_file_names_are_safe_and_reversible(uid):
    name = unit_filename(uid)
    assert "/" not in name and "\\" not in name and not name.startswith(".")
    assert name not in (".", "..") and name.strip() == name and " " not in name
    assert unit_from_filename(name) == uid


@pytest.mark.parametrize("uid", ["", "   ", None, "a\nb", "tab\there", "x" * 500])
def test_impossible_unit_ids_are_refused(uid):
    with pytest.raises(ValueError, match="unit id"):
        check_unit_id(uid, "here")


def test_fit_keeps_serials_intact_and_refuses_empty_ids(real_frame, tmp_path, capsys):
    small = real_frame.iloc[:3000]
    csv = tmp_path / "s.csv"
    small.assign(unit_id="007").to_csv(csv, index=False)
    assert main(["fit", str(csv), "-o", str(tmp_path / "c.json")]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["unit_id"] == "007"
    for bad in ("", "None", "a\x07b"):
        small.assign(unit_id=bad).to_csv(csv, index=False)
        rc = main(["fit", str(csv), "-o", str(tmp_path / "bad.json")])
        err = capsys.readouterr().err
        assert rc == 2 and "unit_id" in err and str(csv) in err, (bad, err)
        assert not (tmp_path / "bad.json").exists()


def test_export_writes_under_the_output_folder_whatever_the_id(real_frame, tmp_path, capsys):
    for uid in ("../../pwned", REAL_ID):
        rec = _write(real_frame, tmp_path / "x.parquet", uid=uid)
        cal = tmp_path / "c.json"
        assert main(["fit", str(rec), "-o", str(cal)]) == 0
        out = tmp_path / "deep" / "er" / "out"
        assert main(["export", str(cal), "-o", str(out), "--no-device-id"]) == 0
        name = unit_filename(uid)
        assert (out / "tables" / f"{name}.json").exists()
        assert json.loads((out / "tables" / f"{name}.json").read_text())["unit_id"] == uid
        assert (out / "firmware" / name / f"{name}.px4.params").exists()
    outside = [p for p in tmp_path.rglob("*") if p.is_file()
               and not str(p).startswith(str(tmp_path / "deep" / "er" / "out"))]
    assert sorted(p.name for p in outside) == ["c.json", "x.parquet"]
    assert not (tmp_path.parent / "pwned").exists()


def test_calibrate_files_units_by_safe_names(real_frame, tmp_path, params, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    _write(real_frame, raw / "bench1" / "s.parquet")           # unit_id 'IMU six/pos 1'
    assert _calibrate(raw, out, params) == 0
    name = unit_filename(REAL_ID)
    files = _tree(out)
    assert f"tables/{name}.csv" in files and f"firmware/{name}/{name}.px4.params" in files, \
        sorted(files)
    assert f"firmware/{name}/IMU_six_pos_1_cal.h" in files       # a C identifier
    # nothing escaped into a sub-folder named after a piece of the id
    assert not (out / "tables" / "IMU six").exists() and not (out / "firmware" / "IMU six").exists()


def test_simulate_names_folders_by_safe_names(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "-o", str(out), "--units", "1", "--prefix", "../esc ",
                 "--duration", "60", "--rate", "5"]) == 0
    made = [p for p in tmp_path.rglob("*.parquet")]
    assert made and all(str(p).startswith(str(out)) for p in made)
    assert pd.read_parquet(made[0])["unit_id"].iloc[0].startswith("../esc ")


# ============================================================================ warnings seen on the way
def test_calibrate_prints_each_unit_error_once(real_frame, tmp_path, params, capfd):
    raw = tmp_path / "raw"
    _write(real_frame, raw / "U1" / "s.parquet", uid="U1")
    bad = raw / "C2" / "sweep.csv"
    bad.parent.mkdir(parents=True)
    bad.write_text("time_s,unit_id,temp_c\n0,C2,20\n0,C2,21\n")
    assert _calibrate(raw, tmp_path / "out", params) == 1
    cap = capfd.readouterr()
    text = cap.out + cap.err
    assert text.count("sweep.csv") == 1, text


def _stored(real_frame, tmp_path: Path, uid: str) -> tuple[Path, Path, Path]:
    """(calibration, fleet store, its Parquet part) of one real unit."""
    rec = _write(real_frame, tmp_path / "x.parquet", uid=uid)
    cal = tmp_path / "c.json"
    assert main(["fit", str(rec), "-o", str(cal)]) == 0
    store = tmp_path / "store"
    assert main(["fleet", "add", str(store), str(cal)]) == 0
    return cal, store, next(store.rglob("*.parquet"))


def test_fleet_add_on_a_corrupt_store_names_the_file(real_frame, tmp_path, capsys):
    cal, store, part = _stored(real_frame, tmp_path, "F1")
    part.write_bytes(b"PAR1 this is not parquet")
    capsys.readouterr()
    rc = main(["fleet", "add", str(store), str(cal)])
    err = capsys.readouterr().err
    assert rc == 2 and str(part) in err and "internal error" not in err, err


def test_acquire_and_ingest_file_units_by_safe_names(tmp_path, capsys, monkeypatch):
    from thermocal.acquisition.recorder import RecorderError, load_rig, read_recording
    from thermocal.pipeline import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", ["thermocal.pipeline.acquire"])
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"interface: virtual\nchannel: ids-{os.getpid()}\n"
                   "units: {0: ../x, 3: 'SN 12/34'}\n")
    out = tmp_path / "acq"
    assert cli.main(["acquire", "--rig", str(rig), "-o", str(out), "--simulate", "2",
                     "--speed", "20", "--duration", "1.5"]) == 0
    names = sorted(p.name for p in (out / "samples").iterdir())
    assert names == sorted(f"{unit_filename(u)}.parquet" for u in ("../x", "SN 12/34"))
    assert set(read_recording(out)) == {"../x", "SN 12/34"}
    assert cli.main(["ingest", str(out / "raw.blf"), "-o", str(tmp_path / "ing"),
                     "--rig", str(rig)]) == 0
    made = sorted(p.name for p in (tmp_path / "ing").rglob("*.parquet"))
    assert made == names and not (tmp_path / "x.parquet").exists()
    for bad in ("''", '"a\\tb"'):
        rig.write_text(f"interface: virtual\nchannel: c\nunits: {{0: {bad}}}\n")
        with pytest.raises(RecorderError, match="unit id"):
            load_rig(rig)


# ============================================================================ 3 unit identity
def _ramped(df: pd.DataFrame) -> pd.DataFrame:
    """The same session with a gyro drift no model explains: it fails acceptance."""
    t = df["time_s"].to_numpy()
    return df.assign(gyro_x=df["gyro_x"] + np.radians(2.0) * t / t[-1])


def test_folder_named_otherwise_is_a_run_of_the_unit_in_the_data(real_frame, tmp_path, params,
                                                                 capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    _write(real_frame, raw / "BENCH-A" / "s.parquet", uid="SIM0002")
    assert _calibrate(raw, out, params) == 0
    text = capsys.readouterr().out
    assert text.count("BENCH-A") == 1 and "SIM0002" in text, text
    for again in range(2):
        assert (out / "tables" / "SIM0002.csv").exists() and (out / "tables" / "SIM0002.json").exists()
        assert (out / "firmware" / "SIM0002" / "SIM0002.px4.params").exists()
        assert (out / "cal" / "BENCH-A.json").exists()
        if not again:
            assert _calibrate(raw, out, params) == 0
            assert "BENCH-A" not in capsys.readouterr().out          # reported once
    doc = json.loads((out / "tables" / "SIM0002.json").read_text())
    assert doc["unit_id"] == "SIM0002" and "run BENCH-A" in doc["run"]


def test_a_retest_is_a_second_run_and_exports_use_the_latest_passing(real_frame, tmp_path,
                                                                     params, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    first = _write(real_frame, raw / "SIM0001" / "s.parquet", uid="SIM0001")
    os.utime(first, (1_700_000_000, 1_700_000_000))
    assert _calibrate(raw, out, params) == 0
    doc = json.loads((out / "tables" / "SIM0001.json").read_text())
    assert "run SIM0001," in doc["run"] and doc["acceptance"]["pass"]
    # a retest recorded later that passes: exported, and the files say which run
    _write(real_frame.assign(gyro_y=real_frame["gyro_y"] + 1e-4), raw / "SIM0001_retest" / "s.parquet",
           uid="SIM0001")
    assert _calibrate(raw, out, params) == 0
    assert (out / "cal" / "SIM0001.json").exists() and (out / "cal" / "SIM0001_retest.json").exists()
    doc = json.loads((out / "tables" / "SIM0001.json").read_text())
    assert "run SIM0001_retest" in doc["run"] and "latest passing of 2 runs" in doc["run"]
    for f in ("SIM0001.px4.params", "SIM0001.ardupilot.parm", "SIM0001_cal.h"):
        assert "SIM0001_retest" in (out / "firmware" / "SIM0001" / f).read_text()
    assert "SIM0001_retest" in (out / "tables" / "SIM0001.csv").read_text()
    store = pd.read_csv(out / "fleet.csv")
    runs = store[store["unit_id"] == "SIM0001"]
    assert len(runs) == 2 and runs["run_id"].nunique() == 2
    assert sorted(runs["run_name"]) == ["SIM0001", "SIM0001_retest"]
    assert runs["inputs_digest"].str.fullmatch(r"xxh3_128:[0-9a-f]{32}").all()
    assert runs["inputs_digest"].nunique() == 2 and runs["recorded_utc"].notna().all()
    s = json.loads((out / "fleet_summary.json").read_text())
    assert s["n_units"] == 1 and s["n_runs"] == 2 and s["n_pass"] == 1
    # the retest is replaced by a failing one: the exports go back to the passing run
    _write(_ramped(real_frame), raw / "SIM0001_retest" / "s.parquet", uid="SIM0001")
    assert _calibrate(raw, out, params) == 0
    v = json.loads((out / "validate" / "SIM0001_retest.json").read_text())
    assert v["pass"] is False
    doc = json.loads((out / "tables" / "SIM0001.json").read_text())
    assert "run SIM0001," in doc["run"] and "latest passing of 2 runs" in doc["run"]
    assert json.loads((out / "fleet_summary.json").read_text())["n_pass"] == 1


# ============================================================================ 6 calibration files validated
@pytest.fixture(scope="module")
def good_cal(real_frame, tmp_path_factory, real_data) -> dict:
    """A real calibration with gyro + accel (six-position session) and mag (SAP6 shots)."""
    d = tmp_path_factory.mktemp("cal")
    rec = _write(real_frame, d / "x.parquet", uid="V1")
    assert main(["fit", str(rec), "-o", str(d / "imu.json")]) == 0
    assert main(["fit", str(real_data / "cave_survey_mag_grav" / "SAP6" / "BB.json"),
                 "-o", str(d / "mag.json")]) == 0
    cal = json.loads((d / "imu.json").read_text())
    cal["mag"] = json.loads((d / "mag.json").read_text())["mag"]
    return cal


def _broken(cal: dict, path: str, value):
    import copy

    c = copy.deepcopy(cal)
    keys = path.split(".")
    d = c
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    last = keys[-1]
    if value is KeyError:
        del d[last]
    elif isinstance(d, list):
        d[int(last)] = value
    else:
        d[last] = value
    return c


BROKEN = [
    ("gyro.model.coeffs.0.0", float("nan"), "gyro.model.coeffs[0][0] is NaN"),
    ("accel.bias_coeffs.1.0", float("inf"), "accel.bias_coeffs[1][0] is inf"),
    ("mag.matrix", [[0.0] * 3] * 3, "mag.matrix is singular"),
    ("gyro.model.coeffs", [[0.0, 0.0]], "gyro.model.coeffs has 1 row"),
    ("accel.matrix", [[1.0, 0.0], [0.0, 1.0]], "accel.matrix is 2×2"),
    ("mag.matrix", KeyError, "mag.matrix is missing"),
    ("temp_range_c", [40.0, 10.0], "temp_range_c [40, 10] is reversed"),
    ("accel.t_min_c", 50.0, "accel.t_min_c 50 > accel.t_max_c"),
    ("mag.offset_poly", "abc", "mag.offset_poly is not a list"),
    ("unit_id", "", "unit_id '' is empty"),
]


@pytest.mark.parametrize("path,value,message", BROKEN, ids=[b[0] for b in BROKEN])
def test_a_damaged_calibration_is_named_on_load(good_cal, tmp_path, real_frame, capsys, path,
                                                value, message):
    cal = _broken(good_cal, path, value)
    if path == "accel.t_min_c":
        cal["accel"]["t_max_c"] = 10.0
    f = tmp_path / "cal.json"
    f.write_text(json.dumps(cal))                     # Python writes NaN/Infinity literals
    rec = _write(real_frame.iloc[:500], tmp_path / "x.parquet", uid=good_cal["unit_id"])
    for argv in (["apply", str(f), str(rec), "-o", str(tmp_path / "y.parquet")],
                 ["export", str(f), "-o", str(tmp_path / "out"), "--no-device-id",
                  "--allow-fail"]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and f"error: {f}: {message}" in err, (argv[0], err)
        assert "internal error" not in err and "Traceback" not in err
    assert not (tmp_path / "y.parquet").exists() and not (tmp_path / "out").exists()


def test_the_good_calibration_passes_validation(good_cal, tmp_path, real_frame):
    f = tmp_path / "cal.json"
    f.write_text(json.dumps(good_cal))
    rec = _write(real_frame.iloc[:500], tmp_path / "x.parquet", uid=good_cal["unit_id"])
    assert main(["apply", str(f), str(rec), "-o", str(tmp_path / "y.parquet")]) == 0


def test_a_failed_export_leaves_nothing(good_cal, tmp_path, monkeypatch, capsys):
    from thermocal.pipeline import exports

    f = tmp_path / "cal.json"
    f.write_text(json.dumps(good_cal))
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")

    def fail(*a, **k):
        raise OSError(28, "No space left on device", str(out / "firmware" / "V1" / "x"))

    monkeypatch.setattr(exports, "c_sources", fail)     # the last files of the export
    rc = main(["export", str(f), "-o", str(out), "--no-device-id"])
    assert rc == 2 and "No space left" in capsys.readouterr().err
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == ["keep.txt"]


# ============================================================================ 8 failed units
def test_fit_of_a_failing_unit_exits_4_and_export_refuses_it(real_data, tmp_path, capsys):
    sd = tmp_path / "counts.yaml"
    sd.write_text("unit_id: ellipsoid-fit-board\nscale: {mag: unknown}\n")
    cal = tmp_path / "c.json"
    rc = main(["fit", str(real_data / "mag_counts" / "mag_out.txt"), "--sensor", str(sd),
               "-o", str(cal), "--field-ut", "50"])
    cap = capsys.readouterr()
    assert rc == 4 and cal.exists() and "FAIL" in cap.out, cap
    reasons = json.loads(cal.read_text())["qc"]["reasons"]
    assert reasons
    out = tmp_path / "out"
    rc = main(["export", str(cal), "-o", str(out), "--no-device-id"])
    err = capsys.readouterr().err
    assert rc == 2 and "failed acceptance" in err and "--allow-fail" in err, err
    assert not out.exists()
    assert main(["export", str(cal), "-o", str(out), "--no-device-id", "--allow-fail"]) == 0
    files = [p for p in out.rglob("*") if p.is_file() and "ellipsoid" in str(p)]
    assert len(files) >= 7, files
    for p in files:
        head = "\n".join(p.read_text().splitlines()[:40])
        assert "FAIL" in head and reasons[0][:30] in head, p
    doc = json.loads((out / "tables" / "ellipsoid-fit-board.json").read_text())
    assert doc["acceptance"] == {"pass": False, "reasons": reasons}
    assert "#define TC_ACCEPTANCE_PASS 0" in (out / "firmware" / "ellipsoid-fit-board"
                                              / "ellipsoid_fit_board_cal.h").read_text()


def test_fleet_commands_refuse_output_over_the_store(real_frame, tmp_path, capsys):
    cal, store, part = _stored(real_frame, tmp_path, "F2")
    before = _sha(part)
    for argv in (["fleet", "export", str(store), "-o", str(part)],
                 ["drift", str(store), "-o", str(part)]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and "is also an input" in err, (argv, err)
    assert _sha(part) == before
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**json.loads(cal.read_text()), "t_ref_c": None}))
    assert main(["fleet", "add", str(store), str(bad)]) == 2
    assert f"{bad}: t_ref_c" in capsys.readouterr().err


def test_virtual_sweep_files_units_by_safe_names(tmp_path):
    from thermocal.acquisition.sim.virtual_sweep import run_virtual_sweep, virtual_rig
    from thermocal.acquisition.sweep import Rig

    profile = {"name": "short", "poll_s": 10.0,
               "stability": {"pv_tolerance_c": 0.5, "unit_slope_c_per_min": 0.1,
                             "slope_window_s": 120},
               "steps": [{"setpoint_c": 25.0, "soak_s": 60.0}]}
    rig = virtual_rig(2)
    rig["units"] = [{"id": "../up", "rated_temp_c": [-40.0, 85.0]},
                    {"id": "SN 12/34", "rated_temp_c": [-40.0, 85.0]}]
    out = tmp_path / "sweep"
    record = run_virtual_sweep(out, profile, rig=rig)
    made = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.parquet"))
    assert made == sorted(Path("sweep") / "samples" / f"{unit_filename(u)}.parquet"
                          for u in ("../up", "SN 12/34")), (made, record.get("faults"))
    for bad in ("", " ", "a\nb"):
        with pytest.raises(ValueError, match="unit id"):
            Rig.load({**rig, "units": [{"id": bad}]})


def test_calibrate_says_which_units_failed_acceptance(real_frame, tmp_path, params, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    _write(real_frame, raw / "OK1" / "s.parquet", uid="OK1")
    _write(_ramped(real_frame), raw / "BAD1" / "s.parquet", uid="BAD1")
    assert _calibrate(raw, out, params) == 0
    text = capsys.readouterr().out
    assert "FAIL: unit BAD1: gyro residual RMS" in text and "FAIL: unit OK1" not in text, text
    assert "unit BAD1 not exported: no passing run" in text
    assert not (out / "tables" / "BAD1.csv").exists() and (out / "tables" / "OK1.csv").exists()
