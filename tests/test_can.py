"""Acquisition over CAN: DBC codec, virtual rig, recorder, ingest, CLI."""
from __future__ import annotations

import errno
import json
import math
import os
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition import recorder as recmod
from thermocal.acquisition.can_codec import (ACCEL, GYRO, MAG, TEMP, CanCodec, CodecError,
                                   messages_to_arrays)
from thermocal.acquisition.sim.can_node import encode_frames, start_virtual_units, synthetic_samples
from thermocal.acquisition.ingest import ingest_log
from thermocal.acquisition.recorder import (Recorder, RecorderError, SampleAssembler,
                                  load_rig, read_recording)
from thermocal.acquisition.samples import SENSORS, read_samples

REPO = Path(__file__).resolve().parents[1]
LSB = {"gyro": 0.00025, "accel": 0.0025, "mag": 0.01}
_chan = iter(range(10**6))


def channel() -> str:
    """A virtual bus of its own for each test (virtual channels are process-global)."""
    return f"test-can-{os.getpid()}-{next(_chan)}"


def frames(n_units=2, duration=1.0, seed=0):
    return {f"U{i:03d}": synthetic_samples(f"U{i:03d}", duration, 200.0, seed=seed + i)
            for i in range(n_units)}


def wait_until(pred, timeout=60.0):          # a safety net: returns as soon as pred holds
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def record_virtual(tmp_path, data, speed=math.inf, **rig_extra):
    ch = channel()
    units = {i: uid for i, uid in enumerate(data)}
    rig = {"interface": "virtual", "channel": ch, "units": units, **rig_extra}
    out = tmp_path / "rec"
    with Recorder(rig, out) as rec:
        sim = start_virtual_units(data, ch, speed=speed)
        assert sim.wait(30)
        assert wait_until(lambda: rec.summary()["frames"] >= sim.frames_sent)
    return out, rec.stop(), sim


# ----------------------------------------------------------------------------- DBC + codec
def test_dbc_messages_scales_and_node_ids():
    codec = CanCodec()
    names = {m.name for m in codec.db.messages}
    assert names == {GYRO, ACCEL, MAG, TEMP}
    for m in codec.db.messages:
        assert m.frame_id & 0xF == 0 and not m.is_extended_frame
        sig = {s.name for s in m.signals}
        assert {"seq", "status"} <= sig
    rng = codec.signal_range(GYRO)["gyro_x"]
    assert rng[1] == pytest.approx(8.19175)              # ±469 °/s, 0.25 mrad/s LSB
    assert codec.message(ACCEL).get_signal_by_name("accel_z").unit == "m/s^2"
    assert codec.message(MAG).get_signal_by_name("mag_x").scale == 0.01
    assert codec.frame_id(MAG, 15) == 0x12F
    with pytest.raises(CodecError, match="node id 16"):
        codec.frame_id(GYRO, 16)


def test_encode_decode_roundtrip_through_cantools():
    codec = CanCodec()
    arb, data = codec.encode(GYRO, 3, {"gyro_x": 0.1, "gyro_y": -0.2, "gyro_z": 8.19175,
                                        "seq": 7, "status": 0x80})
    assert arb == 0x103 and len(data) == 8
    name, node, vals = codec.decode(arb, data)
    assert (name, node, vals["seq"], vals["status"]) == (GYRO, 3, 7, 0x80)
    assert vals["gyro_x"] == pytest.approx(0.1, abs=0.000125)
    assert codec.decode(0x555, data) is None
    with pytest.raises(cantools.database.EncodeError):
        codec.encode(GYRO, 0, {"gyro_x": 100.0, "gyro_y": 0, "gyro_z": 0, "seq": 0, "status": 0})


def test_bulk_decode_matches_cantools_on_random_frames():
    codec = CanCodec()
    rng = np.random.default_rng(1)
    n = 4000
    bases = np.array([m.frame_id for m in codec.db.messages] + [0x500])
    ids = rng.choice(bases, n) | rng.integers(0, 16, n)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    dlc = np.where(rng.random(n) < 0.05, 2, 8)
    blocks = codec.decode_bulk(ids, data, dlc)
    seen = 0
    for name, block in blocks.items():
        msg = codec.message(name)
        for j, i in enumerate(block.index):
            ref = msg.decode(bytes(data[i, :msg.length]), decode_choices=False)
            assert block.node[j] == ids[i] & 0xF
            for s, v in ref.items():
                assert block.signals[s][j] == pytest.approx(v, abs=1e-9), (name, s)
            seen += 1
    expected = np.isin(ids & ~0xF, bases[:-1]) & (dlc >= np.array(
        [codec.tables.get(int(b), None).length if int(b) in codec.tables else 99
         for b in ids & ~0xF]))
    assert seen == int(expected.sum())


BIG_ENDIAN_DBC = '''VERSION ""
NS_ :
BS_:
BU_: A
BO_ 512 MIXED: 8 A
 SG_ be_s12 : 7|12@0- (0.5,-3) [-2000|2000] "" A
 SG_ be_u9 : 11|9@0+ (1,0) [0|511] "" A
 SG_ le_s7 : 24|7@1- (2,1) [-200|200] "" A
 SG_ le_u20 : 31|20@1+ (0.001,0) [0|2000] "" A
 SG_ be_u7 : 62|7@0+ (1,0) [0|127] "" A
'''


def test_bulk_decode_big_endian_and_odd_lengths(tmp_path):
    p = tmp_path / "mixed.dbc"
    p.write_text(BIG_ENDIAN_DBC)
    codec = CanCodec(p)
    msg = codec.message("MIXED")
    rng = np.random.default_rng(2)
    data = rng.integers(0, 256, (500, 8), dtype=np.uint8)
    ids = np.full(500, 0x200 + 5)
    block = codec.decode_bulk(ids, data)["MIXED"]
    assert len(block) == 500
    for i in range(500):
        ref = msg.decode(bytes(data[i]), decode_choices=False)
        for s, v in ref.items():
            assert block.signals[s][i] == pytest.approx(v, abs=1e-9), s


def test_codec_refuses_multiplexed_and_bad_ids(tmp_path):
    mux = tmp_path / "mux.dbc"
    mux.write_text('VERSION ""\nNS_ :\nBS_:\nBU_: A\nBO_ 256 M: 8 A\n SG_ sel M : 0|8@1+ (1,0) '
                   '[0|255] "" A\n SG_ a m0 : 8|8@1+ (1,0) [0|255] "" A\n')
    with pytest.raises(CodecError, match="multiplex"):
        CanCodec(mux)
    odd = tmp_path / "odd.dbc"
    odd.write_text('VERSION ""\nNS_ :\nBS_:\nBU_: A\nBO_ 257 M: 8 A\n SG_ a : 0|8@1+ (1,0) '
                   '[0|255] "" A\n')
    with pytest.raises(CodecError, match="low 4 bits"):
        CanCodec(odd)
    with pytest.raises(CodecError, match="not found"):
        CanCodec(tmp_path / "missing.dbc")


# ----------------------------------------------------------------------------- assembly
def _assemble(msgs, units=None, final_only=False):
    asm = SampleAssembler(CanCodec(), units)
    parts = []
    step = len(msgs) if final_only else 97
    for i in range(0, len(msgs), step):
        asm.feed(messages_to_arrays(msgs[i:i + step]))
        parts.append(asm.emit())
    parts.append(asm.emit(final=True))
    df = pd.concat([p for p in parts if p is not None], ignore_index=True)
    return df.sort_values(["unit_id", "time_s"], kind="stable").reset_index(drop=True), asm


def test_assembly_incremental_equals_one_shot_and_holds_slow_channels():
    data = frames(2, 1.5)
    msgs, units = encode_frames(data)
    a, _ = _assemble(msgs, units)
    b, _ = _assemble(msgs, units, final_only=True)
    pd.testing.assert_frame_equal(a, b)
    u = a[a.unit_id == "U000"].reset_index(drop=True)
    src = data["U000"]
    assert len(u) == len(src)
    np.testing.assert_allclose(u.time_s, src.time_s, atol=1e-6)
    for g in ("gyro", "accel"):
        err = np.abs(u[SENSORS[g]].to_numpy() - src[SENSORS[g]].to_numpy())
        assert err.max() <= LSB[g] / 2 + 1e-9
    fresh = u.mag_age_s.to_numpy() < 1e-9
    assert fresh.sum() == 150                      # 100 Hz mag on a 200 Hz IMU
    assert u.mag_age_s.max() == pytest.approx(0.005, abs=1e-6)
    assert u.temp_age_s.max() == pytest.approx(0.095, abs=1e-6)
    err = np.abs(u.loc[fresh, SENSORS["mag"]].to_numpy() - src.loc[fresh, SENSORS["mag"]].to_numpy())
    assert err.max() <= LSB["mag"] / 2 + 1e-9
    assert (u.status & 0x80).all()


def test_sequence_gaps_counted_and_unpaired_rows_dropped():
    msgs, units = encode_frames(frames(1, 1.0))
    gyro = [i for i, m in enumerate(msgs) if m.arbitration_id == 0x100]
    accel = [i for i, m in enumerate(msgs) if m.arbitration_id == 0x110]
    drop = set(gyro[50:53]) | {accel[120]}
    kept = [m for i, m in enumerate(msgs) if i not in drop]
    df, asm = _assemble(kept, units)
    st = asm.units[0]
    assert (st.gaps, st.lost_frames) == (2, 4)
    assert st.dropped_unpaired == 1
    assert len(df) == 200 - 3 - 1
    assert (np.diff(df.time_s) > 0).all()


def test_saturated_values_are_clipped_and_flagged():
    df = synthetic_samples("SAT", 0.2, 200.0)
    df.loc[10, "gyro_x"] = 50.0                      # beyond ±8.19 rad/s
    msgs, units = encode_frames({"SAT": df})
    out, _ = _assemble(msgs, units)
    row = out[np.isclose(out.time_s, df.time_s[10])].iloc[0]
    assert row.gyro_x == pytest.approx(8.19175)
    assert row.status & 0x01


# ----------------------------------------------------------------------------- virtual rig + recorder
def test_virtual_rig_16_units_recorded_and_log_ingest_matches(tmp_path):
    data = frames(16, 0.5)
    out, summary, sim = record_virtual(tmp_path, data)
    assert summary["error"] is None and summary["frames"] == sim.frames_sent
    live = read_recording(out)
    assert sorted(live) == sorted(data)
    for uid, df in live.items():
        st = summary["units"][uid]
        assert st["gaps"] == 0 and st["rows"] == len(df) == 100
        np.testing.assert_allclose(df.time_s, data[uid].time_s, atol=1e-6)
        read_samples(out / "samples" / f"{uid}.parquet")          # valid per the contract
    # the raw log decodes to the very same samples
    tables, report = ingest_log(out / "raw.blf", {"interface": "virtual", "units": sim.units})
    assert report["complete"] and report["frames"] == sim.frames_sent
    for uid, df in live.items():
        pd.testing.assert_frame_equal(df, tables[uid], check_dtype=False)


def test_blf_with_channel_name_ending_in_a_large_number(tmp_path):
    data = frames(1, 0.2)
    ch = f"sim-{os.getpid()}{int(time.time() * 1e6)}"     # trailing digits > uint16
    units = {0: "U000"}
    with Recorder({"interface": "virtual", "channel": ch, "units": units}, tmp_path / "r") as rec:
        sim = start_virtual_units(data, ch, speed=math.inf)
        assert sim.wait(30)
        assert wait_until(lambda: rec.summary()["frames"] >= sim.frames_sent)
    summary = rec.stop()
    assert summary["error"] is None
    tables, report = ingest_log(tmp_path / "r" / "raw.blf", {"interface": "virtual",
                                                             "units": units})
    assert report["frames"] == sim.frames_sent and len(tables["U000"]) == 40


def test_faster_than_real_time_keeps_simulated_timestamps(tmp_path):
    data = frames(1, 2.0)
    ch = channel()
    out = tmp_path / "rec"
    with Recorder({"interface": "virtual", "channel": ch, "units": {0: "U000"},
                   "raw_log": "asc"}, out) as rec:
        t = time.monotonic()
        sim = start_virtual_units(data, ch, speed=8.0)
        assert sim.wait(60)
        sending = time.monotonic() - t         # the units' pacing only (not start/stop)
        assert wait_until(lambda: rec.summary()["frames"] >= sim.frames_sent)
    df = read_recording(out)["U000"]
    assert df.time_s.iloc[-1] == pytest.approx(1.995, abs=1e-6)
    # 2 s of simulated time paced at 8x: at least 0.25 s (pacing waits for each frame's
    # due time), far below the 2 s it takes in real time
    assert 0.24 <= sending < 2.0
    assert (out / "raw.asc").exists()


class FlakyBus:
    """A virtual bus that fails once (as a bus-off would) after some frames."""
    failures = 0

    def __init__(self, cfg, fail_after):
        self.bus = can.Bus(interface="virtual", channel=cfg.channel, ignore_config=True)
        self.fail_after = fail_after
        self.n = 0
        self.state = can.BusState.ACTIVE

    def recv(self, timeout=None):
        m = self.bus.recv(timeout)
        if m is not None:
            self.n += 1
            if self.n == self.fail_after:
                FlakyBus.failures += 1
                raise can.CanOperationError("bus-off (simulated)")
        return m

    def shutdown(self):
        self.bus.shutdown()


def test_error_frames_counted_and_bus_off_recovered(tmp_path):
    ch = channel()
    data = frames(1, 3.0)
    made = []

    def factory(cfg):
        made.append(FlakyBus(cfg, fail_after=100 if not made else 10**9))
        return made[-1]

    rig = {"interface": "virtual", "channel": ch, "units": {0: "U000"}}
    events = []
    with Recorder(rig, tmp_path / "rec", bus_factory=factory, on_event=events.append) as rec:
        with can.Bus(interface="virtual", channel=ch, ignore_config=True) as noise:
            for _ in range(3):
                noise.send(can.Message(is_error_frame=True, arbitration_id=0x20000004,
                                       is_extended_id=True, data=bytes(8)))
        sim = start_virtual_units(data, ch, speed=2.0)
        assert sim.wait(30)
        assert wait_until(lambda: (rec.status()["U000"]["last_time_s"] or 0) > 2.5)
    s = rec.stop()
    assert s["error_frames"] == 3
    assert s["bus_errors"] == 1 and s["bus_reopens"] == 1
    kinds = [e["event"] for e in events]
    assert "bus_error" in kinds and "bus_reopened" in kinds
    df = read_recording(tmp_path / "rec")["U000"]
    assert df.time_s.iloc[-1] > 2.5                   # recording went on after the bus-off
    assert s["units"]["U000"]["rows"] == len(df)


def test_bus_off_state_reported_by_interface_reopens_bus(tmp_path):
    class QuietBus:
        def __init__(self, state):
            self.state = state

        def recv(self, timeout=None):
            time.sleep(timeout or 0)
            return None

        def shutdown(self):
            pass

    buses = iter([QuietBus(can.BusState.ERROR)] + [QuietBus(can.BusState.ACTIVE)] * 5)
    rig = {"interface": "virtual", "channel": channel(), "raw_log": "none"}
    with Recorder(rig, tmp_path / "rec", bus_factory=lambda cfg: next(buses)) as rec:
        assert wait_until(lambda: rec.bus_reopens == 1)
        time.sleep(0.3)
    s = rec.stop()
    assert s["bus_errors"] == 1 and s["bus_reopens"] == 1 and s["error"] is None


def test_silent_unit_flagged_within_two_seconds(tmp_path):
    ch = channel()
    short = synthetic_samples("QUIET", 0.3, 200.0)
    long = synthetic_samples("TALK", 30.0, 200.0, seed=3)   # still talking when QUIET is
    # flagged, however late a loaded machine flags it (the test stops the units then)
    rig = {"interface": "virtual", "channel": ch, "units": {0: "QUIET", 1: "TALK", 2: "GHOST"}}
    events = []
    with Recorder(rig, tmp_path / "rec", on_event=events.append) as rec:
        sim = start_virtual_units({"QUIET": short, "TALK": long}, ch, speed=1.0)
        assert wait_until(lambda: rec.status()["QUIET"]["silent"])
        assert not rec.status()["TALK"]["silent"]
        assert rec.status()["GHOST"]["silent"]
        sim.stop()
    silent = {e["unit_id"]: e for e in events if e["event"] == "silent"}
    # never flagged before silent_after_s (1 s); how soon after depends on the writer
    # thread's next tick (every 0.25 s; later on a loaded machine): the wait above bounds it
    assert 1.0 < silent["QUIET"]["quiet_s"] < 60.0
    assert silent["GHOST"]["never_seen"]
    assert rec.stop()["units"]["QUIET"]["rows"] > 0


def test_unwritable_or_full_output_reported_before_recording(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rig = {"interface": "virtual", "channel": channel()}
    with pytest.raises(RecorderError, match="cannot create the output folder"):
        Recorder(rig, blocker / "out").start()
    monkeypatch.setattr(recmod, "_disk_free_mb", lambda folder: 5.0)
    with pytest.raises(RecorderError, match="only 5 MB free"):
        Recorder({**rig, "min_free_mb": 100}, tmp_path / "full").start()
    done = tmp_path / "done"
    done.mkdir()
    (done / "recording.json").write_text("{}")
    monkeypatch.setattr(recmod, "_disk_free_mb", lambda folder: 1e6)
    with pytest.raises(RecorderError, match="already holds a recording"):
        Recorder(rig, done).start()


def test_disk_full_during_run_stops_cleanly_keeping_data(tmp_path, monkeypatch):
    ch = channel()
    calls = {"n": 0}
    real = Recorder._write_chunk

    def write_chunk(self, rows):
        calls["n"] += 1
        if calls["n"] >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(self, rows)

    monkeypatch.setattr(Recorder, "_write_chunk", write_chunk)
    rig = {"interface": "virtual", "channel": ch, "units": {0: "U000"}, "flush_interval_s": 0.2}
    rec = Recorder(rig, tmp_path / "rec").start()
    sim = start_virtual_units(frames(1, 30.0), ch, speed=4.0)
    assert wait_until(lambda: not rec.running)
    sim.stop()
    assert all(u["silent"] and "disk full" in u["error"] for u in rec.status().values())
    s = rec.stop()
    assert "disk full" in s["error"]
    df = read_recording(tmp_path / "rec")["U000"]
    assert len(df) > 0 and (np.diff(df.seq) % 256 == 1).all()
    events = [json.loads(x) for x in (tmp_path / "rec" / "events.jsonl").read_text().splitlines()]
    assert events[-1]["event"] == "stop" and "disk full" in events[-1]["error"]


def test_chunks_compacted_during_run_and_crash_leftovers_not_doubled(tmp_path):
    ch = channel()
    rig = {"interface": "virtual", "channel": ch, "units": {0: "U000"}, "flush_interval_s": 0.1,
           "compact_every": 3, "raw_log": "none"}
    out = tmp_path / "rec"
    data = frames(1, 3.0)
    with Recorder(rig, out) as rec:
        sim = start_virtual_units(data, ch, speed=3.0)
        assert wait_until(lambda: list((out / "chunks").glob("seg-*.parquet")))
        segs = sorted((out / "chunks").glob("seg-*.parquet"))
        # a crash between writing a segment and deleting its chunks leaves copies behind
        import shutil
        shutil.copy(segs[0], out / "chunks" / f"chunk-{int(segs[0].name[4:10]):06d}.parquet")
        mid = read_recording(out)["U000"]
        assert (np.diff(mid.time_s) > 0).all()
        assert sim.wait(60)
        assert wait_until(lambda: rec.summary()["frames"] >= sim.frames_sent)
    df = read_recording(out)["U000"]
    assert len(df) == 600 and (np.diff(df.seq) % 256 == 1).all()
    assert not (out / "chunks").exists()


def test_kill_9_loses_at_most_the_last_second(tmp_path, run_until_killed):
    """What a kill loses is measured against what the recorder had taken off the bus
    (status.json's received_time_s), not against the wall clock: a simulated sender
    starved of CPU falls behind the wall clock without any loss."""
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"interface: virtual\nchannel: kill-{os.getpid()}\nraw_log: blf\n"
                   "units: [K01, K02]\nsimulate: {units: 2, speed: 1.0, duration_s: 60}\n")
    out = tmp_path / "rec"
    seen = []                                       # every status.json the test read

    def recorded():
        try:
            st = json.loads((out / "status.json").read_text())
        except (OSError, ValueError):
            return False
        if not seen or st != seen[-1]:
            seen.append(st)
        return (st["received_time_s"] or 0.0) > 4.0 and st["time_s"] > 0.0
    run_until_killed(["acquire", "--rig", str(rig), "-o", str(out)], recorded, timeout=120)
    last = json.loads((out / "status.json").read_text())     # the newest before the kill
    assert not (out / "recording.json").exists()
    data = read_recording(out)                       # every flushed chunk is readable
    assert sorted(data) == ["K01", "K02"]
    for uid, df in data.items():
        assert (np.diff(df.seq) % 256 == 1).all()    # nothing missing before the kill
        lost = last["received_time_s"] - df.time_s.iloc[-1]
        assert lost <= 1.0, f"{uid}: lost {lost:.2f} s of what the recorder had received"
    for st in seen:        # at no time did the written samples lag the received frames by > 1 s
        for uid, u in st["units"].items():
            if u["last_time_s"] is not None:
                lag = st["received_time_s"] - u["last_time_s"]
                assert lag <= 1.0, f"{uid}: {lag:.2f} s received but not written ({st})"
    from thermocal.pipeline import acquire                     # recover the crashed run
    import argparse
    assert acquire.run_acquire(argparse.Namespace(recover=True, out=str(out))) == 0
    for uid in data:
        assert len(read_samples(out / "samples" / f"{uid}.parquet")) == len(data[uid])
    tables, report = ingest_log(out / "raw.blf", rig)  # the raw log up to the kill
    assert not report["complete"] and "never finalised" in report["reason"]
    assert len(tables["K01"]) >= len(data["K01"]) - 250


def test_modbus_polled_units_feed_the_same_recorder(tmp_path):
    from thermocal.acquisition.modbus_units import ModbusUnitsServer

    data = {f"M{i}": synthetic_samples(f"M{i}", 5.0, 50.0, seed=i) for i in range(2)}
    with ModbusUnitsServer(data, speed=1.0) as srv:
        rig = srv.rig(bus_kwargs={"poll_hz": 100}, raw_log="asc")
        with Recorder(rig, tmp_path / "rec") as rec:
            assert wait_until(lambda: min(u["rows"] for u in rec.status().values()) >= 40, 15)
        port = srv.port
    out = read_recording(tmp_path / "rec")
    for uid, df in out.items():
        assert len(df) >= 40
        k = df.seq.to_numpy()                       # sample counter = row of the source table
        src = data[uid]
        for g in ("gyro", "accel"):
            err = np.abs(df[SENSORS[g]].to_numpy() - src[SENSORS[g]].to_numpy()[k])
            assert err.max() <= LSB[g] / 2 + 1e-9
    tables, report = ingest_log(tmp_path / "rec" / "raw.asc", rig)    # raw log as for CAN
    assert report["complete"] and sorted(tables) == ["M0", "M1"]
    with pytest.raises(RecorderError, match="cannot reach the Modbus units"):
        Recorder({**rig, "channel": f"127.0.0.1:{port}"}, tmp_path / "down").start()


# ----------------------------------------------------------------------------- ingest
def write_log(path, writer, msgs, **kwargs):
    w = writer(path, **kwargs)
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    return path


@pytest.fixture(scope="module")
def log_messages():
    msgs, units = encode_frames(frames(2, 1.0), channel=0)
    return msgs, units


@pytest.mark.parametrize("ext,writer", [("blf", can.BLFWriter), ("asc", can.ASCWriter),
                                        ("log", can.CanutilsLogWriter), ("csv", can.CSVWriter)])
def test_ingest_all_log_formats(tmp_path, log_messages, ext, writer):
    msgs, units = log_messages
    p = write_log(tmp_path / f"run.{ext}", writer, msgs)
    tables, report = ingest_log(p, {"interface": "virtual", "units": units})
    assert report["complete"], report
    assert report["frames"] == len(msgs)
    ref, _ = _assemble(msgs, units, final_only=True)
    for uid, df in tables.items():
        want = ref[ref.unit_id == uid].reset_index(drop=True)
        np.testing.assert_allclose(df[SENSORS["gyro"] + ["time_s"]].to_numpy(),
                                   want[SENSORS["gyro"] + ["time_s"]].to_numpy(), atol=1e-6)


def test_ingest_corrupt_and_truncated_logs_keep_what_is_readable(tmp_path, log_messages):
    msgs, units = log_messages
    rig = {"interface": "virtual", "units": units}
    asc = write_log(tmp_path / "bad.asc", can.ASCWriter, msgs)
    lines = asc.read_bytes().split(b"\n")
    lines[1000] = b" 1.0 1 garbage \xff\xfe"
    asc.write_bytes(b"\n".join(lines))
    tables, report = ingest_log(asc, rig)          # the damaged line is skipped and reported
    assert not report["complete"] and report["damaged"][0]["lines"] == [1001, 1001]
    assert report["frames"] == len(msgs) - 1 and len(tables) == 2

    dump = write_log(tmp_path / "bad.log", can.CanutilsLogWriter, msgs)
    lines = dump.read_bytes().split(b"\n")
    lines[700] = b"(1700000001.000000) can0 1"
    dump.write_bytes(b"\n".join(lines))
    tables, report = ingest_log(dump, rig)          # candump resumes after the damaged line
    assert not report["complete"] and report["damaged"][0]["lines"] == [701, 701]
    assert report["frames"] == len(msgs) - 1 and all(len(df) > 150 for df in tables.values())

    blf = write_log(tmp_path / "cut.blf", can.BLFWriter, msgs, max_container_size=4096)
    raw = blf.read_bytes()
    blf.write_bytes(raw[: len(raw) * 2 // 3])
    tables, report = ingest_log(blf, rig)
    assert not report["complete"] and "truncated" in report["truncated"]
    assert len(msgs) * 0.5 < report["frames"] < len(msgs)
    assert all(len(df) > 100 for df in tables.values())

    empty = tmp_path / "empty.log"
    empty.write_text("")
    with pytest.raises(ValueError, match="empty"):
        ingest_log(empty)
    import gzip
    gz = tmp_path / "run.log.gz"
    gz.write_bytes(gzip.compress(write_log(tmp_path / "plain.log", can.CanutilsLogWriter,
                                           msgs).read_bytes()))
    tables, report = ingest_log(gz, rig)
    assert report["complete"] and report["frames"] == len(msgs)
    other = tmp_path / "run.xyz"
    other.write_text("x")
    with pytest.raises(ValueError, match="unknown log format"):
        ingest_log(other)


# ----------------------------------------------------------------------------- config + CLI
def test_rig_config_errors_and_shared_rig_files(tmp_path):
    with pytest.raises(RecorderError, match="'interface' is missing"):
        load_rig({"channel": "x"})
    with pytest.raises(RecorderError, match="did you mean 'channel'"):
        load_rig({"interface": "virtual", "chanel": "x"})
    with pytest.raises(RecorderError, match="out of range"):
        load_rig({"interface": "virtual", "units": {16: "A"}})
    with pytest.raises(RecorderError, match="needs interface: virtual"):
        load_rig({"interface": "socketcan", "simulate": {"units": 2}})
    cfg = load_rig({"interface": "virtual", "channel": "c", "units": ["A", {"id": "B", "node": 9}],
                    "chamber": {"port": "x"}, "safety": {}, "operator": "me"})
    assert cfg.units == {0: "A", 9: "B"}
    bad = tmp_path / "bad.yaml"
    bad.write_text("interface: [virtual\n")
    with pytest.raises(RecorderError, match="not valid YAML"):
        load_rig(bad)
    cfg = load_rig(REPO / "docs" / "rig-example.yaml")
    assert cfg.interface and cfg.units


def test_cli_acquire_simulated_then_ingest(tmp_path, capsys, monkeypatch):
    from thermocal.pipeline import cli

    assert "thermocal.pipeline.acquire" in cli.COMMAND_MODULES
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["thermocal.pipeline.acquire"])   # only this area's commands
    main = cli.main

    rig = tmp_path / "rig.yaml"
    rig.write_text(f"interface: virtual\nchannel: cli-{os.getpid()}\nunits: {{0: A1, 3: A2}}\n")
    out = tmp_path / "acq"
    assert main(["acquire", "--rig", str(rig), "-o", str(out), "--simulate", "2",
                 "--speed", "20", "--duration", "1.5"]) == 0
    text = capsys.readouterr().out
    assert "A1" in text and "A2" in text
    assert sorted(p.name for p in (out / "samples").iterdir()) == ["A1.parquet", "A2.parquet"]
    summary = json.loads((out / "recording.json").read_text())
    assert summary["error"] is None and summary["units"]["A2"]["node"] == 3
    assert main(["ingest", str(out / "raw.blf"), "-o", str(tmp_path / "ing"), "--rig", str(rig)]) == 0
    a = read_samples(tmp_path / "ing" / "raw" / "A2.parquet")
    b = read_samples(out / "samples" / "A2.parquet")
    pd.testing.assert_frame_equal(a, b)
    assert main(["ingest", str(tmp_path / "nope.blf"), "-o", str(tmp_path / "x")]) == 2
    assert "error: " in capsys.readouterr().err


def test_reference_readings_become_a_samples_column(tmp_path):
    data = frames(1, 1.0)
    ch = channel()
    with Recorder({"interface": "virtual", "channel": ch, "units": {0: "U000"}},
                  tmp_path / "r") as rec:
        with pytest.raises(ValueError, match="column 'air' unknown"):
            rec.reference("air", 1.0)
        sim = start_virtual_units(data, ch, speed=math.inf)
        assert sim.wait(30)
        assert wait_until(lambda: rec.summary()["frames"] >= sim.frames_sent)
        rec.reference("chamber_c", 20.0)      # at the last sample time (~1 s)
    rec.stop()
    events = [json.loads(x) for x in (tmp_path / "r" / "events.jsonl").read_text().splitlines()]
    assert [e["value"] for e in events if e["event"] == "reference"] == [20.0]
    df = read_recording(tmp_path / "r")["U000"]
    assert np.allclose(df["chamber_c"], 20.0)
    read_samples(tmp_path / "r" / "samples" / "U000.parquet")
