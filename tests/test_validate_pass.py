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


def test_calibrated_rows_equal_the_whole_frames_rows(unit):
    """apply_calibration_rows gives each row the values apply_calibration gives it, in
    blocks of any size (one-row blocks included)."""
    from thermocal.models.calibration import apply_calibration, apply_calibration_rows
    from thermocal.models.constants import SENSORS

    df, params = unit
    cal = fit_unit(df, params)
    whole, summary = apply_calibration(cal, df)
    rows = np.flatnonzero(static_samples(df, params.get("segmentation")).mask)
    for block in (2, 1000, 1 << 18):
        s, blocks = apply_calibration_rows(cal, df, rows, block)
        assert s == summary
        got = list(blocks)
        assert np.array_equal(np.concatenate([i for i, _ in got]), rows)
        for sensor in summary["calibrated"]:
            v = np.concatenate([b[sensor] for _, b in got])
            assert np.array_equal(v, whole[SENSORS[sensor]].to_numpy()[rows]), (block, sensor)
    (idx, one), = apply_calibration_rows(cal, df, rows[:1])[1]
    assert np.array_equal(one["mag"], whole[SENSORS["mag"]].to_numpy()[rows[:1]])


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
    """Memory (issue 11 item 13): validate calibrates the static rows only, a block at a
    time, and never builds a calibrated copy of the recording (counted, not timed)."""
    import json

    import thermocal.models.calibration as mc
    from thermocal.pipeline import stages

    df, params = unit
    cal = fit_unit(df, params)
    (tmp_path / "cal.json").write_text(json.dumps(cal.to_dict()))
    seen = []
    real = mc._calibrated

    def counting(c, sensor, raw, *a):
        seen.append(len(raw))
        return real(c, sensor, raw, *a)

    monkeypatch.setattr(mc, "_calibrated", counting)
    monkeypatch.setattr(mc, "ROW_BLOCK", 4096)
    monkeypatch.setattr(mc, "apply_calibration",
                        lambda *a, **k: pytest.fail("validate made a calibrated copy"))
    st = static_samples(df, params.get("segmentation")).mask
    job = {"cal": str(tmp_path / "cal.json"), "validation": [], "params": params,
           "out": str(tmp_path / "m.json"), "bias_plot": str(tmp_path),
           "heading_plot": str(tmp_path / "h.csv"), "report_data": None,
           "report_mode": "none", "truth": {}, "unit": "V1", "key": "k"}
    m = stages.validate_samples(job, df, st)["metrics"]
    assert m["self"]["n_static"] == int(st.sum()) and m["self"]["n_holds"] >= 12
    assert sum(seen) == 3 * int(st.sum())       # gyro, accel, mag: each static row once
    assert max(seen) <= 4096 < len(df)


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

