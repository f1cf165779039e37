"""The validate stage's compiled passes give the numbers the numpy code gave, bit for bit.

models.heading._compass_kernel (heading, pitch, dip and |B| per sample) and
models.holds._static_holds_kernel (per-hold sums) replaced numpy expressions; the
expressions are written out here as the reference (what validation and heading
computed before), on random attitudes and on the degenerate rows numpy turns into
NaN or inf without an exception (zero accel, field along gravity, NaN readings).
The plot files are compared with what pandas wrote.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from thermocal.models.heading import (MOUNTINGS, compass_points, heading_of_axis, mounting_axes,
                                      pitch_deg, tilt_compensated_heading)
from thermocal.models.holds import hold_labels
from thermocal.pipeline.validation import bias_plot_csv, heading_plot_csv


def _unit(v):
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _numpy_heading(a, m, f, u_dev, switch_deg):
    """The numpy heading of the axis f (heading_of_axis before the kernel)."""
    up = _unit(a)
    with np.errstate(invalid="ignore"):
        east = _unit(np.cross(m, up))
    north = np.cross(up, east)
    f = f / np.linalg.norm(f)
    sin_p = up @ f
    switched = np.abs(sin_p) > np.sin(np.deg2rad(min(switch_deg, 90.0)))
    h = np.broadcast_to(f, east.shape).copy()
    h[switched] = -np.sign(sin_p[switched])[:, None] * u_dev[None, :]
    with np.errstate(invalid="ignore"):
        hd = np.rad2deg(np.arctan2(np.sum(h * east, axis=1), np.sum(h * north, axis=1))) % 360.0
    return np.where(hd >= 360.0, 0.0, hd), switched


@pytest.fixture(scope="module")
def readings():
    rng = np.random.default_rng(11)
    a = rng.normal(size=(5000, 3)) * rng.lognormal(size=(5000, 1))
    m = rng.normal(size=(5000, 3)) * 45.0
    a[:6] = [[0, 0, 9.8], [0, 9.8, 0], [0, 0, 0], [1, 1, 1e-300], [np.nan, 0, 1], [0, 0, -9.8]]
    m[:6] = [[0, 0, 5], [1, 0, 0], [1, 2, 3], [0, 0, 0], [1, 1, 1], [3, 0, 40]]
    return a, m


def _same(x, y):
    return np.array_equal(x, y, equal_nan=True)


@pytest.mark.parametrize("switch_deg", [70.0, 90.0, 20.0])
def test_heading_is_the_numpy_heading_in_every_mounting(readings, switch_deg):
    a, m = readings
    for mt in MOUNTINGS:
        _, f, u = mounting_axes(mt)
        want, sw_want = _numpy_heading(a, m, f, u, switch_deg)
        got, sw = tilt_compensated_heading(a, m, mt, switch_pitch_deg=switch_deg,
                                           return_switched=True)
        assert _same(got, want), mt
        assert np.array_equal(sw, sw_want), mt


def test_heading_of_an_oblique_axis_is_the_numpy_heading(readings):
    a, m = readings
    f = np.array([0.3, 0.9, -0.2])
    want, _ = _numpy_heading(a, m, f, f / np.linalg.norm(f), 90.0)
    assert _same(heading_of_axis(a, m, f), want)
    with pytest.raises(ValueError, match="must both be"):
        heading_of_axis(a[:3], m[:2], f)


def test_compass_points_are_the_numpy_pitch_dip_field_and_heading(readings):
    a, m = readings
    got = compass_points(a, m)
    assert _same(got["pitch_deg"], pitch_deg(a))
    assert _same(got["heading_deg"], tilt_compensated_heading(a, m))
    nb = np.linalg.norm(m, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(a * m, axis=1) / (np.linalg.norm(a, axis=1) * nb)
    assert _same(got["field"], nb)
    assert _same(got["dip_deg"], np.degrees(np.arcsin(np.clip(-c, -1, 1))))
    assert np.isnan(got["heading_deg"][2]) and np.isnan(got["dip_deg"][3])


def _hold_sums(labels, values, edges):
    """models.holds._static_holds_kernel's per-hold sums of ``values`` taken as a gyro
    whose model is zero (its calibrated values are the raw ones)."""
    from thermocal.models.holds import _static_holds_kernel

    n_lab = int(labels.max()) + 1 if len(labels) else 1
    rows = np.arange(len(values), dtype=np.int64)
    sums = np.zeros((3, n_lab, 3))
    none3, e3 = np.zeros((0, 3)), np.zeros(3)
    lin = (e3, np.zeros((3, 0)), np.zeros((3, 3)), np.zeros((3, 0)))
    _static_holds_kernel(rows, labels, np.asarray(edges, np.int64), np.zeros(len(values)),
                         False, values, np.zeros((3, 1)), np.array([-1.0, 1.0, 0.0]),
                         none3, *lin, none3, *lin, np.zeros((0, 0)), False,
                         np.zeros(0, bool), e3, e3, 1.0, 0.0, 0.0, sums)
    return sums[0]


def test_hold_sums_are_the_bincount_sums_block_by_block():
    """The static pass sums each hold's rows in order from zero within a block, as
    np.bincount with weights did, and adds the blocks' sums (a hold across blocks)."""
    rng = np.random.default_rng(5)
    static = rng.random(4000) < 0.8
    static[100:160] = True
    labels, lengths = hold_labels(static, 5)
    nh = len(lengths)
    values = rng.normal(size=(len(labels), 3)) * 1e3 + 1e-3
    edges = [0, 1000, 1001, 2500, len(labels)]
    want = np.zeros((nh + 1, 3))
    for a, b in zip(edges[:-1], edges[1:]):
        for k in range(3):
            want[:, k] += np.bincount(labels[a:b], weights=values[a:b, k], minlength=nh + 1)
    assert np.array_equal(_hold_sums(labels, values, edges), want)
    assert np.array_equal(np.bincount(labels, minlength=nh + 1)[:nh], lengths)
    lab = labels.copy()
    lab[500] = -1
    with pytest.raises(ValueError, match="label out of range"):
        _hold_sums(lab, values, edges)


def test_plot_files_are_what_pandas_wrote():
    rng = np.random.default_rng(2)
    curve = {"heading_deg": rng.random(400) * 360, "dip_error_deg": rng.normal(size=400) * 1e-5,
             "field_error_ut": rng.normal(size=400), "heading_error_deg": np.full(400, np.nan)}
    curve["field_error_ut"][:3] = [0.0, -np.inf, 1e300]
    assert heading_plot_csv(curve) == pd.DataFrame(curve).to_csv(index=False,
                                                                 float_format="%.6g")
    T = np.arange(-10.0, 61.0)
    bias = {"temp_c": T, **{f"gyro_{a}_dps": rng.normal(size=len(T)) for a in "xyz"},
            **{f"mag_{a}_ut": rng.normal(size=len(T)) * 30 for a in "xyz"}}
    part = pd.DataFrame({"temp_c": T, "gyro_bias_dps": bias["gyro_y_dps"],
                         "mag_offset_ut": bias["mag_y_ut"]})
    assert bias_plot_csv(bias, "y") == part.to_csv(index=False, float_format="%.6g")


def test_degrees_wrap_is_numpys_rad2deg_and_remainder():
    from thermocal.models.heading import _degrees_0_360

    rng = np.random.default_rng(8)
    x = np.concatenate([rng.uniform(-np.pi, np.pi, 20000), rng.normal(size=200) * 100,
                        [0.0, -0.0, np.pi, -np.pi, -1e-300, 1e-300, np.nan, np.inf, -np.inf,
                         -1e-15, 2 * np.pi, -2 * np.pi]])
    with np.errstate(invalid="ignore"):
        want = np.rad2deg(x) % 360.0
        want = np.where(want >= 360.0, 0.0, want)
    got = _degrees_0_360(x.copy())
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(np.signbit(got), np.signbit(want))


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_gyro_correction_is_raw_minus_the_clamped_model(order):
    """calibration._gyro_corrected (the gyro's correction, reading the rows asked for in
    place) gives ``raw − PolyModel.evaluate(T, clamp=True)`` bit for bit: temperatures
    inside, outside and on the validity range, NaN, ±0, NaN readings; the numpy polyval's
    short and long (blocked) paths."""
    from thermocal.models import POLYVAL_COLUMNS_MIN
    from thermocal.models.calibration import _gyro_rows
    from thermocal.models.thermal import PolyModel

    rng = np.random.default_rng(order)
    model = PolyModel(t_ref_c=0.0 if order == 2 else 21.5, order=order,
                      coeffs=(rng.normal(size=(3, order + 1)) * 1e-3).tolist(), unit="rad/s",
                      t_min_c=-0.0 if order == 1 else -20.0, t_max_c=60.0)
    n = POLYVAL_COLUMNS_MIN + 500
    T = rng.uniform(-40, 80, n)
    T[:8] = [np.nan, 0.0, -0.0, -20.0, 60.0, np.inf, -np.inf, 21.5]
    raw = rng.normal(size=(n, 3)) * 0.1
    raw[9] = [np.nan, 0.0, -0.0]
    rows = np.sort(rng.choice(n, n // 2, replace=False))
    rows[:9] = np.arange(9)
    for r in (rows, rows[:40], rows[:1]):          # long and short paths, one row
        want = raw[r] - model.evaluate(T[r], clamp=True)
        assert _same(_gyro_rows(model, raw, T, r), want), len(r)
    assert _same(_gyro_rows(model, raw, T, None), raw - model.evaluate(T, clamp=True))
    with pytest.raises(ValueError, match="rows in"):
        _gyro_rows(model, raw, T, np.array([n]))

