"""The virtual rig for sweeps: simulated chamber server + simulated units, no hardware.

:func:`run_virtual_sweep` runs a :class:`~thermocal.acquisition.sweep.SweepRunner`
sweep on the virtual rig (the simulated chamber server + :class:`SimulatedRecorder`
units whose temperature follows the simulated air with a first-order lag),
time-accelerated or on a virtual clock; :func:`run_virtual_dryer_freezer` does
the same for the operator-guided session.  The units are the simulator's
(:mod:`thermocal.acquisition.sim.simulator` physics through
:mod:`thermocal.acquisition.sim.virtual_rig`);
:func:`thermocal.acquisition.sim.virtual_rig.run_virtual_chamber_sweep` records
them over a virtual CAN bus with the real recorder instead.
"""
from __future__ import annotations

import copy
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..chamber import ChamberClient, ChamberConfig, RealClock, VirtualClock
from ..sweep import DryerFreezerSession, Profile, Rig, SweepRunner
from .virtual_rig import LiveUnit, LiveUnits

class SimulatedRecorder:
    """Virtual units without CAN: the simulator's units written straight to samples files.

    The units are :class:`thermocal.acquisition.sim.virtual_rig.LiveUnit` (the sensor model,
    error parameters and thermal behaviour of :mod:`thermocal.acquisition.sim.simulator`:
    unit k is the unit of ``simulate_unit(config, seed + k)``), on one fixture
    (:class:`~thermocal.acquisition.sim.virtual_rig.LiveUnits`); the die follows ``air_c()``
    with a lag drawn per unit from ``tau_s`` and self-heats by ``self_heat_c``.
    Samples (``rate_hz`` on the run clock) are generated up to ``clock.now()``
    whenever :meth:`status` or :meth:`stop` is called (deterministic on a
    :class:`VirtualClock`) and, as the CAN recorder does, written as crash-safe
    ``chunks/chunk-NNNNNN.parquet`` at least every ``flush_interval_s`` wall
    seconds (a background thread on a wall clock), so a ``kill -9`` loses at most
    that and ``thermocal acquire --recover`` merges the rest.  On a wall clock,
    ``status.json`` says after each take what a kill would lose, as the CAN
    recorder's does: ``received_time_s`` (the newest sample generated),
    ``received_samples``, each unit's ``last_time_s`` (the newest written to a
    chunk), ``chunks_written``; a take that leaves more than ``flush_interval_s``
    times the clock's speed unwritten is flushed at once, so the run time at risk
    is bounded by the run clock, whatever the load on the machine.
    ``stop()`` merges them into one samples file per unit (``samples/<unit_id>.parquet``,
    the samples contract, with ``chamber_c``) and
    returns their paths and each unit's truth (seed, thermal lag, the
    simulator's error parameters).  ``motion="swing"``: holds of about
    ``hold_s`` at random attitudes joined by rotations (orientation coverage);
    ``"still"``: level.  :func:`thermocal.acquisition.sim.virtual_rig.run_virtual_chamber_sweep`
    records the same units over CAN instead.
    """

    def __init__(self, unit_ids: list[str], air_c: Callable[[], float], clock, out_dir,
                 rate_hz: float = 1.0, seed: int = 0, tau_s: tuple[float, float] = (90.0, 180.0),
                 self_heat_c: float = 1.5, motion: str = "still", hold_s: float = 5.0,
                 config: dict | None = None):
        self.unit_ids = list(unit_ids)
        self.out_dir = Path(out_dir)
        taus = np.random.default_rng(seed).uniform(*tau_s, len(self.unit_ids))
        units = []
        for k, uid in enumerate(self.unit_ids):
            cfg = copy.deepcopy(config or {})
            cfg.setdefault("thermal", {}).update(die_tau_s=float(taus[k]),
                                                  self_heat_c=float(self_heat_c))
            cfg["rate_hz"] = float(rate_hz)
            units.append(LiveUnit(uid, seed + k, cfg))
        moves = [max(1.0, 2.0 / rate_hz), max(2.0, 4.0 / rate_hz)]
        self.live = LiveUnits(units, air_c, clock, rate_hz=rate_hz, seed=seed,
                              motion={"mode": motion, "hold_s": [0.5 * hold_s, 1.5 * hold_s],
                                      "move_s": moves})
        self._chunks: list[list[dict]] = [[] for _ in self.unit_ids]
        self._last: list[dict | None] = [None] * len(self.unit_ids)
        self.running = False
        self._lock = threading.RLock()
        self._unflushed: list[list[dict]] = [[] for _ in self.unit_ids]
        self._chunk_no, self._last_flush = 0, time.monotonic()
        self._stop_flusher = threading.Event()
        self._thread = None
        self._received = 0                                  # samples generated (taken)
        self._received_t: float | None = None               # the newest of them
        self._written_t: list[float | None] = [None] * len(self.unit_ids)   # in chunks

    #: wall seconds between chunk files (as the CAN recorder's flush_interval_s)
    flush_interval_s = 0.5

    def _take(self, chunks: dict[str, dict]) -> None:
        for k, uid in enumerate(self.unit_ids):
            if uid in chunks:
                self._chunks[k].append(chunks[uid])
                self._last[k] = chunks[uid]
                self._unflushed[k].append(chunks[uid])
                t = chunks[uid]["time_s"]
                if len(t):
                    self._received += len(t)
                    last = float(t[-1])
                    self._received_t = last if self._received_t is None else \
                        max(self._received_t, last)

    def _at_risk_s(self) -> float:
        """Run seconds generated but not written to a chunk yet (what a kill would lose)."""
        if self._received_t is None:
            return 0.0
        written = [t for t in self._written_t if t is not None]
        return self._received_t - (min(written) if len(written) == len(self._written_t)
                                   else -math.inf)

    def _flush_due(self) -> bool:
        """A flush interval passed on the wall clock, or more than one interval of run
        time (at the clock's speed) is unwritten."""
        return (time.monotonic() - self._last_flush >= self.flush_interval_s
                or self._at_risk_s() > self.flush_interval_s * self._speed())

    def _speed(self) -> float:
        """Run seconds per wall second (a virtual clock: infinite)."""
        return float(getattr(self.live.clock, "speed", math.inf))

    def _write_status(self) -> None:
        """``status.json`` (wall-clock runs): what is generated, what is written."""
        from ..samples import write_json_atomic

        write_json_atomic(self.out_dir / "status.json", {
            "running": self.running, "received_samples": self._received,
            "received_time_s": self._received_t, "chunks_written": self._chunk_no,
            "flush_interval_s": self.flush_interval_s, "speed": self._speed(),
            "units": {uid: {"last_time_s": t} for uid, t in zip(self.unit_ids,
                                                                 self._written_t)}})

    def _frame(self, uid: str, parts: list[dict]):
        import pandas as pd
        cat = {key: np.concatenate([c[key] for c in parts])
               for key in ("time_s", "temp_c", "gyro", "accel", "mag", "chamber_c")}
        df = pd.DataFrame({"time_s": cat["time_s"], "unit_id": uid, "temp_c": cat["temp_c"]})
        for sensor in ("gyro", "accel", "mag"):
            for j, axis in enumerate("xyz"):
                df[f"{sensor}_{axis}"] = cat[sensor][:, j]
        df["chamber_c"] = cat["chamber_c"]
        return df

    def _flush(self) -> None:
        """New samples to ``chunks/chunk-NNNNNN.parquet`` (crash safety: a kill -9 loses
        at most the last ``flush_interval_s``; ``thermocal acquire --recover`` merges them)."""
        import pandas as pd

        from ..recorder import write_chunk
        frames = [self._frame(uid, parts) for uid, parts in zip(self.unit_ids, self._unflushed)
                  if parts and sum(len(c["k"]) for c in parts)]
        self._unflushed = [[] for _ in self.unit_ids]
        self._last_flush = time.monotonic()
        if frames:
            self._chunk_no += 1
            write_chunk(self.out_dir, self._chunk_no, pd.concat(frames, ignore_index=True))
            for k in range(len(self.unit_ids)):
                if self._last[k] is not None and len(self._last[k]["time_s"]):
                    self._written_t[k] = float(self._last[k]["time_s"][-1])

    def _flusher(self) -> None:
        while not self._stop_flusher.wait(self.flush_interval_s):
            with self._lock:
                if self.running:
                    self._take(self.live.advance())
                    self._flush()
                    self._write_status()

    def start(self) -> None:
        self._last_flush = time.monotonic()
        self._take(self.live.start())
        self.running = True
        if isinstance(self.live.clock, RealClock):    # wall-clock run: flush in the background
            self._thread = threading.Thread(target=self._flusher, daemon=True,
                                            name="simulated-recorder-flush")
            self._thread.start()

    def status(self) -> dict[str, dict]:
        with self._lock:
            if self.running:
                self._take(self.live.advance())
                if self._flush_due():
                    self._flush()
                if self._thread is not None:
                    self._write_status()
            out = {}
            for k, uid in enumerate(self.unit_ids):
                last = self._last[k]
                if last is not None:
                    out[uid] = {"temp_c": float(last["temp_c"][-1]),
                                "time_s": float(last["time_s"][-1]),
                                "accel": last["accel"][-1].tolist(),
                                "samples": sum(len(c["k"]) for c in self._chunks[k])}
            return out

    def stop(self) -> dict:
        from ..recorder import finalize_recording
        if self._thread is not None:
            self._stop_flusher.set()
            self._thread.join(10)
        with self._lock:
            if self.running:
                self._take(self.live.advance())
                self._flush()
            self.running = False
            if self._thread is not None:
                self._write_status()
        counts = {uid: sum(len(c["k"]) for c in self._chunks[k])
                  for k, uid in enumerate(self.unit_ids)}
        files = {uid: str(p) for uid, p in finalize_recording(self.out_dir).items()}
        truth = {}
        for u in self.live.units:
            th = u.cfg["thermal"]
            truth[u.unit_id] = {"seed": u.seed, "tau_s": th["die_tau_s"],
                                "self_heat_c": th["self_heat_c"], "t_ref_c": u.cfg["t_ref_c"],
                                "errors": u.errors}
        return {"kind": "simulated", "files": files, "truth": truth, "samples": counts}


DEMO_PROFILE = {
    "name": "demo-25-85-m40-25",
    "poll_s": 10.0,
    "stability": {"pv_tolerance_c": 0.5, "unit_slope_c_per_min": 0.1, "slope_window_s": 120.0},
    "steps": [
        {"setpoint_c": 25.0, "soak_s": 300.0},
        {"ramp_to_c": 85.0, "rate_c_per_min": 5.0, "soak_s": 600.0},
        {"setpoint_c": -40.0, "soak_s": 600.0},
        {"setpoint_c": 25.0, "soak_s": 300.0},
    ],
}


def virtual_rig(n_units: int = 3, **safety) -> dict:
    return {"rig": "virtual", "virtual": True, "operator": "demo",
            "units": [{"id": f"SIM{k + 1:04d}", "rated_temp_c": [-40.0, 85.0]}
                      for k in range(n_units)],
            "chamber": {"map": "generic", "setpoint_limits_c": [-45.0, 90.0],
                        "timeout_s": 1.0, "retries": 3, "backoff_s": 1.0, "backoff_max_s": 30.0},
            "safety": {"safe_setpoint_c": 25.0, **safety}}


def run_virtual_sweep(out_dir, profile=None, n_units: int = 3, speed: float | None = None, *,
                      rig=None, physics: dict | None = None, seed: int = 0,
                      progress: str = "off", clock=None, rate_hz: float = 1.0,
                      operator: str = "", on_server: Callable[[Any, Any], Any] | None = None) -> dict:
    """A sweep on the virtual rig: simulated chamber server + simulated units.

    ``speed=None`` runs on a :class:`VirtualClock` (as fast as possible,
    deterministic); a number runs on a wall clock accelerated by that factor.
    ``on_server(server, clock)`` is called before the run (tests use it to
    schedule an outage).  Returns the run record dict; the samples files and
    ``run.json`` are in ``out_dir``.
    """
    from .chamber_sim import ChamberSimServer

    out_dir = Path(out_dir)
    prof = Profile.load(profile if profile is not None else DEMO_PROFILE)
    rig = Rig.load(rig if rig is not None else virtual_rig(n_units))
    clock = clock or (VirtualClock() if not speed else RealClock(speed))
    chamber_cfg = rig.chamber or ChamberConfig()
    sim_physics = {"start_c": 22.0, "lag_s": 60.0, "max_rate_c_per_min": 8.0, **(physics or {})}
    server = ChamberSimServer(chamber_cfg.map, physics=sim_physics, clock=clock).start()
    try:
        cfg = ChamberConfig.from_dict({**chamber_cfg.to_dict(), "host": server.host,
                                       "port": server.port, "transport": "tcp"})
        client = ChamberClient(cfg, clock=clock, register_map=server.map)
        recorder = SimulatedRecorder([u.id for u in rig.units], server.physics.advance, clock,
                                     out_dir, rate_hz=rate_hz, seed=seed)
        if on_server is not None:
            on_server(server, clock)
        runner = SweepRunner(client, recorder, prof, rig, out_dir, clock=clock,
                             progress=progress, operator=operator,
                             extra={"virtual": {"simulator": server.describe(),
                                                "clock": type(clock).__name__,
                                                "speed": getattr(clock, "speed", None)}})
        return runner.run()
    finally:
        server.close()


class _ScriptedAir:
    """Air around the units in a virtual dryer/freezer session (room, dryer, freezer)."""

    def __init__(self, clock, room_c=22.0, dryer_c=70.0, freezer_c=-25.0, tau_s=60.0):
        self.clock, self.room, self.dryer, self.freezer, self.tau = clock, room_c, dryer_c, \
            freezer_c, tau_s
        self.goal, self.value, self.t = room_c, room_c, clock.now()

    def phase(self, name: str) -> None:
        self()
        self.goal = {"heat": self.dryer, "cool": self.freezer}.get(name, self.room)

    def __call__(self) -> float:
        now = self.clock.now()
        self.value += (self.goal - self.value) * (1 - math.exp(-(now - self.t) / self.tau))
        self.t = now
        return self.value


def run_virtual_dryer_freezer(out_dir, profile=None, n_units: int = 2, *, seed: int = 0,
                              clock=None, progress: str = "off") -> dict:
    """A dryer/freezer session on virtual units with a scripted 'operator' (no prompts)."""
    prof = Profile.load(profile if profile is not None else
                        {"name": "virtual-dryer-freezer", "mode": "dryer-freezer",
                         "dryer_freezer": {"hot_c": 55.0, "span_c": 60.0, "coverage": 0.5}})
    clock = clock or VirtualClock()
    rig = Rig.load({**virtual_rig(n_units), "chamber": None})
    air = _ScriptedAir(clock)
    recorder = SimulatedRecorder([u.id for u in rig.units], air, clock, out_dir, seed=seed,
                                 tau_s=(40.0, 80.0), motion="swing", hold_s=3.0, rate_hz=2.0)
    sess = DryerFreezerSession(recorder, prof, rig, out_dir, clock=clock, prompt=lambda t: None,
                               on_phase=air.phase, progress=progress)
    return sess.run()
