"""Sweep safety (issue 11 item 9): fail fast on an unreachable chamber, SIGTERM
recorded as such, honest progress with silent units, Watlow profile start/stop."""
from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import yaml

from test_chamber import SHORT, FakeRecorder, client_for, rig_for
from thermocal.acquisition.chamber import ChamberClient, RegisterMap, VirtualClock
from thermocal.acquisition.sim.chamber_sim import ChamberSimServer
from thermocal.acquisition.sweep import SweepRunner


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_chamber_fails_before_anything_starts(tmp_path, capsys):
    from thermocal.pipeline.cli import main

    port = _free_port()                              # nothing listens here
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump({
        "interface": "virtual", "channel": f"ff-{os.getpid()}", "units": ["F1"],
        "chamber": {"map": "generic", "host": "127.0.0.1", "port": port, "timeout_s": 0.2,
                    "retries": 1, "backoff_s": 0.1}}))
    prof = tmp_path / "p.yaml"
    prof.write_text(yaml.safe_dump({"name": "p", "steps": [{"setpoint_c": 30, "soak_s": 60}]}))
    out = tmp_path / "out"
    t = time.monotonic()
    assert main(["sweep", "--rig", str(rig), "--profile", str(prof), "-o", str(out)]) == 2
    assert time.monotonic() - t < 60                 # was: recording, 'PV lost' for 300 s
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and err.startswith("error: ") and err.count("\n") == 1
    assert not out.exists()                          # no recording, no run.json


def test_sigterm_is_recorded_as_sigterm_not_ctrl_c(tmp_path, long_virtual_sweep):
    rig, prof = long_virtual_sweep(1)
    out = tmp_path / "t"
    proc = subprocess.Popen([sys.executable, "-m", "thermocal.pipeline.cli", "sweep", "--virtual",
                             "--speed", "20", "--rig", str(rig), "--profile", str(prof), "-o",
                             str(out), "--progress", "off"], stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + 60
        while not (out / "chunks").is_dir() and time.monotonic() < end:
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    import json
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted"
    fault = [f for f in run["faults"] if f["fault"] == "interrupted"][0]
    assert "terminated (SIGTERM)" in fault["message"] and "Ctrl-C" not in fault["message"]
    assert "terminated (SIGTERM)" in err.decode()


def test_progress_with_a_silent_unit_does_not_count_down_to_zero_forever(tmp_path, monkeypatch):
    from thermocal.acquisition import sweep

    class EveryPoll(sweep.Progress):              # a line per poll (the virtual clock is fast)
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.every = 0.0
    monkeypatch.setattr(sweep, "Progress", EveryPoll)

    class SilentU2(FakeRecorder):
        def status(self):
            st = super().status()
            st["U2"]["silent"] = True
            return st

    clock = VirtualClock()
    with ChamberSimServer("generic", physics={"lag_s": 60, "max_rate_c_per_min": 5},
                          clock=clock) as sim:
        stream = io.StringIO()
        prof = {**SHORT, "poll_s": 30.0, "steps": [{"setpoint_c": 30.0, "soak_s": 60.0}]}
        SweepRunner(client_for(sim), SilentU2(sim.physics.advance), prof,
                    rig_for(settle_timeout_s=3000.0), tmp_path, clock=clock, progress="plain",
                    progress_stream=stream).run()
    lines = [ln for ln in stream.getvalue().splitlines() if "left" in ln]
    assert not any("left ~0m00s" in ln for ln in lines[-5:]), lines[-5:]
    assert "waiting for U2 (silent)" in lines[-1]


# ----------------------------------------------------------------------------- Watlow profiles
@pytest.mark.parametrize("map_name,status_reg,running,terminated_by", [
    ("watlow-f4", 200, 2, (1217, 1)),
    ("watlow-f4t", 16568, 149, (16566, 148)),
])
def test_watlow_profile_registers_as_documented(map_name, status_reg, running, terminated_by):
    m = RegisterMap.load(map_name)
    assert m.profile is not None and m.profile.status == status_reg
    assert running in m.profile.running
    assert (m.profile.terminate[0].address, m.profile.terminate[0].value) == terminated_by
    if map_name == "watlow-f4":
        assert [(w.address, w.value) for w in m.profile.start] == \
            [(4000, "profile"), (4001, "step"), (4002, 5)]
        assert [(w.address, w.value) for w in m.profile.hold] == [(1210, 1)]
        assert 3 in m.profile.paused
    else:
        assert [(w.address, w.value) for w in m.profile.start] == \
            [(16558, "profile"), (16560, "step"), (16562, 1782)]
        assert [(w.address, w.value) for w in m.profile.hold] == [(16566, 146)]
        assert 146 in m.profile.paused
        assert (m.registers["run"].address, m.registers["run"].stop_value) == (2730, 62)


@pytest.mark.parametrize("map_name", ["watlow-f4", "watlow-f4t"])
def test_simulator_serves_profile_registers_and_safe_state_terminates_a_running_profile(
        map_name, tmp_path):
    clock = VirtualClock()
    with ChamberSimServer(map_name, physics={"lag_s": 30, "max_rate_c_per_min": 10},
                          clock=clock) as sim:
        client = ChamberClient(sim.client_config(backoff_s=1.0), clock=clock, register_map=sim.map)
        client.start_profile(3)                          # someone left a profile running
        assert client.profile_state() == "running" and sim.profile_number == 3
        client.hold_profile()
        assert client.profile_state() == "paused"
        client.resume_profile()
        assert client.profile_state() == "running"
        prof = {**SHORT, "steps": [{"setpoint_c": 30.0, "soak_s": 60.0}]}
        # the sweep terminates the left-over profile before its first set point ...
        record = SweepRunner(client, FakeRecorder(sim.physics.advance), prof, rig_for(),
                             tmp_path / "a", clock=clock, progress="off").run()
        assert record["status"] == "completed", record["faults"]
        ev = [e["event"] for e in record["events"]]
        assert "profile_terminated" in ev and ev.index("profile_terminated") < ev.index("step_start")
        assert client.profile_state() == "idle"
        # ... and its safe state terminates one started during the run
        client2 = ChamberClient(sim.client_config(backoff_s=1.0), clock=clock,
                                register_map=sim.map)

        class StartsAProfile(FakeRecorder):
            def status(self):
                if self.calls == 3:
                    client2.start_profile(1)
                if self.calls == 6:
                    raise KeyboardInterrupt
                return super().status()

        record = SweepRunner(client, StartsAProfile(sim.physics.advance), prof, rig_for(),
                             tmp_path / "b", clock=clock, progress="off").run()
        assert record["status"] == "interrupted"
        assert record["safe_state"]["commanded"] and record["safe_state"]["profile_terminated"]
        assert client.profile_state() == "idle"
        assert sim.physics.setpoint_c == 25.0            # the safe set point is in force
