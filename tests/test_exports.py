"""Compensation tables, the reference C implementation and the autopilot parameter files."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models.calibration import Calibration, apply_calibration, fit_unit
from thermocal.pipeline import exports
from thermocal.pipeline.config import load_params

SMALL = {"duration_s": 3000.0, "rate_hz": 10.0}


@pytest.fixture(scope="module")
def cal():
    df, _ = simulate_unit({"unit_id": "EXP-01", **SMALL}, seed=11)
    return fit_unit(df, load_params(None))


@pytest.fixture(scope="module")
def exported(cal, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    summary = exports.export_unit(cal, out, load_params(None))
    return out, summary


def test_form_is_exactly_the_models_correction(cal):
    """y = R (M (x - b(T)) / k(T)) reproduces every model's own correct()."""
    assert max(exports.check_form(cal).values()) < 1e-12
    mounted = Calibration.from_dict({**cal.to_dict(), "mounting": "down=+x,forward=+y"})
    assert max(exports.check_form(mounted).values()) < 1e-12


def test_table_interpolation_error_is_stated_and_met(cal, exported):
    out, summary = exported
    doc = json.loads((out / "tables" / "EXP-01.json").read_text())
    assert doc["format"] == "thermocal.compensation-table"
    for name, t in doc["sensors"].items():
        e = t["interp_error"]
        assert e["met"], name
        assert max(e["bias_max"]) <= e["tolerance"]
        # independent check on a random dense set of temperatures
        form = {**exports.sensor_forms(cal)[name], "sensor": name}
        T = np.random.default_rng(0).uniform(t["t_min_c"], t["t_max_c"], 5000)
        b, k = exports.interp_table(t, T)
        err = np.max(np.abs(b - exports.form_bias(form, T)))
        assert err <= max(e["bias_max"]) * 1.0001 + 1e-15
        assert t["bias_coeffs"] == form["bias_coeffs"]           # coefficients shipped too
    assert summary["interp_error"]["gyro"]["bias_max"] > 0
    csv = exports.read_tables_csv(out / "tables" / "EXP-01.csv")
    assert set(csv["sensor"]) == {"gyro", "accel", "mag"}
    assert {"temp_c", "bias_x", "scale_z"} <= set(csv.columns)
    header = (out / "tables" / "EXP-01.csv").read_text().splitlines()[1]
    assert "linear interpolation error max" in header


def test_tighter_tolerance_refines_the_grid(cal):
    loose = exports.compensation_tables(cal, {"gyro": 1e-3}, max_step_c=5.0)
    tight = exports.compensation_tables(cal, {"gyro": 1e-7}, max_step_c=5.0)
    assert tight["sensors"]["gyro"]["grid"]["step_c"] < loose["sensors"]["gyro"]["grid"]["step_c"]
    assert max(tight["sensors"]["gyro"]["interp_error"]["bias_max"]) <= 1e-7


def _run_c(exe: Path, vectors: pd.DataFrame) -> np.ndarray:
    lines = "".join(f"{r.sensor[0]} {r.mode} {r.temp_c!r} {r.x!r} {r.y!r} {r.z!r}\n"
                    for r in vectors.itertuples())
    res = subprocess.run([str(exe)], input=lines, capture_output=True, text=True, check=True,
                         timeout=30)
    return np.array([[float(v) for v in line.split()] for line in res.stdout.splitlines()])


@pytest.mark.skipif(shutil.which("cc") is None, reason="no system C compiler (cc)")
def test_reference_c_agrees_with_python(cal, exported, tmp_path):
    out, _ = exported
    fw = out / "firmware"
    vec = pd.read_csv(fw / "EXP-01" / "EXP-01_vectors.csv", float_precision="round_trip")
    assert {"p", "t"} == set(vec["mode"]) and len(vec) >= 200
    exp = vec[["expected_x", "expected_y", "expected_z"]].to_numpy()
    for real, tol in (("double", 1e-12), ("float", 1e-5)):
        exe = tmp_path / f"tc_vectors_{real}"
        subprocess.run(["cc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic",
                        f"-DTC_REAL={real}", "-DTC_CAL_HEADER=\"EXP_01_cal.h\"", f"-I{fw}",
                        f"-I{fw / 'EXP-01'}", str(fw / "tc_vectors.c"),
                        str(fw / "thermocal_apply.c"), "-lm", "-o", str(exe)],
                       check=True, capture_output=True, timeout=60)
        got = _run_c(exe, vec)
        rel = np.abs(got[:, :3] - exp) / np.maximum(np.abs(exp), 1e-9)
        assert rel.max() < tol, (real, rel.max())          # issue: within 1e-5 relative
        assert np.array_equal(got[:, 3].astype(int), vec["clamped"].to_numpy())
    # the polynomial vectors are the Python apply itself (raw samples → calibrated)
    g = vec[(vec.sensor == "mag") & (vec["mode"] == "p")]
    samples = pd.DataFrame({"time_s": np.arange(len(g), dtype=float), "unit_id": "EXP-01",
                            "temp_c": g["temp_c"].to_numpy(),
                            "mag_x": g["x"].to_numpy(), "mag_y": g["y"].to_numpy(),
                            "mag_z": g["z"].to_numpy()})
    plain = Calibration.from_dict({**cal.to_dict(), "gyro": None})   # no lag filter
    ref, _ = apply_calibration(plain, samples)
    np.testing.assert_allclose(ref[["mag_x", "mag_y", "mag_z"]].to_numpy(), exp[vec.index.isin(
        g.index)], rtol=1e-12, atol=1e-12)


def test_px4_params_reapplied_like_px4(cal, exported):
    out, summary = exported
    text = (out / "firmware" / "EXP-01" / "EXP-01.px4.params").read_text()
    p = exports.parse_px4_params(text)
    g = cal.gyro.model
    # TC_G0 coefficients are the fitted cubic (PX4 offset = sum X_k dT^k, subtracted)
    for ax in range(3):
        for k in range(g.order + 1):
            assert p[f"TC_G0_X{k}_{ax}"] == pytest.approx(g.coeffs[ax][k], rel=1e-6, abs=1e-12)
    assert p["TC_G0_TREF"] == pytest.approx(g.t_ref_c)
    assert p["TC_G_ENABLE"] == 1 and p["TC_A_ENABLE"] == 1
    # offsets in gauss: 1 G = 100 µT
    assert p["CAL_MAG0_XOFF"] == pytest.approx(cal.mag.offset_poly[0][0] / 100.0, rel=1e-6)
    assert "Notes (what PX4 parameters cannot represent" in text
    e = summary["px4"]["errors"]
    assert e["gyro_max_rads"] < 1e-6              # cubic gyro model maps exactly
    assert e["mag_heading_max_deg"] > 0            # the dropped rotation is quantified
    assert any("cannot be represented" in n for n in summary["px4"]["notes"])


def test_ardupilot_parm_reapplied_like_ardupilot(cal, exported):
    out, summary = exported
    text = (out / "firmware" / "EXP-01" / "EXP-01.ardupilot.parm").read_text()
    p = exports.parse_ardupilot_parm(text)
    assert p["INS_TCAL1_ENABLE"] == 1
    # ArduPilot: v -= poly(T-35) - poly(Tcal-35) (no constant, ×1e6), then -= INS_*OFFS
    T = np.linspace(p["INS_TCAL1_TMIN"], p["INS_TCAL1_TMAX"], 7)
    c = np.array([[p[f"INS_TCAL1_GYR{k}_{a}"] for k in (1, 2, 3)] for a in "XYZ"]) * 1e-6

    def poly(u):
        return (c[:, 0] * u[:, None] + c[:, 1] * u[:, None] ** 2 + c[:, 2] * u[:, None] ** 3)
    tcal = np.full(len(T), p["INS_GYR1_CALTEMP"])
    offs = np.array([p[f"INS_GYROFFS_{a}"] for a in "XYZ"])
    ap_bias = poly(T - 35.0) - poly(tcal - 35.0) + offs
    np.testing.assert_allclose(ap_bias, cal.gyro.model.evaluate(T), rtol=1e-5, atol=1e-9)
    # compass offsets are milligauss and *added* to the raw field
    assert p["COMPASS_OFS_X"] == pytest.approx(-cal.mag.offsets(cal.mag.t_ref_c)[0, 0] * 10,
                                               rel=1e-6)
    # one TMIN/TMAX for gyro and accel clamps the gyro early: the stated error covers it
    g = cal.gyro.model
    Tg = np.linspace(g.t_min_c, g.t_max_c, 2001)
    early = np.max(np.abs(g.evaluate(np.clip(Tg, p["INS_TCAL1_TMIN"], p["INS_TCAL1_TMAX"]))
                          - g.evaluate(Tg)))
    stated = summary["ardupilot"]["errors"]["gyro_max_rads"]
    assert early * 0.99 <= stated < early * 1.05 + 1e-6
    assert any("compass: no temperature model" in n for n in summary["ardupilot"]["notes"])


def test_export_command(cal, tmp_path, capsys):
    from thermocal.pipeline.cli import main

    path = tmp_path / "cal.json"
    path.write_text(json.dumps(cal.to_dict()))
    assert main(["export", str(path), "-o", str(tmp_path / "x"), "--grid-step", "2"]) == 2
    assert "no device ids" in capsys.readouterr().err        # refused: PX4 would ignore it
    assert not (tmp_path / "x").exists()
    assert main(["export", str(path), "-o", str(tmp_path / "x"), "--grid-step", "2",
                 "--no-device-id"]) == 0
    assert "interpolation error gyro" in capsys.readouterr().out
    doc = json.loads((tmp_path / "x" / "tables" / "EXP-01.json").read_text())
    assert doc["sensors"]["gyro"]["grid"]["step_c"] <= 2.0
    assert (tmp_path / "x" / "firmware" / "thermocal_apply.c").exists()
    assert main(["export", str(tmp_path / "missing.json"), "-o", str(tmp_path / "y")]) == 2
    assert "calibration file not found" in capsys.readouterr().err


def _brute_worst(form, fn, scale, norm, extra_t=()):
    """The stated worst error evaluated point by point (every direction × temperature)."""
    D = exports._directions()[:, :3]
    T = exports._test_temps(form, extra_t=extra_t)
    d, TT = np.repeat(D, len(T), axis=0), np.tile(T, len(D))
    e = fn(exports._raw_from_body(form, scale * d, TT), TT)
    return float(np.max(np.linalg.norm(e, axis=1)) if norm else np.max(np.abs(e)))


def _brute_heading(form, fn):
    """The stated heading error point by point: every attitude's raw field through the full
    model, corrected by the format, tilt-compensated heading minus the true one."""
    from thermocal.models.heading import tilt_compensated_heading

    F, dip = form.get("field_ut") or 50.0, np.radians(form.get("dip_deg", 60.0))
    R_inv = exports._attitude_grid()
    bb = R_inv.apply(F * np.array([0.0, np.cos(dip), -np.sin(dip)]))
    fb = R_inv.apply(np.array([0.0, 0.0, 9.80665]))
    h_true = tilt_compensated_heading(fb, bb)
    worst = 0.0
    for temp in np.linspace(form["t_min_c"], form["t_max_c"], 9):
        Tn = np.full(len(bb), temp)
        h = tilt_compensated_heading(fb, fn(exports._raw_from_body(form, bb, Tn), Tn))
        worst = max(worst, float(np.max(np.abs((h - h_true + 180.0) % 360.0 - 180.0))))
    return worst


def test_stated_errors_equal_the_point_by_point_evaluation(cal, monkeypatch):
    """The autopilot files' stated errors (one affine map per temperature, one matrix
    product) are the worst cases over every test point and attitude, evaluated one by one
    with the autopilots' own corrections."""
    calls = []
    worst, heading = exports._worst_error, exports._heading_error

    def rec_worst(form, fn, scale, *, norm, extra_t=()):
        got = worst(form, fn, scale, norm=norm, extra_t=extra_t)
        calls.append((got, _brute_worst(form, fn, scale, norm, extra_t)))
        return got

    def rec_heading(form, fn):
        got = heading(form, fn)
        calls.append((got, _brute_heading(form, fn)))
        return got

    monkeypatch.setattr(exports, "_worst_error", rec_worst)
    monkeypatch.setattr(exports, "_heading_error", rec_heading)
    _, summary = exports.export_files(cal, load_params(None))
    assert len(calls) == 6          # gyro, accel, heading for PX4 and for ArduPilot
    for got, ref in calls:
        assert got == pytest.approx(ref, rel=1e-9, abs=1e-14)
    stated = [v for f in ("px4", "ardupilot") for k, v in summary[f]["errors"].items()
              if k in ("gyro_max_rads", "accel_max_ms2", "mag_heading_max_deg")]
    assert sorted(stated) == sorted(got for got, _ in calls)
    assert summary["px4"]["errors"]["mag_heading_max_deg"] > 1.0      # the dropped rotation


def test_error_check_refuses_a_correction_that_is_not_affine(cal):
    form = exports.sensor_forms(cal, with_mounting=False)["mag"]
    with pytest.raises(RuntimeError, match="not affine"):
        exports._heading_error(form, lambda x, T: x * np.abs(x))
