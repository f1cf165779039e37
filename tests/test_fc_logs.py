"""Flight-controller logs: real PX4 logs as they are, simulated sweeps written in the same
layouts through the whole chain (log -> ingest -> fit -> export with ids -> the firmware's
own arithmetic), and the damaged / wrong inputs."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition.logs import (LogError, describe_device_id, log_to_samples,
                                        parse_instances, read_flight_log)
from thermocal.acquisition.samples import read_samples, read_source
from thermocal.acquisition.sim.fc_logs import write_ulog
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models.calibration import apply_calibration
from thermocal.models.heading import tilt_compensated_heading
from thermocal.pipeline import exports
from thermocal.pipeline.cli import main

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "px4_ulog"
if not REAL.exists():
    REAL = Path("/work/shared/data/real/px4_ulog")
SMALL = REAL / "sample_log_small.ulg"
TAGGED = REAL / "sample_logging_tagged_and_default_params.ulg"
SWEEP = {"duration_s": 3000.0, "rate_hz": 10.0}     # a 50-minute thermal sweep


# ============================================================================ real logs
def test_real_px4_log_read_as_it_is():
    log = read_flight_log(SMALL)
    assert log.autopilot == "PX4" and log.firmware["px4_version"] == "v1.11.2-dev"
    assert log.firmware["ver_hw"] == "CUBEPILOT_CUBEORANGE"
    assert [s.instance for s in log.streams["accel"]] == [0, 1, 2]
    assert [s.device_id for s in log.streams["gyro"]] == [2424842, 3670050, 2621474]
    assert [s.device_id for s in log.streams["mag"]] == [589858, 592905]
    assert not log.streams["mag"][0].has_temperature          # mag temperature is NaN
    assert 39 < np.nanmean(log.streams["gyro"][0].temp_c) < 42
    assert log.params["CAL_GYRO0_ID"] == 2424842 and log.params["SENS_BOARD_ROT"] == 4
    assert log.params["CAL_MAG0_ROT"] == -1 and "TC_G_ENABLE" in log.params
    assert log.complete and any("dropout" in w for w in log.warnings)
    assert describe_device_id(2424842).startswith("SPI")
    df, meta = log_to_samples(log, {"mag": 1})
    assert meta["device_ids"] == {"gyro": 2424842, "accel": 2424842, "mag": 592905}
    assert meta["temperature"]["temp_c_from"] == "gyro"
    assert any("mag" in n and "NaN" in n for n in meta["temperature"]["notes"])
    assert any("instances 0" in w and "took instance 0" in w for w in meta["warnings"])
    # gauss -> µT: sensor_mag x of instance 1 is 0.426 G (mag on its own time base)
    assert log.streams["mag"][1].xyz[0, 0] == pytest.approx(42.62049, rel=1e-6)
    df, meta = log_to_samples(log, {"mag": 1}, time_base="mag")
    assert set(df["mag_x"]) <= set(log.streams["mag"][1].xyz[:, 0])   # as logged
    assert "interpolated onto the mag timestamps" in meta["time_alignment"]["sensors"]["gyro"]


def test_real_tagged_log_newer_layout():
    log = read_flight_log(TAGGED)
    assert log.firmware["px4_version"].startswith("v1.13")
    assert len(log.streams["gyro"]) == 3 and len(log.streams["mag"]) == 2
    assert "vehicle_angular_velocity" in log.topics and "sensor_gyro" in log.topics
    assert log.params["CAL_ACC0_ID"] == 1310988
    df, meta = log_to_samples(log, parse_instances("accel=2,gyro=2,mag=1"))
    assert meta["device_ids"] == {"gyro": 1311004, "accel": 1311004, "mag": 197644}
    assert len(df) >= 10


def test_ingest_cli_on_real_log(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["ingest", str(SMALL), "-o", str(out), "--instance",
                 "accel=0,gyro=0,mag=1"]) == 0
    files = list((out / "sample_log_small").glob("*.parquet"))
    assert len(files) == 1
    src = read_source(files[0])
    assert src["device_ids"]["mag"] == 592905 and src["firmware"]["ver_hw"]
    assert src["params"]["CAL_MAG1_ID"] == 592905
    df = read_samples(files[0])
    assert {"temp_gyro_c", "mag_x"} <= set(df.columns)
    report = json.loads((out / "sample_log_small" / "ingest.json").read_text())
    assert set(report["available"]) == {"gyro", "accel", "mag"}
    captured = capsys.readouterr()
    assert "temp_c from sensor_gyro[0]" in captured.out
    assert "mag: sensor_mag[1] has no temperature" in captured.err
    # a wrong instance: one line naming what the log has
    assert main(["ingest", str(SMALL), "-o", str(out), "--instance", "mag=4"]) == 2
    assert "no mag instance 4; the log has 0 (id 589858" in capsys.readouterr().err


# ============================================================================ bad input
def _sim(tmp_path, **kw):
    df, truth = simulate_unit({"unit_id": "FC-1", "duration_s": 120.0, "rate_hz": 50.0},
                              seed=3)
    return df, write_ulog(tmp_path / "sim.ulg", df, **kw)


def test_truncated_ulog_keeps_what_is_readable(tmp_path):
    df, p = _sim(tmp_path, truncate_bytes=17)
    log = read_flight_log(p)
    assert not log.complete and "truncated" in log.reason
    assert log.stopped_at.startswith("byte ") and "log time 119.9" in log.stopped_at
    s, _ = log_to_samples(log)
    assert len(s) >= len(df) - 2


def test_corrupt_bytes_fall_back_to_pyulog_resync(tmp_path):
    df, p = _sim(tmp_path)
    raw = bytearray(p.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 40] = b"\xff" * 40
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(bytes(raw))
    log = read_flight_log(bad)
    s, _ = log_to_samples(log)
    assert 0.4 * len(df) < len(s) <= len(df)


def test_no_imu_topics_lists_what_is_there(tmp_path):
    df, p = _sim(tmp_path)
    only_baro = df[["time_s", "temp_c"]]
    # a log with only the gyro is fine; one without any sensor_* topic names what it has
    with pytest.raises(LogError, match="no IMU or magnetometer data; the log has"):
        from thermocal.acquisition.logs import FlightLog, choose_streams
        choose_streams(FlightLog(str(p), "ulog", "PX4", {}, {}, {}, ["battery_status",
                                                                    "sensor_baro"]), None)
    assert len(only_baro)


def test_not_a_ulog_and_empty(tmp_path):
    f = tmp_path / "x.ulg"
    f.write_bytes(b"hello world, not a log at all")
    with pytest.raises(LogError, match="not a ULog file"):
        read_flight_log(f)
    f.write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        read_flight_log(f)


def test_only_corrected_topics_refused_unless_told(tmp_path):
    from pyulog import ULog
    u = ULog(str(TAGGED))
    keep = [d for d in u.data_list if d.name not in ("sensor_gyro", "sensor_accel", "sensor_mag")]
    u._data_list = keep
    p = tmp_path / "corrected.ulg"
    u.write_ulog(str(p))
    with pytest.raises(LogError, match="only corrected topics.*--allow-corrected"):
        read_flight_log(p)
    log = read_flight_log(p, allow_corrected=True)
    assert log.streams["gyro"][0].corrected
    assert any("CORRECTED" in w for w in log.warnings)


def test_device_id_change_is_two_boards(tmp_path):
    df, _ = _sim(tmp_path)
    a = write_ulog(tmp_path / "a.ulg", df.iloc[: len(df) // 2])
    # the second half from another board: new ids, same topic instances
    from pyulog import ULog
    ua = ULog(str(a))
    b = write_ulog(tmp_path / "b.ulg", df.iloc[len(df) // 2:],
                   device_ids={"gyro": 1, "accel": 1, "mag": 2})
    ub = ULog(str(b))
    for da in ua.data_list:
        db = next(d for d in ub.data_list if d.name == da.name and d.multi_id == da.multi_id)
        for k in da.data:
            da.data[k] = np.concatenate([da.data[k], db.data[k]])
    mixed = tmp_path / "mixed.ulg"
    ua.write_ulog(str(mixed))
    with pytest.raises(LogError, match="changes device_id from 2424842 to 1 at log time "
                                       "60.0.*mixes two boards"):
        read_flight_log(mixed)


# ============================================================================ the whole chain
def _px4_firmware(params: dict, sensor: str, device_id: int, raw, temp_c):
    """PX4's arithmetic, re-implemented from the sources (v1.15):
    TemperatureCompensation::calc_thermal_offsets_3D (clamp to TMIN/TMAX, cubic in
    T - TREF) for the TC_<X>n slot whose _ID matches the sensor's device_id (no match: no
    thermal offset), then sensor_calibration Gyroscope::Correct (x - thermal - offset),
    Accelerometer::Correct ((x - thermal - offset) * scale), Magnetometer::Correct
    (scale matrix * (x - offset), in gauss), board rotation identity."""
    tc, cal = {"gyro": ("G", "GYRO"), "accel": ("A", "ACC"), "mag": ("M", "MAG")}[sensor]
    x = np.asarray(raw, np.float32).astype(np.float64)
    if sensor == "mag":
        x = x / 100.0
    off_t = np.zeros_like(x)
    slot = next((i for i in range(4) if params.get(f"TC_{tc}{i}_ID") == device_id), None)
    if params.get(f"TC_{tc}_ENABLE") == 1 and slot is not None:
        p = lambda n: np.float32(params[f"TC_{tc}{slot}_{n}"])  # noqa: E731
        T = np.clip(np.asarray(temp_c, np.float32), p("TMIN"), p("TMAX"))
        dT = (T - p("TREF")).astype(np.float32)
        for ax in range(3):
            off_t[:, ax] = (p(f"X0_{ax}") + p(f"X1_{ax}") * dT + p(f"X2_{ax}") * dT ** 2
                            + p(f"X3_{ax}") * dT ** 3)
    c = next(i for i in range(4) if params.get(f"CAL_{cal}{i}_ID") == device_id)
    v = lambda n: np.array([params.get(f"CAL_{cal}{c}_{a}{n}", 0.0) for a in "XYZ"])  # noqa
    if sensor == "gyro":
        return x - off_t - v("OFF")
    if sensor == "accel":
        return (x - off_t - v("OFF")) * v("SCALE")
    s, o = v("SCALE"), [params[f"CAL_MAG{c}_{a}ODIAG"] for a in "XYZ"]
    S = np.array([[s[0], o[0], o[1]], [o[0], s[1], o[2]], [o[1], o[2], s[2]]])
    return ((x - off_t) - v("OFF")) @ S.T * 100.0


def _ardupilot_firmware(params: dict, imu: int, sensor: str, raw, temp_c):
    """ArduPilot's arithmetic from the sources (4.1+): AP_InertialSensor_TCal::correct_sensor
    (T and CALTEMP clamped to TMIN/TMAX, v -= poly(T - 35) - poly(Tcal - 35), the
    polynomial without constant, coefficients / 1e6), then the backend's
    _rotate_and_correct_*: accel (v - INS_ACCOFFS) * INS_ACCSCAL, gyro v - INS_GYROFFS."""
    key, name = ("GYR", "GYR") if sensor == "gyro" else ("ACC", "ACC")
    sfx = "" if imu == 1 else str(imu)
    x = np.asarray(raw, np.float32).astype(np.float64)
    tmin, tmax = params[f"INS_TCAL{imu}_TMIN"], params[f"INS_TCAL{imu}_TMAX"]
    T = np.clip(np.asarray(temp_c, float), tmin, tmax)
    tcal = np.clip(params[f"INS_{name}{imu}_CALTEMP"], tmin, tmax)
    c = np.array([[params[f"INS_TCAL{imu}_{key}{k}_{a}"] for k in (1, 2, 3)]
                  for a in "XYZ"], np.float32).astype(float) * 1e-6

    def poly(u):
        u = np.asarray(u, float)[:, None] if np.ndim(u) else np.full((len(x), 1), u)
        return (c[:, 0] + (c[:, 1] + c[:, 2] * u) * u) * u
    v = x - poly(T - 35.0) + poly(tcal - 35.0)
    off = np.array([params[f"INS_{name}{sfx}OFFS_{a}"] for a in "XYZ"])
    if sensor == "gyro":
        return v - off
    return (v - off) * np.array([params[f"INS_ACC{sfx}SCAL_{a}"] for a in "XYZ"])


def _stated(text: str) -> dict:
    line = next(li for li in text.splitlines() if li.startswith("# Error of this file"))
    return json.loads(line.split(": ", 1)[1])


def _check_imu(tmp, err: dict, firmware, unit="FCU-7"):
    """The firmware's gyro/accel output against ``thermocal apply`` on the ingested raw
    samples, within the errors the file states; returns (samples, T, ours)."""
    from thermocal.pipeline.commands import load_calibration
    c = load_calibration(tmp / "cal.json")
    s = read_samples(tmp / "in" / "sweep" / f"{unit}.parquet")
    T = s["temp_c"].to_numpy()
    ours, _ = apply_calibration(c, s)
    for sensor, key in (("gyro", "gyro_max_rads"), ("accel", "accel_max_ms2")):
        cols = [f"{sensor}_{a}" for a in "xyz"]
        d = firmware(sensor, s[cols].to_numpy(), T) - ours[cols].to_numpy()
        worst = np.max(np.abs(d)) if sensor == "gyro" else np.max(np.linalg.norm(d, axis=1))
        assert worst <= err[key] * 1.001 + 2e-6, (sensor, worst, err[key])
    return s, T, ours


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """A 50-minute sweep as a ULog -> ingest -> fit -> export; and the same samples as
    Parquet -> fit."""
    tmp = tmp_path_factory.mktemp("chain")
    df, truth = simulate_unit({"unit_id": "FCU-7", **SWEEP}, seed=21)
    ids = {"gyro": 2490378, "accel": 2490378, "mag": 461834}
    write_ulog(tmp / "sweep.ulg", df, device_ids=ids, params={"SENS_BOARD_ROT": 0,
               "CAL_GYRO0_ID": 2490378, "CAL_ACC0_ID": 2490378, "CAL_MAG0_ID": 461834})
    assert main(["ingest", str(tmp / "sweep.ulg"), "-o", str(tmp / "in"),
                 "--unit-id", "FCU-7"]) == 0
    samples = tmp / "in" / "sweep" / "FCU-7.parquet"
    assert main(["fit", str(samples), "-o", str(tmp / "cal.json")]) == 0
    assert main(["export", str(tmp / "cal.json"), "-o", str(tmp / "exp")]) == 0
    # the same samples, float32 as the log holds them, as Parquet
    ref = df.copy()
    for c in [c for c in ref.columns if c[:4] in ("gyro", "acce", "mag_")]:
        ref[c] = ref[c].astype(np.float32).astype(float)
    ref["temp_c"] = ref["temp_c"].astype(np.float32).astype(float)
    from thermocal.acquisition.samples import write_samples
    write_samples(ref.drop(columns=["chamber_c"]), tmp / "ref.parquet")
    assert main(["fit", str(tmp / "ref.parquet"), "-o", str(tmp / "ref.json")]) == 0
    return tmp, ids, df


def _same_fit(tmp, rtol, atol_gyro, atol_accel, atol_mag) -> dict:
    """The calibration from the log (cal.json) against the one from Parquet (ref.json)."""
    a = json.loads((tmp / "cal.json").read_text())
    b = json.loads((tmp / "ref.json").read_text())
    np.testing.assert_allclose(a["gyro"]["model"]["coeffs"], b["gyro"]["model"]["coeffs"],
                               rtol=rtol, atol=atol_gyro)
    np.testing.assert_allclose(a["accel"]["bias_coeffs"], b["accel"]["bias_coeffs"],
                               rtol=rtol, atol=atol_accel)
    np.testing.assert_allclose(a["mag"]["matrix"], b["mag"]["matrix"], rtol=rtol, atol=atol_mag)
    return a, b


def test_ulog_sweep_fits_like_the_same_samples_as_parquet(chain):
    tmp, ids, _ = chain
    a, b = _same_fit(tmp, 1e-6, 1e-12, 1e-10, 1e-9)
    assert a["provenance"]["source"]["device_ids"] == ids
    assert "source" not in b["provenance"]


def test_px4_export_ids_and_firmware_round_trip(chain):
    tmp, ids, df = chain
    text = (tmp / "exp" / "firmware" / "FCU-7" / "FCU-7.px4.params").read_text()
    p = exports.parse_px4_params(text)
    assert p["TC_G0_ID"] == ids["gyro"] and p["TC_A0_ID"] == ids["accel"]
    assert p["TC_M0_ID"] == ids["mag"] and p["CAL_MAG0_ID"] == ids["mag"]
    assert p["CAL_GYRO0_ID"] == ids["gyro"] and p["CAL_ACC0_ID"] == ids["accel"]
    assert p["CAL_MAG0_ROT"] == -1                      # internal magnetometer
    assert "PX4 v1.15 or later" in text and "device ids unknown" not in text
    err = _stated(text)
    s, T, ours = _check_imu(tmp, err, lambda sensor, raw, T: _px4_firmware(
        p, sensor, ids[sensor], raw, T))
    fw_mag = _px4_firmware(p, "mag", ids["mag"], s[["mag_x", "mag_y", "mag_z"]].to_numpy(), T)
    acc = ours[["accel_x", "accel_y", "accel_z"]].to_numpy()
    h_fw = tilt_compensated_heading(acc, fw_mag)
    h_us = tilt_compensated_heading(acc, ours[["mag_x", "mag_y", "mag_z"]].to_numpy())
    dh = np.abs((h_fw - h_us + 180) % 360 - 180)
    assert np.max(dh) <= err["mag_heading_max_deg"] * 1.01 + 1e-3
    # a wrong device id: PX4 applies no thermal correction at all
    wrong = _px4_firmware({**p, "TC_G0_ID": 0}, "gyro", ids["gyro"],
                          s[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(), T)
    assert np.max(np.abs(wrong - ours[["gyro_x", "gyro_y", "gyro_z"]].to_numpy())) > 1e-3


def test_ardupilot_export_ids_and_firmware_round_trip(chain):
    tmp, ids, _ = chain
    text = (tmp / "exp" / "firmware" / "FCU-7" / "FCU-7.ardupilot.parm").read_text()
    # PX4 ids are never written as ArduPilot ids (device types are numbered differently)
    assert "INS_GYR_ID=2490378" not in text
    assert "PX4 ids from PX4 log sweep.ulg are not valid here; give --device-id" in text
    assert "35 degC reference" in text
    p = exports.parse_ardupilot_parm(text)
    err = _stated(text)
    _check_imu(tmp, err, lambda sensor, raw, T: _ardupilot_firmware(p, 1, sensor, raw, T))
    assert err["gyro_max_rads"] > 1e-6        # the early clamp of the shared TMIN/TMAX


def test_export_device_id_option_and_mixing(chain, tmp_path, capsys):
    tmp, ids, _ = chain
    assert main(["export", str(tmp / "ref.json"), "-o", str(tmp_path / "a")]) == 2
    assert "--device-id" in capsys.readouterr().err
    assert main(["export", str(tmp / "ref.json"), "-o", str(tmp_path / "a"), "--device-id",
                 "gyro=0x26000a,accel=0x26000a,mag=461834"]) == 0
    p = exports.parse_px4_params((tmp_path / "a" / "firmware" / "FCU-7" /
                                  "FCU-7.px4.params").read_text())
    assert p["TC_G0_ID"] == 0x26000A and p["TC_M0_ID"] == 461834
    assert main(["export", str(tmp / "ref.json"), "-o", str(tmp_path / "b"),
                 "--no-device-id"]) == 0
    text = (tmp_path / "b" / "firmware" / "FCU-7" / "FCU-7.px4.params").read_text()
    assert sum("will apply NONE" in li for li in text.splitlines()) == 1
    # gyro and accel from different IMUs cannot share one INS_TCALn
    cal = json.loads((tmp / "cal.json").read_text())
    cal["provenance"]["source"]["instances"] = {"gyro": 0, "accel": 1, "mag": 0}
    (tmp_path / "mixed.json").write_text(json.dumps(cal))
    assert main(["export", str(tmp_path / "mixed.json"), "-o", str(tmp_path / "c")]) == 2
    assert "different IMUs" in capsys.readouterr().err


def test_fit_refuses_mixed_sensors_and_corrected(chain, tmp_path, capsys):
    tmp, ids, df = chain
    other = write_ulog(tmp_path / "other.ulg", df.iloc[:3000], device_ids={"gyro": 5})
    assert main(["ingest", str(other), "-o", str(tmp_path / "o"), "--unit-id", "FCU-7"]) == 0
    a = tmp / "in" / "sweep" / "FCU-7.parquet"
    b = tmp_path / "o" / "other" / "FCU-7.parquet"
    capsys.readouterr()
    assert main(["fit", str(a), str(b), "-o", str(tmp_path / "x.json")]) == 2
    assert "different sensors" in capsys.readouterr().err
    from thermocal.acquisition.samples import write_samples
    meta = read_source(a)
    meta["corrected"] = ["gyro", "accel"]
    write_samples(read_samples(a), tmp_path / "corr.parquet", metadata=meta)
    assert main(["fit", str(tmp_path / "corr.parquet"), "-o", str(tmp_path / "y.json")]) == 2
    assert "already corrected" in capsys.readouterr().err


# ============================================================================ ArduPilot DataFlash
AP_ACTIVE = {   # an INS_TCAL1 calibration already active while logging, plus offsets/scale
    "INS_TCAL1_ENABLE": 1, "INS_TCAL1_TMIN": 0.0, "INS_TCAL1_TMAX": 45.0,
    "INS_TCAL1_GYR1_X": 400.0, "INS_TCAL1_GYR2_Y": -12.0, "INS_TCAL1_ACC1_Z": 2000.0,
    "INS_TCAL1_ACC3_X": 0.5, "INS_GYR1_CALTEMP": 28.0, "INS_ACC1_CALTEMP": 28.0,
    "INS_GYROFFS_X": 0.012, "INS_ACCOFFS_Z": 0.21, "INS_ACCSCAL_X": 1.01,
    "COMPASS_OFS_X": -123.0, "COMPASS_OFS_Z": 45.0}


def test_dataflash_undoes_active_corrections(tmp_path):
    from thermocal.acquisition.sim.fc_logs import write_dataflash
    df, _ = simulate_unit({"unit_id": "AP-1", "duration_s": 300.0, "rate_hz": 50.0}, seed=4)
    p = write_dataflash(tmp_path / "ap.bin", df, params=AP_ACTIVE)
    log = read_flight_log(p)
    assert log.autopilot == "ArduPilot" and log.firmware["version"].startswith("ArduCopter V4.5")
    assert log.board == "004500233130510B39393233" and log.complete
    assert log.params["INS_TCAL1_ENABLE"] == 1 and log.params["INS_GYR_ID"] == 2752522
    assert any("INS_TCAL1 (active" in w and "tempcal_IMU.py" in w for w in log.warnings)
    s, meta = log_to_samples(log)
    assert meta["device_ids"] == {"gyro": 2752522, "accel": 2752522, "mag": 658953}
    n = len(s)
    for c, tol in (("gyro_x", 1e-6), ("accel_x", 2e-6), ("accel_z", 2e-6), ("mag_x", 0.051)):
        np.testing.assert_allclose(s[c], df[c].iloc[:n], atol=tol, rtol=0, err_msg=c)
    assert any("MAG" in n_ and "no temperature" in n_ for n_ in meta["temperature"]["notes"])
    # one IMU's gyro and accel share their note: said once, not once per sensor
    undone = [w for w in meta["warnings"] if w.startswith("IMU[0] corrections undone")]
    assert len(undone) == 1


def test_dataflash_bad_input(tmp_path):
    from thermocal.acquisition.sim.fc_logs import write_dataflash
    df, _ = simulate_unit({"unit_id": "AP-1", "duration_s": 60.0, "rate_hz": 50.0}, seed=4)
    cut = read_flight_log(write_dataflash(tmp_path / "cut.bin", df, truncate_bytes=7))
    assert not cut.complete and "truncated" in cut.reason and cut.stopped_at.startswith("byte")
    assert len(cut.streams["gyro"][0].time_s) == len(df)      # the cut message is a MAG
    assert len(cut.streams["mag"][0].time_s) == len(df) - 1
    two = write_dataflash(tmp_path / "two.bin", df, parm_changes=[(30.0, "INS_GYR_ID", 99.0)])
    with pytest.raises(LogError, match="device ids change during the log.*INS_GYR_ID"):
        read_flight_log(two)
    moved = read_flight_log(write_dataflash(tmp_path / "m.bin", df,
                                            params={"INS_GYROFFS_X": 0.0},
                                            parm_changes=[(30.0, "INS_GYROFFS_X", 0.5)]))
    assert any("change during the log" in w for w in moved.warnings)
    (tmp_path / "x.bin").write_bytes(b"\x00" * 100)
    with pytest.raises(LogError, match="not a DataFlash log"):
        read_flight_log(tmp_path / "x.bin")
    from thermocal.acquisition.sim.fc_logs import _df_dtype
    one_row = _df_dtype("IMU").itemsize + _df_dtype("MAG").itemsize
    only = write_dataflash(tmp_path / "noimu.bin", df.iloc[:1], truncate_bytes=one_row)
    with pytest.raises(LogError, match="no IMU or MAG messages; the log has FMT, .*MSG, PARM"):
        read_flight_log(only)


@pytest.fixture(scope="module")
def ap_chain(tmp_path_factory):
    from thermocal.acquisition.sim.fc_logs import write_dataflash
    tmp = tmp_path_factory.mktemp("apchain")
    df, _ = simulate_unit({"unit_id": "APU-3", **SWEEP}, seed=22)
    write_dataflash(tmp / "sweep.bin", df, params=AP_ACTIVE)
    assert main(["ingest", str(tmp / "sweep.bin"), "-o", str(tmp / "in"),
                 "--unit-id", "APU-3"]) == 0
    assert main(["fit", str(tmp / "in" / "sweep" / "APU-3.parquet"), "-o",
                 str(tmp / "cal.json")]) == 0
    assert main(["export", str(tmp / "cal.json"), "-o", str(tmp / "exp")]) == 0
    return tmp, df


def test_dataflash_sweep_fits_like_parquet(ap_chain):
    tmp, df = ap_chain
    from thermocal.acquisition.samples import write_samples
    ref = df.drop(columns=["chamber_c"]).copy()
    for c in [c for c in ref.columns if c[:4] in ("gyro", "acce")] + ["temp_c"]:
        ref[c] = ref[c].astype(np.float32).astype(float)
    for c in ("mag_x", "mag_y", "mag_z"):          # DataFlash MAG is int16 milligauss
        ref[c] = np.round(ref[c] * 10.0) / 10.0
    write_samples(ref, tmp / "ref.parquet")
    assert main(["fit", str(tmp / "ref.parquet"), "-o", str(tmp / "ref.json")]) == 0
    # the undo of INS_TCAL/offsets/scale is float arithmetic on float32 values
    a, _ = _same_fit(tmp, 1e-4, 2e-8, 2e-7, 1e-6)
    assert a["provenance"]["source"]["autopilot"] == "ArduPilot"


def test_dataflash_chain_ardupilot_ids_and_firmware_round_trip(ap_chain):
    tmp, _ = ap_chain
    text = (tmp / "exp" / "firmware" / "APU-3" / "APU-3.ardupilot.parm").read_text()
    assert "INS_GYR_ID=2752522, INS_ACC_ID=2752522, COMPASS_DEV_ID=658953" in text
    p = exports.parse_ardupilot_parm(text)
    err = _stated(text)
    _check_imu(tmp, err, lambda sensor, raw, T: _ardupilot_firmware(p, 1, sensor, raw, T),
               "APU-3")
    # ArduPilot ids are not PX4 ids: the PX4 file of this unit has none
    px4 = (tmp / "exp" / "firmware" / "APU-3" / "APU-3.px4.params").read_text()
    assert "ArduPilot ids from ArduPilot log sweep.bin are not valid here" in px4


def _dfreader_messages(path, types):
    """pymavlink's DFReader on ``path``: {type: [message dicts]} in log order."""
    import contextlib
    import io

    from pymavlink import DFReader
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        r = DFReader.DFReader_binary(str(path), zero_time_base=False)
        out = {t: [] for t in types}
        while True:
            m = r.recv_match(type=list(types))
            if m is None:
                break
            out[m.get_type()].append(m.to_dict())
    return out, sorted(r.name_to_id)


@pytest.mark.parametrize("damage", ["none", "corrupt", "truncated"])
def test_dataflash_walk_gives_what_dfreader_gives(tmp_path, damage):
    """The vectorised DataFlash walk against pymavlink's DFReader on the same file:
    every IMU / MAG field of every message, every PARM and MSG, the message types."""
    from thermocal.acquisition.logs.dataflash import BULK, read_messages
    from thermocal.acquisition.sim.fc_logs import write_dataflash
    df, _ = simulate_unit({"unit_id": "AP-1", "duration_s": 40.0, "rate_hz": 50.0}, seed=5)
    p = write_dataflash(tmp_path / "x.bin", df, params=AP_ACTIVE, mag_every=2,
                        parm_changes=[(20.0, "INS_GYROFFS_X", 0.5)],
                        truncate_bytes=30 if damage == "truncated" else 0)
    if damage == "corrupt":
        raw = bytearray(p.read_bytes())
        raw[len(raw) // 3:len(raw) // 3 + 40] = b"\xa3" * 40      # header-like garbage
        p.write_bytes(bytes(raw))
    ref, names = _dfreader_messages(p, ("IMU", "MAG", "PARM", "MSG"))
    w = read_messages(p)
    assert sorted(f.name for f in w.formats.values()) == names
    for name, cols in BULK.items():
        got = w.bulk(name)
        want = ref[name]
        assert sum(len(c["TimeUS"]) for c in got.values()) == len(want) > 100
        for inst, c in got.items():
            mine = [m for m in want if m["I"] == inst]
            for col in cols:
                if col in c:
                    np.testing.assert_array_equal(c[col], [m[col] for m in mine], err_msg=col)
    for name in ("PARM", "MSG"):
        assert [{k: v for k, v in m.items() if k != "mavpackettype"} for m in ref[name]] == \
            w.parsed[name]
    if damage == "none":
        assert not w.skips and w.cut is None and w.last_end == p.stat().st_size
    elif damage == "corrupt":
        assert len(w.skips) == 1 and w.cut is None
        assert "corrupt" in read_flight_log(p).stopped_at
    else:
        assert w.cut is not None and "truncated" in read_flight_log(p).reason


@pytest.mark.parametrize("kind", ["ulog", "dataflash"])
def test_chunked_ingest_gives_the_whole_table(tmp_path, kind):
    """Written chunk by chunk (here 1000 rows a chunk, the mag interpolated across chunk
    edges, ArduPilot's corrections undone per chunk) the Parquet file holds exactly the
    table built in one piece, one row group per chunk."""
    import pyarrow.parquet as pq

    from thermocal.acquisition.logs import plan_samples, write_samples_chunks
    from thermocal.acquisition.sim.fc_logs import write_dataflash
    df, _ = simulate_unit({"unit_id": "C-1", "duration_s": 120.0, "rate_hz": 50.0}, seed=6)
    p = (write_ulog(tmp_path / "c.ulg", df, mag_every=3) if kind == "ulog" else
         write_dataflash(tmp_path / "c.bin", df, params=AP_ACTIVE, mag_every=3))
    log = read_flight_log(p)
    whole, meta = log_to_samples(log)
    f, rows = write_samples_chunks(plan_samples(log), tmp_path / "c.parquet", rows=1000)
    assert rows == len(whole) and pq.ParquetFile(f).num_row_groups == -(-len(whole) // 1000)
    pd.testing.assert_frame_equal(read_samples(f), whole)
    assert read_source(f) == meta and "interpolated" in meta["time_alignment"]["sensors"]["mag"]


def test_invalid_reading_is_one_line_naming_column_and_time(tmp_path, capsys):
    df, _ = simulate_unit({"unit_id": "N-1", "duration_s": 60.0, "rate_hz": 50.0}, seed=7)
    df.loc[1500, "gyro_y"] = np.nan
    p = write_ulog(tmp_path / "nan.ulg", df)
    assert main(["ingest", str(p), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "column 'gyro_y' has NaN or inf at log time 30.000 s (1 such " \
        "rows between 0.0 and 60.0 s)" in err[0]
    assert not list((tmp_path / "o").rglob("*.parquet"))


@pytest.mark.parametrize("log", [SMALL, TAGGED], ids=["small", "tagged"])
def test_ulog_walk_gives_what_pyulog_gives(log):
    """The reader's own walk of a real log's data section against pyulog's parser: every
    kept field of every sensor topic instance, message for message."""
    from pyulog import ULog

    from thermocal.acquisition.logs import ulog
    wanted = set(ulog.RAW_TOPICS.values()) | set(ulog.CORRECTED_TOPICS)
    got = ulog._read_data(log, ulog._header(log), wanted)
    assert got is not None and got[3]                    # walked, complete
    ref = {(d.name, d.multi_id): d.data for d in ULog(str(log), sorted(wanted)).data_list}
    mine = {(d.name, d.multi_id): d.data for d in got[0]}
    assert set(mine) == set(ref) and len(mine) >= 8
    for key, data in mine.items():
        for name, v in data.items():
            parts = ulog.VECTORS.get(name)
            want = np.stack([ref[key][c] for c in parts], 1) if parts else ref[key][name]
            np.testing.assert_array_equal(v, want, err_msg=f"{key} {name}")


def test_two_ingests_of_one_board_with_other_instances_are_two_units(tmp_path, capsys):
    """Ingesting the same log with instance 0 and then with mag instance 1 (the external
    compass) into one folder keeps both tables, under different unit ids: the board id,
    and the board id with the instances (the second no longer replaces the first)."""
    out = tmp_path / "out"
    assert main(["ingest", str(SMALL), "-o", str(out)]) == 0
    assert main(["ingest", str(SMALL), "-o", str(out), "--instance", "mag=1"]) == 0
    capsys.readouterr()
    files = sorted((out / "sample_log_small").glob("*.parquet"))
    ids = sorted(str(read_samples(f)["unit_id"].iloc[0]) for f in files)
    assert len(files) == 2 and len(set(ids)) == 2, ids
    board = min(ids, key=len)
    assert max(ids, key=len).startswith(board + "-") and ids[1].endswith("m1"), ids
    mags = {str(read_samples(f)["unit_id"].iloc[0]): read_source(f)["device_ids"]["mag"]
            for f in files}
    assert mags[board] != mags[max(ids, key=len)]
