"""An outsider's files and mistakes, end to end through the CLI: contract CSVs written by
other tools (semicolons and decimal commas, padded headers, units in brackets), raw
temperature counts, and wrong settings in params.yaml.  Each case failed (a misleading
message or a message blaming the wrong file) before its fix."""
from __future__ import annotations

import json

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from thermocal.pipeline.cli import main


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def sweep(sim_unit):
    """A simulated sweep thinned to 5 Hz (the contract's columns, SI units)."""
    df = sim_unit[0]
    return df.iloc[::10].drop(columns=[c for c in ("chamber_c",) if c in df]).reset_index(
        drop=True)


def _fit_coeffs(path):
    import json

    d = json.loads(Path(path).read_text())
    return np.array(d["gyro"]["model"]["coeffs"][0]), np.array(d["mag"]["matrix"])


def test_semicolon_decimal_comma_csv_fits_like_the_plain_csv(sweep, tmp_path, capsys):
    """A spreadsheet export (';' separator, ',' decimal mark) was 'missing column time_s'."""
    plain, semi = tmp_path / "plain.csv", tmp_path / "semi.csv"
    sweep.to_csv(plain, index=False)
    sweep.to_csv(semi, index=False, sep=";", decimal=",")
    assert _cli(["fit", plain, "-o", tmp_path / "a.json"], capsys)[0] == 0
    rc, out, err = _cli(["fit", semi, "-o", tmp_path / "b.json"], capsys)
    assert rc == 0, err
    for x, y in zip(_fit_coeffs(tmp_path / "a.json"), _fit_coeffs(tmp_path / "b.json")):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)


def test_padded_header_and_units_in_brackets_are_read(sweep, tmp_path, capsys):
    """'time_s [s], temp_c [°C], gyro_x [rad/s], …' with spaces after the commas (Arduino
    sketches, lab loggers) was 'missing column time_s'."""
    units = {"time_s": "s", "temp_c": "°C", "unit_id": None, **{
        f"{g}_{a}": u for g, u in (("gyro", "rad/s"), ("accel", "m/s²"), ("mag", "µT"))
        for a in "xyz"}}
    f = tmp_path / "units.csv"
    named = sweep.rename(columns={c: (f"{c} [{u}]" if u else c) for c, u in units.items()})
    with open(f, "w", encoding="utf-8-sig", newline="") as fh:     # BOM + CRLF too
        fh.write(", ".join(named.columns) + "\r\n")
        for row in named.itertuples(index=False):
            fh.write(", ".join(str(v) for v in row) + "\r\n")
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "u.json"], capsys)
    assert rc == 0, err
    assert "PASS" in out


def test_a_bracketed_unit_that_is_not_the_contracts_is_one_line(sweep, tmp_path, capsys):
    f = tmp_path / "deg.csv"
    sweep.rename(columns={"gyro_x": "gyro_x [deg/s]", "gyro_y": "gyro_y [deg/s]",
                          "gyro_z": "gyro_z [deg/s]"}).to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "d.json"], capsys)
    assert rc == 2 and not (tmp_path / "d.json").exists()
    line, = err.strip().splitlines()
    assert "gyro_x [deg/s]" in line and "rad/s" in line and "--sensor" in line


def test_padded_maker_header_suggests_a_mapping_that_works(sweep, tmp_path, capsys):
    """'time_ms, ax, ay, …' suggested 'columns: { ax: accel_x, …}' (the names with their
    leading space), a mapping that then matched no column."""
    f = tmp_path / "maker.csv"
    cols = {"accel_x": "ax", "accel_y": "ay", "accel_z": "az", "gyro_x": "gx",
            "gyro_y": "gy", "gyro_z": "gz"}
    d = sweep[["time_s", *cols]].rename(columns=cols)
    with open(f, "w") as fh:
        fh.write(", ".join(d.columns) + "\n")
        for row in d.itertuples(index=False):
            fh.write(", ".join(str(v) for v in row) + "\n")
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "m.json"], capsys)
    assert rc == 2
    assert "{ax: accel_x, ay: accel_y" in err and "' ax" not in err
    (tmp_path / "s.yaml").write_text("unit_id: M1\ncolumns: {" + ", ".join(
        f"{v}: {k}" for k, v in cols.items()) + "}\n")
    rc, out, err = _cli(["fit", f, "--sensor", tmp_path / "s.yaml", "-o", tmp_path / "m.json"],
                        capsys)
    assert rc == 0, err


def test_raw_temperature_counts_say_how_to_scale_them(sweep, tmp_path, capsys):
    """A temp column in raw counts said 'it looks like not °C'."""
    d = sweep.copy()
    d["temp_c"] = np.round((d["temp_c"] - 21.0) * 333.87)
    f = tmp_path / "counts_t.csv"
    d.to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "t.json"], capsys)
    assert rc == 2
    line, = err.strip().splitlines()
    assert "temp_c" in line and "not °C" not in line and "scale.temp" in line


@pytest.mark.parametrize("yaml_text, where", [
    ("mag:\n  method: magneto\n", "'mag.method'"),
    ("mag:\n  temp_model: linear\n", "'mag.temp_model'"),
    ("mag: auto\n", "section 'mag'"),
    ("thermal:\n  lag: sometimes\n", "'thermal.lag'"),        # was accepted as 'auto'
    ("thermal:\n  selection: aic\n", "'thermal.selection'"),
    ("mag:\n  offset_order: many\n", "'mag.offset_order'"),  # was "invalid literal for int()"
    ("fit:\n  mounting: down=-q\n", "'fit.mounting'"),
])
def test_a_wrong_setting_value_names_the_params_file_and_setting(sweep, tmp_path, capsys,
                                                                 yaml_text, where):
    """'mag.method: magneto' blamed the samples file ('rec.csv: mag fit: method …')."""
    f = tmp_path / "rec.csv"
    sweep.to_csv(f, index=False)
    (tmp_path / "p.yaml").write_text(yaml_text)
    rc, out, err = _cli(["fit", f, "--params", tmp_path / "p.yaml", "-o", tmp_path / "x.json"],
                        capsys)
    assert rc == 2 and not (tmp_path / "x.json").exists()
    line, = err.strip().splitlines()
    assert line.startswith("error: p.yaml: ") and where in line, line


def test_a_wrong_mag_method_option_names_the_option(sweep, tmp_path, capsys):
    f = tmp_path / "rec.csv"
    sweep.to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "--mag-method", "magneto", "-o", tmp_path / "x.json"], capsys)
    assert rc == 2
    assert err.startswith("error: --mag-method") and "iterative9" in err


# ----------------------------------------------------------------------------- ingest mixes
def test_ingest_finds_every_input_before_writing_any(real_data, tmp_path, capsys):
    """A missing log after an outside-format recording (or after a flight log) was found
    only after the first had been written (exit 2 with X/mag_out/ left behind)."""
    mag = real_data / "mag_counts" / "mag_out.txt"
    ulg = real_data / "px4_ulog" / "sample_log_small.ulg"
    (tmp_path / "s.yaml").write_text("scale: {mag: unknown}\n")
    for good, missing in ((mag, tmp_path / "missing.ulg"), (ulg, tmp_path / "missing.bin"),
                          (mag, tmp_path / "nothing*.txt")):
        out = tmp_path / "X"
        rc, o, err = _cli(["ingest", good, missing, "--sensor", tmp_path / "s.yaml", "-o", out],
                          capsys)
        assert rc == 2 and not out.exists(), (good, missing, err)
        line, = err.strip().splitlines()
        assert line.startswith(f"error: {missing}") and "not found" in line


def test_ingest_refuses_two_logs_for_one_folder(tmp_path, sim_unit, capsys):
    """flight.ulg and flight.bin were both written into -o/flight/ (two boards' tables in
    one run folder, the second's ingest.json replacing the first's)."""
    from thermocal.acquisition.sim.fc_logs import write_dataflash, write_ulog

    df = sim_unit[0].iloc[:3000]
    write_ulog(tmp_path / "flight.ulg", df)
    write_dataflash(tmp_path / "flight.bin", df)
    out = tmp_path / "in"
    rc, o, err = _cli(["ingest", tmp_path / "flight.ulg", tmp_path / "flight.bin", "-o", out],
                      capsys)
    assert rc == 2 and not out.exists()
    assert "two logs are named 'flight'" in err.strip().splitlines()[-1]


def test_flight_log_unit_files_use_the_one_reversible_id_mapping(tmp_path, sim_unit, capsys):
    """'--unit-id "Cube Orange/7"' was written as Cube_Orange_7.parquet (not reversible:
    'Cube Orange_7' would be the same file)."""
    from thermocal.acquisition.samples import read_samples
    from thermocal.acquisition.sim.fc_logs import write_ulog

    write_ulog(tmp_path / "f.ulg", sim_unit[0].iloc[:3000])
    rc, o, err = _cli(["ingest", tmp_path / "f.ulg", "--unit-id", "Cube Orange/7",
                       "-o", tmp_path / "in"], capsys)
    assert rc == 0, err
    f, = (tmp_path / "in" / "f").glob("*.parquet")
    assert f.name == "Cube%20Orange%2F7.parquet"
    assert read_samples(f)["unit_id"].iloc[0] == "Cube Orange/7"


def test_an_interrupted_flight_log_ingest_leaves_no_folder(tmp_path, sim_unit, monkeypatch):
    """Ctrl-C while a flight log's tables were written left -o/<log>/ with some tables and
    no ingest.json: a folder that looks like a recording."""
    from thermocal.acquisition import logs
    from thermocal.acquisition.sim.fc_logs import write_ulog

    write_ulog(tmp_path / "f.ulg", sim_unit[0].iloc[:3000])

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(logs, "write_json_atomic", interrupted)
    with pytest.raises(KeyboardInterrupt):
        logs.ingest_flight_log(tmp_path / "f.ulg", tmp_path / "in")
    assert list((tmp_path / "in").iterdir()) == []


def test_a_time_column_named_in_ms_needs_time_unit(sweep, tmp_path, capsys):
    """'time_ms: time_s' (the mapping the look-alike message suggested) without time_unit
    read a 5 Hz recording's milliseconds as seconds (0.005 Hz passes as plausible only
    below 0.01 Hz; a 10-100 Hz logger in ms is not caught at all) and fitted a different
    thermal lag with exit 0."""
    d = sweep[["time_s", "unit_id", "temp_c", "gyro_x", "gyro_y", "gyro_z"]].copy()
    d["time_s"] = np.round(d["time_s"] * 1000).astype(int)
    d = d.rename(columns={"time_s": "time_ms", "temp_c": "temp"})
    f = tmp_path / "ms.csv"
    d.to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "x.json"], capsys)
    assert rc == 2 and "time_ms: time_s}' and 'time_unit: ms'" in err
    sensor = tmp_path / "s.yaml"
    sensor.write_text("columns: {time_ms: time_s, temp: temp_c}\n")
    rc, out, err = _cli(["fit", f, "--sensor", sensor, "-o", tmp_path / "x.json"], capsys)
    assert rc == 2 and not (tmp_path / "x.json").exists()
    line, = err.strip().splitlines()
    assert "s.yaml: 'columns.time_ms'" in line and "time_unit: ms" in line
    sensor.write_text("columns: {time_ms: time_s, temp: temp_c}\ntime_unit: ms\n")
    rc, out, err = _cli(["fit", f, "--sensor", sensor, "-o", tmp_path / "x.json"], capsys)
    assert rc == 0, err


def test_apply_refuses_samples_read_unlike_the_fit(real_data, tmp_path, capsys):
    """'fit mag_out.txt --sensor s.yaml' (0.15 µT/LSB) then 'apply cal mag_out.txt' without
    the --sensor wrote a 'calibrated' field of ~360 µT (counts × the µT matrix), exit 0."""
    mag = real_data / "mag_counts" / "mag_out.txt"
    s = tmp_path / "s.yaml"
    s.write_text("scale: {mag: 0.15 uT/LSB}\n")
    cal = tmp_path / "cal.json"
    assert _cli(["fit", mag, "--sensor", s, "-o", cal], capsys)[0] in (0, 4)
    rc, out, err = _cli(["apply", cal, mag, "-o", tmp_path / "a.parquet"], capsys)
    assert rc == 2 and not (tmp_path / "a.parquet").exists()
    line = err.strip().splitlines()[-1]
    assert "mag" in line and "0.15" in line and "--sensor" in line and "s.yaml" in line, line
    rc, out, err = _cli(["apply", cal, mag, "--sensor", s, "-o", tmp_path / "a.parquet"], capsys)
    assert rc == 0, err
    b = pd.read_parquet(tmp_path / "a.parquet")[["mag_x", "mag_y", "mag_z"]].to_numpy()
    assert 15 < np.median(np.linalg.norm(b, axis=1)) < 80      # µT, not counts
    ingested = tmp_path / "raw"                 # ingested with it: the scale travels along
    assert _cli(["ingest", mag, "--sensor", s, "-o", ingested], capsys)[0] == 0
    rec, = ingested.glob("*/*.parquet")
    rc, out, err = _cli(["apply", cal, rec, "-o", tmp_path / "b.parquet"], capsys)
    assert rc == 0, err


def test_api_sensor_as_a_mapping(real_data):
    """thermocal.read_samples(path, sensor={...}) said the file was 'corrupt or truncated'
    ('dict' object has no attribute 'columns')."""
    import thermocal

    mag = real_data / "mag_counts" / "mag_out.txt"
    s = thermocal.read_samples(mag, sensor={"scale": {"mag": "unknown"}})
    assert len(s) == 347
    cal = thermocal.fit(mag, sensor={"scale": {"mag": "unknown"}})
    assert cal.sensors == ["mag"]
    with pytest.raises(ValueError, match="sensor: .*'scale.mag' unit 'furlong'"):
        thermocal.read_samples(mag, sensor={"scale": {"mag": "1 furlong/LSB"}})
    with pytest.raises(ValueError, match="sensor: give a sensor-description YAML path"):
        thermocal.read_samples(mag, sensor=3)


def test_an_output_folder_that_cannot_be_written_says_what_to_do(sweep, tmp_path, capsys,
                                                                 monkeypatch):
    """EPERM (a read-only or foreign-owned mount) printed 'error: out: Operation not
    permitted' with nothing to do."""
    import errno

    from thermocal.pipeline import commands

    def refuse(path):
        raise PermissionError(errno.EPERM, "Operation not permitted", str(path))
    monkeypatch.setattr(commands, "check_writable", refuse)
    f = tmp_path / "rec.csv"
    sweep.to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "ro" / "x.json"], capsys)
    assert rc == 2
    assert err.strip() == (f"error: {tmp_path / 'ro' / 'x.json'}: Operation not permitted; "
                           "check its permissions or choose a writable folder")


def test_a_column_named_twice_is_named(sweep, tmp_path, capsys):
    """Two 'temp_c' columns (a logger's board and chip temperature) were reported as
    'cannot read as csv (Duplicate names are not allowed.); the file is corrupt'."""
    f = tmp_path / "dup.csv"
    d = sweep.copy()
    d.insert(3, "temp_c ", d["temp_c"] + 1.0)          # 'temp_c' again once stripped
    d.to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "x.json"], capsys)
    assert rc == 2
    line, = err.strip().splitlines()
    assert "column 'temp_c' appears twice in the header (columns 3 and 4)" in line


def test_ingest_a_maker_csv_with_its_sensor_description(sweep, tmp_path, capsys):
    """'ingest counts.csv --sensor s.yaml' (the documented way to make a samples folder
    that fit/calibrate read without --sensor) took the maker CSV for a python-can CAN log:
    'not a python-can CSV log (header 'time_ms,ax,…')'; 'fit' read the same file."""
    d = sweep.copy()
    maker = pd.DataFrame({"time_ms": np.round(d["time_s"] * 1000).astype(int),
                          **{n: np.round(d[f"accel_{a}"] / 9.80665 * 16384).astype(int)
                             for n, a in (("ax", "x"), ("ay", "y"), ("az", "z"))},
                          **{n: np.round(d[f"mag_{a}"] / 0.15).astype(int)
                             for n, a in (("mx", "x"), ("my", "y"), ("mz", "z"))},
                          "temp": d["temp_c"]})
    f = tmp_path / "board7.csv"
    maker.to_csv(f, index=False)
    s = tmp_path / "s.yaml"
    s.write_text("unit_id: BOARD 7\ncolumns: {time_ms: time_s, ax: accel_x, ay: accel_y, "
                 "az: accel_z, mx: mag_x, my: mag_y, mz: mag_z, temp: temp_c}\ntime_unit: ms\n"
                 "scale: {accel: 1/16384 g/LSB, mag: 0.15 uT/LSB}\n")
    raw = tmp_path / "raw"
    rc, out, err = _cli(["ingest", f, "--sensor", s, "-o", raw], capsys)
    assert rc == 0, err
    rec, = (raw / "board7").glob("*.parquet")
    assert rec.name == "BOARD%207.parquet"
    rc, out, err = _cli(["fit", rec, "-o", tmp_path / "a.json"], capsys)
    rc2, out2, err2 = _cli(["fit", f, "--sensor", s, "-o", tmp_path / "b.json"], capsys)
    assert (rc, rc2) == (0, 0), (err, err2)
    a, b = (pd.read_json(tmp_path / n, typ="series") for n in ("a.json", "b.json"))
    np.testing.assert_allclose(a["mag"]["matrix"], b["mag"]["matrix"], rtol=1e-12)


def test_fit_refuses_a_samples_file_name_for_the_calibration(sweep, tmp_path, capsys):
    """'fit rec.csv -o calibrated.parquet' wrote JSON into a .parquet file (which calibrate
    then reads as a corrupt recording)."""
    f = tmp_path / "rec.csv"
    sweep.to_csv(f, index=False)
    rc, out, err = _cli(["fit", f, "-o", tmp_path / "calibrated.parquet"], capsys)
    assert rc == 2 and not (tmp_path / "calibrated.parquet").exists()
    assert "calibrated.json" in err and "thermocal apply" in err


def test_report_unit_reads_the_recordings_as_the_fit_did(real_data, tmp_path, capsys):
    """'report unit cal.json mag_out.txt' of a fit made with --sensor (0.15 µT/LSB) plotted
    the raw counts against the µT calibration (report unit had no --sensor), exit 0."""
    mag = real_data / "mag_counts" / "mag_out.txt"
    s = tmp_path / "s.yaml"
    s.write_text("scale: {mag: 0.15 uT/LSB}\n")
    cal = tmp_path / "cal.json"
    assert _cli(["fit", mag, "--sensor", s, "-o", cal], capsys)[0] in (0, 4)
    rc, out, err = _cli(["report", "unit", cal, mag, "-o", tmp_path / "r.html"], capsys)
    assert rc == 2 and not (tmp_path / "r.html").exists()
    assert "pass the fit's --sensor FILE" in err
    rc, out, err = _cli(["report", "unit", cal, mag, "--sensor", s, "-o", tmp_path / "r.html"],
                        capsys)
    assert rc == 0, err


def test_calibrate_of_outside_formats_points_to_ingest(real_data, sweep, tmp_path, capsys):
    """calibrate of a folder of SAP6 *.json shots said only 'no recordings (*.parquet, *.csv)',
    and of a maker CSV 'pass --sensor FILE', an option calibrate does not take."""
    import shutil

    raw = tmp_path / "raw"
    (raw / "sap6").mkdir(parents=True)
    for p in sorted((real_data / "cave_survey_mag_grav" / "SAP6").glob("*.json"))[:2]:
        shutil.copy(p, raw / "sap6" / p.name)
    rc, out, err = _cli(["calibrate", raw, "-o", tmp_path / "out"], capsys)
    assert rc == 2 and not (tmp_path / "out").exists()
    line, = err.strip().splitlines()
    assert "no recordings" in line and "*.json" in line and "thermocal ingest" in line

    raw2 = tmp_path / "raw2"
    (raw2 / "M1").mkdir(parents=True)
    cols = {"accel_x": "ax", "accel_y": "ay", "accel_z": "az", "gyro_x": "gx",
            "gyro_y": "gy", "gyro_z": "gz"}
    sweep[["time_s", *cols]].rename(columns=cols).to_csv(raw2 / "M1" / "maker.csv", index=False)
    rc, out, err = _cli(["calibrate", raw2, "-o", tmp_path / "out2"], capsys)
    assert rc != 0
    msg = [ln for ln in (out + err).splitlines() if "maker.csv" in ln]
    assert msg and all("thermocal ingest FILE --sensor" in ln for ln in msg), err


SIX_POSITION_SENSOR = ("columns: {acc_x: accel_x, acc_y: accel_y, acc_z: accel_z, "
                       "gyr_x: gyro_x, gyr_y: gyro_y, gyr_z: gyro_z}\n"
                       "scale: {gyro: 1 deg/s/LSB}\nrate_hz: 204.8\n")


def test_real_six_position_session_gets_a_fleet_report_with_its_verdict(real_data, tmp_path,
                                                                          capsys):
    """The real six-position session (no temperature: a constant gyro model), ingested as
    the field-calibration page says and calibrated: the fleet report was not rendered
    ('list index out of range', printed twice: gyro tempco/residual taken from a model that
    has neither), and once rendered it said 'Failed units (0)' while the summary said
    0 of 1 pass (the fleet report judged by the fit's QC, not by the run's acceptance)."""
    sensor = tmp_path / "six.yaml"
    sensor.write_text(SIX_POSITION_SENSOR)
    rec = real_data / "imu_six_position" / "session.csv"
    rc, out, err = _cli(["ingest", rec, "--sensor", sensor, "-o", tmp_path / "raw"], capsys)
    assert rc == 0, err
    rc, out, err = _cli(["calibrate", tmp_path / "raw", "-o", tmp_path / "out"], capsys)
    assert "fleet report" not in err.lower(), err
    assert "FAIL: unit session: temperature span 0.0" in out
    html = (tmp_path / "out" / "fleet_report.html").read_text(encoding="utf-8")
    assert "Failed units (1)" in html and "min_temp_span_c" in html
    assert "Fleet report failed" not in html
    # the calibration file itself passes the fit's QC: `report fleet` of it renders
    cal = tmp_path / "out" / "cal" / "session.json"
    rc, out, err = _cli(["report", "fleet", cal, "-o", tmp_path / "f.html"], capsys)
    assert rc == 0 and "1 units" in out, err
    # adding the run's calibration file to the store the stage filled replaced the
    # stage's row: the FAIL verdict became the fit's PASS, the run name and recording
    # time were lost (drift and 'latest' then ordered it by fitting time)
    from thermocal.pipeline.fleet import FleetStore

    store = FleetStore(tmp_path / "out" / "fleet")
    before = store.read(exclude=("calibration_json",))
    rc, out, err = _cli(["fleet", "add", store.root, cal], capsys)
    assert rc == 0 and "1 already stored" in out and "--metrics" in out, out
    after = store.read(exclude=("calibration_json",))
    pd.testing.assert_frame_equal(before, after)
    assert not after["pass"].iloc[0] and after["run_name"].iloc[0] == "session"


def test_the_instruments_own_cfg_is_named_as_no_shot_file(real_data, tmp_path, capsys):
    """SAP6/BB.cfg (the instrument's calibration, beside the BB.json shots) given to fit
    said only "not a {mag, grav} shot file ('mag')"."""
    cfg = real_data / "cave_survey_mag_grav" / "SAP6" / "BB.cfg"
    rc, out, err = _cli(["fit", cfg, "-o", tmp_path / "c.json"], capsys)
    line, = err.strip().splitlines()
    assert rc == 2 and "BB.cfg" in line and "no top-level 'mag' list" in line
    assert "units, calib" in line and "shot file" in line
    assert not (tmp_path / "c.json").exists()


def test_study_of_recordings_without_gyro_is_a_clean_error(real_data, sweep, tmp_path, capsys,
                                                           caplog):
    """`study --samples` of the real SAP6 shots (accel + mag, no temperature) or of a swept
    accel + mag recording was an internal KeyError (exit 3) naming pandas' index."""
    from thermocal.acquisition.samples import write_samples

    bb = real_data / "cave_survey_mag_grav" / "SAP6" / "BB.json"
    assert _cli(["ingest", bb, "-o", tmp_path / "raw"], capsys)[0] == 0
    rc, out, err = _cli(["study", "--samples", tmp_path / "raw" / "BB" / "BB.parquet"], capsys)
    assert rc == 2 and "internal error" not in err and "0 swept units" in err, err
    assert "unit BB skipped" in caplog.text and "no temp_c column" in caplog.text
    caplog.clear()
    no_gyro = sweep.drop(columns=["gyro_x", "gyro_y", "gyro_z"])
    f = write_samples(no_gyro, tmp_path / "nogyro.parquet")
    rc, out, err = _cli(["study", "--samples", f], capsys)
    assert rc == 2 and "internal error" not in err and "0 swept units" in err, err
    assert "no gyro columns (gyro_x/y/z)" in caplog.text


def test_an_empty_unit_id_for_a_real_px4_log_is_refused(real_data, tmp_path, capsys):
    """`ingest flight.ulg --unit-id ''` (an empty shell variable) silently took the board id."""
    ulg = real_data / "px4_ulog" / "sample_log_small.ulg"
    rc, out, err = _cli(["ingest", ulg, "-o", tmp_path / "o", "--unit-id", ""], capsys)
    line, = err.strip().splitlines()
    assert rc == 2 and line.startswith("error: --unit-id '': empty") and "board id" in line
    assert not (tmp_path / "o").exists()


def test_report_unit_of_another_units_shots_names_the_files(real_data, tmp_path, capsys):
    """`report unit BB-cal CF.json` said 'samples are of unit CF but the calibration is of
    BB' without naming either file."""
    sap = real_data / "cave_survey_mag_grav" / "SAP6"
    cal = tmp_path / "BB.json"
    assert _cli(["fit", sap / "BB.json", "-o", cal], capsys)[0] == 0
    rc, out, err = _cli(["report", "unit", cal, sap / "CF.json", "-o", tmp_path / "r.html"],
                        capsys)
    line = [x for x in err.splitlines() if x.startswith("error:")]
    assert rc == 2 and len(line) == 1 and "CF.json: recordings of unit CF" in line[0]
    assert f"{cal} is the calibration of BB" in line[0] and not (tmp_path / "r.html").exists()


def test_export_says_when_an_autopilot_file_leaves_a_large_heading_error(real_data, tmp_path,
                                                                         capsys):
    """SAP6's magnetometer sits rotated against its accelerometer; PX4's CAL_MAG* cannot
    hold the rotation, so the PX4 file's stated heading error reaches far beyond any use.
    That was only in the file's header; export now says it on the console, once per file."""
    sap = real_data / "cave_survey_mag_grav" / "SAP6"
    cal = tmp_path / "BB.json"
    assert _cli(["fit", sap / "BB.json", "-o", cal], capsys)[0] == 0
    rc, out, err = _cli(["export", cal, "-o", tmp_path / "x", "--no-device-id"], capsys)
    assert rc == 0
    summary = json.loads(next((tmp_path / "x" / "firmware").rglob("export.json")).read_text())
    worst = summary["px4"]["errors"]["mag_heading_max_deg"]
    warned = [x for x in err.splitlines() if "PX4 parameter file" in x]
    assert worst > 30.0 and len(warned) == 1 and f"{worst:.1f}°" in warned[0], err
    assert "rotation into the accelerometer frame" in warned[0]
