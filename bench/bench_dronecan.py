"""DroneCAN nodes recorded live: the 8-node target of issue 12.

    python bench/bench_dronecan.py                 # 8 nodes x 600 s, as fast as the recorder takes them
    python bench/bench_dronecan.py --quick         # 8 nodes x 60 s
    python bench/bench_dronecan.py --speed 1       # paced at real time (600 s wall)

Simulated nodes (``acquisition/sim/dronecan_nodes.py``: RawIMU 100 Hz, MagneticFieldStrength2
50 Hz, device.Temperature 1 Hz, NodeStatus 1 Hz each, samples from the simulator) send on a
python-can ``virtual`` bus to the real :class:`~thermocal.acquisition.recorder.Recorder`
(raw BLF, chunks, samples files), which asks every node ``GetNodeInfo`` (the nodes answer)
and names the units from the answers.  The sender waits while the recorder has more than
``--backlog`` frames queued (bounded memory; at ``--speed 1`` it never has to).  Prints frames
sent / decoded / lost, transfers, CRC errors, lost transfers (RawIMU transfer-id jumps),
rows, ids from GetNodeInfo, the DroneCAN decode CPU per frame, and the recorder's whole CPU
(process CPU minus the sending thread) per frame and as a share of one core at the
real-time frame rate.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import threading
import time

import numpy as np

from thermocal.acquisition.recorder import Recorder, open_bus
from thermocal.acquisition.sim.dronecan_nodes import (NodeInfoResponder, frame_nodes,
                                                      merge_frames, node_frames, node_info,
                                                      to_messages)
from thermocal.acquisition.sim.simulator import simulate_unit

SLICE = 20_000


def build(nodes: int, seconds: float) -> dict:
    per = []
    for k in range(nodes):
        df, _ = simulate_unit({"duration_s": seconds, "rate_hz": 100.0}, seed=k)
        per.append(node_frames(df, 10 + k, uptime0=5 + k))
    return merge_frames(*per)


def run(nodes: int, seconds: float, speed: float, backlog: int) -> dict:
    import can

    frames = build(nodes, seconds)
    n = len(frames["t"])
    ch = f"bench-dronecan-{os.getpid()}"
    buses = []

    def factory(rig):
        b = open_bus(rig)
        buses.append(b)
        return b

    tx = can.Bus(interface="virtual", channel=ch, ignore_config=True, preserve_timestamps=True)
    epoch = time.time()
    stamp = [epoch]
    responder = NodeInfoResponder(tx, {m: node_info(m) for m in frame_nodes(frames)},
                                  lambda: stamp[0], epoch)
    sent, sender_cpu = [0], [0.0]
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder({"interface": "virtual", "channel": ch, "units": {}, "dronecan": {},
                        "raw_log": "blf"}, os.path.join(d, "rec"), bus_factory=factory)
        rec.start()

        def queued() -> int:
            return buses[-1].queue.qsize() + len(rec._pending)

        def send():
            wall0 = time.monotonic()
            for i in range(0, n, SLICE):
                while queued() > backlog:
                    responder.answer(0.01)
                part = {k: v[i:i + SLICE] for k, v in frames.items()}
                for m in to_messages(part):
                    if math.isfinite(speed):
                        lag = m.timestamp / speed - (time.monotonic() - wall0)
                        if lag > 0:
                            responder.answer(lag)
                    m.timestamp = stamp[0] = epoch + m.timestamp
                    tx.send(m)
                    sent[0] += 1
                responder.answer(0.0)
            while not done.is_set():
                responder.answer(0.05)
            sender_cpu[0] = time.thread_time()

        done = threading.Event()
        th = threading.Thread(target=send, daemon=True)
        cpu0, t0 = time.process_time(), time.perf_counter()
        th.start()
        while th.is_alive() and sent[0] < n:
            time.sleep(0.2)
        end = time.monotonic() + 60
        dc = rec.dronecan
        while (dc.frames < sent[0] or dc.pending_ids) and time.monotonic() < end:
            time.sleep(0.1)
        summary = rec.stop()
        wall = time.perf_counter() - t0
        blf_mb = os.path.getsize(os.path.join(d, "rec", "raw.blf")) / 2**20
        done.set()
        th.join(10)
        cpu = time.process_time() - cpu0
        tx.shutdown()
    s = summary["dronecan"]
    per = s["nodes"].values()
    return {"nodes": nodes, "sim_s": seconds, "speed": speed, "frames_sent": sent[0],
            "frames_decoded": s["frames"], "lost": sent[0] - s["frames"],
            "transfers": sum(sum(v["transfers"].values()) for v in per),
            "crc_errors": sum(sum(v["crc_errors"].values()) for v in per),
            "lost_transfers": sum(v["lost_transfers"] for v in per),
            "rows": sum(v["rows"] for v in per),
            "rows_expected": nodes * int(round(seconds * 100)),
            "rows_before_first_mag_temp": sum(v["rows_without_mag_or_temp"] for v in per),
            "ids_from_getnodeinfo": sum(v["id_source"] == "GetNodeInfo" for v in per),
            "info_requests": s["info_requests"], "warnings": len(s["warnings"]),
            "wall_s": wall, "decode_us": 1e6 * s["decode_cpu_s"] / max(s["frames"], 1),
            "recorder_cpu_s": cpu - sender_cpu[0], "fps": n / seconds,
            "error": summary["error"], "blf_mb": blf_mb}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--quick", action="store_true", help="60 s of traffic")
    ap.add_argument("--speed", type=float, default=math.inf,
                    help="simulated seconds per wall second (default: as fast as possible)")
    ap.add_argument("--backlog", type=int, default=200_000,
                    help="frames the recorder may have queued before the sender waits")
    a = ap.parse_args(argv)
    r = run(a.nodes, 60.0 if a.quick else a.seconds, a.speed, a.backlog)
    per_frame = 1e6 * r["recorder_cpu_s"] / max(r["frames_sent"], 1)
    print(f"DroneCAN: {r['nodes']} nodes x {r['sim_s']:.0f} s (RawIMU 100 Hz, mag 50 Hz, "
          f"temperature 1 Hz, NodeStatus 1 Hz = {r['fps']:,.0f} frames/s) -> Recorder, "
          f"speed {r['speed']:g}, load {os.getloadavg()[0]:.1f}")
    rows = [("frames sent", f"{r['frames_sent']:,}"),
            ("frames decoded", f"{r['frames_decoded']:,}"),
            ("frames lost", f"{r['lost']:,}"),
            ("transfers", f"{r['transfers']:,}"),
            ("CRC errors", f"{r['crc_errors']}"),
            ("lost transfers (RawIMU transfer id)", f"{r['lost_transfers']}"),
            ("rows (expected)", f"{r['rows']:,} ({r['rows_expected']:,}; "
                                f"{r['rows_before_first_mag_temp']} before the first mag/temp)"),
            ("unit ids from GetNodeInfo", f"{r['ids_from_getnodeinfo']} of {r['nodes']} "
                                          f"({r['info_requests']} requests)"),
            ("warnings", f"{r['warnings']}"),
            ("wall s", f"{r['wall_s']:.1f}"),
            ("raw.blf MB", f"{r['blf_mb']:.1f}"),
            ("DroneCAN decode CPU per frame", f"{r['decode_us']:.1f} us "
                                              f"({r['decode_us'] * r['fps'] / 1e4:.1f} % of a "
                                              "core at the real-time rate)"),
            ("recorder CPU per frame (all: decode, BLF, chunks)",
             f"{per_frame:.1f} us ({per_frame * r['fps'] / 1e4:.1f} % of a core at the "
             "real-time rate)")]
    for k, v in rows:
        print(f"  {k:<52} {v}")
    if r["error"]:
        print(f"  recorder error: {r['error']}")
    ok = (r["lost"] == 0 and r["crc_errors"] == 0 and r["lost_transfers"] == 0
          and r["ids_from_getnodeinfo"] == r["nodes"] and not r["error"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
