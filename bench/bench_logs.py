"""Flight-controller logs and DroneCAN: ingest speed, memory, and the 8-node DroneCAN run.

    python bench/bench_logs.py                 # ULog + DataFlash of 1 M samples per topic, DroneCAN 8 nodes x 10 min
    python bench/bench_logs.py --quick         # 200 k samples per topic, DroneCAN 8 nodes x 1 min
    python bench/bench_logs.py --no-dronecan
    python bench/bench_logs.py --no-dronecan --large-mb 1000   # also a ~1 GB log of each format

Prints one table: per format the log size, samples per sensor topic, and two runs,
each in a fresh process: "table" = ``read_flight_log`` + ``log_to_samples`` (the whole
samples table in memory, as the tests use it) and "ingest" = ``ingest_flight_log``
(read, chunked samples table, Parquet written: what ``thermocal ingest`` does); per run
the wall and CPU seconds, the rate in samples per CPU second per topic (one core), and
the peak memory (RSS, VmHWM) relative to the log size, with the machine's 1-minute
load average (the figures scale with it on a shared machine).  ``--large-mb`` writes
a log of about that size per format (in pieces, appended) and runs "ingest" on it:
the memory a large log needs.  Then the DroneCAN run: 8 simulated nodes (RawIMU
100 Hz, MagneticFieldStrength2 50 Hz, device.Temperature 1 Hz, NodeStatus 1 Hz) sent
on a python-can virtual bus as fast as it takes them and decoded by the recorder's
DroneCAN receiver: frames sent / received / lost, transfers, rows, decode CPU per frame.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent


def synthetic(n: int, rate_hz: float = 400.0, seed: int = 0) -> pd.DataFrame:
    """n rows of plausible IMU/mag readings on a slow temperature ramp (no physics needed
    to time a reader)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    df = pd.DataFrame({"time_s": t, "unit_id": "BENCH",
                       "temp_c": 20 + 40 * t / max(t[-1], 1) + rng.normal(0, 0.05, n)})
    for k, c in enumerate("xyz"):
        df[f"gyro_{c}"] = rng.normal(0, 0.01, n)
        df[f"accel_{c}"] = rng.normal([0, 0, 9.81][k], 0.02, n)
        df[f"mag_{c}"] = rng.normal([20, 5, -40][k], 0.2, n)
    return df


def _measure(mode: str, path: str) -> dict:
    """Run in a fresh process: time and peak RSS of one log into samples ("table") or
    into a Parquet samples file ("ingest")."""
    from thermocal.acquisition.logs import (ingest_flight_log, log_to_samples,
                                            read_flight_log)

    t, c = time.perf_counter(), time.process_time()
    if mode == "table":
        log = read_flight_log(path)
        df, _ = log_to_samples(log)
        rows = len(df)
        per_topic = max(len(s) for v in log.streams.values() for s in v)
        topics = sum(len(v) for v in log.streams.values())
    else:
        with tempfile.TemporaryDirectory(dir=Path(path).parent) as out:
            r = ingest_flight_log(path, out)
        rows = sum(u["rows"] for u in r["units"].values())
        per_topic = max(x["samples"] for v in r["available"].values() for x in v)
        topics = sum(len(v) for v in r["available"].values())
    wall = time.perf_counter() - t
    cpu = time.process_time() - c
    return {"wall_s": wall, "cpu_s": cpu, "rows": rows, "per_topic": per_topic,
            "topics": topics, "peak_rss_mb": _peak_mb(), "load": os.getloadavg()[0]}


def _peak_mb() -> float:
    """This process's peak RSS (VmHWM; ru_maxrss would include the parent's before exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _data_start(kind: str, data: bytes) -> int:
    """Offset of the first sensor message of a log written by the simulator (after the
    definitions, parameters and subscriptions)."""
    from thermocal.acquisition.sim.fc_logs import DF_FORMATS, _df_dtype

    if kind == "ULog":
        pos = 16
        while data[pos + 2] != ord("D"):
            pos += 3 + int.from_bytes(data[pos:pos + 2], "little")
        return pos
    length = {tid: _df_dtype(name).itemsize for name, (tid, _, _) in DF_FORMATS.items()}
    pos = 0
    while data[pos + 2] != DF_FORMATS["IMU"][0]:
        pos += length[data[pos + 2]]
    return pos


def write_log(kind: str, path: Path, n: int, piece: int = 1_000_000) -> Path:
    """A simulator-layout log of ``n`` samples per topic, written ``piece`` samples at a
    time (each piece's messages appended to the first piece's file), so a log of any
    size costs one piece of memory to make."""
    from thermocal.acquisition.sim.fc_logs import write_dataflash, write_ulog

    writer = write_ulog if kind == "ULog" else write_dataflash
    seg = path.with_name("piece" + path.suffix)
    with open(path, "wb") as out:
        for k, a in enumerate(range(0, n, piece)):
            df = synthetic(min(piece, n - a), seed=k)
            df["time_s"] += a / 400.0
            writer(seg, df)
            data = seg.read_bytes()
            out.write(data if k == 0 else data[_data_start(kind, data):])
            del df, data
    seg.unlink()
    return path


def measure(mode: str, path: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--measure", mode, str(path)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_format(kind: str, n: int, tmp: Path, modes=("table", "ingest")) -> list[dict]:
    path = write_log(kind, tmp / ("bench.ulg" if kind == "ULog" else "bench.bin"), n)
    rows = []
    for mode in modes:
        r = measure(mode, path)
        r.update(kind=kind, mode=mode, size_mb=path.stat().st_size / 2**20)
        rows.append(r)
    path.unlink()
    return rows


def _print_row(r: dict) -> None:
    print(f"{r['kind']:<10} {r['mode']:<7} {r['size_mb']:>7.1f} {r['per_topic']:>12,} "
          f"{r['topics']:>6} {r['wall_s']:>7.2f} {r['cpu_s']:>6.2f} "
          f"{r['per_topic'] / r['cpu_s']:>20,.0f} {r['peak_rss_mb']:>12.0f} "
          f"{r['peak_rss_mb'] / r['size_mb']:>8.2f} {r['load']:>5.1f}", flush=True)


def bench_dronecan(nodes: int, seconds: float) -> dict:
    import can

    from thermocal.acquisition.dronecan_rx import DroneCANDecoder
    from thermocal.acquisition.sim.dronecan_nodes import merge_frames, node_frames, to_messages

    per_node = []
    for k in range(nodes):
        df = synthetic(int(seconds * 100), rate_hz=100.0, seed=k)
        per_node.append(node_frames(df, 10 + k, uptime0=k))
    frames = merge_frames(*per_node)
    del per_node
    n = len(frames["t"])
    ch = f"bench-dc-{os.getpid()}"
    tx = can.Bus(interface="virtual", channel=ch, ignore_config=True, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=ch, ignore_config=True)
    dec = DroneCANDecoder({10 + k: f"NODE{k}" for k in range(nodes)})
    sent = [0]

    def send():
        for i in range(0, n, 50_000):
            while rx.queue.qsize() > 200_000:     # bounded memory: the reader drains it
                time.sleep(0.01)
            for m in to_messages({k: v[i:i + 50_000] for k, v in frames.items()}):
                tx.send(m)
                sent[0] += 1

    th = threading.Thread(target=send, daemon=True)
    t = time.perf_counter()
    th.start()
    got, rows, batch = 0, 0, []
    while got < n:
        m = rx.recv(timeout=5.0)
        if m is None:
            break
        batch.append(m)
        got += 1
        if len(batch) >= 20_000:
            dec.feed(batch)
            r = dec.emit()
            rows += 0 if r is None else len(r)
            batch = []
    dec.feed(batch)
    r = dec.emit(final=True)
    rows += 0 if r is None else len(r)
    wall = time.perf_counter() - t
    th.join(10)
    tx.shutdown()
    rx.shutdown()
    s = dec.summary()
    transfers = sum(sum(v["transfers"].values()) for v in s["nodes"].values())
    crc = sum(sum(v["crc_errors"].values()) for v in s["nodes"].values())
    return {"nodes": nodes, "sim_s": seconds, "frames_sent": sent[0], "frames_received": got,
            "lost": sent[0] - got, "decoded_frames": s["frames"], "transfers": transfers,
            "crc_errors": crc, "rows": rows, "wall_s": wall,
            "decode_us_per_frame": 1e6 * s["decode_cpu_s"] / max(s["frames"], 1),
            "bus_fps_needed": n / seconds, "warnings": len(s["warnings"])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--samples", type=int, default=None, help="samples per sensor topic")
    ap.add_argument("--no-dronecan", action="store_true", help="only the log formats")
    ap.add_argument("--large-mb", type=float, default=0,
                    help="also ingest a log of about this many MB per format (memory)")
    ap.add_argument("--measure", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.measure:
        print(json.dumps(_measure(*a.measure)))
        return 0
    n = a.samples or (200_000 if a.quick else 1_000_000)
    print(f"{'log':<10} {'run':<7} {'MB':>7} {'samples/topic':>12} {'topics':>6} "
          f"{'wall s':>7} {'CPU s':>6} {'samples/CPU-s/topic':>20} {'peak RSS MB':>12} "
          f"{'RSS/log':>8} {'load':>5}")
    with tempfile.TemporaryDirectory() as d:
        for kind in ("ULog", "DataFlash"):
            for r in bench_format(kind, n, Path(d)):
                _print_row(r)
        for kind in ("ULog", "DataFlash") if a.large_mb else ():
            per_sample = {"ULog": 136.0, "DataFlash": 89.0}[kind]     # bytes per sample row
            big = int(a.large_mb * 2**20 / per_sample)
            for r in bench_format(kind, big, Path(d), modes=("ingest",)):
                _print_row(r)
    if a.no_dronecan:
        return 0
    r = bench_dronecan(8, 60.0 if a.quick else 600.0)
    print(f"\nDroneCAN: {r['nodes']} nodes x {r['sim_s']:.0f} s simulated (RawIMU 100 Hz, "
          f"mag 50 Hz, temperature 1 Hz, NodeStatus 1 Hz) on a virtual bus, as fast as possible")
    print(f"  frames sent {r['frames_sent']:,}, received {r['frames_received']:,}, lost "
          f"{r['lost']}, CRC errors {r['crc_errors']}, transfers {r['transfers']:,}, rows "
          f"{r['rows']:,}, warnings {r['warnings']}")
    print(f"  wall {r['wall_s']:.1f} s for {r['sim_s']:.0f} s of traffic "
          f"({r['bus_fps_needed']:,.0f} frames/s on the bus); decode "
          f"{r['decode_us_per_frame']:.1f} us CPU per frame "
          f"({r['decode_us_per_frame'] * r['bus_fps_needed'] / 1e4:.1f} % of a core in real time)")
    return 0 if r["lost"] == 0 and r["crc_errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
