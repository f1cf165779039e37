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
