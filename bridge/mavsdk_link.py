"""A vehicle link backed by MAVSDK 4.x (the native ctypes binding, asyncio API): the MAVSDK
transport of the link core.

The same contract as ``bridge.link.VehicleLink`` (bridge.linkapi.VehicleLinkApi; of its
capabilities PARAMS, through MAVSDK's Param plugin), so ``bridge.fleet.LinkFleet``, mission.app.live
and the integration tests run over either backend; everything but the transport is
bridge.linkcore.LinkCore's.

MAVSDK's asyncio loop runs in a background thread; every public method is synchronous and waits
for its coroutine. MAVSDK does the control path (actions, offboard with its 20 Hz setpoint
resend, takeoff altitude, parameters) and the telemetry plugin supplies position, velocity,
attitude, landed state, battery, GPS and home.

The UDP socket is ours, not MAVSDK's: MAVSDK runs on a ``raw://`` connection and we pass it every
datagram and send every frame it emits. That tap is what lets this backend write the same tlog as
the pymavlink link (every frame in and out) and keep the same link statistics, and it feeds the
core what MAVSDK's telemetry API does not expose: the vehicle's clock (time_boot_ms, which stamps
the position samples), the HEARTBEAT (armed, loss, and the flight mode name in the dialect's own
terms, GUIDED vs OFFBOARD, via the autopilot strategy), STATUSTEXT, the pre-arm bit and home in
the local frame. Supported URLs: udpin:HOST:PORT and udpout:HOST:PORT. MAVLink signing is not
available on this backend.
"""
from __future__ import annotations

import asyncio
import logging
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
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ParamResult  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from bridge.autopilots import AutopilotStrategy  # noqa: E402
from bridge.errors import CommandError, LinkError, LinkTimeout  # noqa: E402
from bridge.linkapi import PARAMS  # noqa: E402
from bridge.linkcore import LinkConfig, LinkCore, Setpoint  # noqa: E402
from bridge.tlog import TlogWriter  # noqa: E402
from bridge.wire import parse_datagram  # noqa: E402

# MAVSDK prints its log (every STATUSTEXT and discovery at debug/info level) to stdout. Its
# warnings and errors go to the "mavsdk" logger instead (shown by Python's default handler, captured
# by a test run), the rest nowhere, nor its note that we subscribe to raw bytes before adding the
# raw connection (on purpose).
_mavsdk_log = logging.getLogger("mavsdk")
_LOG_LEVELS = {LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}


def _mavsdk_to_logging(level, message, file, line) -> bool:
    if level in _LOG_LEVELS and "No raw connection" not in (message or ""):
        _mavsdk_log.log(_LOG_LEVELS[level], "%s (%s:%s)", message, file, line)
    return True   # handled: MAVSDK prints nothing itself


log_subscribe(_mavsdk_to_logging)

# MAVSDK result names -> the MAV_RESULT-style names the pymavlink link reports
_RESULTS = {"COMMAND_DENIED": "DENIED", "COMMAND_DENIED_NOT_LANDED": "DENIED",
            "COMMAND_DENIED_LANDED_STATE_UNKNOWN": "DENIED", "BUSY": "TEMPORARILY_REJECTED"}
# The Param plugin's answers to a read of the other type (an int parameter read as a float ...)
_WRONG_TYPE = frozenset({ParamResult.WRONG_TYPE, ParamResult.TYPE_MISMATCH})
# Longest (wall s) one Param plugin request may take (the plugin resends on its own)
PARAM_TIMEOUT_S = 15.0


def parse_udp_url(url: str) -> tuple[str, tuple[str, int]]:
    """'udpin:H:P' / 'udpout:H:P' (pymavlink style, also with '://') -> (kind, (host, port))."""
    kind, sep, rest = url.partition(":")
    rest = rest.removeprefix("//")
    host, _, port = rest.rpartition(":")
    if not sep or kind not in ("udpin", "udpout") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"mavsdk backend endpoint must be udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    return kind, (host, int(port))


class MavsdkLink(LinkCore):
    """One vehicle over MAVSDK (see the module doc)."""

    backend = "mavsdk"
    capabilities = frozenset({PARAMS})

    def __init__(self, url: str, cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None,
                 timeout_s: float = 15.0):
        if cfg.signing_key is not None:
            raise LinkError("MAVLink signing is not available on the mavsdk backend (use pymavlink)")
        super().__init__(cfg, 0, f"vehicle ? on {url}")
        self.url, self.tlog = url, tlog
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
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._param_int: dict[str, bool] = {}   # parameter name -> an int parameter (else float)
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
            self._param = ParamAsync(system)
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
            (t.subscribe_landed_state, self._set_landed),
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
                self._notify_listeners()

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
        """What the core takes from the wire itself (MAVSDK's telemetry has the rest)."""
        self._frame(m, time.monotonic())
        mtype = m.get_type()
        if mtype == "LOCAL_POSITION_NED":
            self._pos_clock = m.time_boot_ms * 1e-3   # stamps the position MAVSDK reports next
        elif mtype == "HEARTBEAT":
            if not self.sysid and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.sysid = m.get_srcSystem()  # before MAVSDK reports it, so events name the vehicle
            self._on_heartbeat(m)
        elif mtype == "STATUSTEXT":
            self._on_statustext(m)
        elif mtype == "SYS_STATUS":
            self._on_sys_status_health(m)
        elif mtype == "HOME_POSITION":
            self._home_local = np.array([m.x, m.y, m.z], dtype=float)

    # ------------------------------------------------------------------ telemetry callbacks (under _cv)
    def _on_pv(self, pv) -> None:
        p, v = pv.position, pv.velocity
        # stamped with the clock of the LOCAL_POSITION_NED the tap just passed to MAVSDK
        self._set_position(self._pos_clock, (p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s))

    def _on_att(self, e) -> None:
        clock = e.timestamp_us * 1e-6 if e.timestamp_us else self._clock
        self._set_attitude(clock, math.radians(e.roll_deg), math.radians(e.pitch_deg), math.radians(e.yaw_deg))

    def _on_battery(self, b) -> None:
        self._batt = (b.voltage_v, b.remaining_percent)

    def _on_gps(self, g) -> None:
        self._fix = int(g.fix_type)

    def _on_position(self, p) -> None:
        self._global = np.array([p.latitude_deg, p.longitude_deg, p.absolute_altitude_m], dtype=float)

    def _on_home(self, h) -> None:
        self._home = np.array([h.latitude_deg, h.longitude_deg, h.absolute_altitude_m], dtype=float)

    # ------------------------------------------------------------------ transport
    @property
    def endpoint_url(self) -> str:
        return self.url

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

    # ------------------------------------------------------------------ actions
    def _act(self, what: str, coro_fn, timeout_s: float = 15.0) -> None:
        started = time.monotonic()
        try:
            self._run(coro_fn(), timeout_s)
        except (ActionError, OffboardError) as e:
            self.stats.command_failures += 1
            raw = getattr(e.result, "name", str(e.result))
            raise CommandError(self.sysid, what, _RESULTS.get(raw, raw),
                               f"MAVSDK {raw}{self.last_text(started)}") from None
        except LinkTimeout:
            self.stats.command_failures += 1
            raise CommandError(self.sysid, what, "TIMEOUT", f"MAVSDK gave no result within {timeout_s:g} s") from None

    def arm(self, timeout_s: float = 5.0) -> None:
        self._act("arm", self._action.arm)
        self.wait_until(lambda t: t.armed, timeout_s, "armed")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        self._act("disarm", self._action.kill if force else self._action.disarm)
        self.wait_until(lambda t: not t.armed, timeout_s, "disarmed")

    def _takeoff(self, strategy: AutopilotStrategy, alt_m: float) -> None:
        self._act("set takeoff altitude", lambda: self._action.set_takeoff_altitude(float(alt_m)))
        self._act("takeoff", self._action.takeoff)

    def land(self) -> None:
        self.commanded_mode = self._require_strategy().land_mode
        self.stop_streaming()
        self._act("land", self._action.land)

    def hold(self, timeout_s: float = 5.0) -> None:
        self.commanded_mode = self._require_strategy().hold_mode
        self.stop_streaming()
        self._act("hold", self._action.hold)

    def enter_offboard(self, timeout_s: float = 10.0) -> None:
        """MAVSDK's offboard start (PX4: OFFBOARD, ArduPilot: GUIDED). The plugin wants a setpoint
        first, and resends the last one by itself from then on: the current position if nothing
        streams yet."""
        if not self.streaming:
            self.hold_here()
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
        strategy = self._require_strategy()
        self.wait_until(lambda t: t.mode == strategy.offboard_mode, timeout_s, f"mode {strategy.offboard_mode}")

    def stop_offboard(self, timeout_s: float = 5.0) -> None:
        self._act("offboard stop", self._offboard.stop)
        self.stop_streaming()

    # ------------------------------------------------------------------ parameters (PARAMS)
    def get_param(self, name: str, timeout_s: float | None = None) -> float:
        """Read a parameter through the Param plugin (an int one as int, else as float)."""
        return self._param_call(f"PARAM_REQUEST_READ {name}", self._read_param(name), timeout_s)

    def set_param(self, name: str, value: float, param_type: int | None = None,
                  timeout_s: float | None = None) -> float:
        """Write a parameter through the Param plugin (its type read first, once) and read it back;
        returns the new value. param_type is not needed: MAVSDK knows the dialect's encoding."""
        if not math.isfinite(float(value)):
            raise ValueError(f"{self.name}: parameter {name} value must be finite, got {value!r}")
        what = f"PARAM_SET {name}={value}"
        if name not in self._param_int:
            self.get_param(name, timeout_s)
        if self._param_int[name]:
            if float(value) != round(float(value)):
                raise ValueError(f"{self.name}: parameter {name} is an integer, got {value!r}")
            self._param_call(what, self._param.set_param_int(name, int(round(float(value)))), timeout_s)
        else:
            self._param_call(what, self._param.set_param_float(name, float(value)), timeout_s)
        now = self.get_param(name, timeout_s)
        if not math.isclose(now, float(value), rel_tol=1e-6, abs_tol=1e-6):
            raise CommandError(self.sysid, what, "REJECTED", f"the vehicle kept {now}{self.last_text()}")
        return now

    async def _read_param(self, name: str) -> float:
        if not self._param_int.get(name, True):
            return float(await self._param.get_param_float(name))
        try:
            value = float(await self._param.get_param_int(name))
        except ParamError as e:
            if e.result not in _WRONG_TYPE:
                raise
            self._param_int[name] = False
            return float(await self._param.get_param_float(name))
        self._param_int[name] = True
        return value

    def _param_call(self, what: str, coro, timeout_s: float | None):
        wait_s = PARAM_TIMEOUT_S if timeout_s is None else timeout_s
        try:
            return self._run(coro, wait_s)
        except ParamError as e:
            self.stats.command_failures += 1
            raise CommandError(self.sysid, what, e.result.name, f"MAVSDK Param plugin{self.last_text()}") from None
        except LinkTimeout:
            self.stats.command_failures += 1
            raise CommandError(self.sysid, what, "TIMEOUT", f"MAVSDK gave no result within {wait_s:g} s") from None

    # ------------------------------------------------------------------ setpoints
    def _transmit_setpoint(self, sp: Setpoint, yaw_given: bool) -> None:
        """Through the offboard plugin, which resends the last one at 20 Hz."""
        pos, vel, acc = (list(v) if math.isfinite(v[0]) else None for v in (sp.pos, sp.vel, sp.acc))
        if yaw_given:
            yaw_deg = math.degrees(sp.yaw)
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
        self._last_sp = make
        try:
            self._run(make(), 5.0)
        except OffboardError as e:
            raise CommandError(self.sysid, "offboard setpoint", getattr(e.result, "name", str(e))) from None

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
