"""Field calibration: outside formats, sensor descriptions, plausibility on reading,
magnetometer-only fits, the World Magnetic Model and the bad-input cases (issue 16, 11.7)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition.samples import SampleError, read_samples, write_samples
from thermocal.acquisition.sensor import load_sensor, parse_scale, parse_sensor
from thermocal.models import FitError
from thermocal.models.magnetic import fit_ellipsoid_dls, fit_magnetic
from thermocal.pipeline.cli import main

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
MAG_COUNTS = REAL / "mag_counts" / "mag_out.txt"
SAP6 = REAL / "cave_survey_mag_grav" / "SAP6"


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _sphere_points(n=400, seed=0, F=48.0):
    """Raw mag points of a unit with hard + soft iron (µT), directions all over the sphere."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    S = np.array([[1.08, 0.04, -0.02], [0.04, 0.95, 0.03], [-0.02, 0.03, 1.0]])
    return F * u @ S.T + np.array([12.0, -7.0, 20.0]) + rng.normal(0, 0.2, (n, 3))


def _spread(b):
    F = np.linalg.norm(b, axis=1)
    return float(F.std() / F.mean())


# ----------------------------------------------------------------------------- sensor file
def test_scale_parsing():
    assert parse_scale("0.15 uT/LSB", "mag") == pytest.approx(0.15)
    assert parse_scale("1/16384 g/LSB", "accel") == pytest.approx(9.80665 / 16384)
    assert parse_scale("1/16.4 deg/s/LSB", "gyro") == pytest.approx(math.pi / 180 / 16.4)
    assert parse_scale(0.1, "mag") == 0.1
    assert parse_scale("unknown", "mag") == "unknown"
    with pytest.raises(SampleError, match="scale.accel.*unknown is only allowed for mag"):
        parse_scale("unknown", "accel")
    with pytest.raises(SampleError, match="unit 'furlong'"):
        parse_scale("3 furlong/LSB", "mag")


def test_sensor_description_errors_name_the_key(tmp_path):
    with pytest.raises(SampleError, match="'columns.mx' maps to 'magx'"):
        parse_sensor({"columns": {"mx": "magx"}}, "s.yaml")
    with pytest.raises(SampleError, match="'rate' is not a sensor description key"):
        parse_sensor({"rate": 10}, "s.yaml")
    with pytest.raises(SampleError, match="axis_map"):
        parse_sensor({"axis_map": "+X+X-Z"}, "s.yaml")
    p = tmp_path / "s.yaml"
    p.write_text("columns: {mx: mag_x\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_sensor(p)


def test_maker_columns_counts_and_rate_through_sensor(tmp_path):
    m = _sphere_points(300)
    counts = np.round(m / 0.15).astype(int)
    df = pd.DataFrame({"MagX": counts[:, 0], "MagY": counts[:, 1], "MagZ": counts[:, 2],
                       "degC_x100": np.full(300, 2150)})
    f = tmp_path / "board.csv"
    df.to_csv(f, index=False)
    with pytest.raises(SampleError, match=r"MagX, MagY, MagZ look like sensor columns.*"
                       r"columns: \{MagX: mag_x, MagY: mag_y, MagZ: mag_z\}"):
        read_samples(f)
    sd = tmp_path / "sensor.yaml"
    sd.write_text("unit_id: BOARD-7\ncolumns: {MagX: mag_x, MagY: mag_y, MagZ: mag_z, "
                  "degC_x100: temp_c}\nscale:\n  mag: 0.15 uT/LSB\n  temp: {scale: 0.01}\n"
                  "rate_hz: 25\n")
    out = read_samples(f, sensor=load_sensor(sd))
    assert out["unit_id"].iloc[0] == "BOARD-7"
    np.testing.assert_allclose(out["mag_x"], counts[:, 0] * 0.15)
    np.testing.assert_allclose(out["temp_c"], 21.5)
    np.testing.assert_allclose(np.diff(out["time_s"]), 0.04)
    assert out.attrs["thermocal.sensor"]["time_base"] == "fixed rate 25 Hz"


# ----------------------------------------------------------------------------- plausibility (11.7)
def _contract(n=200, **over):
    rng = np.random.default_rng(1)
    d = {"time_s": np.arange(n) * 0.02, "unit_id": "U1", "temp_c": np.full(n, 25.0),
         "mag_x": rng.normal(20, 1, n), "mag_y": rng.normal(0, 1, n), "mag_z": rng.normal(-40, 1, n)}
    d.update(over)
    return pd.DataFrame(d)


@pytest.mark.parametrize("temp,match", [(298.15, "kelvin: subtract 273.15"),
                                        (-150.0, "raw sensor counts.*scale.temp"), (390.0, "kelvin")])
def test_temperature_in_kelvin_is_refused(tmp_path, temp, match):
    f = tmp_path / "k.csv"
    _contract(temp_c=np.full(200, temp)).to_csv(f, index=False)
    with pytest.raises(SampleError, match=f"temp_c.*outside -100..200 °C.*{match}"):
        read_samples(f)


def test_time_in_milliseconds_is_refused(tmp_path):
    f = tmp_path / "ms.csv"
    _contract(time_s=np.arange(200) * 200.0).to_csv(f, index=False)   # 5 Hz written in ms
    with pytest.raises(SampleError, match="time_s.*looks like milliseconds.*divide by 1000"):
        read_samples(f)
    f2 = tmp_path / "fast.csv"
    _contract(time_s=np.arange(200) * 1e-6).to_csv(f2, index=False)
    with pytest.raises(SampleError, match="above 10000 Hz"):
        read_samples(f2)


def test_accel_named_ax_is_an_error_listing_the_mapping(tmp_path):
    # the original failure: ax/ay/az silently ignored ("sensors gyro, mag, PASS")
    df = _contract()
    df["ax"], df["ay"], df["az"] = 0.0, 0.0, 9.81
    f = tmp_path / "ax.csv"
    df.to_csv(f, index=False)
    with pytest.raises(SampleError, match=r"columns: \{ax: accel_x, ay: accel_y, az: accel_z\}"):
        read_samples(f)


def test_real_six_position_columns_are_named(real_data):
    with pytest.raises(SampleError, match=r"acc_x: accel_x.*gyr_x: gyro_x"):
        read_samples(real_data / "imu_six_position" / "session.csv")


def test_inf_is_treated_like_nan_with_column_and_count(tmp_path):
    df = _contract()
    df.loc[[5, 9], "mag_y"] = np.inf
    df.loc[7, "temp_c"] = -np.inf
    f = tmp_path / "inf.parquet"
    write_samples(df, f)
    with pytest.raises(SampleError, match=r"3 rows have NaN or inf \(first at row 5, column "
                       r"'mag_y'\) \(inf: 2 rows in 'mag_y', 1 rows in 'temp_c'\)"):
        read_samples(f)
    assert len(read_samples(f, drop_nan=True)) == 197


# ----------------------------------------------------------------------------- formats
def test_magneto_text_with_tabs_and_header(tmp_path):
    m = _sphere_points(200)
    f = tmp_path / "magneto.txt"
    f.write_text("x\ty\tz\n" + "".join(f"{a:.3f}\t{b:.3f}\t{c:.3f}\n" for a, b, c in m))
    df = read_samples(f)
    assert df.attrs["thermocal.sensor"]["format"] == "xyz"
    np.testing.assert_allclose(df[["mag_x", "mag_y", "mag_z"]].to_numpy(), m, atol=1e-3)


def test_imu_csv_header_and_headerless(tmp_path):
    m = _sphere_points(120)
    a = np.tile([0.0, 0.0, 16384.0], (120, 1))
    f1 = tmp_path / "ahrs.csv"
    f1.write_text("ax,ay,az,mx,my,mz\n" + "".join(
        f"{int(x)},{int(y)},{int(z)},{p:.1f},{q:.1f},{r:.1f}\n" for (x, y, z), (p, q, r)
        in zip(a, m)))
    f2 = tmp_path / "ahrs_raw.csv"
    f2.write_text("".join(f"{int(x)}, {int(y)}, {int(z)}, {p:.1f}, {q:.1f}, {r:.1f}\n"
                          for (x, y, z), (p, q, r) in zip(a, m)))
    sd = tmp_path / "s.yaml"
    sd.write_text("scale: {accel: 1/16384 g/LSB}\n")
    for f in (f1, f2):
        df = read_samples(f, sensor=load_sensor(sd))
        assert df.attrs["thermocal.sensor"]["format"] == "imu-csv"
        np.testing.assert_allclose(df["accel_z"], 9.80665)
        np.testing.assert_allclose(df["mag_x"], m[:, 0], atol=0.05)


def test_motioncal_raw_lines(tmp_path):
    # exactly what Adafruit's imucal sketch prints: accel*8192/9.8, gyro(dps)*16, mag(µT)*10
    m = _sphere_points(150)
    lines = ["Adafruit SensorLab - IMU Calibration!", "Cal1:0.000,0.000,0.000,0.000,0.000,0.000"
             ",0.000,0.000,0.000,50.000"]
    for p in m:
        lines.append("Raw:{},{},{},{},{},{},{},{},{}".format(
            0, 0, int(9.81 * 8192 / 9.8), 16, -32, 0, *(int(v * 10) for v in p)))
    lines.insert(40, "Raw:12,34")                         # a line cut short on the serial port
    f = tmp_path / "motioncal.log"
    f.write_text("\r\n".join(lines) + "\r\n")
    df = read_samples(f)
    info = df.attrs["thermocal.sensor"]
    assert info["format"] == "motioncal" and len(df) == 150
    assert any("1 'Raw' lines are incomplete" in n for n in info["notes"])
    np.testing.assert_allclose(df["accel_z"], 9.81, atol=0.002)
    np.testing.assert_allclose(df["gyro_x"], math.radians(1.0))
    np.testing.assert_allclose(df["mag_x"], np.trunc(m[:, 0] * 10) / 10)


@pytest.mark.skipif(not SAP6.exists(), reason="SAP6 real data not present")
def test_sap6_through_the_cli_keeps_its_results(tmp_path, capsys):
    from bench.bench_magnetic import _grav_to_accel, _spreads
    d = json.loads((SAP6 / "BB.json").read_text())
    mag, acc = np.asarray(d["mag"]), _grav_to_accel(np.asarray(d["grav"]))
    ref = fit_magnetic(mag, None, acc, None, method="auto")
    rc, out, err = _cli(["fit", SAP6 / "BB.json", "-o", tmp_path / "bb.json"], capsys)
    assert rc in (0, 4), err      # 4: calibration written, acceptance failed
    cal = json.loads((tmp_path / "bb.json").read_text())
    assert cal["mag"]["method"] == "accel_dot" and cal["mag"]["axis_map"] == ref.axis_map
    assert abs(cal["mag"]["dip_deg"] - ref.dip_deg) < 0.05
    assert cal["mag"]["stats"]["selection"]["kind"] == "static shots"
    from thermocal.models.magnetic import MagCalibration
    mb = MagCalibration.from_dict(cal["mag"]).correct(mag)
    f_cli, d_cli = _spreads(mb, acc)
    f_ref, d_ref = _spreads(ref.correct(mag), acc)
    assert d_cli <= d_ref * 1.001 + 1e-9 and f_cli <= f_ref * 1.001 + 1e-9


# ----------------------------------------------------------------------------- mag only
@pytest.mark.skipif(not MAG_COUNTS.exists(), reason="mag_counts real data not present")
def test_mag_counts_cli_reaches_li_griffiths(tmp_path, capsys):
    sd = tmp_path / "counts.yaml"
    sd.write_text("unit_id: ellipsoid-fit-board\nscale: {mag: unknown}\n")
    rc, out, err = _cli(["fit", MAG_COUNTS, "--sensor", sd, "-o", tmp_path / "c.json",
                         "--field-ut", "50"], capsys)
    assert rc in (0, 4), err      # 4: calibration written, acceptance failed
    cal = json.loads((tmp_path / "c.json").read_text())
    assert cal["sensors" if "sensors" in cal else "mag"]
    assert cal["mag"]["stats"]["auto"]["chosen"]
    assert any("cannot be checked without an accelerometer" in w
               for w in cal["mag"]["qc"]["warnings"])
    rc, out, err = _cli(["apply", tmp_path / "c.json", MAG_COUNTS, "--sensor", sd, "-o",
                         tmp_path / "c.parquet"], capsys)
    assert rc == 0, err
    b = pd.read_parquet(tmp_path / "c.parquet")[["mag_x", "mag_y", "mag_z"]].to_numpy()
    m = np.loadtxt(MAG_COUNTS)
    c0, T = fit_ellipsoid_dls(m)
    assert _spread(b) <= _spread((m - c0) @ T.T)
    assert abs(np.linalg.norm(b, axis=1).mean() - 50.0) < 0.5


def test_mag_only_auto_prefers_hard_iron_for_a_pure_offset():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    m = 45.0 * u + [5.0, -3.0, 9.0] + rng.normal(0, 0.3, (300, 3))
    cal = fit_magnetic(m)
    assert cal.method == "hard_iron", cal.stats["auto"]
    cal2 = fit_magnetic(_sphere_points(300))
    assert cal2.method in ("iterative9", "ellipsoid_dls"), cal2.stats["auto"]
    assert cal2.qc["pass"], cal2.qc["reasons"]


def test_outliers_rejected_in_mag_only_fit():
    m = _sphere_points(400)
    m[::40] += 30.0                                   # 10 disturbed readings
    cal = fit_magnetic(m, method="iterative9")
    assert cal.stats["n_rejected"] >= 10
    assert cal.qc["pass"], cal.qc["reasons"]


# ----------------------------------------------------------------------------- expected field
def test_world_magnetic_model_values():
    from thermocal.models.earth_field import expected_field, parse_site
    f = expected_field(parse_site("51.48,0.0,40"), "2026-06-01")        # Greenwich
    assert 48.5 < f["field_ut"] < 50.0 and 66.0 < f["dip_deg"] < 67.5
    assert f["model"] == "WMM-2025" and f["package"].startswith("pygeomag")
    s = expected_field(parse_site("47.6205,-122.3493"), 2025.25)      # pygeomag's own example
    assert abs(s["declination_deg"] - 15.0656) < 1e-3
    south = expected_field(parse_site("-33.9,151.2"), 2026.0)          # Sydney: dip up
    assert south["dip_deg"] < -60
    with pytest.raises(ValueError, match="--site"):
        parse_site("north")


def test_field_far_from_expected_fails_qc_naming_both():
    m = _sphere_points(300, F=48.0)
    cal = fit_magnetic(m, expected_field={"field_ut": 30.0, "source": "given"})
    assert not cal.qc["pass"]
    r = [x for x in cal.qc["reasons"] if "expected" in x][0]
    assert "field found 48" in r and "expected 30 µT" in r and "move away from iron" in r
    assert cal.field_ut == 30.0
    ok = fit_magnetic(m, expected_field={"field_ut": 48.5, "source": "WMM"})
    assert ok.qc["pass"] and ok.qc["checks"]["field_vs_expected"]["pass"]


def test_cli_site_records_model_in_calibration(tmp_path, capsys):
    f = tmp_path / "pts.txt"
    np.savetxt(f, _sphere_points(300, F=49.2), fmt="%.3f")
    rc, out, err = _cli(["fit", f, "--site", "51.48,0.0,40", "--date", "2026-06-01", "-o",
                         tmp_path / "c.json"], capsys)
    assert rc == 0, err
    cal = json.loads((tmp_path / "c.json").read_text())
    ef = cal["provenance"]["expected_field"]
    assert ef["model"] == "WMM-2025" and ef["site"]["lat_deg"] == 51.48
    assert ef["date_source"] == "--date"
    assert cal["mag"]["field_ut"] == pytest.approx(ef["field_ut"])
    rc, out, err = _cli(["fit", f, "--site", "51.48", "-o", tmp_path / "d.json"], capsys)
    assert rc == 2 and "--site 51.48" in err and not (tmp_path / "d.json").exists()


# ----------------------------------------------------------------------------- bad input
def test_points_in_one_plane_name_the_normal():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 200)
    m = np.column_stack([40 * np.cos(a), 40 * np.sin(a), np.full(200, -20.0)])
    with pytest.raises(FitError, match=r"plane normal \[0\.0, 0\.0, -?1\.0\].*turn the unit about "
                       "another axis"):
        fit_magnetic(m, method="iterative9")


def test_fewer_than_ten_points():
    with pytest.raises(FitError, match="only 6 usable points.*need ≥ 10"):
        fit_magnetic(_sphere_points(6), method="hard_iron")


def test_clipped_axis_fails_qc():
    m = _sphere_points(400)
    full = np.percentile(m[:, 2], 85)
    m[:, 2] = np.minimum(m[:, 2], full)               # the z axis stuck at full scale
    cal = fit_magnetic(m, method="iterative9")
    assert not cal.qc["pass"]
    assert any("mag axis z clipped" in r and "lower the gain" in r for r in cal.qc["reasons"])


def test_poor_coverage_names_the_fraction():
    rng = np.random.default_rng(2)
    u = rng.normal(size=(300, 3)) * [0.3, 0.3, 0.0] + [0.0, 0.0, 1.0]    # a cap about +z
    u /= np.linalg.norm(u, axis=1)[:, None]
    cal = fit_magnetic(45 * u + 3, method="hard_iron")
    assert not cal.qc["pass"]
    assert any("coverage fraction" in r and "turn the unit" in r for r in cal.qc["reasons"])


# ----------------------------------------------------------------------------- hand-turned
def _hand(seed=0, **over):
    from thermocal.acquisition.sim.simulator import DEFAULT_CONFIG, HAND_PRESET, merge_config
    cfg = merge_config(DEFAULT_CONFIG, HAND_PRESET)
    cfg.update(over)
    from thermocal.acquisition.sim.simulator import simulate_unit
    return simulate_unit(cfg, seed=seed)


def test_hand_motion_is_continuous_turning_with_pauses():
    from thermocal.acquisition.sim.simulator import true_state
    df, truth = _hand(1, duration_s=100.0, rate_hz=50.0)
    st = true_state(truth)
    w = np.linalg.norm(st["omega"], axis=1)
    assert len(df) == 5000 and df["temp_c"].std() < 0.2      # no temperature sweep
    moving = st["moving"]
    assert 0.6 < moving.mean() < 0.98                           # turning, with pauses
    assert np.median(w[~moving]) < 0.5                          # pauses: tremor only
    assert 0.4 < np.percentile(w[moving], 10) and np.percentile(w, 95) < 3.6
    tilt = np.degrees(np.arccos(np.clip(st["rot"].as_matrix()[:, 2, 2], -1, 1)))
    assert tilt.max() > 150                                    # all round the sphere


def test_hand_counts_and_mag_axes():
    df, truth = _hand(2, sensors=["accel", "mag"], mag_axes="+X-Y-Z",
                      counts={"mag_ut_per_lsb": 0.15, "accel_g_per_lsb": 1 / 16384,
                              "mag_full_scale_lsb": 32752, "accel_full_scale_lsb": 32767})
    assert "gyro_x" not in df.columns and df["mag_x"].dtype.kind == "i"
    assert abs(np.median(np.linalg.norm(df[["accel_x", "accel_y", "accel_z"]], axis=1))
               - 16384) < 400
    assert truth["errors"]["mag"]["axes"] == "+X-Y-Z"


def test_hand_turned_fit_finds_the_ak09916_mapping_through_the_cli(tmp_path, capsys):
    rc, out, err = _cli(["simulate", "--motion", "hand", "--sensors", "accel,mag",
                         "--mag-axes", "+X-Y-Z", "--units", "1", "--seed", "5", "-o",
                         tmp_path / "raw"], capsys)
    assert rc == 0, err
    rec = tmp_path / "raw" / "SIM0001" / "sweep.parquet"
    assert len(pd.read_parquet(rec)) == 300
    rc, out, err = _cli(["fit", rec, "-o", tmp_path / "c.json"], capsys)
    assert rc == 0, err
    mag = json.loads((tmp_path / "c.json").read_text())["mag"]
    assert mag["method"] == "accel_dot" and mag["axis_map"] == "+X-Y-Z"
    sel = mag["stats"]["selection"]
    assert sel["kind"] == "quasi-static samples" and 50 < sel["n_kept"] <= 300
    assert mag["stats"]["dip_std_deg"] < 4.0 and abs(mag["dip_deg"] - 60.0) < 2.0


def test_hand_counts_through_the_cli_with_the_written_sensor_file(tmp_path, capsys):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("counts: {mag_ut_per_lsb: 0.15, accel_g_per_lsb: 6.103515625e-05, "
                   "gyro_dps_per_lsb: 0.00763358778, mag_full_scale_lsb: 32752}\n")
    rc, out, err = _cli(["simulate", "--motion", "hand", "--mag-axes", "+X-Y-Z", "--units", "1",
                         "--config", cfg, "-o", tmp_path / "raw"], capsys)
    assert rc == 0, err
    u = tmp_path / "raw" / "SIM0001"
    rc, out, err = _cli(["fit", u / "sweep.parquet", "-o", tmp_path / "c.json"], capsys)
    assert rc == 2 and "median |a| = 1.6" in err
    rc, out, err = _cli(["fit", u / "sweep.parquet", "--sensor", u / "sweep.sensor.yaml",
                         "--field-ut", "50", "--dip-deg", "60", "-o", tmp_path / "c.json"], capsys)
    assert rc == 0, err
    cal = json.loads((tmp_path / "c.json").read_text())
    assert cal["mag"]["axis_map"] == "+X-Y-Z"
    assert cal["mag"]["qc"]["checks"]["dip_vs_expected"]["pass"]
    assert any("gyro: not calibrated" in w for w in cal["qc"]["warnings"])


# ----------------------------------------------------------------------------- time alignment
def test_slow_mag_is_interpolated_to_each_imu_sample_during_a_turn():
    from thermocal.acquisition.can_codec import messages_to_arrays
    from thermocal.acquisition.recorder import SampleAssembler
    from thermocal.acquisition.samples import SENSORS
    from thermocal.acquisition.sim.can_node import encode_frames
    from thermocal.acquisition.can_codec import CanCodec

    src, _ = _hand(4, duration_s=3.0, rate_hz=200.0, sensors=["gyro", "accel", "mag"],
                   noise={"gyro_rads": 0.002, "accel_ms2": 0.02, "mag_ut": 0.0})
    src = src.drop(columns=["chamber_c"])
    msgs, units = encode_frames({"U1": src}, rates={"mag_hz": 20, "temp_hz": 10})
    asm = SampleAssembler(CanCodec(), units)
    parts = []
    for i in range(0, len(msgs), 97):                  # incremental, as the recorder does
        asm.feed(messages_to_arrays(msgs[i:i + 97]))
        parts.append(asm.emit())
    parts.append(asm.emit(final=True))
    out = pd.concat([p for p in parts if p is not None], ignore_index=True)
    ref = src.set_index(np.round(src["time_s"], 6)).loc[np.round(out["time_s"], 6)]
    truth = ref[SENSORS["mag"]].to_numpy()
    got = out[SENSORS["mag"]].to_numpy()
    inner = out["mag_held_s"].to_numpy() == 0.0
    assert inner.mean() > 0.95                         # all but the tail are interpolated
    t_frame = np.round(out["time_s"] - out["mag_age_s"], 6)   # holding the last frame
    held_val = src.set_index(np.round(src["time_s"], 6)).loc[t_frame, SENSORS["mag"]].to_numpy()
    e_int = np.sqrt(np.mean((got[inner] - truth[inner]) ** 2))
    e_hold = np.sqrt(np.mean((held_val[inner] - truth[inner]) ** 2))
    assert e_int < 0.25 * e_hold, (e_int, e_hold)
    timing = asm.units[0].summary()["slow_channel_timing"]["mag"]
    assert timing["interpolated"] + timing["held"] == len(out)
    assert abs(timing["interpolated"] - int(inner.sum())) <= 1    # a row at a frame's own time
    assert 0 < timing["max_held_s"] <= 0.05 + 1e-6


@pytest.mark.skipif(not MAG_COUNTS.exists(), reason="mag_counts real data not present")
def test_ingest_reads_outside_formats_and_keeps_the_sensor_story(tmp_path, capsys):
    sd = tmp_path / "counts.yaml"
    sd.write_text("unit_id: board-1\nscale: {mag: unknown}\nrate_hz: 20\n")
    rc, out, err = _cli(["ingest", MAG_COUNTS, "--sensor", sd, "-o", tmp_path / "raw"], capsys)
    assert rc == 0, err
    assert "xyz, 347 rows, unit board-1" in out
    rec = tmp_path / "raw" / "mag_out" / "board-1.parquet"
    rep = json.loads((tmp_path / "raw" / "mag_out" / "ingest.json").read_text())
    assert rep["format"] == "xyz" and rep["reader"]["time_base"] == "fixed rate 20 Hz"
    df = read_samples(rec)
    assert df.attrs["thermocal.sensor"]["scale"]["mag"] == "unknown"
    rc, out, err = _cli(["fit", rec, "-o", tmp_path / "c.json"], capsys)   # no --sensor needed
    assert rc in (0, 4), err
    cal = json.loads((tmp_path / "c.json").read_text())
    assert cal["mag"]["stats"]["raw_unit"] == "counts"
    rc, out, err = _cli(["ingest", MAG_COUNTS, "--sensor", sd, "-o", tmp_path / "raw"], capsys)
    assert rc == 2 and "already exists" in err


@pytest.mark.skipif(not MAG_COUNTS.exists(), reason="mag_counts real data not present")
def test_calibrate_report_and_export_of_a_magnetometer_only_recording(tmp_path, capsys):
    sd = tmp_path / "counts.yaml"
    sd.write_text("scale: {mag: unknown}\n")
    assert _cli(["ingest", MAG_COUNTS, "--sensor", sd, "-o", tmp_path / "raw"], capsys)[0] == 0
    rc, out, err = _cli(["calibrate", tmp_path / "raw", "-o", tmp_path / "out"], capsys)
    assert (tmp_path / "out" / "cal" / "mag_out.json").exists(), out + err
    html = (tmp_path / "out" / "reports" / "mag_out.html").read_text()
    assert "Direction coverage" in html and "Points, field and checks" in html
    assert "Cannot be checked:</b> magnetometer only: the dip angle" in html
    assert list((tmp_path / "out" / "tables").glob("**/*")), "no tables exported"


def test_ingested_samples_state_the_slow_channel_timing(tmp_path, capsys):
    import can
    from thermocal.acquisition.samples import read_source
    from thermocal.acquisition.sim.can_node import encode_frames

    src, _ = _hand(6, duration_s=2.0, rate_hz=200.0, sensors=["gyro", "accel", "mag"])
    msgs, units = encode_frames({"U1": src.drop(columns=["chamber_c"])}, channel=0,
                                rates={"mag_hz": 50, "temp_hz": 10})
    w = can.ASCWriter(tmp_path / "turn.asc")
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    rc, out, err = _cli(["ingest", tmp_path / "turn.asc", "-o", tmp_path / "raw"], capsys)
    assert rc == 0, err
    f = next((tmp_path / "raw" / "turn").glob("*.parquet"))
    t = read_source(f)["slow_channel_timing"]
    assert t["mag"]["interpolated"] > 0.95 * len(pd.read_parquet(f))
    assert 0 <= t["mag"]["max_held_s"] <= 0.02 + 1e-6
    rep = json.loads((tmp_path / "raw" / "turn" / "ingest.json").read_text())
    assert next(iter(rep["units"].values()))["slow_channel_timing"]["mag"] == t["mag"]
