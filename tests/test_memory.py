"""Large inputs (issue 11 item 13): memory grows with the samples, not with copies of them.

Measured in a child process (a fresh interpreter: the peak is the child's alone)
on a 300,000-row recording.  Bounds are multiples of the samples' numeric size
(rows × 11 float64); before this work the read step peaked at 3.4× and the fit's
arrays at 3.6× (static detection alone 2.7×), so the bounds below fail on a
regression to those copies.  Correctness, not time, is checked.
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROWS = 300_000
CHILD = r'''
import json, sys, tracemalloc
from thermocal.pipeline.commands import read_recordings
from thermocal.models.calibration import fit_unit
from thermocal.pipeline.config import load_params

def rss(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
import pyarrow.parquet, thermocal.acquisition.logs, thermocal.acquisition.unit_ids  # loaded
import numpy, thermocal.models.contract  # the contract checks' compiled pass: its machine
thermocal.models.contract.norm_counts(numpy.ones((3, 3)), 5.0, 20.0)  # code, not data
params = load_params(None)
before = rss("VmRSS:")
df = read_recordings([sys.argv[1]])
read_peak = rss("VmHWM:") - before
tracemalloc.start()
start = tracemalloc.get_traced_memory()[0]
cal = fit_unit(df, params)
fit_peak = tracemalloc.get_traced_memory()[1] - start
print(json.dumps({"read_peak": read_peak, "fit_peak": fit_peak, "rows": len(df),
                  "pass": bool(cal.qc.get("passed", True))}))
'''


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    from thermocal.acquisition.samples import write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit

    df, _ = simulate_unit({"unit_id": "MEM1", "duration_s": ROWS / 50.0, "rate_hz": 50.0},
                          seed=1)
    return write_samples(df, tmp_path_factory.mktemp("mem") / "rec.parquet")


@pytest.fixture(scope="module")
def measured(recording) -> dict:
    if not Path("/proc/self/status").exists():
        pytest.skip("needs /proc (Linux) for the resident set size")
    out = subprocess.run([sys.executable, "-c", CHILD, str(recording)], capture_output=True,
                         text=True, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_read_holds_the_frame_not_copies_of_it(measured):
    samples = measured["rows"] * 11 * 8.0
    assert measured["rows"] >= ROWS * 0.99
    # the frame itself (11 floats + unit id) plus one column's decode buffer and the checks
    assert measured["read_peak"] < 3.0 * samples, measured


def test_fit_temporaries_stay_a_few_copies(measured):
    samples = measured["rows"] * 11 * 8.0
    # the sensor arrays (9 columns), accel in the body frame, times, then each step's buffers
    assert measured["fit_peak"] < 3.3 * samples, measured


def test_apply_in_chunks_writes_what_the_whole_frame_gives(tmp_path):
    """`apply` calibrates and writes row group by row group (apply_calibration_chunks +
    write_samples_chunks): the file equals writing apply_calibration's whole frame, with
    chunks of any size (a one-row tail is folded into the chunk before it)."""
    import numpy as np
    import pandas as pd
    import pyarrow.parquet as pq

    from thermocal.acquisition.samples import (read_samples, write_samples,
                                               write_samples_chunks)
    from thermocal.acquisition.sim.simulator import simulate_unit
    from thermocal.models.calibration import (apply_calibration, apply_calibration_chunks,
                                              fit_unit)
    from thermocal.pipeline.config import load_params

    df, _ = simulate_unit({"unit_id": "CH1", "duration_s": 1200.0}, seed=2)
    path = write_samples(df, tmp_path / "rec.parquet")
    df = read_samples(path)
    cal = fit_unit(df, load_params(None))
    cal.mounting = "down=-z,forward=+y"              # the rotation step too
    whole, summary = apply_calibration(cal, df)
    want = write_samples(whole, tmp_path / "whole.parquet")
    for rows in (len(df) - 1, 1001, 7):
        got_summary, chunks = apply_calibration_chunks(cal, df, rows=rows)
        frames = list(chunks)
        assert min(len(f) for f in frames) >= 2 and sum(map(len, frames)) == len(df)
        pd.testing.assert_frame_equal(pd.concat(frames), whole, check_exact=True)
        assert got_summary == summary
        _, chunks = apply_calibration_chunks(cal, df, rows=rows)
        got = write_samples_chunks(chunks, tmp_path / f"chunks{rows}.parquet")
        assert pq.read_table(got).equals(pq.read_table(want), check_metadata=True)
    assert np.isfinite(whole["mag_x"]).all() and "temp_extrapolated" in whole


def test_apply_in_chunks_never_holds_the_calibrated_copy(recording, tmp_path):
    """The calibrated samples are made and written a chunk at a time: the traced peak of
    calibrating + writing in 50,000-row chunks stays well under the whole-frame way
    (which holds the nine calibrated columns and each sensor's temporaries at once)."""
    import tracemalloc

    from thermocal.acquisition.samples import read_samples, write_samples, write_samples_chunks
    from thermocal.models.calibration import (apply_calibration, apply_calibration_chunks,
                                              fit_unit)
    from thermocal.pipeline.config import load_params

    df = read_samples(recording)
    cal = fit_unit(df, load_params(None))

    def peak(fn):
        tracemalloc.start()
        start = tracemalloc.get_traced_memory()[0]
        fn()
        top = tracemalloc.get_traced_memory()[1] - start
        tracemalloc.stop()
        return top

    def whole():
        out, _ = apply_calibration(cal, df)
        write_samples(out, tmp_path / "whole.parquet")

    def chunked():
        _, chunks = apply_calibration_chunks(cal, df, rows=50_000)
        write_samples_chunks(chunks, tmp_path / "chunks.parquet")

    samples = len(df) * 11 * 8.0
    p_whole, p_chunks = peak(whole), peak(chunked)
    assert p_chunks < 0.5 * p_whole and p_chunks < 0.6 * samples, (p_whole, p_chunks)
