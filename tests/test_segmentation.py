"""Static/motion segmentation: simulated sweeps and the annotated real session."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition.sim.simulator import simulate_unit, true_state
from thermocal.models import FitError
from thermocal.models.segmentation import StaticSegments, detect_static

REAL = Path(__file__).resolve().parents[1].parent / "shared/data/real/imu_six_position"
RATE_HZ = 204.8   # imucal example_data session sample rate


@pytest.fixture(scope="module")
def session():
    if not (REAL / "session.csv").exists():
        pytest.skip("real data not available")
    d = pd.read_csv(REAL / "session.csv")
    ann = json.loads((REAL / "segments.json").read_text())
    t = d["n_samples"].to_numpy() / RATE_HZ
    gyro = np.deg2rad(d[["gyr_x", "gyr_y", "gyr_z"]].to_numpy())
    accel = d[["acc_x", "acc_y", "acc_z"]].to_numpy()
    return t, gyro, accel, ann


def test_real_session_matches_annotation(session):
    t, gyro, accel, ann = session
    seg = detect_static(t, gyro, accel)
    for name, r in ann.items():
        cover = seg.mask[r["start"]:r["end"]].mean()
        if name.endswith("_rot"):
            assert cover == 0.0, f"static detected inside rotation {name}"
        else:
            # one detected segment covers >= 90 % of the annotated pose
            best = max((min(b, r["end"]) - max(a, r["start"])) for a, b in seg.segments)
            assert best >= 0.9 * (r["end"] - r["start"]), name
            assert cover >= 0.9, name
    assert seg.threshold["candidates"] and "multiple" in seg.threshold


def test_real_session_gyro_only_and_accel_only(session):
    t, gyro, accel, ann = session
    for kw in ({"gyro": gyro}, {"accel": accel}):
        seg = detect_static(t, **kw)
        for name, r in ann.items():
            cover = seg.mask[r["start"]:r["end"]].mean()
            if not name.endswith("_rot"):
                assert cover >= 0.9, (list(kw), name)
    # accel alone cannot see a rotation about the vertical; gyro alone must
    seg = detect_static(t, gyro=gyro)
    for name in ("x_rot", "y_rot", "z_rot"):
        r = ann[name]
        assert seg.mask[r["start"]:r["end"]].mean() == 0.0


def test_simulated_swing_with_drift():
    cfg = {"duration_s": 900.0, "thermal": {"sensor_lag_s": 20.0},
           "spikes": {"rate": 0.001, "size": 10.0}}
    df, truth = simulate_unit(cfg, seed=3)
    st = true_state(truth)
    g = df[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    a = df[["accel_x", "accel_y", "accel_z"]].to_numpy()
    seg = detect_static(df["time_s"].to_numpy(), g, a)
    moving = st["moving"]
    assert (seg.mask & moving).sum() < 0.002 * seg.mask.sum()
    assert seg.mask[~moving].mean() > 0.75
    d = seg.to_dict()
    json.dumps(d)
    back = StaticSegments.from_dict(d)
    assert np.array_equal(back.mask, seg.mask) and back.to_dict() == d


def test_still_is_all_static():
    df, _ = simulate_unit({"duration_s": 300.0, "motion": {"mode": "still"}}, seed=1)
    seg = detect_static(df["time_s"].to_numpy(),
                        df[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(),
                        df[["accel_x", "accel_y", "accel_z"]].to_numpy())
    assert seg.mask.mean() > 0.97


def test_errors():
    with pytest.raises(FitError, match="gyro"):
        detect_static(np.arange(100.0))
    with pytest.raises(FitError, match="at least 20"):
        detect_static(np.arange(5.0), gyro=np.zeros((5, 3)))
    with pytest.raises(FitError, match=r"accel must be an \(n, 3\) array .* \(100, 2\)"):
        detect_static(np.arange(100.0), accel=np.zeros((100, 2)))
    with pytest.raises(FitError, match="gyro must be an"):
        detect_static(np.arange(100.0), gyro=np.zeros((99, 3)))
