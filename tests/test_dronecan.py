"""DroneCAN nodes on the CAN rig: decoding against the dronecan package, the recorder with
DroneCAN nodes beside DBC units on a virtual bus, and the bad cases (CRC / signature,
node id change)."""
import math
import os
import time

import numpy as np
import pytest

from thermocal.acquisition.dronecan_rx import (MAG2, RAW_IMU, TEMPERATURE, DroneCANDecoder,
                                               struct_layout, _types)
from thermocal.acquisition.recorder import Recorder, RecorderError, read_recording
from thermocal.acquisition.sim.dronecan_nodes import (DroneCANNodes, crc16_rows, merge_frames,
                                                      node_frames, to_messages)
from thermocal.acquisition.sim.can_node import start_virtual_units, synthetic_samples
from thermocal.acquisition.sim.simulator import simulate_unit


def _unit(seed=1, duration=20.0):
    df, _ = simulate_unit({"duration_s": duration, "rate_hz": 100.0}, seed=seed)
    return df


def test_sim_payloads_decode_with_dronecan_itself():
    """The layouts from the DSDL definitions match dronecan's own serialiser both ways."""
    import dronecan
    from dronecan.dsdl import common

    m = dronecan.uavcan.equipment.ahrs.RawIMU()
    m.integration_interval = 0.01
    m.rate_gyro_latest = [0.125, -0.25, 0.5]
    m.rate_gyro_integral = [0.00125, -0.0025, 0.005]
    m.accelerometer_latest = [0.5, 1.0, 9.75]
    m.accelerometer_integral = [0.005, 0.01, 0.0975]
    m.timestamp.usec = 123456
    t = dronecan.transport.Transfer(transfer_id=5, source_node_id=12, payload=m,
                                    transfer_priority=20)
    payload = bytes(t.payload)
    s, names = struct_layout(_types()[RAW_IMU])
    v = s.unpack_from(payload)
    assert [n for n, _ in names][:6] == ["timestamp", "integration_interval", "rate_gyro_latest",
                                         "rate_gyro_integral", "accelerometer_latest",
                                         "accelerometer_integral"]
    assert int.from_bytes(v[0], "little") == 123456 and v[2:5] == (0.125, -0.25, 0.5)
    assert v[11:14] == pytest.approx((0.005, 0.01, 0.0975), rel=1e-6)
    assert crc16_rows(np.frombuffer(payload, np.uint8)[None, :], 777)[0] == \
        common.crc16_from_bytes(payload, initial=777)
    # our frames -> dronecan's reassembly and decoder
    fr = to_messages(node_frames(_unit(duration=2.0), 12))
    tm = dronecan.transport.TransferManager()
    seen = {}
    for msg in fr:
        done = tm.receive_frame(dronecan.transport.Frame(msg.arbitration_id, msg.data))
        if done:
            x = dronecan.transport.Transfer()
            x.from_frames(done)                     # checks the CRC with the DSDL signature
            seen.setdefault(x.data_type_id, x.payload)
    assert set(seen) == {RAW_IMU, MAG2, TEMPERATURE, 341}
    assert seen[TEMPERATURE].temperature > 273


def test_decoder_rows_match_the_samples():
    df = _unit()
    d = DroneCANDecoder({12: "GPS-0001"})
    d.feed(to_messages(node_frames(df, 12)))
    rows = d.emit(final=True)
    s = d.summary()
    assert s["nodes"]["GPS-0001"]["transfers"]["1003"] == len(df)
    assert s["nodes"]["GPS-0001"]["crc_errors"] == {} and not s["warnings"]
    m = rows.assign(time_s=rows.time_s.round(6)).merge(df.assign(time_s=df.time_s.round(6)),
                                                        on="time_s", suffixes=("", "_ref"))
    assert len(m) == len(rows) == len(df)
    for c, tol in (("gyro_x", 1e-6), ("accel_z", 1e-5), ("mag_x", 5.0), ("temp_c", 0.6)):
        assert np.max(np.abs(m[c] - m[c + "_ref"])) < tol, c     # mag/temp: held, float16
    assert d.decode_s / d.frames < 1e-3


def test_wrong_signature_and_node_id_change_are_recorded():
    df = _unit(duration=12.0)
    bad = node_frames(df, 20, signature_crc={RAW_IMU: 0x1234})     # another DSDL version
    first = node_frames(df.iloc[:600], 21, uptime0=100)            # node 21 for 6 s ...
    second = node_frames(df.iloc[700:], 22, uptime0=107)            # ... then as node 22
    d = DroneCANDecoder({21: "MAG-A", 22: "MAG-B"})
    d.feed(to_messages(merge_frames(bad, first, second)))
    rows = d.emit(final=True)
    w = "\n".join(d.warnings)
    assert "node 20" in w and "failed its CRC" in w and "data type signature" in w
    assert "node 21 (MAG-A) fell silent" in w and "node 22 appeared" in w
    assert "not merged into MAG-A" in w
    assert d.summary()["nodes"]["dronecan-node20"]["crc_errors"]["1003"] == 1200
    assert set(rows["unit_id"]) == {"MAG-A", "MAG-B"}          # no rows from node 20
    assert rows.groupby("unit_id")["time_s"].max()["MAG-A"] < 6.0


def _channel():
    return f"dc-{os.getpid()}-{time.monotonic_ns()}"


# nodes that answer get a generous GetNodeInfo timeout (a safety net: a loaded machine can
# keep the simulated node's thread off the CPU for longer than a real node would take);
# a test of a node that never answers sets a short one
ANSWER_S = 10.0


def _record(tmp_path, frames, rig_extra=None, nodes_kw=None, dbc_units=True):
    """Record DroneCAN node frames (and a DBC unit) with a real Recorder on a virtual
    bus; the simulated nodes answer GetNodeInfo.  Returns (summary, nodes, folder)."""
    ch = _channel()
    data = {"U000": synthetic_samples("U000", 3.0, 200.0, seed=3)}
    rig = {"interface": "virtual", "channel": ch, "units": {0: "U000"} if dbc_units else {},
           "dronecan": {"info_timeout_s": ANSWER_S, **(rig_extra or {})}}
    out = tmp_path / "rec"
    with Recorder(rig, out) as rec:
        nodes = DroneCANNodes(frames, ch, **(nodes_kw or {})).start()
        sim = start_virtual_units(data, ch, speed=math.inf) if dbc_units else None
        assert nodes.wait(30) and (sim is None or sim.wait(30))
        end = time.monotonic() + 120           # safety net only: the loop ends on the counts
        want = nodes.sent + (sim.frames_sent if sim else 0)
        # every frame fed (the DroneCAN decoder counts after the assembler) and every
        # node's unit id settled
        while time.monotonic() < end and (rec.assembler.frames < want
                                          or rec.dronecan.frames < nodes.sent
                                          or rec.dronecan.pending_ids):
            time.sleep(0.05)
        summary = rec.stop()
        nodes.stop()
    assert summary["error"] is None
    return summary, nodes, out


def test_recorder_records_dronecan_nodes_beside_dbc_units(tmp_path):
    """Node 12 is mapped by the rig file; node 13 is asked GetNodeInfo and recorded under a
    serial made of its name and unique id; the raw values are kept."""
    from thermocal.acquisition.dronecan_rx import node_serial
    from thermocal.acquisition.samples import read_source
    from thermocal.acquisition.sim.dronecan_nodes import node_info

    frames = merge_frames(node_frames(_unit(seed=5, duration=3.0), 12),
                          node_frames(_unit(seed=6, duration=3.0), 13))
    summary, nodes, out = _record(tmp_path, frames, {"nodes": {12: "GPS-0012"}})
    dc = summary["dronecan"]
    info = node_info(13)
    serial = node_serial(info["name"], info["unique_id"])
    assert serial.startswith(info["name"].rsplit(".", 1)[-1] + "-") and len(serial) > 20
    assert dc["frames"] == nodes.sent and not dc["warnings"], dc["warnings"]
    assert nodes.answered >= 1 and dc["info_requests"] >= 1
    assert set(dc["nodes"]) == {"GPS-0012", serial}
    n13 = dc["nodes"][serial]
    assert n13["id_source"] == "GetNodeInfo"
    assert n13["node_info"]["unique_id"] == info["unique_id"].hex()
    assert n13["node_info"]["name"] == info["name"]
    got = read_recording(out)
    assert {"U000", "GPS-0012", serial} <= set(got)
    assert len(got["GPS-0012"]) == 300 and got["GPS-0012"]["temp_c"].notna().all()
    assert len(got[serial]) == 300                 # rows held until the answer, none lost
    src = read_source(out / "samples" / f"{serial}.parquet")
    assert src["dronecan"]["node_info"]["unique_id"] == info["unique_id"].hex()
    assert src["dronecan"]["node"] == 13


def test_recorder_status_shows_dronecan_nodes_and_their_silence(tmp_path):
    """Recorder.status() (what the sweep runner and acquire's progress poll) listed the
    DBC units only: a DroneCAN node's temperature, attitude and silence were not seen
    until the recording stopped."""
    frames = node_frames(_unit(seed=5, duration=3.0), 12)
    ch = _channel()
    rig = {"interface": "virtual", "channel": ch, "units": {},
           "dronecan": {"nodes": {12: "GPS-0012"}}}
    with Recorder(rig, tmp_path / "rec") as rec:
        nodes = DroneCANNodes(frames, ch).start()
        assert nodes.wait(60)
        end = time.monotonic() + 120               # a safety net: ends on the status
        while time.monotonic() < end and not rec.status().get("GPS-0012", {}).get("silent"):
            time.sleep(0.05)
        st = rec.status()["GPS-0012"]              # every frame sent, then quiet > 1 s
        summary = rec.stop()
        nodes.stop()
    assert st["silent"] and st["node"] == 12 and st["dronecan"]["id_source"] == "rig file"
    # the last 0.5 s of rows wait for the newer frames of their node until the stop
    assert 0 < st["rows"] <= 300 and st["lost_frames"] == 0 and st["last_time_s"] > 2.9
    assert st["temp_c"] is not None and len(st["accel"]) == 3
    assert 8.0 < float(np.linalg.norm(st["accel"])) < 11.6
    assert summary["units"]["GPS-0012"]["rows"] == 300
    assert summary["dronecan"]["units"]["GPS-0012"]["rows"] == 300


def test_node_that_does_not_answer_getnodeinfo_falls_back_with_a_warning(tmp_path):
    frames = node_frames(_unit(seed=5, duration=3.0), 13)
    summary, nodes, out = _record(tmp_path, frames, {"info_tries": 2, "info_timeout_s": 0.3},
                                  {"silent_info": [13]}, dbc_units=False)
    dc = summary["dronecan"]
    assert nodes.answered == 0 and dc["info_requests"] == 2
    w = [x for x in dc["warnings"] if "node 13" in x]
    assert len(w) == 1 and "did not answer uavcan.protocol.GetNodeInfo (2 requests" in w[0]
    assert "dronecan-node13" in w[0] and "dronecan.nodes" in w[0]
    assert set(read_recording(out)) == {"dronecan-node13"}
    ev = (out / "events.jsonl").read_text()
    assert "did not answer" in ev and '"id_source": "node id"' in ev


def test_node_id_change_with_the_same_unique_id_keeps_one_unit_and_says_so(tmp_path):
    """Node 21 falls silent at 6 s and reappears as node 22 (same unique id): one unit,
    a one-line warning; a second node with the same unique id sending at the same time
    is kept apart."""
    from thermocal.acquisition.sim.dronecan_nodes import node_info

    df = _unit(duration=12.0)
    me, clone = node_info(21), node_info(30)
    frames = merge_frames(node_frames(df.iloc[:600], 21, uptime0=100),
                          node_frames(df.iloc[700:], 22, uptime0=107),
                          node_frames(_unit(seed=4, duration=12.0), 30),
                          node_frames(_unit(seed=5, duration=12.0), 31))
    summary, nodes, out = _record(tmp_path, frames, None,
                                  {"info": {21: me, 22: me, 30: clone, 31: clone}},
                                  dbc_units=False)
    w = summary["dronecan"]["warnings"]
    change = [x for x in w if "changed its node id" in x]
    assert len(change) == 1 and "node 21" in change[0] and "to 22" in change[0]
    assert "same unique id" in change[0] and "continue as unit" in change[0]
    twin = [x for x in w if "both send with the unique id" in x]
    assert len(twin) == 1 and "nodes 30 and 31" in twin[0]
    got = read_recording(out)
    assert len(got) == 3                            # 21+22 one unit; 30 and 31 kept apart
    uid = next(u for u in got if len(got[u]) > 1000 and u.endswith(me["unique_id"].rstrip(
        b"\0").hex().upper()))
    t = got[uid]["time_s"].to_numpy()
    assert t.min() < 1.0 and t.max() > 11.0 and np.all(np.diff(t) > 0)
    assert any(u.endswith("-node31") for u in got)


def test_getnodeinfo_bad_cases_in_the_decoder():
    """A response with a wrong data type signature, an all-zero unique id, a
    Temperature of the wrong size: each one recorded warning, no unit mixed."""
    import can
    import dronecan

    from thermocal.acquisition.sim.dronecan_nodes import info_response, node_info

    df = _unit(duration=3.0)
    zero = dict(node_info(41), unique_id=bytes(16))
    msgs = to_messages(merge_frames(node_frames(df, 40), node_frames(df, 41)))
    bad = info_response(node_info(40), 40, 127, 0, 1, msgs[50].timestamp)
    for m in bad:                                     # another DSDL version: CRC seed differs
        if m is bad[0]:
            m.data = bytearray([m.data[0] ^ 0x5A]) + m.data[1:]
    msgs[100:100] = bad + info_response(zero, 41, 127, 0, 1, msgs[50].timestamp)
    t = dronecan.uavcan.equipment.device.Temperature()
    x = dronecan.transport.Transfer(source_node_id=42, payload=t, transfer_priority=20)
    f = x.to_frames()[0]
    msgs.append(can.Message(timestamp=msgs[-1].timestamp, arbitration_id=f.message_id,
                            data=bytes(f.bytes[:3]) + bytes(f.bytes[-1:]), is_extended_id=True))
    d = DroneCANDecoder()
    d.feed(msgs)
    rows = d.emit(final=True)
    w = "\n".join(d.warnings)
    assert "node 40: its uavcan.protocol.GetNodeInfo response is unreadable" in w
    assert "data type signature" in w
    assert "node 41 reports an all-zero unique id" in w and "dronecan-node41" in w
    assert "node 42" in w and "Temperature payload of 3 bytes, the type has 5" in w
    assert set(rows["unit_id"]) == {"dronecan-node40", "dronecan-node41"}
    assert all(w.count(f"node {n} ") + w.count(f"node {n}:") >= 1 for n in (40, 41, 42))


def test_serial_from_name_and_unique_id():
    from thermocal.acquisition.dronecan_rx import node_serial

    uid = bytes.fromhex("3a0021000b51333136383831") + bytes(4)
    assert node_serial("org.ardupilot.f405_MatekGPS", uid) == \
        "f405_MatekGPS-3A0021000B51333136383831"
    assert node_serial("", uid).startswith("dronecan-")
    assert node_serial("org.x.a b/c", uid).startswith("a-b-c-")
    assert node_serial("org.cuav.gps", bytes(16)) is None


def test_rig_dronecan_section_checked(tmp_path):
    for bad, match in (({"nodes": {"x": "A"}}, "dronecan.nodes"),
                       ({"local_node_id": 200}, "dronecan.local_node_id"),
                       ({"info_tries": "many"}, "dronecan.info_tries"),
                       ({"ask_node_info": "yes"}, "dronecan.ask_node_info"),
                       ({"nodes": {12: "A"}, "local_node_id": 12}, "free node id"),
                       ({"nodez": {}}, "dronecan.nodez' unknown")):
        with pytest.raises(RecorderError, match=match):
            Recorder({"interface": "virtual", "channel": _channel(), "dronecan": bad},
                     tmp_path / "r")


# ----------------------------------------------------------------------------- ingest
def _write(path, msgs):
    import can

    w = can.BLFWriter(path) if path.suffix == ".blf" else can.ASCWriter(path)
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    return path


@pytest.mark.parametrize("ext", ["blf", "asc"])
def test_ingest_decodes_dronecan_nodes_beside_dbc_units(tmp_path, capsys, monkeypatch, ext):
    """A python-can BLF / ASC log with DBC units and DroneCAN nodes: one samples table per
    node; node 12's unique id comes from a GetNodeInfo response a flight controller (node 1)
    got in the log, node 13 has none and falls back to its node id with a warning."""
    import json

    from thermocal.acquisition.dronecan_rx import node_serial
    from thermocal.acquisition.samples import read_samples, read_source
    from thermocal.acquisition.sim.can_node import encode_frames
    from thermocal.acquisition.sim.dronecan_nodes import info_response, node_info
    from thermocal.pipeline import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", ["thermocal.pipeline.acquire"])
    t0 = 1.7e9
    dbc, units = encode_frames({"U000": synthetic_samples("U000", 4.0, 200.0, seed=3)},
                               start_time=t0)
    a, b = _unit(seed=5, duration=4.0), _unit(seed=6, duration=4.0)
    dc = to_messages(merge_frames(node_frames(a, 12, t0=t0), node_frames(b, 13, t0=t0)))
    dc[30:30] = info_response(node_info(12), 12, 1, 7, 1, dc[30].timestamp)
    msgs = sorted(dbc + dc, key=lambda m: m.timestamp)
    log = _write(tmp_path / f"bench.{ext}", msgs)
    rig = tmp_path / "rig.yaml"
    rig.write_text("interface: virtual\nunits: {0: U000}\n")
    assert cli.main(["ingest", str(log), "-o", str(tmp_path / "ing"), "--rig", str(rig)]) == 0
    out = capsys.readouterr()
    serial = node_serial(node_info(12)["name"], node_info(12)["unique_id"])
    folder = tmp_path / "ing" / "bench"
    assert sorted(p.stem for p in folder.glob("*.parquet")) == sorted(
        ["U000", serial, "dronecan-node13"])
    assert "3 units" in out.out and serial in out.out and "dronecan-node13" in out.out
    assert "node 13 sent no uavcan.protocol.GetNodeInfo response" in out.err
    rep = json.loads((folder / "ingest.json").read_text())
    assert rep["dronecan"]["nodes"][serial]["id_source"] == "GetNodeInfo"
    assert rep["units"][serial]["rows"] == len(a) and rep["units"][serial]["lost_frames"] == 0
    got = read_samples(folder / f"{serial}.parquet")
    ref = a.assign(time_s=(a.time_s + t0 - msgs[0].timestamp).round(6))
    m = got.merge(ref, on="time_s", suffixes=("", "_ref"))
    assert len(m) == len(got) == len(a)
    assert np.max(np.abs(m.gyro_x - m.gyro_x_ref)) < 1e-6
    assert np.max(np.abs(m.accel_z - m.accel_z_ref)) < 1e-5
    assert read_source(folder / f"{serial}.parquet")["dronecan"]["node_info"]["name"] == \
        node_info(12)["name"]
    u = read_samples(folder / "U000.parquet")
    assert abs(u.time_s.iloc[0] - got.time_s.iloc[0]) < 0.05          # one time base


def test_ingest_of_a_recorder_raw_log_gives_its_dronecan_samples(tmp_path):
    """The recorder's raw.blf holds the nodes' GetNodeInfo responses: ingest finds the
    same unit ids and the same rows as the live recording."""
    from thermocal.acquisition.ingest import ingest_log

    frames = merge_frames(node_frames(_unit(seed=5, duration=3.0), 12),
                          node_frames(_unit(seed=6, duration=3.0), 13))
    # one sender (at infinite speed two senders' clocks would interleave in the raw log)
    summary, nodes, out = _record(tmp_path, frames, {"nodes": {12: "GPS-0012"}},
                                  dbc_units=False)
    live = read_recording(out)
    assert len(live) == 2 and nodes.answered >= 1
    tables, report = ingest_log(out / "raw.blf", {"interface": "virtual",
                                                  "dronecan": {"nodes": {12: "GPS-0012"}}})
    assert set(tables) == set(live)
    for uid in live:
        cols = ["time_s", "gyro_x", "accel_z", "mag_x", "temp_c"]
        np.testing.assert_allclose(tables[uid][cols].to_numpy(), live[uid][cols].to_numpy(),
                                   atol=1e-9, err_msg=uid)
    assert not report["dronecan"]["warnings"]


# ----------------------------------------------------------------------------- --simulate
def test_acquire_simulate_dronecan_nodes_then_fit(tmp_path, capsys):
    """thermocal acquire --simulate 1 --simulate-dronecan 2: DBC unit and two DroneCAN
    nodes on one virtual bus, unit ids from GetNodeInfo; one node's samples fitted; the
    raw log ingests to the same DroneCAN units."""
    import json

    from thermocal.acquisition.dronecan_rx import node_serial
    from thermocal.acquisition.samples import read_samples
    from thermocal.acquisition.sim.dronecan_nodes import node_info
    from thermocal.pipeline.cli import main

    rig = tmp_path / "rig.yaml"
    rig.write_text(f"interface: virtual\nchannel: {_channel()}\nunits: {{0: A1}}\n"
                   "simulate: {source: simulator, config: {duration_s: 240, rate_hz: 100},"
                   f" seed: 2}}\ndronecan: {{info_timeout_s: {ANSWER_S}}}\n")
    out = tmp_path / "acq"
    assert main(["acquire", "--rig", str(rig), "-o", str(out), "--simulate", "1",
                 "--simulate-dronecan", "2", "--speed", "inf"]) == 0
    text = capsys.readouterr()
    serials = [node_serial(node_info(n, 2)["name"], node_info(n, 2)["unique_id"])
               for n in (10, 11)]
    assert all(s in text.out for s in serials) and "A1" in text.out
    assert "warning" not in text.err, text.err
    summary = json.loads((out / "recording.json").read_text())
    dc = summary["dronecan"]
    assert not dc["warnings"] and dc["info_requests"] >= 2
    assert {dc["nodes"][s]["id_source"] for s in serials} == {"GetNodeInfo"}
    files = sorted(p.stem for p in (out / "samples").glob("*.parquet"))
    assert files == sorted(["A1", *serials])
    df = read_samples(out / "samples" / f"{serials[0]}.parquet")
    assert len(df) == dc["units"][serials[0]]["rows"] >= 23_900       # 240 s at 100 Hz
    assert df.temp_c.max() - df.temp_c.min() > 20                     # the simulator's sweep
    cal = tmp_path / "cal.json"
    assert main(["fit", str(out / "samples" / f"{serials[0]}.parquet"), "-o", str(cal)]) == 0
    c = json.loads(cal.read_text())
    assert c["unit_id"] == serials[0] and {"gyro", "accel", "mag"} <= set(c)
    assert main(["ingest", str(out / "raw.blf"), "-o", str(tmp_path / "ing"),
                 "--rig", str(rig)]) == 0
    ing = {p.stem for p in (tmp_path / "ing" / "raw").glob("*.parquet")}
    assert ing == set(files)


def test_ingest_of_frames_serialised_by_the_dronecan_package(tmp_path):
    """Frames made only by the dronecan package (its own Transfer.to_frames, covariance
    arrays filled as a node may send them, float16 mag) in a candump log written by
    python-can's CanutilsLogWriter decode to the values that were sent."""
    import can
    import dronecan

    from thermocal.acquisition.ingest import ingest_log

    u = dronecan.uavcan
    msgs, sent = [], []
    tid = {}

    def put(t, payload, node=25):
        k = type(payload).__name__ + str(dronecan.get_dronecan_data_type(payload).default_dtid)
        tid[k] = (tid.get(k, -1) + 1) & 0x1F
        x = dronecan.transport.Transfer(transfer_id=tid[k], source_node_id=node,
                                        payload=payload, transfer_priority=16)
        for f in x.to_frames():
            msgs.append(can.Message(timestamp=1.7e9 + t, arbitration_id=f.message_id,
                                    data=bytes(f.bytes), is_extended_id=True, channel=0))

    rng = np.random.default_rng(3)
    for i in range(300):                                    # 3 s at 100 Hz
        t = i / 100
        if i % 100 == 0:
            st = u.protocol.NodeStatus(uptime_sec=10 + i // 100)
            put(t, st)
            tm = u.equipment.device.Temperature(device_id=0, temperature=300.0 + i / 100)
            put(t, tm)
        if i % 2 == 0:
            mg = u.equipment.ahrs.MagneticFieldStrength2()
            mg.magnetic_field_ga = [0.2, -0.05, 0.4]
            mg.magnetic_field_covariance = [1e-4, 1e-4, 1e-4]
            put(t, mg)
        g, a = rng.normal(0, 0.01, 3), np.array([0.1, -0.2, 9.8]) + rng.normal(0, 0.01, 3)
        r = u.equipment.ahrs.RawIMU(integration_interval=0.01)
        r.timestamp.usec = int(t * 1e6)
        r.rate_gyro_latest, r.rate_gyro_integral = list(g), list(g * 0.01)
        r.accelerometer_latest, r.accelerometer_integral = list(a), list(a * 0.01)
        r.rate_gyro_covariance = [1e-6] * 3
        r.accelerometer_covariance = [1e-4] * 9
        put(t, r)
        sent.append((t, *g, *a))
    log = tmp_path / "node25.log"
    w = can.CanutilsLogWriter(log)
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    tables, report = ingest_log(log, {"interface": "virtual",
                                      "dronecan": {"nodes": {25: "IMU-25"}}})
    assert report["complete"] and set(tables) == {"IMU-25"}
    df = tables["IMU-25"]
    ref = np.array(sent)
    assert len(df) == len(ref) and not report["dronecan"]["warnings"]
    np.testing.assert_allclose(df[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(), ref[:, 1:4],
                               atol=1e-7)                  # float32 integral / interval
    np.testing.assert_allclose(df["accel_z"].to_numpy(), ref[:, 6], rtol=1e-6)
    np.testing.assert_allclose(df[["mag_x", "mag_y", "mag_z"]].to_numpy()[0],
                               [20.0, -5.0, 40.0], atol=0.02)   # float16 gauss -> µT
    assert abs(df["temp_c"].iloc[-1] - (302.0 - 273.15)) < 0.3       # float16 K: 0.25 K steps
