import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL.exists():
        pytest.skip(f"real data not found at {REAL}")
    return REAL


@pytest.fixture(scope="session")
def sim_unit():
    """One simulated unit: (sweep samples, truth) and a validation run of it."""
    from thermocal.acquisition.sim.simulator import simulate_unit
    from thermocal.pipeline.demo import VALIDATION

    df, truth = simulate_unit({"unit_id": "T0001"}, seed=7)
    vdf, vtruth = simulate_unit({"unit_id": "T0001", **VALIDATION}, seed=7, run=1)
    return df, truth, vdf, vtruth


@pytest.fixture
def long_virtual_sweep(tmp_path):
    """Write a virtual rig of ``n`` units and a profile that soaks far longer than any
    test runs (for sweeps that are killed or signalled mid-run); returns (rig, profile)."""
    import yaml

    from thermocal.acquisition.sim.virtual_sweep import virtual_rig

    def write(n_units: int):
        rig, prof = tmp_path / "rig.yaml", tmp_path / "p.yaml"
        rig.write_text(yaml.safe_dump(virtual_rig(n_units)))
        prof.write_text(yaml.safe_dump({"name": "long", "poll_s": 5.0,
                                        "steps": [{"setpoint_c": 60.0, "soak_s": 6000}]}))
        return rig, prof
    return write


def _run_until_killed(cmd, ready, timeout=60):
    """Run ``thermocal CMD…`` in a subprocess, wait until ``ready()`` (the run got going;
    fails with its stderr if it ended first), ``kill -9`` it; returns the kill's epoch time."""
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "thermocal.pipeline.cli", *cmd],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < end, "the run never got going"
            time.sleep(0.05)
        killed_at = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    return killed_at


@pytest.fixture
def run_until_killed():
    """``run_until_killed(cmd, ready, timeout=60)``: a CLI run killed with -9 once ready."""
    return _run_until_killed
