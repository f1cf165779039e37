"""Score calibrated samples of simulated units against their truth.

Heading error: tilt-compensated heading of the body x axis from accelerometer
and magnetometer, against the true heading (world ENU, field north along +y,
no declination), on static samples.  Gyro residual: RMS of the gyro output on
static samples (the true rate is zero there), rad/s.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from acquisition.simulator import true_state
from models.heading import tilt_compensated_heading

ACC = ["accel_x", "accel_y", "accel_z"]
MAG = ["mag_x", "mag_y", "mag_z"]
GYR = ["gyro_x", "gyro_y", "gyro_z"]


def true_heading_deg(rot) -> np.ndarray:
    """Heading of the body x axis, clockwise from north, degrees in [0, 360)."""
    fwd = rot.apply(np.array([1.0, 0.0, 0.0]))
    return np.mod(np.degrees(np.arctan2(fwd[:, 0], fwd[:, 1])), 360.0)


def wrap180(deg: np.ndarray) -> np.ndarray:
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def score(samples: pd.DataFrame, truth: dict, state: dict | None = None,
          max_pitch_deg: float = 60.0) -> dict:
    """Heading RMS error (deg) and gyro residual RMS (deg/s) over static samples.

    Samples whose body x axis is pitched more than ``max_pitch_deg`` are left
    out of the heading score (heading is ill-defined there).
    """
    state = state or true_state(truth)
    if len(state["die_c"]) != len(samples):
        raise ValueError("samples and truth differ in length; score the full recording")
    static = ~state["moving"]
    fwd = state["rot"].apply(np.array([1.0, 0.0, 0.0]))
    level = np.abs(np.degrees(np.arcsin(np.clip(fwd[:, 2], -1, 1)))) < max_pitch_deg
    use = static & level
    out = {}
    if all(c in samples for c in ACC + MAG):
        h = tilt_compensated_heading(samples[ACC].to_numpy()[use], samples[MAG].to_numpy()[use])
        err = wrap180(h - true_heading_deg(state["rot"])[use])
        out["heading_rms_deg"] = float(np.sqrt(np.mean(err ** 2)))
        out["heading_max_deg"] = float(np.max(np.abs(err)))
    if all(c in samples for c in GYR):
        g = samples[GYR].to_numpy()[static]
        out["gyro_rms_dps"] = float(np.degrees(np.sqrt(np.mean(g ** 2))))
    return out
