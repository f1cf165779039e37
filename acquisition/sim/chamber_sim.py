"""Simulated climatic chamber: a real pymodbus Modbus TCP server.

The server is built on the current ``pymodbus.simulator`` API (``SimDevice``
holding ``SimData`` register blocks laid out from a chamber register map, see
:mod:`thermocal.acquisition.chamber`) with an ``action`` hook that computes the air
temperature on every request, so the very same :class:`ChamberClient` drives
the simulator and a real controller.

Physics (:class:`ChamberPhysics`): the controller's internal target moves
towards the setpoint at most ``max_rate_c_per_min`` (ramp-rate limit); the air
follows that target with a first-order lag ``lag_s``; ``overshoot`` > 0 makes
it a second-order (under-damped) response with that fractional overshoot.
When stopped (run register off) the air relaxes towards ``ambient_c``.  The
state is advanced lazily to ``clock.now()`` on every access, so with a
:class:`~thermocal.acquisition.chamber.VirtualClock` the simulation is deterministic and
with an accelerated :class:`~thermocal.acquisition.chamber.RealClock` it runs faster
than real time.

``ChamberSimServer`` runs the server on its own asyncio loop in a background
thread (``start()``/``stop()``/``close()``; ``stop()`` then ``start()`` again
simulates an outage on the same port; the physics keeps running meanwhile).
``thermocal chamber-sim`` serves one from the command line.
"""
from __future__ import annotations

import asyncio
import logging
import math
import threading
from dataclasses import asdict, dataclass

import numpy as np

from ..chamber import RealClock, RegisterMap

log = logging.getLogger(__name__)


@dataclass
class PhysicsParams:
    start_c: float = 22.0
    ambient_c: float = 22.0
    max_rate_c_per_min: float = 5.0      # heating ramp limit
    cool_rate_c_per_min: float | None = None   # cooling ramp limit (default: same)
    lag_s: float = 60.0                  # first-order lag of the air behind the target
    overshoot: float = 0.0               # 0 = first-order; e.g. 0.1 = 10 % overshoot
    noise_c: float = 0.0                 # PV read noise, 1 sigma
    seed: int = 0
    fault: str | None = None             # None | "stuck" (air no longer follows)

    @classmethod
    def from_dict(cls, d: dict | None) -> "PhysicsParams":
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"chamber simulator: unknown setting '{sorted(unknown)[0]}'; known: "
                             + ", ".join(cls.__dataclass_fields__))
        p = cls(**d)
        if p.lag_s <= 0 or p.max_rate_c_per_min <= 0:
            raise ValueError("chamber simulator: lag_s and max_rate_c_per_min must be > 0")
        if not 0 <= p.overshoot < 1:
            raise ValueError("chamber simulator: overshoot must be in [0, 1)")
        if p.fault not in (None, "stuck"):
            raise ValueError(f"chamber simulator: fault '{p.fault}' must be null or 'stuck'")
        return p


class ChamberPhysics:
    """Air temperature of a chamber following its setpoint; thread-safe, lazy."""

    def __init__(self, params: PhysicsParams | dict | None = None, clock=None,
                 setpoint_c: float | None = None, running: bool = True):
        self.p = params if isinstance(params, PhysicsParams) else PhysicsParams.from_dict(params)
        self.clock = clock or RealClock()
        self._lock = threading.RLock()
        self._t = self.clock.now()
        self.air_c = self.p.start_c
        self._v = 0.0                      # d(air)/dt for the second-order response
        self._target = self.p.start_c      # ramp-limited internal target
        self.setpoint_c = self.p.start_c if setpoint_c is None else float(setpoint_c)
        self.running = running
        self._rng = np.random.default_rng(self.p.seed)
        self.history: list[tuple[float, str, float]] = []   # (t, what, value) writes
        if self.p.overshoot > 0:
            lo = math.log(self.p.overshoot)
            self._zeta = -lo / math.sqrt(math.pi ** 2 + lo ** 2)
        else:
            self._zeta = None

    def advance(self, now: float | None = None) -> float:
        """Integrate up to ``now`` (default clock.now()); returns the air temperature."""
        with self._lock:
            now = self.clock.now() if now is None else now
            dt_total = now - self._t
            if dt_total <= 0:
                return self.air_c
            p = self.p
            h_max = min(p.lag_s / 20.0, 5.0)
            n = max(1, math.ceil(dt_total / h_max))
            h = dt_total / n
            up = p.max_rate_c_per_min / 60.0
            down = (p.cool_rate_c_per_min or p.max_rate_c_per_min) / 60.0
            goal = self.setpoint_c if self.running else p.ambient_c
            for _ in range(n):
                d = goal - self._target
                self._target += min(d, up * h) if d > 0 else max(d, -down * h)
                if p.fault == "stuck":
                    continue
                if self._zeta is None:
                    self.air_c += (self._target - self.air_c) * (1.0 - math.exp(-h / p.lag_s))
                else:
                    wn = 1.0 / p.lag_s
                    a = wn * wn * (self._target - self.air_c) - 2 * self._zeta * wn * self._v
                    self._v += a * h
                    self.air_c += self._v * h
            self._t = now
            return self.air_c

    def read_pv(self) -> float:
        with self._lock:
            x = self.advance()
            if self.p.noise_c > 0:
                x += float(self._rng.normal(0.0, self.p.noise_c))
            return x

    def set_setpoint(self, value_c: float) -> None:
        with self._lock:
            self.advance()
            self.setpoint_c = float(value_c)
            self.history.append((self._t, "setpoint", float(value_c)))

    def set_running(self, running: bool) -> None:
        with self._lock:
            self.advance()
            self.running = bool(running)
            self.history.append((self._t, "run", float(running)))

    def state(self) -> dict:
        with self._lock:
            self.advance()
            return {"t_s": self._t, "air_c": self.air_c, "setpoint_c": self.setpoint_c,
                    "target_c": self._target, "running": self.running}


class ChamberSimServer:
    """A Modbus TCP server (pymodbus ``SimDevice``) in front of :class:`ChamberPhysics`."""

    def __init__(self, register_map: str | RegisterMap = "generic", physics=None, clock=None,
                 host: str = "127.0.0.1", port: int = 0, device_id: int = 1,
                 framer: str = "socket", hardware_limits_c: tuple[float, float] | None = None):
        self.map = register_map if isinstance(register_map, RegisterMap) else \
            RegisterMap.load(register_map)
        self.clock = clock or (physics.clock if isinstance(physics, ChamberPhysics) else RealClock())
        if isinstance(physics, ChamberPhysics):
            self.physics = physics
        else:
            self.physics = ChamberPhysics(physics, clock=self.clock,
                                          running="run" not in self.map.registers)
        self.host = host
        self.port = int(port)
        self.device_id = int(device_id)
        if framer not in ("socket", "rtu"):
            raise ValueError(f"chamber simulator: framer '{framer}' must be socket or rtu")
        self.framer = framer
        self.hardware_limits_c = hardware_limits_c or self.map.limits_c or (-70.0, 180.0)
        self.requests = 0
        self.refused_writes: list[float] = []
        # stored-profile emulation (maps with a ``profile:`` section): while a profile
        # runs it drives the air to ``profile_setpoint_c`` and a written set point
        # only takes effect once the profile is terminated, as on the controller
        self.profile_setpoint_c = 60.0
        self.profile_state = "idle"
        self.profile_number: int | None = None
        self.profile_step: int | None = None
        self._profile_args: dict[str, int] = {}
        self.static_sp = self.physics.setpoint_c
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server = None

    # -- register layout
    def build_device(self):
        """The pymodbus ``SimDevice`` for this map (registers start at zero, see action)."""
        from pymodbus.simulator import DataType, SimData, SimDevice
        blocks = []
        spans = []
        for role, spec in sorted(self.map.registers.items(), key=lambda kv: kv[1].address):
            spans.append((spec.address, spec.count, not spec.writable))
        taken = {a for a0, n, _ in spans for a in range(a0, a0 + n)}
        if self.map.profile is not None:
            spans += [(a, 1, False) for a in self.map.profile.addresses() if a not in taken]
        for a0, n, ro in sorted(spans):
            blocks.append(SimData(address=a0, count=n, values=0, datatype=DataType.REGISTERS,
                                  readonly=ro))
        return SimDevice(id=self.device_id, simdata=blocks, action=self._action)

    def _profile_status(self) -> int:
        p = self.map.profile
        return {"running": p.running[0], "paused": (p.paused or p.running)[0]}.get(
            self.profile_state, p.idle)

    def _profile_write(self, address: int, value: int) -> None:
        """A write to a profile register: store start arguments, act on a command."""
        p, ph = self.map.profile, self.physics
        for w in p.start[:-1]:
            if w.address == address and isinstance(w.value, str):
                self._profile_args[w.value] = value

        def hit(action):
            cmd = getattr(p, action)
            return bool(cmd) and cmd[-1].address == address and cmd[-1].value == value
        if hit("start"):
            self.profile_state = "running"
            self.profile_number = self._profile_args.get("profile")
            self.profile_step = self._profile_args.get("step")
            ph.set_setpoint(self.profile_setpoint_c)
        elif hit("hold") and self.profile_state == "running":
            self.profile_state = "paused"
        elif hit("resume") and self.profile_state == "paused":
            self.profile_state = "running"
        elif hit("terminate") and self.profile_state != "idle":
            self.profile_state = "idle"
            ph.set_setpoint(self.static_sp)      # back to the static set point

    def _put(self, regs: list[int], start: int, role: str, words: list[int]) -> None:
        a = self.map.registers[role].address - start
        regs[a:a + len(words)] = words

    async def _action(self, function_code, start_address, address, count, registers, set_values):
        from pymodbus.constants import ExcCodes
        self.requests += 1
        ph = self.physics
        try:
            with ph._lock:
                pv = ph.read_pv()
                self._put(registers, start_address, "process_value",
                          self.map.encode("process_value", pv))
                self._put(registers, start_address, "setpoint",
                          self.map.encode("setpoint", self.static_sp))
                if self.map.profile is not None:
                    a = self.map.profile.status - start_address
                    registers[a:a + 1] = [self._profile_status()]
                if "run" in self.map.registers:
                    spec = self.map.registers["run"]
                    self._put(registers, start_address, "run",
                              self.map.encode_raw("run", spec.run_value if ph.running else spec.stop_value))
                if not set_values:
                    return None
                new = list(registers)
                off = address - start_address
                new[off:off + len(set_values)] = [int(v) for v in set_values]
                if self.map.profile is not None:
                    for k, v in enumerate(set_values):
                        self._profile_write(address + k, int(v))
                for role, spec in self.map.registers.items():
                    a0 = spec.address
                    if address + len(set_values) <= a0 or address >= a0 + spec.count:
                        continue
                    words = new[a0 - start_address:a0 - start_address + spec.count]
                    if role == "setpoint":
                        value = self.map.decode("setpoint", words)
                        lo, hi = self.hardware_limits_c
                        if not (math.isfinite(value) and lo <= value <= hi):
                            self.refused_writes.append(value)
                            return ExcCodes.ILLEGAL_VALUE
                        self.static_sp = value
                        if self.profile_state == "idle":
                            ph.set_setpoint(value)
                    elif role == "run":
                        ph.set_running(int(self.map.decode_raw("run", words)) == spec.run_value)
        except Exception:  # noqa: BLE001 - never kill the server thread
            log.exception("chamber simulator: request failed")
            return ExcCodes.DEVICE_FAILURE
        return None

    # -- lifecycle
    def _ensure_loop(self) -> None:
        if self._loop is not None:
            return
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="chamber-sim",
                                        daemon=True)
        self._thread.start()

    def _run(self, coro, timeout: float = 60.0):     # a safety net: a loaded machine is slow
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    async def _start(self):
        from pymodbus import FramerType
        from pymodbus.server import ModbusTcpServer
        framer = FramerType.RTU if self.framer == "rtu" else FramerType.SOCKET
        server = ModbusTcpServer(self.build_device(), address=(self.host, self.port),
                                 framer=framer)
        await server.serve_forever(background=True)
        sock = server.transport.sockets[0]
        return server, sock.getsockname()[1]

    def start(self) -> "ChamberSimServer":
        """Start listening (again); the first start picks the port when ``port`` is 0."""
        if self._server is not None:
            return self
        self._ensure_loop()
        try:
            self._server, self.port = self._run(self._start())
        except RuntimeError as exc:     # pymodbus: "Could not start listen, …"
            raise OSError(f"{self.host}:{self.port}: cannot listen ({exc}); the port is in use "
                          "or not allowed, choose another one (--port)") from None
        log.info("chamber simulator listening on %s:%d (map %s)", self.host, self.port,
                 self.map.name)
        return self

    def stop(self) -> None:
        """Stop listening and drop the connections (an outage); physics keeps running."""
        if self._server is None:
            return
        server, self._server = self._server, None
        self._run(server.shutdown())
        log.info("chamber simulator on port %d stopped", self.port)

    @property
    def running(self) -> bool:
        return self._server is not None

    def close(self) -> None:
        self.stop()
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(60)
            self._loop.close()
            self._loop = None
            self._thread = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def client_config(self, **overrides) -> dict:
        """A ``chamber:`` rig section that reaches this server."""
        d = {"map": self.map.to_dict(), "transport": "tcp" if self.framer == "socket"
             else "rtu-over-tcp", "host": self.host, "port": self.port,
             "device_id": self.device_id, "timeout_s": 1.0}
        d.update(overrides)
        return d

    def describe(self) -> dict:
        return {"map": self.map.name, "host": self.host, "port": self.port,
                "physics": asdict(self.physics.p)}


def serve(register_map: str = "generic", host: str = "127.0.0.1", port: int = 5020,
          speed: float = 1.0, physics: dict | None = None, framer: str = "socket",
          report_s: float = 10.0, out=None) -> int:
    """Serve a simulated chamber until Ctrl-C, printing PV/SP every ``report_s`` wall seconds."""
    import sys
    import time
    out = out or sys.stderr
    clock = RealClock(speed)
    sim = ChamberSimServer(register_map, physics=physics, clock=clock, host=host, port=port,
                           framer=framer)
    sim.start()
    m = sim.map
    print(f"chamber simulator: map {m.name} ({m.description}) on {host}:{sim.port}, "
          f"device id {sim.device_id}, speed x{speed:g}; "
          f"SP register {m.registers['setpoint'].address}, PV register "
          f"{m.registers['process_value'].address}; Ctrl-C to stop", file=out, flush=True)
    if "run" in m.registers:
        r = m.registers["run"]
        print(f"controller is stopped: write {r.run_value} to register {r.address} to run "
              "(ChamberClient.start(); the sweep runner does this)", file=out, flush=True)
    try:
        while True:
            time.sleep(report_s)
            s = sim.physics.state()
            print(f"t={s['t_s']:.0f} s  PV={s['air_c']:.2f} °C  SP={s['setpoint_c']:.2f} °C  "
                  f"{'running' if s['running'] else 'stopped'}  requests={sim.requests}",
                  file=out, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return 0
