"""The validate step (issue 11 item 13, issue 14 item 2): in calibrate's one pass it uses
the fit's static holds instead of detecting them again, and it gives what the stage
gives on its own."""
import numpy as np
import pytest

from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models.calibration import fit_unit, static_samples
from thermocal.pipeline.config import load_params

SHORT = {"duration_s": 3000.0, "rate_hz": 10.0}


@pytest.fixture(scope="module")
def unit():
    df, _ = simulate_unit({"unit_id": "V1", **SHORT}, seed=11)
    return df, load_params(None)


def test_fit_hands_over_the_static_holds_validate_would_find(unit):
    df, params = unit
    detected = {}
    cal = fit_unit(df, params, detected=detected)
    mask = static_samples(df, params.get("segmentation")).mask
    assert detected["static"].mask.dtype == bool
    assert np.array_equal(detected["static"].mask, mask)
    assert cal.static["n_static"] == int(mask.sum())
    # the fit's result does not depend on being asked for its holds
    assert fit_unit(df, params).to_dict()["gyro"] == cal.to_dict()["gyro"]


def test_static_shots_are_not_handed_over(unit):
    """Static shots: the fit takes every row as a point; validate detects holds itself."""
    df, params = unit
    shots = df.iloc[::50].reset_index(drop=True)
    shots.attrs["thermocal.sensor"] = {"shots": True}
    detected = {}
    cal = fit_unit(shots, params, detected=detected)
    assert cal.static["n_static"] == len(shots)       # every shot a static point
    assert "static" not in detected
    assert static_samples(shots, params.get("segmentation")).mask.sum() < len(shots)


def _reference_pass(cal, df, st, keep=None, block=None):
    """What the static pass must give, the numpy way: the calibrated copy of the recording
    (apply_calibration), the hold sums of its static rows by np.bincount a block of rows
    at a time, and compass_points of every static row kept where |pitch| < 60°."""
    from thermocal.models import ROW_BLOCK, row_blocks
    from thermocal.models.calibration import apply_calibration
    from thermocal.models.constants import SENSORS
    from thermocal.models.heading import compass_points
    from thermocal.models.holds import hold_labels

    whole, summary = apply_calibration(cal, df)
    rows = np.flatnonzero(st)
    labels, lengths = hold_labels(st, 5)
    nh = len(lengths)
    means = {}
    for sensor in summary["calibrated"]:
        v = whole[SENSORS[sensor]].to_numpy()[rows]
        sums = np.zeros((nh + 1, 3))
        for a, b in row_blocks(len(rows), block or ROW_BLOCK):
            for k in range(3):
                sums[:, k] += np.bincount(labels[a:b], weights=v[a:b, k], minlength=nh + 1)
        means[sensor] = sums[:nh] / lengths[:, None]
    pts = None
    if {"accel", "mag"} <= set(summary["calibrated"]):
        full = compass_points(whole[SENSORS["accel"]].to_numpy()[rows],
                              whole[SENSORS["mag"]].to_numpy()[rows])
        ok = np.abs(full["pitch_deg"]) < 60.0
        if keep is not None:
            ok &= keep[rows]
        pts = {"rows": rows[ok], **{k: full[k][ok] for k in ("heading_deg", "dip_deg",
                                                               "field")}}
    return summary, means, pts


def _same(a, b):
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("case", ["plain", "mounting", "no temperature", "blocks", "keep",
                                  "gyro only"])
def test_static_pass_is_the_calibrated_copys_numbers(unit, monkeypatch, case):
    """The one compiled pass over the static rows gives, bit for bit, the hold means and
    heading points of the calibrated copy of the recording (apply_calibration, the
    numpy order of the sums): with a mounting, without a temperature column, with the
    rows summed in several blocks, with the truth's not-moving mask, with a gyro only."""
    import thermocal.models.holds as mh
    from thermocal.models.holds import static_holds_pass

    df, params = unit
    cal = fit_unit(df, params)
    st = static_samples(df, params.get("segmentation")).mask
    keep, block = None, None
    if case == "mounting":
        cal.mounting = "down=+x,forward=-z"
    elif case == "no temperature":
        df = df.drop(columns=["temp_c"])
    elif case == "blocks":
        block = 1001
        monkeypatch.setattr(mh, "ROW_BLOCK", block)
    elif case == "keep":
        keep = np.random.default_rng(3).random(len(df)) < 0.7
    elif case == "gyro only":
        cal.accel = cal.mag = None
    summary, means, pts = _reference_pass(cal, df, st, keep, block)
    got = static_holds_pass(cal, df, st, 5, compass=True, keep=keep)
    assert got["summary"] == summary and got["n_static"] == int(st.sum())
    assert sorted(got["means"]) == sorted(summary["calibrated"])
    for sensor, m in means.items():
        assert _same(got["means"][sensor], m), sensor
    if pts is None:
        assert got["points"] is None
    else:
        assert len(pts["rows"]) > 1000
        for k, v in pts.items():
            assert _same(got["points"][k], v), k


def test_heading_points_on_the_pitch_limit_are_decided_as_numpy_decides(unit):
    """Samples whose pitch is within a few roundings of the 60° limit (decided by arcsin,
    not by sin p) go where |pitch_deg| < 60 puts them."""
    from thermocal.models.holds import static_holds_pass

    df, params = unit
    cal = fit_unit(df, params)
    cal.accel.matrix = np.eye(3).tolist()          # calibrated accel = raw − bias: steer it
    cal.accel.scale_coeffs = []
    df = df.copy()
    st = np.zeros(len(df), bool)
    st[:300] = True
    p = np.deg2rad(60.0) + (np.arange(300) - 150) * 1.6e-15
    bias = cal.accel.bias(df["temp_c"].to_numpy()[:300])
    g = 9.8
    df.loc[:299, "accel_x"] = bias[:, 0]
    df.loc[:299, "accel_y"] = g * np.sin(p) * np.where(np.arange(300) % 2, 1, -1) + bias[:, 1]
    df.loc[:299, "accel_z"] = g * np.cos(p) + bias[:, 2]
    _, _, pts = _reference_pass(cal, df, st)
    got = static_holds_pass(cal, df, st, 5, compass=True)["points"]
    assert 0 < len(pts["rows"]) < 300                 # both sides of the limit are there
    for k, v in pts.items():
        assert _same(got[k], v), k


def test_hold_means_are_the_exact_means_of_the_calibrated_holds(unit):
    """The residual metrics' hold means: each static hold of >= 5 samples, summed row by
    row (not as differences of a running sum over the whole recording, whose rounding
    grows with its length)."""
    import math

    from thermocal.models.calibration import apply_calibration
    from thermocal.models.constants import SENSORS
    from thermocal.models.segmentation import runs
    from thermocal.pipeline.validation import static_pass

    df, params = unit
    cal = fit_unit(df, params)
    st = static_samples(df, params.get("segmentation")).mask
    st[np.flatnonzero(st)[:3]] = False          # a short hold appears at the start
    whole, _ = apply_calibration(cal, df)
    sp = static_pass(cal, df, st)
    holds = [(a, b) for a, b in runs(st) if b - a >= 5]
    assert sp.n_static == int(st.sum()) and len(holds) >= 3
    for sensor in ("gyro", "accel", "mag"):
        v = whole[SENSORS[sensor]].to_numpy()
        exact = np.array([[math.fsum(v[a:b, k]) / (b - a) for k in range(3)] for a, b in holds])
        assert np.allclose(sp.means[sensor], exact, rtol=1e-14, atol=1e-15 * np.abs(exact).max())


def test_validate_never_calibrates_more_rows_than_the_static_ones(unit, tmp_path, monkeypatch):
    """Memory (issue 11 item 13): validate calibrates the static rows only (a few hundred
    at a time inside the compiled pass, models/holds.py), never a calibrated copy of the
    recording nor a whole sensor's values."""
    import json

    import thermocal.models.calibration as mc
    from thermocal.pipeline import stages

    df, params = unit
    cal = fit_unit(df, params)
    (tmp_path / "cal.json").write_text(json.dumps(cal.to_dict()))
    for name in ("apply_calibration", "apply_calibration_chunks", "_calibrated"):
        monkeypatch.setattr(mc, name, lambda *a, **k: pytest.fail("validate calibrated a "
                                                                  "whole sensor or copy"))
    st = static_samples(df, params.get("segmentation")).mask
    job = {"cal": str(tmp_path / "cal.json"), "validation": [], "params": params,
           "out": str(tmp_path / "m.json"), "bias_plot": str(tmp_path),
           "heading_plot": str(tmp_path / "h.csv"), "report_data": None,
           "report_mode": "none", "truth": {}, "unit": "V1", "key": "k"}
    m = stages.validate_samples(job, df, st)["metrics"]
    assert m["self"]["n_static"] == int(st.sum()) and m["self"]["n_holds"] >= 12


def test_report_data_is_the_same_calibrated_a_block_at_a_time(unit, monkeypatch):
    """The report data's field-direction coverage is counted a block at a time (the
    calibrated magnetometer of the whole recording is never made): any block size gives
    the same report data."""
    import thermocal.pipeline.unit_diagnostics as ud

    df, params = unit
    cal = fit_unit(df, params)
    st = static_samples(df, params.get("segmentation")).mask

    def data():
        d = ud.unit_report_data(cal, df, params, None, static=st)
        d.pop("created_utc")
        return d

    whole = data()
    monkeypatch.setattr(ud, "REPORT_BLOCK", 1000)
    assert data() == whole
    assert sum(map(sum, whole["magnetic"]["coverage"]["counts"])) == len(df)



def test_static_mask_of_another_length_is_refused(unit):
    """The compiled pass reads rows without bounds checks: a static mask that is not one
    row per sample is refused with a ValueError instead of reading past the arrays."""
    from thermocal.models.holds import static_holds_pass

    df, params = unit
    cal = fit_unit(df, params)
    st = static_samples(df, params.get("segmentation")).mask
    for bad in (np.concatenate([st, [True] * 10]), st[:-1]):
        with pytest.raises(ValueError, match="static mask"):
            static_holds_pass(cal, df, bad, 5, compass=True)
