"""Fit and apply one simulated unit end to end, scored against the truth."""
import json

import numpy as np
import pytest
import xxhash

from thermocal.acquisition.samples import read_samples, write_samples
from thermocal.acquisition.sim.simulator import true_state
from thermocal.models.calibration import Calibration, apply_calibration, fit_unit
from thermocal.pipeline.cli import main
from thermocal.pipeline.config import load_params
from thermocal.pipeline.scoring import score


@pytest.fixture(scope="module")
def fitted(sim_unit):
    df, truth, vdf, vtruth = sim_unit
    cal = fit_unit(df, load_params(None))
    return cal, vdf, vtruth


def test_heading_and_gyro_improve_tenfold(fitted):
    cal, vdf, vtruth = fitted
    state = true_state(vtruth)
    out, summary = apply_calibration(cal, vdf)
    raw, after = score(vdf, vtruth, state), score(out, vtruth, state)
    assert set(summary["calibrated"]) == {"gyro", "accel", "mag"}
    assert after["heading_rms_deg"] * 10 <= raw["heading_rms_deg"]
    assert after["gyro_rms_dps"] * 10 <= raw["gyro_rms_dps"]
    assert after["heading_rms_deg"] < 1.5


def test_calibrated_field_magnitude_and_gravity(fitted):
    cal, vdf, vtruth = fitted
    out, _ = apply_calibration(cal, vdf)
    state = true_state(vtruth)
    st = ~state["moving"]
    b = np.linalg.norm(out[["mag_x", "mag_y", "mag_z"]].to_numpy()[st], axis=1)
    g = np.linalg.norm(out[["accel_x", "accel_y", "accel_z"]].to_numpy()[st], axis=1)
    assert np.median(b) == pytest.approx(cal.mag.field_ut, rel=0.01)
    assert np.std(b) < 0.02 * np.median(b)
    assert np.median(g) == pytest.approx(9.80665, rel=0.005)


def test_calibration_roundtrips_through_json(fitted):
    cal, vdf, _ = fitted
    text = json.dumps(cal.to_dict(), allow_nan=False)
    back = Calibration.from_dict(json.loads(text))
    a, _ = apply_calibration(cal, vdf)
    b, _ = apply_calibration(back, vdf)
    cols = [c for c in a.columns if c.startswith(("gyro_", "accel_", "mag_"))]
    assert np.allclose(a[cols].to_numpy(), b[cols].to_numpy(), rtol=0, atol=1e-12)
    assert back.to_dict()["format"] == "thermocal.calibration"


def test_cli_fit_apply_end_to_end(sim_unit, tmp_path, capsys):
    df, truth, vdf, vtruth = sim_unit
    sweep = write_samples(df, tmp_path / "sweep.parquet")
    val = write_samples(vdf, tmp_path / "val.parquet")
    cal_path = tmp_path / "cal.json"
    assert main(["fit", str(sweep), "-o", str(cal_path)]) == 0
    data = json.loads(cal_path.read_text())
    assert data["version"] == 1 and data["units"]["gyro"] == "rad/s"
    prov = data["provenance"]
    assert prov["inputs"] == [{"path": str(sweep), "digest": "xxh3_128:"
                               + xxhash.xxh3_128(sweep.read_bytes()).hexdigest()}]
    assert prov["software_version"] and prov["created_utc"]
    assert "fit" in prov["params"]
    out_path = tmp_path / "out.parquet"
    assert main(["apply", str(cal_path), str(val), "-o", str(out_path)]) == 0
    out = read_samples(out_path)
    assert list(out.columns[:12]) == list(vdf.columns[:12])
    assert "temp_extrapolated" in out
    assert score(out, vtruth)["heading_rms_deg"] < 1.5


def test_apply_passes_through_uncovered_sensor_with_warning(sim_unit, tmp_path, capsys):
    df, _, vdf, _ = sim_unit
    no_gyro = df.drop(columns=["gyro_x", "gyro_y", "gyro_z"])
    sweep = write_samples(no_gyro, tmp_path / "sweep.parquet")
    cal_path = tmp_path / "cal.json"
    assert main(["fit", str(sweep), "-o", str(cal_path)]) == 0
    val = write_samples(vdf, tmp_path / "val.parquet")
    capsys.readouterr()
    assert main(["apply", str(cal_path), str(val), "-o", str(tmp_path / "o.parquet")]) == 0
    err = capsys.readouterr().err
    assert "no gyro calibration" in err
    out = read_samples(tmp_path / "o.parquet")
    assert np.array_equal(out["gyro_x"].to_numpy(), vdf["gyro_x"].to_numpy())


def test_apply_clamps_outside_validity_range(fitted):
    cal, vdf, _ = fitted
    hot = vdf.assign(temp_c=vdf["temp_c"] + 200.0)
    out, summary = apply_calibration(cal, hot)
    assert summary["n_extrapolated"] == len(hot)
    assert out["temp_extrapolated"].all()


def test_apply_rejects_other_unit_and_bad_calibration(sim_unit, tmp_path, capsys):
    df, _, _, _ = sim_unit
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    s = write_samples(df.assign(unit_id="OTHER"), tmp_path / "s.parquet")
    assert main(["apply", str(bad), str(s), "-o", str(tmp_path / "o.parquet")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"format": "something else"}))
    assert main(["apply", str(wrong), str(s), "-o", str(tmp_path / "o.parquet")]) == 2
    assert "not a thermocal calibration" in capsys.readouterr().err
    assert not (tmp_path / "o.parquet").exists()


def test_without_temperature_constant_models(sim_unit):
    df, _, vdf, vtruth = sim_unit
    cal = fit_unit(df.drop(columns=["temp_c", "chamber_c"]).iloc[:60000], load_params(None))
    assert cal.gyro.model.order == 0 and cal.temp_range_c is None
    out, summary = apply_calibration(cal, vdf.drop(columns=["temp_c"]))
    assert "n_extrapolated" not in summary
    raw, after = score(vdf, vtruth), score(out, vtruth)
    assert after["heading_rms_deg"] < raw["heading_rms_deg"] / 3


def test_mounting_rotates_outputs_into_device_axes(fitted, sim_unit):
    cal, vdf, _ = fitted
    body, _ = apply_calibration(cal, vdf)
    mounted = Calibration.from_dict({**cal.to_dict(), "mounting": "down=-x,forward=+y"})
    dev, _ = apply_calibration(mounted, vdf)
    # device up (z) is body +x, device forward (y) is body +y, right = forward × up = -z
    assert np.allclose(dev["accel_z"], body["accel_x"])
    assert np.allclose(dev["mag_y"], body["mag_y"])
    assert np.allclose(dev["gyro_x"], -body["gyro_z"])


def test_sensor_qc_failure_fails_the_unit_with_reason():
    from thermocal.acquisition.sim.simulator import simulate_unit

    # a field of 400 µT is outside the accepted Earth-field range: the magnetic check fails
    df, _ = simulate_unit({"duration_s": 900.0, "field": {"total_ut": 400.0, "dip_deg": 60.0}},
                          seed=11)
    cal = fit_unit(df, load_params(None))
    assert cal.mag.qc["pass"] is False
    assert cal.qc["pass"] is False
    assert any(r.startswith("mag: ") for r in cal.qc["reasons"])


def test_mag_matrix_standard_errors_match_run_to_run_scatter():
    """The stated σ of the (|det A| = 1) matrix entries agrees with repeat runs of one unit."""
    from thermocal.acquisition.sim.simulator import simulate_unit

    params = load_params(None)
    mats, sig = [], []
    for run in range(6):
        df, _ = simulate_unit({"duration_s": 900.0}, seed=9, run=run)
        d = fit_unit(df, params).mag.to_dict()
        mats.append(np.ravel(d["matrix"]))
        sig.append([d["stats"]["param_std"][f"A{i}{j}"] for i in range(3) for j in range(3)])
    ratio = np.median(np.std(mats, axis=0, ddof=1)) / np.median(sig)
    assert 0.4 < ratio < 2.5, ratio


def test_still_unit_gets_thermal_models_and_a_clear_mag_reason():
    from thermocal.acquisition.sim.simulator import simulate_unit

    df, _ = simulate_unit({"duration_s": 1200.0, "motion": {"mode": "still"}}, seed=10)
    cal = fit_unit(df, load_params(None))
    assert cal.gyro is not None and cal.accel is not None and cal.mag is None
    assert cal.qc["pass"] is False
    assert "held one orientation" in cal.qc["not_calibrated"]["mag"]
    assert any(r.startswith("mag: not calibrated") for r in cal.qc["reasons"])
    out, summary = apply_calibration(cal, df)
    assert summary["passed_through"] == ["mag"]
    # a thermal-only characterisation asks for no magnetometer: the unit passes
    params = load_params(None)
    params["mag"]["method"] = "none"
    cal = fit_unit(df, params)
    assert cal.mag is None and cal.qc["pass"] and "not_calibrated" not in cal.qc
