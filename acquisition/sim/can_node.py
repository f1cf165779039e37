"""Virtual rig: simulated units as CAN nodes transmitting per the DBC.

Each unit's samples table (the samples contract) is sent row by row:
IMU_GYRO + IMU_ACCEL for every IMU sample (``imu_hz``; default every row),
MAG at ``mag_hz`` and TEMP at ``temp_hz``, every frame encoded by cantools
(:meth:`thermocal.acquisition.can_codec.CanCodec.encode`).  Values outside a signal's
range are clipped and flagged with the ``status`` saturated bit; simulated
units also set bit 0x80.  Up to 16 units share one bus, node id = position
(or ``node_ids``).

Simulated time may run faster than real time (``speed``; ``math.inf`` = as
fast as possible): a frame of sample time ``time_s`` is sent at wall time
``time_s / speed`` after start, stamped ``start_time + time_s`` (the bus is
opened with ``preserve_timestamps``), so the recorder sees the simulated clock.

API::

    sim = start_virtual_units(frames, "sim0", speed=10.0)  # DataFrame(s) or {unit_id: df}
    sim.units        # {node: unit_id}, pass as the rig's "units"
    sim.wait()       # until all frames are sent; sim.stop() ends early; context manager
    sim.frames_sent

:func:`synthetic_samples` makes a still unit on a temperature ramp with the
simulator's sensor model.  Virtual buses only
connect within one process.
"""
from __future__ import annotations

import heapq
import math
import threading
import time
from typing import Iterator

import numpy as np
import pandas as pd

from thermocal.acquisition.can_codec import (ACCEL, GYRO, MAG, MAX_NODES, STATUS_SATURATED, STATUS_SIMULATED,
                                   TEMP, CanCodec)
from thermocal.acquisition.samples import GRAVITY, SENSORS

DEFAULT_RATES = {"imu_hz": None, "mag_hz": 100.0, "temp_hz": 10.0}
_MESSAGE_COLUMNS = [(GYRO, SENSORS["gyro"]), (ACCEL, SENSORS["accel"]), (MAG, SENSORS["mag"]),
                    (TEMP, ["temp_c"])]


def _as_units(frames) -> list[tuple[str, pd.DataFrame]]:
    if isinstance(frames, pd.DataFrame):
        frames = [frames]
    if isinstance(frames, dict):
        items = [(str(k), v) for k, v in frames.items()]
    else:
        items = []
        for df in frames:
            if "unit_id" in df.columns:
                for uid, part in df.groupby(df["unit_id"].astype(str), sort=False):
                    items.append((uid, part))
            else:
                items.append((f"unit{len(items):02d}", df))
    if not items:
        raise ValueError("start_virtual_units: no samples frames given")
    if len(items) > MAX_NODES:
        raise ValueError(f"start_virtual_units: {len(items)} units, a bus carries at most "
                         f"{MAX_NODES}")
    for uid, df in items:
        if "time_s" not in df.columns or "gyro_x" not in df.columns:
            raise ValueError(f"start_virtual_units: unit {uid}: samples need time_s and "
                             "gyro_x/y/z columns (see acquisition/samples.py)")
    return items


def _ticks(t: np.ndarray, rate: float | None) -> np.ndarray:
    """Rows at which a channel of ``rate`` Hz is sampled (every row if None)."""
    if rate is None or len(t) == 0:
        return np.ones(len(t), dtype=bool)
    k = np.floor((t - t[0]) * float(rate) + 1e-9)
    return np.concatenate([[True], np.diff(k) > 0])


class _UnitPlan:
    """Which frames one unit sends, with values clipped to the DBC ranges."""

    def __init__(self, codec: CanCodec, node: int, df: pd.DataFrame, rates: dict):
        self.node = node
        t = df["time_s"].to_numpy(dtype=float)
        self.t = t
        imu = _ticks(t, rates.get("imu_hz"))
        self.plan: list[tuple[str, list[str], np.ndarray, np.ndarray, np.ndarray]] = []
        for name, cols in _MESSAGE_COLUMNS:
            if not all(c in df.columns for c in cols):
                continue
            if name in (GYRO, ACCEL):
                rows = imu
            else:
                rows = imu & _ticks(t, rates.get("mag_hz" if name == MAG else "temp_hz"))
            vals = df[cols].to_numpy(dtype=float)
            rows = rows & np.isfinite(vals).all(axis=1)
            rng = codec.signal_range(name)
            lo = np.array([rng[c][0] for c in cols])
            hi = np.array([rng[c][1] for c in cols])
            clipped = np.clip(vals, lo, hi)
            sat = (clipped != vals).any(axis=1)
            idx = np.flatnonzero(rows)
            if name == ACCEL:
                # accel carries the seq of the gyro frame of the same sample
                seq = (np.cumsum(imu)[idx] - 1) % 256
            else:
                seq = np.arange(len(idx)) % 256
            self.plan.append((name, cols, idx, clipped[idx], np.c_[seq, sat[idx]]))

    def frames(self, codec: CanCodec) -> Iterator[tuple[float, int, int, bytes]]:
        """(time_s, order, arbitration id, data) in time order."""
        its = []
        for order, (name, cols, idx, vals, meta) in enumerate(self.plan):
            its.append(self._message_frames(codec, order, name, cols, idx, vals, meta))
        return heapq.merge(*its)

    def _message_frames(self, codec, order, name, cols, idx, vals, meta):
        node = self.node
        for i in range(len(idx)):
            values = dict(zip(cols, vals[i].tolist()))
            values["seq"] = int(meta[i, 0])
            values["status"] = STATUS_SIMULATED | (STATUS_SATURATED if meta[i, 1] else 0)
            arb, data = codec.encode(name, node, values)
            yield (float(self.t[idx[i]]), order * MAX_NODES + node, arb, data)


class VirtualRig:
    """Simulated units transmitting on a bus from a background thread."""

    def __init__(self, frames, channel: str = "thermocal-sim", *, speed: float = 1.0,
                 rates: dict | None = None, node_ids: dict | None = None,
                 dbc=None, interface: str = "virtual", start_time: float | None = None,
                 bus_kwargs: dict | None = None, extra_frames=None):
        import can

        if not speed or speed <= 0:
            raise ValueError(f"start_virtual_units: speed must be > 0 (got {speed}); "
                             "use math.inf for as fast as possible")
        self.codec = CanCodec(dbc)
        self.units, plans = _plans(self.codec, frames, rates, node_ids)
        self.speed = float(speed)
        self.channel = channel
        self.start_time = time.time() if start_time is None else float(start_time)
        self.t_first = min(float(p.t[0]) for p in plans if len(p.t)) if any(len(p.t) for p in plans) else 0.0
        self.frames_sent = 0
        self.frames_total = sum(len(x[2]) for p in plans for x in p.plan)
        # further frames (e.g. simulated DroneCAN nodes), sent in one time order with the
        # units' own: (time_s, order, arbitration id, data) sorted by time; ids > 0x7FF
        # are 29-bit
        self._extra = extra_frames
        self.last_stamp = self.start_time       # time stamp of the newest frame sent
        self.error: str | None = None
        self.cpu_s = 0.0          # CPU time of the sending thread (encode + bus send)
        self._plans = plans
        kwargs = dict(bus_kwargs or {})
        if interface == "virtual":
            kwargs.setdefault("preserve_timestamps", True)
        self._bus = can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="thermocal-virtual-units",
                                        daemon=True)
        self._thread.start()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def __enter__(self) -> "VirtualRig":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        import can

        try:
            stream = heapq.merge(*(p.frames(self.codec) for p in self._plans),
                                 *([self._extra] if self._extra is not None else []))
            wall0 = time.monotonic()
            fast = math.isinf(self.speed)
            for t, _, arb, data in stream:
                if self._stop.is_set():
                    break
                if not fast:
                    due = wall0 + (t - self.t_first) / self.speed
                    delay = due - time.monotonic()
                    if delay > 0.002:
                        if self._stop.wait(delay):
                            break
                msg = can.Message(timestamp=self.start_time + t, arbitration_id=arb, data=data,
                                  is_extended_id=arb > 0x7FF)
                self._bus.send(msg)
                self.last_stamp = msg.timestamp
                self.frames_sent += 1
        except Exception as exc:  # reported through .error; the thread must not die silently
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.cpu_s = time.thread_time()
            self._done.set()
            self._bus.shutdown()


def _plans(codec: CanCodec, frames, rates: dict | None, node_ids: dict | None
           ) -> tuple[dict[int, str], list[_UnitPlan]]:
    rates = {**DEFAULT_RATES, **(rates or {})}
    units: dict[int, str] = {}
    plans = []
    for i, (uid, df) in enumerate(_as_units(frames)):
        node = int((node_ids or {}).get(uid, i))
        if not 0 <= node < MAX_NODES or node in units:
            raise ValueError(f"start_virtual_units: node id {node} for unit {uid} is out of "
                             f"range 0..{MAX_NODES - 1} or used twice")
        units[node] = uid
        plans.append(_UnitPlan(codec, node, df.reset_index(drop=True), rates))
    return units, plans


def encode_frames(frames, *, rates: dict | None = None, node_ids: dict | None = None, dbc=None,
                  start_time: float = 1.7e9, channel=None) -> tuple[list, dict[int, str]]:
    """All frames the units of ``frames`` would send, as python-can Messages in
    time order (timestamp ``start_time + time_s``), and the node -> unit id map.
    For writing test logs without a bus."""
    import can

    codec = CanCodec(dbc)
    units, plans = _plans(codec, frames, rates, node_ids)
    msgs = [can.Message(timestamp=start_time + t, arbitration_id=arb, data=data,
                        is_extended_id=False, channel=channel)
            for t, _, arb, data in heapq.merge(*(p.frames(codec) for p in plans))]
    return msgs, units


def start_virtual_units(frames, channel: str = "thermocal-sim", *, speed: float = 1.0,
                        rates: dict | None = None, node_ids: dict | None = None, dbc=None,
                        interface: str = "virtual", start_time: float | None = None,
                        bus_kwargs: dict | None = None, extra_frames=None) -> VirtualRig:
    """Start simulated units sending ``frames`` (samples tables) on ``channel``.

    ``rates``: ``imu_hz`` (None = every row), ``mag_hz`` (100), ``temp_hz`` (10).
    ``extra_frames``: further frames sent in one time order with the units' (see
    :class:`VirtualRig`).  Start the recorder first: frames sent before it opens the bus are lost.
    """
    return VirtualRig(frames, channel, speed=speed, rates=rates, node_ids=node_ids, dbc=dbc,
                      interface=interface, start_time=start_time, bus_kwargs=bus_kwargs,
                      extra_frames=extra_frames)


def synthetic_samples(unit_id: str = "SIM01", duration_s: float = 10.0, rate_hz: float = 200.0,
                      seed: int = 0, temp_start_c: float = 20.0,
                      temp_end_c: float = 30.0) -> pd.DataFrame:
    """A samples table of a unit at rest while its temperature ramps.

    The project's one sensor model (:func:`thermocal.acquisition.sim.simulator.simulate_unit`,
    unit ``seed``), held still while the air ramps from ``temp_start_c`` to
    ``temp_end_c`` over ``duration_s``.
    """
    from thermocal.acquisition.sim.simulator import simulate_unit

    ramp = abs(temp_end_c - temp_start_c) / max(duration_s / 60.0, 1e-9)   # °C/min
    cfg = {"unit_id": unit_id, "duration_s": float(duration_s), "rate_hz": float(rate_hz),
           "motion": {"mode": "still"},
           "thermal": {"profile": "chamber", "die_tau_s": 0.0, "self_heat_c": 0.0,
                       "chamber_steps": [[temp_start_c, ramp, 0.0],
                                         [temp_end_c, ramp, max(duration_s, 1.0)]]}}
    df, _ = simulate_unit(cfg, seed=seed)
    return df.drop(columns=["chamber_c"])


def start_simulated_rig(rig, plan: dict | None = None) -> VirtualRig:
    """Start the in-process units of a rig's ``simulate`` section.

    ``simulate``: ``units`` (count: the rig's first N ``units``, then SIMnn;
    or a list of unit ids; default the rig's ``units`` or 2), ``duration_s`` (60), ``speed`` (1.0), ``seed`` (0),
    ``rate_hz`` (200), ``rates`` (mag_hz, temp_hz), ``source``
    (``synthetic`` or ``simulator`` = ``thermocal.acquisition.sim.simulator.simulate_unit``
    with ``config``), ``dronecan_nodes`` (a count: node ids 10, 11, ...; or a list of node
    ids): simulated DroneCAN nodes (RawIMU 100 Hz, mag 50 Hz, temperature 1 Hz, NodeStatus
    1 Hz) sent by the same thread in one time order with the DBC units; the returned rig's
    ``dronecan_nodes`` lists them (:class:`SimulatedRig` answers their GetNodeInfo).
    """
    plan = dict(plan or simulated_rig_plan(rig))
    dc_nodes = plan.pop("dronecan_nodes")
    vr = start_virtual_units(**plan)
    vr.dronecan_nodes = dc_nodes
    return vr


def simulated_rig_plan(rig) -> dict:
    """What :func:`start_simulated_rig` sends, built before anything is sent (the samples
    take a while: built while the recorder is not yet listening, no unit looks silent)."""
    sim = dict(rig.simulate or {})
    ids = assign_simulated_units(rig)
    seed = int(sim.get("seed", 0))
    frames = {uid: _simulated_samples(rig, sim, uid, seed + i) for i, uid in enumerate(ids)}
    extra, dc_nodes = None, []
    if sim.get("dronecan_nodes") is not None:
        from thermocal.acquisition.sim import dronecan_nodes as dcn

        dc_nodes = dcn.simulated_node_ids(sim["dronecan_nodes"])
        extra = dcn.rig_stream(dcn.merge_frames(*(
            dcn.node_frames(_simulated_samples(rig, sim, f"DC{n}", seed + 1000 + n), n,
                            uptime0=3 + j) for j, n in enumerate(dc_nodes))))
    return {"frames": frames, "channel": str(rig.channel), "speed": float(sim.get("speed", 1.0)),
            "rates": sim.get("rates"), "node_ids": {uid: node for node, uid in rig.units.items()},
            "dbc": rig.dbc, "extra_frames": extra, "dronecan_nodes": dc_nodes}


def _simulated_samples(rig, sim: dict, uid: str, seed: int) -> pd.DataFrame:
    """One simulated unit's samples for a rig's ``simulate`` section."""
    source = sim.get("source", "synthetic")
    if source == "simulator":
        from thermocal.acquisition.sim.simulator import simulate_unit

        df, _ = simulate_unit(sim.get("config", {}), seed)
        return df.assign(unit_id=uid)
    if source == "synthetic":
        return synthetic_samples(uid, float(sim.get("duration_s", 60.0)),
                                 float(sim.get("rate_hz", 200.0)), seed)
    raise ValueError(f"{rig.source}: simulate.source is {source!r}; use synthetic or "
                     "simulator")


def assign_simulated_units(rig) -> list[str]:
    """Unit ids of a rig's simulated units; adds them to ``rig.units`` (idempotent)."""
    units = (rig.simulate or {}).get("units")
    if units is None:
        ids = [rig.units[k] for k in sorted(rig.units)] or ["SIM01", "SIM02"]
    elif isinstance(units, int):
        if not 1 <= units <= MAX_NODES:
            raise ValueError(f"{rig.source}: simulate.units = {units}; use 1..{MAX_NODES}")
        ids = [rig.units[k] for k in sorted(rig.units)][:units]      # configured units first
        ids += [f"SIM{i + 1:02d}" for i in range(len(ids), units)]
    else:
        ids = [str(u) for u in units]
    taken = set(rig.units.values())
    free = iter(n for n in range(MAX_NODES) if n not in rig.units)
    for uid in ids:
        if uid not in taken:
            try:
                rig.units[next(free)] = uid
            except StopIteration:
                raise ValueError(f"{rig.source}: more than {MAX_NODES} units on one bus") from None
            taken.add(uid)
    return ids


class SimulatedRig:
    """Bus factory for :class:`~thermocal.acquisition.recorder.Recorder` that also runs
    the rig's ``simulate:`` units.

    ``SimulatedRig(rig)`` adds the simulated units to ``rig.units`` (so pass the
    same :class:`~thermocal.acquisition.recorder.RigConfig` to the recorder);
    calling it opens the rig's virtual bus (again after a bus error); the recorder
    calls :meth:`start` once it listens, reads :attr:`done` and calls :meth:`stop`.
    The real recorder so never imports the simulated rig.
    """

    def __init__(self, rig):
        self.rig = rig
        assign_simulated_units(rig)
        self.sim: VirtualRig | None = None
        self.info_service = None
        spec = (rig.simulate or {}).get("dronecan_nodes")
        if spec is not None:                 # simulated DroneCAN nodes: record them too
            from thermocal.acquisition.dronecan_rx import dronecan_settings
            from thermocal.acquisition.sim.dronecan_nodes import simulated_node_ids

            try:
                nodes = simulated_node_ids(spec)
            except ValueError as exc:
                raise ValueError(f"{rig.source}: {exc}") from None
            if rig.dronecan is None:
                rig.dronecan = {}
            local = dronecan_settings(rig.dronecan, live=True)["local_node_id"]
            if local in nodes:
                raise ValueError(f"{rig.source}: simulated DroneCAN node {local} is the "
                                 "recorder's dronecan.local_node_id; choose other node ids")
        self._plan = simulated_rig_plan(rig)

    def __call__(self, rig):
        from thermocal.acquisition.recorder import open_bus

        return open_bus(rig)

    def start(self) -> None:
        if self.sim is None:
            self.sim = start_simulated_rig(self.rig, self._plan)
            self._plan = None
            if self.sim.dronecan_nodes:
                from thermocal.acquisition.sim.dronecan_nodes import NodeInfoService, node_info

                seed = int((self.rig.simulate or {}).get("seed", 0))
                sim = self.sim
                self.info_service = NodeInfoService(
                    str(self.rig.channel), {n: node_info(n, seed) for n in sim.dronecan_nodes},
                    lambda: sim.last_stamp, sim.start_time)

    @property
    def done(self) -> bool:
        return self.sim is not None and self.sim.done

    @property
    def frames_sent(self) -> int:
        """Frames the simulated units (and nodes) have put on the bus."""
        return self.sim.frames_sent if self.sim is not None else 0

    def stop(self) -> None:
        if self.sim is not None:
            self.sim.stop()
        if self.info_service is not None:
            self.info_service.stop()
            self.info_service = None
