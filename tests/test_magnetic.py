"""Magnetic calibration and heading tests (simulated units and real recordings)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acquisition.simulator import simulate_unit, oracle_apply, true_state
from models import FitError
from models.heading import (MOUNTINGS, tilt_compensated_heading, true_heading_from_rotation,
                            wrap180, mounting_axes)
from models.magnetic import METHODS, MagCalibration, fit_magnetic

REAL = Path(__file__).resolve().parents[1].parent / "shared/data/real"


@pytest.fixture(scope="module")
def unit():
    df, truth = simulate_unit({"duration_s": 1500, "thermal": {"dryer_s": 300,
                                                              "freezer_tau_s": 300}}, seed=11)
    st = true_state(truth)
    orc = oracle_apply(truth, df)
    return {
        "mag": df[["mag_x", "mag_y", "mag_z"]].to_numpy(),
        "temp": df["temp_c"].to_numpy(),
        "acc": orc[["accel_x", "accel_y", "accel_z"]].to_numpy(),
        "static": ~st["moving"],
        "R": st["rot"].as_matrix(),
        "oracle_mag": orc[["mag_x", "mag_y", "mag_z"]].to_numpy(),
        "truth": truth,
    }


def _heading_rms(u, mag_body, max_tilt=40.0):
    R = u["R"]
    tilt = np.rad2deg(np.arccos(np.clip(R[:, 2, 2], -1, 1)))
    sel = u["static"] & (tilt < max_tilt)
    ref = true_heading_from_rotation(R[sel])
    err = wrap180(tilt_compensated_heading(u["acc"][sel], mag_body[sel]) - ref)
    return float(np.sqrt(np.mean(err ** 2)))


def test_auto_accel_aided_reaches_oracle_and_roundtrips(unit):
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"])
    assert cal.method == "accel_dot"
    assert cal.qc["ok"], cal.qc["reasons"]
    oracle = _heading_rms(unit, unit["oracle_mag"])
    mine = _heading_rms(unit, cal.correct(unit["mag"], unit["temp"]))
    assert mine <= 1.1 * oracle + 0.02
    assert abs(cal.dip_deg - 60.0) < 0.2
    d = json.loads(json.dumps(cal.to_dict()))
    cal2 = MagCalibration.from_dict(d)
    assert cal2.to_dict() == cal.to_dict()
    np.testing.assert_allclose(cal2.correct(unit["mag"][:50], unit["temp"][:50]),
                               cal.correct(unit["mag"][:50], unit["temp"][:50]))
    # offsets(T) recovered
    h = np.asarray(unit["truth"]["errors"]["mag"]["hard_poly_ut"])
    np.testing.assert_allclose(np.asarray(cal.offset_poly)[:, 1], h[:, 1], atol=0.01)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_fits(unit, method):
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"], method=method)
    assert cal.stats["converged"]
    b = cal.correct(unit["mag"], unit["temp"])
    spread = np.std(np.linalg.norm(b, axis=1))
    assert spread < 0.05 * cal.field_ut
    assert _heading_rms(unit, b) < 8.0


def test_planar_data_refused():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 500)
    mag = np.column_stack([30 * np.cos(a) + 5, 30 * np.sin(a) - 3, np.full(500, 10.0)])
    with pytest.raises(FitError, match="plane"):
        fit_magnetic(mag, method="iterative9")


def test_heading_basic_and_mountings():
    # level, facing east: forward (+y) points east -> 90 deg
    dip = np.deg2rad(60)
    b_world = np.array([0, np.cos(dip), -np.sin(dip)])
    yaw = np.deg2rad(-90.0)    # rotate body so +y points east
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    b_body = Rz.T @ b_world
    up_body = Rz.T @ np.array([0, 0, 9.8])
    h = tilt_compensated_heading(up_body[None], b_body[None])
    assert abs(h[0] - 90.0) < 1e-9
    assert len(MOUNTINGS) == 24
    r, f, u = mounting_axes(("-z", "+y"))
    np.testing.assert_allclose(r, [1, 0, 0])
