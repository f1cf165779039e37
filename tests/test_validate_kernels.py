"""The validate stage's compiled passes give the numbers the numpy code gave, bit for bit.

models.heading._compass_kernel (heading, pitch, dip and |B| per sample) and
models.holds._add_hold_sums (per-hold sums) replaced numpy expressions; the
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
from thermocal.models.holds import add_hold_sums, hold_labels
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


def test_hold_sums_are_the_bincount_sums_block_by_block():
    rng = np.random.default_rng(5)
    static = rng.random(4000) < 0.8
    static[100:160] = True
    labels, lengths = hold_labels(static, 5)
    nh = len(lengths)
    values = rng.normal(size=(len(labels), 3)) * 1e3 + 1e-3
    want = np.zeros((nh + 1, 3))
    got = np.zeros((nh + 1, 3))
    for a, b in ((0, 1000), (1000, 1001), (1001, len(labels))):    # blocks, as static_pass
        for k in range(3):
            want[:, k] += np.bincount(labels[a:b], weights=values[a:b, k], minlength=nh + 1)
        add_hold_sums(got, labels[a:b], values[a:b])
    assert np.array_equal(got, want)
    assert np.array_equal(np.bincount(labels, minlength=nh + 1)[:nh], lengths)
    with pytest.raises(ValueError, match="labels"):
        add_hold_sums(got, labels[:10] + nh + 1, values[:10])
    # a label out of range where a run starts (first row, mid-block, negative): refused,
    # nothing added
    before = got.copy()
    for bad_at, bad in ((0, nh + 1), (500, nh + 1), (500, -1), (len(labels) - 1, -1)):
        lab = labels.copy()
        lab[bad_at] = bad
        with pytest.raises(ValueError, match="labels"):
            add_hold_sums(got, lab, values)
        assert np.array_equal(got, before)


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
