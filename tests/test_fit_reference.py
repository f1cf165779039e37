"""The fit's numbers against stored references (the speed work's "identical results").

``fit_unit(read_samples(file)).to_dict()`` of two simulated 150,000-sample units (a
swinging and a still one, written with ``write_samples`` and read back, as
``bench/bench_fit.py`` measures them) and of two real recordings is compared with the
calibration written by the code before the speed work (tests/vectors/fit_reference/):
every text, flag and count equal, every number within 1e-9 relative (the promise of
issue 14), timings left out.  A change that moves a number further must say why in
docs/performance.md and regenerate the references on purpose:

    THERMOCAL_WRITE_FIT_REFERENCE=1 .venv/bin/python -m pytest tests/test_fit_reference.py
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from thermocal.acquisition.samples import read_samples, write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models.calibration import fit_unit
from thermocal.pipeline.config import load_params

VECTORS = Path(__file__).parent / "vectors" / "fit_reference"
REL = 1e-9
TIMING_KEYS = ("fit_time_s",)
SIM_CASES = {"swing_seed0": (None, 0), "still_seed1": ({"motion": {"mode": "still"}}, 1)}
IMU_SENSOR = ("unit_id: IMUCAL\ncolumns: {acc_x: accel_x, acc_y: accel_y, acc_z: accel_z, "
              "gyr_x: gyro_x, gyr_y: gyro_y, gyr_z: gyro_z}\nscale: {gyro: 1 deg/s}\n"
              "rate_hz: 204.8\n")


def _strip(d):
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k not in TIMING_KEYS}
    if isinstance(d, list):
        return [_strip(v) for v in d]
    return d


def _differences(want, got, path="") -> list[str]:
    """Where ``got`` differs from ``want``: numbers beyond REL, anything else unequal."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{path}: keys {sorted(set(want) ^ set(got))}"] if set(want) != set(got) else []
        for k in sorted(set(want) & set(got)):
            out += _differences(want[k], got[k], f"{path}.{k}")
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{path}: {len(got)} items, want {len(want)}"]
        return [d for i, (a, b) in enumerate(zip(want, got))
                for d in _differences(a, b, f"{path}[{i}]")]
    if isinstance(want, float) and isinstance(got, (int, float)) and not isinstance(got, bool):
        if math.isnan(want) and math.isnan(got) or want == got:
            return []
        rel = abs(want - got) / max(abs(want), abs(got))
        return [] if rel <= REL else [f"{path}: {got!r}, want {want!r} (rel {rel:.1e})"]
    return [] if want == got else [f"{path}: {got!r}, want {want!r}"]


def _check(name: str, cal) -> None:
    got = json.loads(json.dumps(_strip(cal.to_dict())))
    ref = VECTORS / f"{name}.json"
    if os.environ.get("THERMOCAL_WRITE_FIT_REFERENCE"):
        VECTORS.mkdir(parents=True, exist_ok=True)
        ref.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(ref.read_text())
    diff = _differences(want, got)
    assert not diff, f"{name}: {len(diff)} differences, first: " + "; ".join(diff[:5])


@pytest.mark.parametrize("name", sorted(SIM_CASES))
def test_simulated_unit_fits_as_before(name, tmp_path):
    cfg, seed = SIM_CASES[name]
    df, _ = simulate_unit(cfg, seed=seed)
    samples = read_samples(write_samples(df, tmp_path / "unit.parquet"))
    _check(name, fit_unit(samples, load_params(None)))


def test_real_six_position_session_fits_as_before(real_data, tmp_path):
    from thermocal.acquisition.sensor import load_sensor

    sensor = tmp_path / "sensor.yaml"
    sensor.write_text(IMU_SENSOR)
    samples = read_samples(real_data / "imu_six_position" / "session.csv",
                           sensor=load_sensor(sensor))
    _check("imu_six_position", fit_unit(samples, load_params(None)))


def test_real_sap6_shots_fit_as_before(real_data):
    samples = read_samples(real_data / "cave_survey_mag_grav" / "SAP6" / "BB.json")
    _check("sap6_BB", fit_unit(samples, load_params(None)))


def test_the_comparison_can_fail():
    """A number off by more than 1e-9 relative, a changed flag and a missing key are found."""
    want = {"a": 1.0, "b": [True, 2.0], "c": "x"}
    assert not _differences(want, {"a": 1.0 + 1e-12, "b": [True, 2.0], "c": "x"})
    assert _differences(want, {"a": 1.0 + 1e-8, "b": [True, 2.0], "c": "x"})
    assert _differences(want, {"a": 1.0, "b": [False, 2.0], "c": "x"})
    assert _differences(want, {"a": 1.0, "b": [True, 2.0]})


def test_reusing_freed_memory_changes_no_number(tmp_path, monkeypatch):
    """The CLI and the pool's workers keep freed memory for reuse (glibc's mallopt,
    pipeline.process.keep_freed_memory): the fit gives the same numbers with it; a
    user's MALLOC_* variable is left to rule."""
    from thermocal.pipeline.process import keep_freed_memory

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert keep_freed_memory() is False
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    if not os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc"):
        pytest.skip("not glibc")
    assert keep_freed_memory() is True
    test_simulated_unit_fits_as_before("swing_seed0", tmp_path)
