"""-v logs each step with its time and memory; a tqdm bar only on a terminal (issue 11 item 13)."""
import os
import subprocess
import sys
import time

import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline import progress


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    df, _ = simulate_unit({"unit_id": "P1", "duration_s": 3000.0, "rate_hz": 10.0}, seed=4)
    return write_samples(df, tmp_path_factory.mktemp("p") / "sweep.parquet"), len(df)


def _run(args, env=None):
    return subprocess.run([sys.executable, "-m", "thermocal.pipeline.cli", *args],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def test_verbose_logs_each_step_with_time_and_peak_memory(samples, tmp_path):
    path, n = samples
    cal = tmp_path / "cal.json"
    r = _run(["-v", "fit", str(path), "-o", str(cal)])
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.startswith("INFO: ")]
    for name in ("read 1 recording(s)", f"fit {n} samples", f"write {cal}"):
        assert f"INFO: {name}: started" in lines
        done = [x for x in lines if x.startswith(f"INFO: {name}: ") and "started" not in x]
        assert len(done) == 1 and " s (CPU " in done[0] and "peak RSS" in done[0], lines
    assert "\r" not in r.stderr              # not a terminal: no progress bar drawn
    out = tmp_path / "out.parquet"
    r = _run(["-v", "apply", str(cal), str(path), "-o", str(out)])
    assert r.returncode == 0, r.stderr
    assert f"INFO: apply to {n} samples: started" in r.stderr
    # without -v: the one result line only
    r = _run(["fit", str(path), "-o", str(tmp_path / "cal2.json")])
    assert r.returncode == 0 and "INFO" not in r.stderr


def test_bar_appears_only_for_long_steps_on_a_terminal(monkeypatch, capsys):
    monkeypatch.setattr(progress, "REFRESH_S", 0.05)
    monkeypatch.setenv("THERMOCAL_PROGRESS", "always")      # stand-in for a terminal
    monkeypatch.setattr(progress, "PROGRESS_AFTER_S", 60.0)  # far longer than the step
    with progress.step("quick"):
        pass
    assert "quick" not in capsys.readouterr().err
    monkeypatch.setattr(progress, "PROGRESS_AFTER_S", 0.3)
    err, end = "", time.monotonic() + 60                    # 60 s: a safety net only
    with progress.step("slow step"):                         # runs until its bar is drawn
        while "slow step" not in err and time.monotonic() < end:
            time.sleep(0.05)
            err += capsys.readouterr().err
    assert "slow step" in err
    monkeypatch.setenv("THERMOCAL_PROGRESS", "off")
    with progress.step("slow step"):
        time.sleep(0.5)
    assert capsys.readouterr().err == ""
    assert progress.peak_rss_bytes() > 10e6
