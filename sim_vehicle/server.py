"""The fixed-step loop hosting N simulated vehicles in one process.

Physics and controller run for the whole fleet as arrays at `physics_hz` (250 Hz); the autopilot
state machine ticks at `autopilot_hz`; telemetry is scheduled by sim time. Sim time follows
`speedup` x wall time (inf: as fast as the CPU allows). If the CPU cannot keep up, the loop runs
slower than asked rather than bursting (it re-bases the clock), so rates stay right in sim time.
"""
from __future__ import annotations

import math
import selectors
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from contracts.constants import (AP_TCP_BASE, AP_TCP_STEP, GCS_PORT, PX4_BASE_PORT, PX4_GCS_LOCAL_BASE,
                                 PX4_LISTEN_OFFSET, PX4_SITL_HOME)
from contracts.frames import enu_to_ned
from sim_vehicle.autopilot import Autopilot
from sim_vehicle.controller import CascadedController, FlightLimits
from sim_vehicle.endpoint import Endpoint, Link, TcpLink
from sim_vehicle.models import MODELS, persona_model
from sim_vehicle.personas import PERSONAS, make_persona
from sim_vehicle.physics import QuadFleet, Wind, airframe_spread
from sim_vehicle.streams import STREAM_NAMES, StreamSet

MAX_LAG_S = 0.25          # wall seconds behind schedule before the clock is re-based


def _port_ok(p: int) -> bool:
    return 1 <= p <= 65535


@dataclass(frozen=True)
class SimConfig:
    """Everything `sim-vehicle` takes on its command line. Positions ENU metres from home."""
    count: int = 1
    persona: str = "px4"
    base_port: int = PX4_BASE_PORT
    instance: int = 0
    speedup: float = 1.0
    home: tuple[float, float, float] = PX4_SITL_HOME
    spawns_enu: tuple[tuple[float, float, float], ...] = ()   # empty: a row 2 m apart along east
    signing_key: bytes | None = None
    gcs_sysid: int | None = None
    listen_addr: str = "127.0.0.1"
    target_addr: str = "127.0.0.1"
    listen_base: int | None = None     # default base_port + 40
    target_base: int | None = None     # default base_port
    wind_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std: float = 0.0
    gust_length: float = 0.0         # m; > 0: one gust field over space (physics.Wind)
    airframe_spread: float = 0.0     # each vehicle's mass, drag and thrust within +-this fraction (physics.airframe_spread)
    gps_noise: float = 0.0
    rates_hz: tuple[tuple[str, float], ...] = ()       # the API link's streams
    # The persona's ground-station link beside the API link (off here; `sim-vehicle` turns it on):
    # PX4 sends UDP to gcs_port from gcs_local_base + K + i, ArduPilot serves TCP on
    # tcp_base + 10 (K + i). Addresses: listen_addr / target_addr.
    gcs_link: bool = False
    gcs_port: int = GCS_PORT
    gcs_local_base: int = PX4_GCS_LOCAL_BASE
    tcp_base: int = AP_TCP_BASE
    gcs_rates_hz: tuple[tuple[str, float], ...] = ()   # over the persona's GCS-link defaults
    # (vehicle index in this process, motor 1..4, sim time s, remaining thrust fraction 0..1)
    motor_faults: tuple[tuple[int, int, float, float], ...] = ()
    params: tuple[tuple[str, float], ...] = ()   # (NAME, value) set on every vehicle at start
    physics_hz: float = 250.0
    autopilot_hz: float = 50.0
    seed: int = 0
    airframe: str | None = None   # a sim_vehicle.models name; None: the persona's calibrated one

    def __post_init__(self):
        def bad(name, value, why):
            raise ValueError(f"{name}: {value!r} {why}")
        if isinstance(self.count, bool) or not isinstance(self.count, int) or not 1 <= self.count <= 1000:
            bad("count", self.count, "must be an integer in 1..1000")
        if self.persona not in PERSONAS:
            bad("persona", self.persona, f"must be one of {', '.join(PERSONAS)}")
        if self.airframe is not None and self.airframe not in MODELS:
            bad("airframe", self.airframe, f"must be one of {', '.join(MODELS)}")
        if not isinstance(self.instance, int) or not 0 <= self.instance or self.instance + self.count > 250:
            bad("instance", self.instance, "must be >= 0 with instance + count <= 250 (system ids 1..250)")
        for name in ("listen_addr", "target_addr"):
            try:
                socket.inet_aton(getattr(self, name))
            except (OSError, TypeError):
                bad(name, getattr(self, name), "must be an IPv4 address like 127.0.0.1")
        lb = self.listen_base if self.listen_base is not None else self.base_port + PX4_LISTEN_OFFSET
        tb = self.target_base if self.target_base is not None else self.base_port
        for name, port in (("base_port", self.base_port), ("listen_base", lb), ("target_base", tb)):
            if not isinstance(port, int) or not (_port_ok(port + self.instance) and _port_ok(port + self.instance + self.count - 1)):
                bad(name, port, f"gives ports outside 1..65535 for instance {self.instance}, count {self.count}")
        if self.gcs_link:
            first, last = self.instance, self.instance + self.count - 1
            for name, lo, hi in (("gcs_port", self.gcs_port, self.gcs_port),
                                 ("gcs_local_base", self.gcs_local_base + first, self.gcs_local_base + last),
                                 ("tcp_base", self.tcp_base + AP_TCP_STEP * first, self.tcp_base + AP_TCP_STEP * last)):
                if not (isinstance(lo, int) and _port_ok(lo) and _port_ok(hi)):
                    bad(name, getattr(self, name), f"gives ports outside 1..65535 for instance {self.instance}, "
                                                   f"count {self.count}")
        if lb + self.instance < tb + self.instance + self.count and tb + self.instance < lb + self.instance + self.count \
                and self.listen_addr == self.target_addr:
            bad("listen_base", lb, f"overlaps the send ports {tb + self.instance}..{tb + self.instance + self.count - 1}"
                                   f" (more than {PX4_LISTEN_OFFSET} vehicles need a separate listen port range)")
        if not (self.speedup > 0 and not math.isnan(self.speedup)):
            bad("speedup", self.speedup, "must be > 0 (inf: as fast as possible)")
        lat, lon, alt = self.home if len(self.home) == 3 else bad("home", self.home, "must be LAT,LON,ALT")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -500 <= alt <= 10000):
            bad("home", self.home, "must be lat in [-90, 90], lon in [-180, 180], alt in [-500, 10000] m")
        if self.spawns_enu:
            if len(self.spawns_enu) != self.count:
                bad("spawns_enu", len(self.spawns_enu), f"spawn positions given, need one per vehicle ({self.count})")
            arr = np.asarray(self.spawns_enu, dtype=float)
            if arr.shape != (self.count, 3) or not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 10_000):
                bad("spawns_enu", self.spawns_enu, "must be finite X,Y,Z triples within 10 km")
        if self.signing_key is not None and len(self.signing_key) != 32:
            bad("signing_key", self.signing_key, "must be 32 bytes")
        if self.gcs_sysid is not None and not 1 <= self.gcs_sysid <= 255:
            bad("gcs_sysid", self.gcs_sysid, "must be in 1..255")
        wind = np.asarray(self.wind_enu, dtype=float)
        if wind.shape != (3,) or not np.all(np.isfinite(wind)) or np.linalg.norm(wind) > 30:
            bad("wind_enu", self.wind_enu, "must be three finite numbers, at most 30 m/s")
        if not 0 <= self.gust_std <= 10:
            bad("gust_std", self.gust_std, "must be in [0, 10] m/s")
        if not 0 <= self.gust_length <= 1e4:
            bad("gust_length", self.gust_length, "must be in [0, 10000] m")
        if not 0 <= self.airframe_spread <= 0.5:
            bad("airframe_spread", self.airframe_spread, "must be in [0, 0.5]")
        if not 0 <= self.gps_noise <= 50:
            bad("gps_noise", self.gps_noise, "must be in [0, 50] m")
        for field in ("rates_hz", "gcs_rates_hz"):
            for name, hz in getattr(self, field):
                if name not in STREAM_NAMES:
                    bad(field, name, f"is not a stream ({', '.join(STREAM_NAMES)})")
                if not 0 <= hz <= self.physics_hz:
                    bad(field, (name, hz), f"rate must be in [0, {self.physics_hz:g}] Hz")
        for fault in self.motor_faults:
            if len(fault) != 4:
                bad("motor_faults", fault, "must be VEHICLE,MOTOR,TIME[,HEALTH]")
            v, motor, t_s, health = fault
            if not (isinstance(v, int) and 0 <= v < self.count and isinstance(motor, int) and 1 <= motor <= 4
                    and math.isfinite(t_s) and t_s >= 0 and 0 <= health <= 1):
                bad("motor_faults", fault, f"needs vehicle 0..{self.count - 1}, motor 1..4, time >= 0, health in [0, 1]")
        table = {d.name: d for d in make_persona(self.persona).params}
        for name, value in self.params:
            d = table.get(name)
            if d is None:
                bad("params", name, f"is not a {self.persona} parameter")
            if not (math.isfinite(value) and d.lo <= value <= d.hi) or (d.kind == "i" and value != int(value)):
                bad("params", f"{name}={value:g}", f"must be {'an integer ' if d.kind == 'i' else ''}in "
                    f"[{d.lo:g}, {d.hi:g}] {d.unit}".rstrip())
        if not 50 <= self.physics_hz <= 2000:
            bad("physics_hz", self.physics_hz, "must be in [50, 2000]")
        if not (1 <= self.autopilot_hz <= self.physics_hz):
            bad("autopilot_hz", self.autopilot_hz, "must be in [1, physics_hz]")

    @property
    def airframe_name(self) -> str:
        return self.airframe if self.airframe is not None else PERSONAS[self.persona].default_airframe

    def sysid(self, i: int) -> int:
        return self.instance + i + 1

    def listen(self, i: int) -> tuple[str, int]:
        base = self.listen_base if self.listen_base is not None else self.base_port + PX4_LISTEN_OFFSET
        return self.listen_addr, base + self.instance + i

    def target(self, i: int) -> tuple[str, int]:
        base = self.target_base if self.target_base is not None else self.base_port
        return self.target_addr, base + self.instance + i

    def gcs_local(self, i: int) -> tuple[str, int]:
        """PX4: vehicle i's GCS link binds here (PX4 SITL's 18570 + instance)."""
        return self.listen_addr, self.gcs_local_base + self.instance + i

    def gcs_target(self) -> tuple[str, int]:
        return self.target_addr, self.gcs_port

    def tcp_listen(self, i: int) -> tuple[str, int]:
        """ArduPilot: vehicle i's SERIAL0 TCP port (SITL's 5760 + 10 * instance)."""
        return self.listen_addr, self.tcp_base + AP_TCP_STEP * (self.instance + i)

    def spawn_enu_array(self) -> np.ndarray:
        if self.spawns_enu:
            return np.asarray(self.spawns_enu, dtype=float)
        east = 2.0 * (self.instance + np.arange(self.count))
        return np.column_stack([east, np.zeros(self.count), np.zeros(self.count)])


@dataclass
class LoopStats:
    steps: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    rebases: int = 0
    handler_errors: int = 0

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


class SimServer:
    """N vehicles: physics + controller + autopilot + their MAVLink links: the API link (UDP, PX4's
    offboard port layout) and, with config.gcs_link, the persona's ground-station link."""

    def __init__(self, config: SimConfig, send: Callable[[int, object], None] | None = None):
        """With `send` given, no sockets are opened: vehicle i's messages go to send(i, msg) and
        input is fed with `autopilot.handle(i, msg)` (in-process use and tests)."""
        self.config = c = config
        n = c.count
        spawn_ned = enu_to_ned(c.spawn_enu_array())
        wind = Wind(mean_ned_mps=tuple(enu_to_ned(np.asarray(c.wind_enu, dtype=float)).tolist()), gust_std_mps=c.gust_std,
                    gust_length_m=c.gust_length)
        m = persona_model(make_persona(c.persona), c.airframe)
        spread = airframe_spread(c.seed, c.instance + np.arange(n), c.airframe_spread) if c.airframe_spread else None
        self.fleet = QuadFleet(n, m.airframe, dt=1.0 / c.physics_hz, wind=wind, seed=c.seed, estimator=m.estimator,
                               origin_ned=spawn_ned, spread=spread)
        self.limits = FlightLimits.default(n)
        self.controller = CascadedController(n, m.airframe, m.gains, self.limits)
        self.endpoints: list[Endpoint] = []            # each vehicle's API link (link kind 0)
        self.gcs_links: list[Link | None] = []          # its GCS link (kind 1; None: off, or its port was taken)
        self.links: list[list] = [self.endpoints, self.gcs_links]
        self.warnings: list[str] = []                   # links that could not be opened
        self._selector = selectors.DefaultSelector()
        if send is None:
            try:
                for i in range(n):
                    self.endpoints.append(Endpoint(c.sysid(i), c.listen(i), c.target(i), c.signing_key, link_id=0))
            except OSError:
                self.close()
                raise
            send = self._send
            for i, ep in enumerate(self.endpoints):
                self._selector.register(ep.sock, selectors.EVENT_READ, (0, i))
        self.autopilot = Autopilot(make_persona(c.persona), self.fleet, self.limits,
                                   np.array([c.sysid(i) for i in range(n)]), c.home, spawn_ned,
                                   send, gcs_sysid=c.gcs_sysid, rates_hz=dict(c.rates_hz),
                                   gps_noise_m=c.gps_noise, seed=c.seed, airframe_params=m.airframe_params)
        persona = self.autopilot.persona
        for key, value in m.param_defaults:   # the model's own defaults, before the user's --param
            name, factor = persona.si_map[key]
            for i in range(n):
                self.autopilot.params.set(i, name, round(value / factor, 6))
        for name, value in c.params:      # like PX4 SITL's `param set` in its startup script
            for i in range(n):
                self.autopilot.params.set(i, name, value)
        self.autopilot._apply_limits()
        if self.endpoints:
            self.autopilot.link_counters = [ep.counters for ep in self.endpoints]
            if c.gcs_link:
                self._open_gcs_links()
        self._ap_every = max(1, round(c.physics_hz / c.autopilot_hz))
        self._sp, self._spin = self.autopilot.setpoints()
        self._faults = sorted(c.motor_faults, key=lambda f: f[2])   # pending, earliest first
        self._stop = threading.Event()
        self.stats = LoopStats()

    def _open_gcs_links(self) -> None:
        """The persona's GCS link per vehicle. A port another process holds costs that vehicle its
        GCS link (a warning), not the flight: several fleets may run on one machine."""
        c, ap = self.config, self.autopilot
        tcp = ap.persona.gcs_over_tcp
        for i in range(c.count):
            try:
                link = (TcpLink(c.sysid(i), c.tcp_listen(i), c.signing_key, link_id=1) if tcp
                        else Endpoint(c.sysid(i), c.gcs_local(i), c.gcs_target(), c.signing_key, link_id=1))
            except OSError as e:
                link = None
                self.warnings.append(f"vehicle {c.instance + i}: no GCS link: {e}")
            self.gcs_links.append(link)
        defaults = ap.persona.gcs_streams
        defaults = StreamSet.of(defaults.name, dict(defaults.rates_hz, **dict(c.gcs_rates_hz)))
        # PX4 streams to the GCS port unasked; a TCP row streams once a client is connected
        k = ap.add_link(defaults, self._send_gcs, streaming=not tcp)
        for i, link in enumerate(self.gcs_links):
            if link is None:
                ap.streams[k].close(i)
            else:
                self._selector.register(link.sock, selectors.EVENT_READ, (k, i))

    # -------------------------------------------------------------------
    def _send(self, i: int, msg) -> None:
        self.endpoints[i].send(msg)

    def _send_gcs(self, i: int, msg) -> None:
        link = self.gcs_links[i]
        if link is not None and link.connected:
            link.send(msg)

    def counters(self, i: int) -> dict[str, int]:
        """Link and rejection counters of vehicle i (its GCS link's prefixed gcs_)."""
        d = vars(self.endpoints[i].counters).copy() if self.endpoints else {}
        d["setpoints_rejected"] = int(self.autopilot.setpoints_rejected[i])
        d["commands_rejected"] = int(self.autopilot.commands_rejected[i])
        if self.gcs_links and self.gcs_links[i] is not None:
            d.update({f"gcs_{k}": v for k, v in vars(self.gcs_links[i].counters).items()})
        return d

    def step(self, steps: int = 1, streams: bool = False) -> None:
        """Advance the whole fleet by `steps` physics steps; with streams, send telemetry as it
        falls due (per step, so stream rates hold whatever the burst length)."""
        f, ap = self.fleet, self.autopilot
        for _ in range(steps):
            if f.step_count % self._ap_every == 0:
                ap.tick(f.t, f.dt * self._ap_every)
                self._sp, self._spin = ap.setpoints()
                self.controller.reset(~np.isnan(self._spin))
            elif ap.setpoints_changed:
                # an offboard/guided setpoint arrived: fly it from this step, not the next tick
                self._sp, self._spin = ap.setpoints()
            while self._faults and f.t >= self._faults[0][2]:
                v, motor, _, health = self._faults.pop(0)
                f.motor_health[v, motor - 1] = health
                ap.text(v, f"Fault: motor {motor} at {100 * health:.0f}% thrust")
            cmd = self.controller.update(f.t, f, self._sp)
            cmd = np.where(np.isnan(self._spin)[:, None], cmd, self._spin[:, None])
            f.step(cmd)
            ap.t = f.t
            if streams:
                ap.pump_streams(f.t)
        self.stats.steps += steps

    def poll(self, timeout: float = 0.0) -> int:
        """Handle pending datagrams (waiting up to timeout wall seconds for the first one)."""
        handled = 0
        events = self._selector.select(timeout)
        for key, _ in events:
            k, i = key.data
            link = self.links[k][i]
            msgs = link.receive()
            if link.sock is not key.fileobj:
                self._rewire(k, i, key.fileobj, link)
            for msg in msgs:
                try:
                    self.autopilot.handle_on(k, i, msg)
                except Exception:   # one bad message must not stop N vehicles
                    self.stats.handler_errors += 1
                    if self.stats.handler_errors <= 5:
                        traceback.print_exc(file=sys.stderr)
                handled += 1
        return handled

    def _rewire(self, k: int, i: int, old, link: TcpLink) -> None:
        """A TCP client came or went: wait on its socket or on the listener again, and stream to
        it from now (the link's defaults, what a fresh port sends) or no more."""
        self._selector.unregister(old)
        self._selector.register(link.sock, selectors.EVENT_READ, (k, i))
        table = self.autopilot.streams[k]
        if link.connected:
            table.open(i, self.fleet.t)
        else:
            table.close(i)

    def run(self) -> None:
        """Blocking loop until stop()."""
        c, f = self.config, self.fleet
        dt = f.dt
        wall0, sim0 = time.monotonic(), f.t
        max_burst = max(1, int(0.05 / dt))   # at most 50 ms of sim between clock checks
        start, sim_start = time.monotonic(), f.t
        while not self._stop.is_set():
            now = time.monotonic()
            target = sim0 + c.speedup * (now - wall0) if math.isfinite(c.speedup) else f.t + max_burst * dt
            due = min(max_burst, int((target - f.t) / dt + 1e-9))
            for _ in range(due):
                self.step(1, streams=True)
                # Datagrams that came in during a catch-up burst are taken at the next step, not
                # after the burst: a setpoint is carried along its feed-forward from when it is
                # taken, so one taken late leaves its vehicle behind by its speed times the delay
                # (up to 0.25 m at 5 m/s), and vehicles whose setpoints fell either side of a
                # burst flew out of formation.
                self.poll(0.0)
            if math.isfinite(c.speedup) and (target - f.t) / c.speedup > MAX_LAG_S:
                wall0, sim0 = time.monotonic(), f.t   # cannot keep up: run slower instead of bursting
                self.stats.rebases += 1
            wait = 0.0 if not math.isfinite(c.speedup) else max(0.0, (f.t + dt - target) / c.speedup)
            self.poll(wait)
            self.stats.wall_s = time.monotonic() - start
            self.stats.sim_s = f.t - sim_start

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for link in self.endpoints + self.gcs_links:
            if link is not None:
                link.close()
        self._selector.close()

    def __enter__(self) -> "SimServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
