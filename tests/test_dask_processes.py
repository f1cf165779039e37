"""calibrate on a real Dask cluster: `dask scheduler` and two `dask worker` processes on
127.0.0.1, one worker killed mid-run (issue 14 item 5): every unit calibrated once, the
fleet store without duplicate rows."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.fleet import FleetStore

pytest.importorskip("distributed")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from dask_cluster import DASK, local_cluster  # noqa: E402

UNITS = [f"K{i}" for i in range(4)]


def _cals(out):
    return [p for p in (out / "cal").glob("*.json") if not p.name.startswith(".")]


@pytest.mark.skipif(not DASK.exists(), reason="dask command-line tools not installed")
def test_calibrate_on_dask_processes_survives_a_killed_worker(tmp_path):
    raw = tmp_path / "raw"
    for k, uid in enumerate(UNITS):
        df, _ = simulate_unit({"unit_id": uid, "duration_s": 3000.0, "rate_hz": 10.0},
                              seed=60 + k)
        write_samples(df, raw / uid / "sweep.parquet")
    params = tmp_path / "params.yaml"
    params.write_text("report: {fleet: false, units: none}\n")
    with local_cluster(2, tmp_path / "logs") as (addr, procs):
        out = tmp_path / "out"
        cal = subprocess.Popen([sys.executable, "-m", "thermocal.pipeline.cli", "calibrate",
                                str(raw), "-o", str(out), "--params", str(params),
                                "--validation", str(tmp_path / "none"), "--scheduler", addr],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        # kill one worker as soon as the fit stage has written its first calibration
        end = time.time() + 300
        while time.time() < end and not _cals(out):
            if cal.poll() is not None:
                break
            time.sleep(0.1)
        n_done = len(_cals(out))
        mid_run = cal.poll() is None
        os.killpg(procs[1].pid, signal.SIGKILL)
        text, _ = cal.communicate(timeout=600)
        assert mid_run and n_done < len(UNITS), "the worker was not killed mid-run"
        assert cal.returncode == 0, text
        for uid in UNITS:
            assert json.loads((out / "cal" / f"{uid}.json").read_text())["unit_id"] == uid
        df = FleetStore(out / "fleet").read(columns=["pass"])
        assert sorted(df["unit_id"]) == UNITS          # each unit once, no duplicate row
        assert not df.duplicated(["unit_id", "run_id"]).any()
        assert f"{out}: {len(UNITS)} units" in text
    shutil.rmtree(tmp_path / "out", ignore_errors=True)
