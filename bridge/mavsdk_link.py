"""A vehicle link backed by MAVSDK 4.x (the native ctypes binding, asyncio API).

The same interface as ``bridge.link.VehicleLink`` (telemetry snapshot, sample_at, arm, disarm,
takeoff, land, hold, start/stop offboard, engage, send_setpoint in the vehicle's local frame in
ENU), so ``bridge.fleet.LinkFleet`` and the integration tests run over either backend.

MAVSDK's asyncio loop runs in a background thread; every public method is synchronous and waits
for its coroutine. MAVSDK does the control path (actions, offboard with its 20 Hz setpoint
resend, takeoff altitude) and the telemetry plugin supplies position, velocity, attitude, armed,
landed state, battery, GPS and home.

The UDP socket is ours, not MAVSDK's: MAVSDK runs on a ``raw://`` connection and we pass it every
datagram and send every frame it emits. That tap is what lets this backend write the same tlog as
the pymavlink link (every frame in and out) and keep the same link statistics, and it supplies the
two things MAVSDK's telemetry API does not expose: the vehicle's clock (time_boot_ms, which
stamps the position samples) and the flight mode name in the dialect's own terms (GUIDED vs
OFFBOARD) via the autopilot strategy. Supported URLs: udpin:HOST:PORT and udpout:HOST:PORT.
MAVLink signing is not available on this backend.
"""
from __future__ import annotations

import asyncio
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from mavsdk import LogLevel, log_subscribe  # noqa: E402
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (AccelerationNed, OffboardAsync, OffboardError,  # noqa: E402
                                             PositionNedYaw, VelocityNedYaw)
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from bridge.autopilots import AutopilotStrategy, UnsupportedAutopilot, strategy_for  # noqa: E402
from bridge.statustext import StatusTexts  # noqa: E402
from bridge.errors import CommandError, LinkError, LinkTimeout  # noqa: E402
from bridge.link import LinkConfig, LinkWaits, _tilt, prearm_from_sys_status  # noqa: E402
from bridge.stats import ClockRate, LinkStats, SampleRing, SeqLossCounter, sample_from  # noqa: E402
from bridge.telemetry import Event, Telemetry  # noqa: E402
from bridge.tlog import TlogWriter  # noqa: E402
from bridge.wire import parse_datagram  # noqa: E402
from contracts.frames import enu_to_ned, ned_to_enu, yaw_enu_to_ned  # noqa: E402

# MAVSDK logs every STATUSTEXT and discovery at debug/info level to stdout; keep warnings and errors
# except its note that we subscribe to raw bytes before adding the raw connection (on purpose).
log_subscribe(lambda level, message, file, line: level < LogLevel.WARN or "No raw connection" in (message or ""))

# MAVSDK result names -> the MAV_RESULT-style names the pymavlink link reports
_RESULTS = {"COMMAND_DENIED": "DENIED", "COMMAND_DENIED_NOT_LANDED": "DENIED",
            "COMMAND_DENIED_LANDED_STATE_UNKNOWN": "DENIED", "BUSY": "TEMPORARILY_REJECTED"}
_LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


def parse_udp_url(url: str) -> tuple[str, tuple[str, int]]:
    """'udpin:H:P' / 'udpout:H:P' (pymavlink style, also with '://') -> (kind, (host, port))."""
    kind, sep, rest = url.partition(":")
    rest = rest.removeprefix("//")
    host, _, port = rest.rpartition(":")
    if not sep or kind not in ("udpin", "udpout") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"mavsdk backend endpoint must be udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    return kind, (host, int(port))


class MavsdkLink(LinkWaits):
    """One vehicle over MAVSDK (see the module doc)."""

    backend = "mavsdk"

    def __init__(self, url: str, cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None,
                 timeout_s: float = 15.0):
        if cfg.signing_key is not None:
            raise LinkError("MAVLink signing is not available on the mavsdk backend (use pymavlink)")
        self.url, self.cfg, self.tlog = url, cfg, tlog
        kind, addr = parse_udp_url(url)
        self._udpin = kind == "udpin"
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if kind == "udpin":
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind(addr)
            self._peer: tuple | None = None
        else:
            self._sock.bind(("0.0.0.0", 0))
            self._peer = addr
        self._sock.setblocking(False)
        self.sysid = 0
        self.name = f"vehicle ? on {url}"
        self.stats = LinkStats()
        self.events: list[Event] = []
        self.statustext = StatusTexts()
        self.strategy: AutopilotStrategy | None = None
        self.strategy_error: UnsupportedAutopilot | None = None
        self._cv = threading.Condition()
        self._listeners: list[threading.Condition] = []
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._seq = SeqLossCounter()
        self._pos_hist = SampleRing(6)
        self._att_hist = SampleRing(1)
        # cache
        self._mode, self._armed, self._landed = "UNKNOWN", False, "UNDEFINED"
        self._pos_ned, self._vel_ned = np.full(3, np.nan), np.full(3, np.nan)
        self._att = (math.nan, math.nan, math.nan)
        self._batt = (math.nan, math.nan)
        self._fix = 0
        self._prearm: bool | None = None
        self._global, self._home = np.full(3, np.nan), np.full(3, np.nan)
        self._home_local = np.full(3, np.nan)
        self._clock = self._pos_clock = self._last_heard = self._last_hb = math.nan
        self._rate = ClockRate()
        self._lost = False
        self._has_sp = False
        self._sp_stream_clock0 = math.nan
        self._sp_user_wall = math.nan
        self._running = True
        self._tasks: list[asyncio.Task] = []

        self._loop = asyncio.new_event_loop()
        self._loop_thread = threading.Thread(target=self._loop.run_forever, name=f"mavsdk {url}", daemon=True)
        self._loop_thread.start()
        try:
            self._drone = self._run(self._create(), 10.0)
            self._tap = threading.Thread(target=self._rx, name=f"mavsdk-tap {url}", daemon=True)
            self._tap.start()
            system = self._run(self._drone.first_autopilot(timeout_s), timeout_s + 5.0)
            if system is None:
                raise LinkTimeout(f"no autopilot found on {url} within {timeout_s:g} s (mavsdk)")
            self._system = system
            self.sysid = self._run(system.get_system_id(), 5.0)
            self.name = f"vehicle {self.sysid}"
            self._action = ActionAsync(system)
            self._offboard = OffboardAsync(system)
            self._telemetry = TelemetryAsync(system)
            self._run(self._subscribe(), 10.0)
            self.wait_heartbeat(timeout_s)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ loop plumbing
    def _run(self, coro, timeout_s: float):
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout_s)
        except TimeoutError:
            fut.cancel()
            raise LinkTimeout(f"{self.name}: MAVSDK call did not return within {timeout_s:g} s") from None

    async def _create(self):
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        config.system_id = self.cfg.gcs_sysid
        config.component_id = self.cfg.gcs_compid
        drone = Mavsdk(config)
        drone._mavsdk.subscribe_raw_bytes_to_be_sent(self._tx)  # before the first heartbeat goes out
        await drone.add_any_connection("raw://")
        return drone

    async def _subscribe(self):
        t = self._telemetry
        rate = self.cfg.stream_rate_hz
        for setter in (t.set_rate_position_velocity_ned, t.set_rate_attitude_euler, t.set_rate_position):
            try:
                await setter(rate)
            except Exception as e:  # a refused rate is not fatal: the vehicle streams anyway
                self.note("stream_refused", f"{setter.__name__}: {e}")
        subs: list[tuple[Callable, Callable]] = [
            (t.subscribe_position_velocity_ned, self._on_pv), (t.subscribe_attitude_euler, self._on_att),
            (t.subscribe_armed, self._on_armed), (t.subscribe_landed_state, self._on_landed),
            (t.subscribe_battery, self._on_battery), (t.subscribe_gps_info, self._on_gps),
            (t.subscribe_position, self._on_position), (t.subscribe_home, self._on_home)]
        for sub, cb in subs:
            self._tasks.append(asyncio.ensure_future(self._pump(sub, cb)))

    async def _pump(self, sub, cb):
        async for item in sub():
            with self._cv:
                cb(item)
                self._cv.notify_all()
            if cb == self._on_pv:  # what fleet waiters wait for
                self._notify()

    def _notify(self):
        for cv in self._listeners:
            with cv:
                cv.notify_all()

    # ------------------------------------------------------------------ the UDP tap
    def _tx(self, data: bytes) -> None:
        """Every frame MAVSDK wants to send (MAVSDK's thread)."""
        peer = self._peer
        if peer is None:
            return  # nobody heard yet on udpin: nothing to answer
        try:
            self._sock.sendto(data, peer)
        except OSError:
            return
        self.stats.sent += 1
        if self.tlog is not None:
            self.tlog.write(data)

    def _rx(self) -> None:
        next_check = 0.0
        while self._running:
            try:
                r, _, _ = select.select([self._sock], [], [], 0.05)
            except (OSError, ValueError):
                return  # socket closed
            drained = True
            if r:
                for _ in range(256):  # what is queued, a bounded batch at a time
                    try:
                        data, addr = self._sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        return
                    if self._udpin:
                        self._peer = addr  # answer whoever the vehicle talks from
                    self._tap_frames(data)
                    self._drone._mavsdk.pass_received_raw_bytes(data)
                else:
                    drained = False
            now = time.monotonic()
            # loss is judged only with nothing queued (a starved thread has unread heartbeats)
            if drained and now >= next_check:
                next_check = now + 0.1
                self._check_lost(now)

    def _tap_frames(self, data: bytes) -> None:
        msgs = parse_datagram(self._parser, data)
        if msgs is None:
            self.stats.bad += 1
            msgs = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.bad += 1
                continue
            if m.get_srcSystem() == self.cfg.gcs_sysid:
                continue
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            with self._cv:
                self._tap_one(m)
                self._cv.notify_all()

    def _tap_one(self, m) -> None:
        self.stats.received += 1
        self._seq.count((m.get_srcSystem(), m.get_srcComponent()), m.get_seq())
        self.stats.lost = self._seq.lost
        self._last_heard = time.monotonic()
        mtype = m.get_type()
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            self._clock = tb * 1e-3
            self._rate.update(self._last_heard, self._clock)
        if mtype == "LOCAL_POSITION_NED":
            self._pos_clock = tb * 1e-3
        elif mtype == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            self._last_hb = time.monotonic()
            if not self.sysid:
                self.sysid = m.get_srcSystem()  # before MAVSDK reports it, so events name the vehicle
            if self._lost:
                self._lost = False
                self._event("regained")
            if self.strategy is None and self.strategy_error is None:
                try:
                    self.strategy = strategy_for(m.autopilot, m.get_srcSystem())
                    self._event("heartbeat", self.strategy.name)
                except UnsupportedAutopilot as e:
                    self.strategy_error = e
            if self.strategy is not None:
                mode = self.strategy.decode_mode(m.base_mode, m.custom_mode)
                if mode != self._mode:
                    self._mode = mode
                    self._event("mode", mode)
        elif mtype == "STATUSTEXT":
            self.statustext.add(time.monotonic(), m.severity, m.text, getattr(m, "id", 0), getattr(m, "chunk_seq", 0))
        elif mtype == "SYS_STATUS":
            self._prearm = prearm_from_sys_status(m, self.strategy)
        elif mtype == "HOME_POSITION":
            self._home_local = np.array([m.x, m.y, m.z], dtype=float)

    def _check_lost(self, now: float) -> None:
        with self._cv:
            if not self._lost and math.isfinite(self._last_hb) and now - self._last_hb > self.cfg.heartbeat_timeout_s:
                self._lost = True
                self._event("lost", f"no HEARTBEAT for {now - self._last_hb:.1f} s")
                self._cv.notify_all()
        if self._lost:
            self._notify()

    # ------------------------------------------------------------------ telemetry callbacks (under _cv)
    def _event(self, name: str, detail: str = "") -> None:
        self.events.append(Event(time.time(), self._clock, self.sysid, name, detail))

    def note(self, name: str, detail: str = "") -> None:
        with self._cv:
            self._event(name, detail)

    def _on_pv(self, pv) -> None:
        p, v = pv.position, pv.velocity
        self._pos_ned = np.array([p.north_m, p.east_m, p.down_m], dtype=float)
        self._vel_ned = np.array([v.north_m_s, v.east_m_s, v.down_m_s], dtype=float)
        # stamped with the clock of the LOCAL_POSITION_NED the tap just passed to MAVSDK
        if math.isfinite(self._pos_clock):
            self._pos_hist.append(self._pos_clock, (*self._pos_ned, *self._vel_ned))

    def _on_att(self, e) -> None:
        roll, pitch, yaw = (math.radians(e.roll_deg), math.radians(e.pitch_deg), math.radians(e.yaw_deg))
        self._att = (roll, pitch, yaw)
        clock = e.timestamp_us * 1e-6 if e.timestamp_us else self._clock
        if math.isfinite(clock):
            self._att_hist.append(clock, (_tilt(roll, pitch),))

    def _on_armed(self, armed: bool) -> None:
        if bool(armed) != self._armed:
            self._armed = bool(armed)
            self._event("armed" if armed else "disarmed")

    def _on_landed(self, state) -> None:
        landed = _LANDED.get(int(state), "UNDEFINED")
        if landed != self._landed:
            self._landed = landed
            self._event({"ON_GROUND": "landed", "IN_AIR": "in_air"}.get(landed, landed.lower()))

    def _on_battery(self, b) -> None:
        self._batt = (b.voltage_v, b.remaining_percent)

    def _on_gps(self, g) -> None:
        self._fix = int(g.fix_type)

    def _on_position(self, p) -> None:
        self._global = np.array([p.latitude_deg, p.longitude_deg, p.absolute_altitude_m], dtype=float)

    def _on_home(self, h) -> None:
        self._home = np.array([h.latitude_deg, h.longitude_deg, h.absolute_altitude_m], dtype=float)

    # ------------------------------------------------------------------ state (same as VehicleLink)
    @property
    def endpoint_url(self) -> str:
        return self.url

    def add_listener(self, cv: threading.Condition) -> None:
        self._listeners.append(cv)

    def telemetry(self) -> Telemetry:
        with self._cv:
            roll, pitch, yaw = self._att
            return Telemetry(
                sysid=self.sysid, autopilot=self.strategy.name if self.strategy else "unknown",
                mode=self._mode, armed=self._armed, landed_state=self._landed,
                pos_ned=self._pos_ned.copy(), vel_ned=self._vel_ned.copy(),
                pos_enu=ned_to_enu(self._pos_ned), vel_enu=ned_to_enu(self._vel_ned),
                roll=roll, pitch=pitch, yaw_ned=yaw, tilt=_tilt(roll, pitch),
                battery_v=self._batt[0], battery_pct=self._batt[1], gps_fix_type=self._fix,
                global_lla=self._global.copy(), home_lla=self._home.copy(),
                home_local_ned=self._home_local.copy(), clock_s=self._clock, pos_clock_s=self._pos_clock,
                last_heard=self._last_heard, lost=self._lost, prearm_ok=self._prearm)

    def sample_at(self, clock_s: float):
        with self._cv:
            return sample_from(self._pos_hist, self._att_hist, clock_s)

    def request_streams(self, rate_hz: float | None = None) -> list[str]:
        """Rates were set when the link opened; a different rate is asked through MAVSDK."""
        if rate_hz is None or rate_hz == self.cfg.stream_rate_hz:
            return []
        refused = []
        for name in ("set_rate_position_velocity_ned", "set_rate_attitude_euler", "set_rate_position"):
            try:
                self._run(getattr(self._telemetry, name)(rate_hz), 10.0)
            except Exception as e:  # not fatal, as on the pymavlink link
                refused.append(f"{name}: {e}")
                self.note("stream_refused", refused[-1])
        return refused

    @property
    def streaming(self) -> bool:
        return self._has_sp

    # ------------------------------------------------------------------ actions
    def _act(self, what: str, coro_fn, timeout_s: float = 15.0) -> None:
        started = time.monotonic()
        try:
            self._run(coro_fn(), timeout_s)
        except (ActionError, OffboardError) as e:
            self.stats.command_failures += 1
            raw = getattr(e.result, "name", str(e.result))
            raise CommandError(self.sysid, what, _RESULTS.get(raw, raw),
                               f"MAVSDK {raw}{self._last_text(started)}") from None
        except LinkTimeout:
            self.stats.command_failures += 1
            raise CommandError(self.sysid, what, "TIMEOUT", f"MAVSDK gave no result within {timeout_s:g} s") from None

    def arm(self, timeout_s: float = 5.0) -> None:
        self._act("arm", self._action.arm)
        self.wait_until(lambda t: t.armed, timeout_s, "armed")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        self._act("disarm", self._action.kill if force else self._action.disarm)
        self.wait_until(lambda t: not t.armed, timeout_s, "disarmed")

    def takeoff(self, alt_m: float) -> None:
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"{self.name}: takeoff altitude must be a positive number, got {alt_m!r}")
        self._act("set takeoff altitude", lambda: self._action.set_takeoff_altitude(float(alt_m)))
        self._act("takeoff", self._action.takeoff)

    def land(self) -> None:
        self._stop_sp()
        self._act("land", self._action.land)

    def hold(self, timeout_s: float = 5.0) -> None:
        self._stop_sp()
        self._act("hold", self._action.hold)

    def start_offboard(self, timeout_s: float = 10.0) -> None:
        if not self._has_sp:
            self.hold_here()
        self.wait_setpoint_stream(1.0, timeout_s)
        # MAVSDK stops resending (and start() says NO_SETPOINT_SET) once a heartbeat shows the
        # vehicle outside offboard more than 3 s after the plugin last started: set it again first.
        for attempt in range(3):
            self._run(self._last_sp(), 5.0)
            try:
                self._act("offboard start", self._offboard.start)
                break
            except CommandError as e:
                if "NO_SETPOINT_SET" not in str(e) or attempt == 2:
                    raise
        strategy = self.wait_heartbeat(timeout_s)
        self.wait_until(lambda t: t.mode == strategy.offboard_mode, timeout_s, f"mode {strategy.offboard_mode}")

    def stop_offboard(self, timeout_s: float = 5.0) -> None:
        self._act("offboard stop", self._offboard.stop)
        self._has_sp = False

    def engage(self, takeoff_alt_m: float, timeout_s: float = 30.0) -> None:
        """PX4: stream the current position, arm on the ground, OFFBOARD (the setpoints lift it).
        ArduPilot: GUIDED (MAVSDK's offboard start), arm, take off to takeoff_alt_m, hold there."""
        strategy = self.wait_heartbeat(timeout_s)
        if strategy.autopilot_id == mavlink.MAV_AUTOPILOT_PX4:
            self.hold_here()
            self.wait_setpoint_stream(1.0, timeout_s)
            if not self.telemetry().armed:
                self.arm()
            self.start_offboard(timeout_s)
            return
        self.hold_here()
        self.start_offboard(timeout_s)
        if not self.telemetry().armed:
            self.arm()
        here = self.telemetry().pos_enu
        z0 = here[2]
        # MAVSDK keeps resending the last setpoint: make it the take-off point, not the ground
        self.send_setpoint(pos_enu=here + [0.0, 0.0, takeoff_alt_m])
        self.takeoff(takeoff_alt_m)
        self.wait_until(lambda t: t.pos_enu[2] - z0 >= 0.9 * takeoff_alt_m, timeout_s,
                        f"take-off to {takeoff_alt_m:.1f} m")
        self.hold_here()

    def _stop_sp(self) -> None:
        with self._cv:
            self._has_sp = False
            self._sp_user_wall = math.nan

    # ------------------------------------------------------------------ setpoints
    def send_setpoint(self, pos_enu=None, vel_enu=None, acc_enu=None, yaw: float | None = None) -> None:
        """Setpoint in the vehicle's local frame, ENU; MAVSDK resends the last one at 20 Hz."""
        strategy = self.wait_heartbeat(5.0)
        ned = []
        for label, v in (("pos_enu", pos_enu), ("vel_enu", vel_enu), ("acc_enu", acc_enu)):
            if v is None:
                ned.append(None)
                continue
            a = np.asarray(v, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{self.name}: setpoint {label} must be 3 finite numbers, got {v!r}")
            ned.append([float(x) for x in enu_to_ned(a)])
        if yaw is not None and not math.isfinite(yaw):
            raise ValueError(f"{self.name}: setpoint yaw must be finite, got {yaw!r}")
        pos, vel, acc = ned
        strategy.type_mask(pos is not None, vel is not None, acc is not None, yaw is not None)  # validates
        if yaw is not None:
            yaw_deg = math.degrees(float(yaw_enu_to_ned(yaw)))
        else:  # MAVSDK always sends a yaw: keep the current heading
            y = self.telemetry().yaw_ned
            yaw_deg = math.degrees(y) if math.isfinite(y) else 0.0
        off = self._offboard
        if pos is not None and vel is not None and acc is not None:
            def make():
                return off.set_position_velocity_acceleration_ned(
                    PositionNedYaw(*pos, yaw_deg), VelocityNedYaw(*vel, yaw_deg), AccelerationNed(*acc))
        elif pos is not None and vel is not None:
            def make():
                return off.set_position_velocity_ned(PositionNedYaw(*pos, yaw_deg), VelocityNedYaw(*vel, yaw_deg))
        elif pos is not None:
            def make():
                return off.set_position_ned(PositionNedYaw(*pos, yaw_deg))
        elif vel is not None:
            def make():
                return off.set_velocity_ned(VelocityNedYaw(*vel, yaw_deg))
        else:
            def make():
                return off.set_acceleration_ned(AccelerationNed(*acc))
        now = time.monotonic()
        self._last_sp = make
        with self._cv:
            if not self._has_sp:
                self._sp_stream_clock0 = self._clock
            elif math.isfinite(self._sp_user_wall):
                self.stats.max_setpoint_gap_s = max(self.stats.max_setpoint_gap_s, now - self._sp_user_wall)
            self._has_sp = True
            self._sp_user_wall = now
        self.stats.setpoints += 1
        try:
            self._run(make(), 5.0)
        except OffboardError as e:
            raise CommandError(self.sysid, "offboard setpoint", getattr(e.result, "name", str(e))) from None

    def stop_streaming(self) -> None:
        self._stop_sp()

    def wait_setpoint_stream(self, vehicle_s: float, timeout_s: float) -> None:
        with self._cv:
            if not self._has_sp:
                raise LinkError(f"{self.name}: no setpoint stream running")
            if not math.isfinite(self._sp_stream_clock0):
                self._sp_stream_clock0 = self._clock
        self.wait_until(lambda t: math.isfinite(self._sp_stream_clock0)
                        and t.clock_s - self._sp_stream_clock0 >= vehicle_s,
                        timeout_s, f"{vehicle_s:g} s of setpoint streaming")

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Idempotent. The tap stops first: MAVSDK must not be fed after it is destroyed."""
        if not self._running and not self._loop.is_running():
            return
        self._running = False
        tap = getattr(self, "_tap", None)
        if tap is not None and tap is not threading.current_thread():
            tap.join(2.0)
        drone = getattr(self, "_drone", None)

        async def _shutdown():
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            if drone is not None:
                drone.destroy()
        if self._loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(_shutdown(), self._loop).result(5.0)
            except Exception:  # closing must not raise; the process may be going down anyway
                pass
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._loop_thread.join(2.0)
        self._sock.close()

    def __enter__(self) -> "MavsdkLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
