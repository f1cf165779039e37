"""acquire / chamber-sim argument checks and recordings that got nothing (issue 11 items 11, 12)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import yaml

from thermocal.acquisition.recorder import read_recording
from thermocal.acquisition.samples import read_samples
from thermocal.pipeline import cli

_n = iter(range(10**6))


@pytest.fixture
def main(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["thermocal.pipeline.acquire",
                                                 "thermocal.pipeline.sweep_cli"])
    return cli.main


@pytest.fixture
def rig(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text(f"interface: virtual\nchannel: acq-safety-{os.getpid()}-{next(_n)}\n"
                 "units: {0: A1, 3: A2}\n")
    return p


@pytest.mark.parametrize("flags,message", [
    (["--duration", "-5"], "--duration -5"),
    (["--duration", "0"], "--duration 0"),
    (["--duration", "nan"], "--duration nan"),
    (["--simulate", "2", "--speed", "0"], "--speed 0"),
    (["--simulate", "2", "--speed", "-1"], "--speed -1"),
    (["--simulate", "17"], "--simulate 17"),
    (["--simulate", "0"], "--simulate 0"),
])
def test_bad_flags_are_named_before_anything_is_created(main, rig, tmp_path, capsys, flags,
                                                        message):
    out = tmp_path / "out"
    assert main(["acquire", "--rig", str(rig), "-o", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: acquire: {message}") and err.count("\n") == 1, err
    assert "simulate.units" not in err                 # not blamed on the rig file
    assert not out.exists()                             # was: an empty folder / 1 row, exit 0


def test_existing_recording_is_refused_before_recording_starts(main, rig, tmp_path, capsys):
    out = tmp_path / "acq"
    assert main(["acquire", "--rig", str(rig), "-o", str(out), "--simulate", "1",
                 "--speed", "50", "--duration", "0.5"]) == 0
    capsys.readouterr()
    before = sorted(p.name for p in out.iterdir())
    assert main(["acquire", "--rig", str(rig), "-o", str(out), "--simulate", "1",
                 "--duration", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "already holds a recording" in err and "recording virtual" not in err
    assert sorted(p.name for p in out.iterdir()) == before


def test_a_recording_that_got_nothing_exits_non_zero(main, rig, tmp_path, capsys):
    out = tmp_path / "silent"
    assert main(["acquire", "--rig", str(rig), "-o", str(out), "--duration", "1.5"]) == 1
    err = capsys.readouterr().err
    assert "error: no frames received" in err and "A1" in err and "A2" in err
    assert (out / "recording.json").exists()           # the (empty) record is still written


def test_recover_of_a_folder_without_a_recording(main, tmp_path, capsys):
    assert main(["acquire", "--recover", "-o", str(tmp_path / "nothing")]) == 2
    assert "no recording" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()


@pytest.mark.parametrize("port", ["99999", "-1", "65536"])
def test_chamber_sim_port_out_of_range_is_one_line(main, capsys, port):
    assert main(["chamber-sim", "--port", port]) == 2       # was an internal OverflowError
    err = capsys.readouterr().err
    assert err == f"error: chamber-sim: --port {port} is not a TCP port; use 0..65535 (0: any free port)\n"


# ----------------------------------------------------------------------------- kill -9 (item 10)
def _json(path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def test_recover_after_kill_9_of_a_can_sweep_marks_the_run_interrupted(main, tmp_path, capsys,
                                                                         run_until_killed):
    from thermocal.acquisition.chamber import RealClock
    from thermocal.acquisition.sim.chamber_sim import ChamberSimServer

    with ChamberSimServer("generic", physics={"start_c": 25.0}, clock=RealClock()) as server:
        rig = tmp_path / "rig.yaml"
        rig.write_text(yaml.safe_dump({
            "interface": "virtual", "channel": f"kill-sweep-{os.getpid()}", "raw_log": "none",
            "min_free_mb": 0, "units": [{"id": "K01", "node": 0}, {"id": "K02", "node": 1}],
            "simulate": {"units": ["K01", "K02"], "duration_s": 120, "rate_hz": 50},
            "chamber": {"map": "generic", "host": server.host, "port": server.port},
            "safety": {"safe_setpoint_c": 25.0}}))
        prof = tmp_path / "p.yaml"
        prof.write_text(yaml.safe_dump({"name": "long", "poll_s": 0.5,
                                        "steps": [{"setpoint_c": 26.0, "soak_s": 600}]}))
        out = tmp_path / "run"

        def ready():
            st = _json(out / "status.json")
            return bool(st) and st["time_s"] > 2.0 and st["chunks_written"] >= 3
        run_until_killed(["sweep", "--rig", str(rig), "--profile", str(prof), "-o", str(out),
                           "--progress", "off"], ready)
    assert _json(out / "run.json")["status"] == "running"      # what kill -9 leaves
    assert main(["acquire", "--recover", "-o", str(out)]) == 0
    assert "run.json: marked interrupted" in capsys.readouterr().out
    run = _json(out / "run.json")
    last = max(read_samples(out / "samples" / f"{u}.parquet")["time_s"].iloc[-1]
               for u in ("K01", "K02"))
    assert run["status"] == "interrupted" and run["ended_utc"] is not None
    assert run["last_sample_time_s"] == pytest.approx(last)
    assert run["faults"][-1]["fault"] == "killed"
    rec = _json(out / "recording.json")
    assert rec["status"] == "interrupted" and rec["last_time_s"] == pytest.approx(last)


def test_virtual_sweep_killed_with_9_keeps_all_but_the_last_second(main, tmp_path, capsys,
                                                                    long_virtual_sweep,
                                                                    run_until_killed):
    """What a kill loses is measured against what the simulated recorder had generated
    (status.json's received_time_s), in run time, not against the wall clock: at --speed 20
    the 0.5 s flush interval is 10 s of run time, whatever the load on the machine."""
    rig, prof = long_virtual_sweep(2)
    out = tmp_path / "v"
    speed, bound = 20.0, 20.0 * 0.5          # run seconds per wall second; run seconds at risk
    seen = []                                 # every status.json the test read

    def ready():
        st = _json(out / "status.json")
        if not st:
            return False
        if not seen or st != seen[-1]:
            seen.append(st)
        return st["chunks_written"] >= 4 and (st["received_time_s"] or 0.0) > 2 * bound
    run_until_killed(["sweep", "--virtual", "--speed", str(speed), "--rig", str(rig),
                      "--profile", str(prof), "-o", str(out), "--progress", "off"], ready)
    last = _json(out / "status.json")         # the newest before the kill
    assert last["speed"] == speed and last["running"]
    data = read_recording(out)
    assert sorted(data) == ["SIM0001", "SIM0002"]
    for uid, df in data.items():
        assert np.all(np.diff(df["time_s"]) > 0)
        assert df["time_s"].iloc[-1] >= last["units"][uid]["last_time_s"]   # written is there
        lost = last["received_time_s"] - df["time_s"].iloc[-1]
        assert lost <= bound, f"{uid}: lost {lost:.1f} run s of what the recorder had generated"
    for st in seen:   # at no time was more than one flush interval generated but not written
        for uid, u in st["units"].items():
            if u["last_time_s"] is not None:
                lag = st["received_time_s"] - u["last_time_s"]
                assert lag <= bound, f"{uid}: {lag:.1f} run s generated but not written ({st})"
    assert main(["acquire", "--recover", "-o", str(out)]) == 0
    for uid, df in data.items():
        got = read_samples(out / "samples" / f"{uid}.parquet")
        assert len(got) == len(df) and np.all(np.diff(got["time_s"]) > 0)
    run = _json(out / "run.json")
    assert run["status"] == "interrupted"
    assert run["last_sample_time_s"] == pytest.approx(max(d["time_s"].iloc[-1]
                                                          for d in data.values()))


def test_csv_with_a_string_in_a_numeric_column_gives_one_line_and_no_dtype_warning(tmp_path):
    """pandas warned DtypeWarning (mixed types in chunks) before naming the bad value."""
    import warnings

    import pandas as pd

    from thermocal.acquisition.samples import SampleError

    n = 300_000                       # more rows than pandas' low-memory chunk
    df = pd.DataFrame({"time_s": np.arange(n) / 100.0, "unit_id": "U1", "temp_c": 25.0,
                       **{f"{s}_{a}": 0.01 for s in ("gyro", "accel", "mag") for a in "xyz"}})
    p = tmp_path / "rec.csv"
    df.to_csv(p, index=False)
    lines = p.read_text().split("\n")
    cells = lines[250_001].split(",")
    cells[4] = "oops"                 # gyro_y
    lines[250_001] = ",".join(cells)
    p.write_text("\n".join(lines))
    with warnings.catch_warnings():
        warnings.simplefilter("error", pd.errors.DtypeWarning)
        with pytest.raises(SampleError, match=r"column 'gyro_y' has a non-numeric value 'oops'"):
            read_samples(p)
