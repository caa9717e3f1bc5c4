"""MAVLink vehicle links over pymavlink.

``MavConnection`` owns one pymavlink connection (udpin/udpout/tcp/serial URL) and one receive
thread; it demultiplexes frames by source system id to ``VehicleLink`` objects, so several
vehicles behind one port (a router, a multi-vehicle simulator) are told apart. Malformed frames
are dropped and counted, never raised. On ``udpin`` each vehicle is answered at the address it
was last heard from (pymavlink alone would send every frame to every peer).

``VehicleLink`` is one vehicle: a telemetry cache (``telemetry()`` returns a frozen snapshot),
link statistics, an event list, commands with COMMAND_ACK handling, retries and timeouts
(``CommandError`` names the vehicle, the command and the result), parameters in the dialect's
encoding, actions (arm, takeoff, land, hold, offboard/guided via the autopilot strategy) and
setpoints in the vehicle's LOCAL frame given in ENU (converted to NED by contracts.frames).

Timeouts here are wall-clock bounds on waiting for a reply, never a model of vehicle time; the
vehicle's own clock (time_boot_ms) is exposed as ``Telemetry.clock_s``.
"""
from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its wire protocol
from pymavlink import mavutil  # noqa: E402

from bridge.autopilots import AutopilotStrategy, UnsupportedAutopilot, strategy_for  # noqa: E402
from bridge.errors import CommandError, LinkError, LinkTimeout  # noqa: E402
from bridge.stats import ClockRate, LinkStats, RoundTrip, SampleRing, SeqLossCounter, sample_from  # noqa: E402
from bridge.statustext import StatusTexts  # noqa: E402
from bridge.telemetry import Event, Telemetry  # noqa: E402
from bridge.tlog import GCS_COMPID, GCS_SYSID, TlogWriter  # noqa: E402
from bridge.wire import parse_datagram  # noqa: E402
from contracts.feedforward import carry  # noqa: E402
from contracts.frames import enu_to_ned, ned_to_enu, yaw_enu_to_ned  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # someone imported mavutil in v1 mode first
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

# Shortest wall time a command or parameter round trip is given before it is resent.
MIN_ROUND_TRIP_S = 0.1
# TEMPORARILY_REJECTED commands are asked again after this (wall s), doubling up to the max.
BUSY_BACKOFF_S = 0.5
BUSY_BACKOFF_MAX_S = 4.0
# How long a refused command waits for the vehicle's STATUSTEXT saying why (wall s).
REASON_WAIT_S = 0.3
# Longest a keepalive carries the last setpoint along its feed-forward (vehicle s): see _carried.
KEEPALIVE_CARRY_MAX_S = 0.5
_LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
_NAN3 = (math.nan, math.nan, math.nan)


def _tilt(roll: float, pitch: float) -> float:
    """Angle between the body z axis and the vertical."""
    if not (math.isfinite(roll) and math.isfinite(pitch)):
        return math.nan
    return math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))


def _durations(waits: Sequence[float]) -> str:
    lo, hi = min(waits), max(waits)
    return f"{lo:.3g} s" if hi - lo < 1e-3 else f"{lo:.3g}-{hi:.3g} s"


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def prearm_from_sys_status(m, strategy: AutopilotStrategy | None) -> bool | None:
    """SYS_STATUS's pre-arm bit as the vehicle's dialect reports it (None: not reported)."""
    bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    present = bool(m.onboard_control_sensors_present & bit)
    healthy = bool(m.onboard_control_sensors_health & bit)
    if strategy is None:
        return healthy if present else None
    return strategy.prearm_ok(present, healthy)


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"RESULT {result}"


@dataclass(frozen=True)
class LinkConfig:
    """How to talk to vehicles; times are wall-clock seconds unless noted."""
    gcs_sysid: int = GCS_SYSID
    gcs_compid: int = GCS_COMPID
    signing_key: bytes | None = field(default=None, repr=False)   # 32 bytes; MAVLink 2 signing, never printed
    heartbeat_timeout_s: float = 3.0          # no HEARTBEAT for this long -> vehicle lost
    command_timeout_s: float = 1.0            # per attempt, in the vehicle's time (see _round_trip_timeout)
    command_retries: int = 3                  # resends after the first attempt
    # Parameter reads/writes are resent more: a set_param is a read then a write, each a round
    # trip, and at 20 % loss each way 36 % of round trips fail (4 attempts: 1.7 % per parameter).
    param_retries: int = 7
    # TEMPORARILY_REJECTED answers are asked again with back-off this long (wall s): PX4 refuses
    # to arm for ~30 s after boot while its estimator settles ("Preflight Fail: ...").
    busy_retry_s: float = 60.0
    stream_rate_hz: float = 50.0              # LOCAL_POSITION_NED / ATTITUDE rate we ask for
    keepalive_hz: float = 20.0                # resend the last setpoint this often when idle (wall) ...
    keepalive_vehicle_hz: float = 5.0         # ... and at least this often in vehicle time (sim speedup)
    gcs_heartbeat_hz: float = 1.0
    # UDP receive buffer asked of the kernel (it grants up to net.core.rmem_max, x2 for its own
    # bookkeeping; 0 = the kernel default). PX4 sends every MAVLink frame as one datagram, charged
    # ~770 bytes of buffer however small: the default 208 kB held 0.3 s of a PX4 SITL at speed
    # factor 3 before its streams are trimmed (~1000 frames/s), and a coordinator starved of CPU that
    # long lost half its frames, COMMAND_ACKs and PARAM_VALUEs with them (the kernel's UDP
    # RcvbufErrors). Not more: a buffer holds what a coordinator that cannot keep up reads late, and
    # 8 MB filled up to 9 s of stale telemetry and ACKs under a PX4 SITL running real-time.
    udp_rcvbuf_bytes: int = 1 << 20

    def __post_init__(self):
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(self.signing_key)}")
        for name in ("heartbeat_timeout_s", "command_timeout_s", "stream_rate_hz", "keepalive_hz", "keepalive_vehicle_hz",
                     "gcs_heartbeat_hz", "busy_retry_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"LinkConfig.{name} must be a positive number, got {v!r}")
        for name in ("command_retries", "param_retries", "udp_rcvbuf_bytes"):
            if getattr(self, name) < 0:
                raise ValueError(f"LinkConfig.{name} must be >= 0, got {getattr(self, name)}")


class LinkWaits:
    """What both link implementations (pymavlink here, MAVSDK in bridge.mavsdk_link) share: waiting
    on the telemetry cache, the vehicle clock estimate, holding position, the setpoint-gap statistic,
    the last STATUSTEXT for error messages. Needs ``_cv``, ``telemetry()``, ``strategy`` /
    ``strategy_error``, ``statustext``, ``_rate``, ``stats``, ``_sp_user_wall``, ``_pos_clock``,
    ``_lost``, ``_batt``, ``send_setpoint()``, ``name`` and ``endpoint_url``."""

    def wait_until(self, pred: Callable[[Telemetry], bool], timeout_s: float, what: str) -> Telemetry:
        """Block until pred(telemetry) holds; LinkTimeout naming ``what`` and the vehicle state."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                tel = self.telemetry()
                if pred(tel):
                    return tel
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"{self.name}: {what} not reached within {timeout_s:g} s "
                                      f"(mode {tel.mode}, armed {tel.armed}, landed {tel.landed_state}, "
                                      f"z_enu {tel.pos_enu[2]:.2f} m{self._last_text()})")
                self._cv.wait(min(left, 0.1))

    def wait_heartbeat(self, timeout_s: float) -> AutopilotStrategy:
        """Wait for the first autopilot HEARTBEAT; UnsupportedAutopilot if we cannot fly it."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self.strategy is None:
                if self.strategy_error is not None:
                    raise self.strategy_error
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"{self.name}: no HEARTBEAT within {timeout_s:g} s on {self.endpoint_url}")
                self._cv.wait(min(left, 0.1))
            return self.strategy

    def clock_now(self) -> float:
        """Estimate of the vehicle's clock at this instant (NaN before its first message)."""
        with self._cv:
            return self._rate.estimate(time.monotonic())

    def clock_aligned_now(self) -> float:
        """The clock at this instant from the fastest recent frame (ClockRate.estimate_fastest):
        the same for vehicles sharing a clock, whatever each link's delays."""
        with self._cv:
            return self._rate.estimate_fastest(time.monotonic())

    def hold_here(self) -> None:
        """Stream the current local position as the setpoint."""
        tel = self.wait_until(lambda t: np.all(np.isfinite(t.pos_enu)), 5.0, "a local position")
        self.send_setpoint(pos_enu=tel.pos_enu)

    def reset_setpoint_gap(self) -> None:
        """Measure max_setpoint_gap_s from the next setpoint on (the fleet calls it at mission start)."""
        with self._cv:
            self.stats.max_setpoint_gap_s = 0.0
            self._sp_user_wall = math.nan

    @property
    def pos_clock_s(self) -> float:
        """Vehicle clock of the latest LOCAL_POSITION_NED (cheap: no snapshot)."""
        return self._pos_clock

    @property
    def lost(self) -> bool:
        return self._lost

    @property
    def battery_fraction(self) -> float:
        """Remaining charge 0..1 from the latest SYS_STATUS / BATTERY_STATUS (NaN: not reported)."""
        return self._batt[1] / 100.0

    def _last_text(self, since: float = -math.inf) -> str:
        with self._cv:
            st = self.statustext.latest(since)
        return f"; vehicle said: {st.text!r}" if st is not None else ""


@dataclass
class _Pending:
    result: int | None = None
    progress: bool = False


@dataclass
class _Setpoint:
    mask: int
    pos: tuple = _NAN3
    vel: tuple = _NAN3
    acc: tuple = _NAN3
    yaw: float = 0.0


def _carried(sp: _Setpoint, age_s: float) -> _Setpoint:
    """The setpoint moved along its own feed-forward by age_s of vehicle time.

    A keepalive resent as it was would pull the vehicle back by its velocity times the pause (a
    stalled ground station at 5 m/s: 1 m per 0.2 s), each vehicle by its own pause, and bend the
    formation. Past KEEPALIVE_CARRY_MAX_S the setpoint stops where the carry ended: a coordinator
    that stays silent gets its vehicles held, not flown on."""
    vel = np.array(sp.vel)
    if not (np.all(np.isfinite(sp.pos)) and np.all(np.isfinite(vel))) or not age_s > 0:
        return sp
    acc_given = bool(np.all(np.isfinite(sp.acc)))
    acc = np.array(sp.acc) if acc_given else np.zeros(3)
    pos, vel = carry(np.array(sp.pos), vel, acc, age_s, KEEPALIVE_CARRY_MAX_S)
    pos = tuple(float(x) for x in pos)
    if age_s >= KEEPALIVE_CARRY_MAX_S:
        stop = (0.0, 0.0, 0.0)
        return replace(sp, pos=pos, vel=stop, acc=stop if acc_given else sp.acc)
    return replace(sp, pos=pos, vel=tuple(float(x) for x in vel))


class VehicleLink(LinkWaits):
    """One vehicle behind a MavConnection. Create with ``MavConnection.vehicle(sysid)``."""

    def __init__(self, conn: "MavConnection", sysid: int):
        self.conn = conn
        self.sysid = sysid
        self.name = f"vehicle {sysid}"
        self.cfg = conn.cfg
        self.strategy: AutopilotStrategy | None = None
        self.strategy_error: UnsupportedAutopilot | None = None
        self.stats = LinkStats()
        self.events: list[Event] = []
        self.statustext = StatusTexts()
        self._cv = threading.Condition()
        self._cmd_lock = threading.Lock()    # one command in flight per vehicle
        self._pending: dict[int, _Pending] = {}
        self.round_trip = RoundTrip()        # how fast this vehicle answers (commands and parameters)
        self._params: dict[str, tuple[float, int]] = {}
        self._param_waits: set[str] = set()
        self._listeners: list[threading.Condition] = []
        self._seq = SeqLossCounter()
        # recent samples by vehicle clock, so the fleet can sample every vehicle at one instant
        self._pos_hist = SampleRing(6)     # x y z vx vy vz NED
        self._att_hist = SampleRing(1)     # tilt
        # telemetry cache (written by the receive thread under _cv)
        self._autopilot = "unknown"
        self._mode = "UNKNOWN"
        self._armed = False
        self._landed = "UNDEFINED"
        self._pos_ned = np.full(3, np.nan)
        self._vel_ned = np.full(3, np.nan)
        self._att = (math.nan, math.nan, math.nan)
        self._batt = (math.nan, math.nan)
        self._fix = 0
        self._prearm: bool | None = None
        self._global = np.full(3, np.nan)
        self._home = np.full(3, np.nan)
        self._home_local = np.full(3, np.nan)
        self._clock = math.nan
        self._pos_clock = math.nan
        self._rate = ClockRate()
        self._last_heard = math.nan
        self._last_hb = math.nan
        self._lost = False
        # setpoint stream
        self._sp: _Setpoint | None = None
        self._sp_last_wall = math.nan       # last time any setpoint frame went out
        self._sp_user_wall = math.nan       # last send_setpoint() call
        self._sp_stream_clock0 = math.nan   # vehicle clock when the current stream started
        self.commanded_mode: str | None = None   # the mode we last asked for (set_mode, land)
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ receive side
    @property
    def endpoint_url(self) -> str:
        return self.conn.url

    def _event(self, name: str, detail: str = "") -> None:
        self.events.append(Event(time.time(), self._clock, self.sysid, name, detail))

    def note(self, name: str, detail: str = "") -> None:
        """Record an event from outside the receive thread (fleet, strategies)."""
        with self._cv:
            self._event(name, detail)

    def add_listener(self, cv: threading.Condition) -> None:
        """Notify cv whenever new telemetry arrived (the fleet waits on one condition)."""
        self._listeners.append(cv)

    def _handle(self, msg) -> None:
        """Update the cache from one frame (receive thread)."""
        mtype = msg.get_type()
        now = time.monotonic()
        with self._cv:
            self.stats.received += 1
            self._seq.count(msg.get_srcComponent(), msg.get_seq())
            self.stats.lost = self._seq.lost
            self._last_heard = now
            tb = getattr(msg, "time_boot_ms", None)
            if tb is not None and mtype != "SET_POSITION_TARGET_LOCAL_NED":
                c = tb * 1e-3
                if math.isfinite(self._clock) and c < self._clock - 1.0:
                    self._event("reboot", f"clock went back from {self._clock:.1f} s to {c:.1f} s")
                    self._rate.restart(now, c)
                self._clock = c
                self._rate.update(now, c)
            handler = _HANDLERS.get(mtype)
            if handler is not None:
                handler(self, msg)
            self._cv.notify_all()
        if mtype == "LOCAL_POSITION_NED":  # what fleet waiters wait for; not every frame
            self._notify_listeners()

    def _notify_listeners(self) -> None:
        for cv in self._listeners:
            with cv:
                cv.notify_all()

    def _on_heartbeat(self, m) -> None:
        if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a GCS, camera or gimbal sharing the system id
        self._last_hb = time.monotonic()
        if self._lost:
            self._lost = False
            self._event("regained")
        if self.strategy is None and self.strategy_error is None:
            try:
                self.strategy = strategy_for(m.autopilot, self.sysid)
                self._autopilot = self.strategy.name
                self._event("heartbeat", self.strategy.name)
            except UnsupportedAutopilot as e:
                self.strategy_error = e
                self._event("unsupported", str(e))
        armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed != self._armed:
            self._armed = armed
            self._event("armed" if armed else "disarmed")
        if self.strategy is not None:
            mode = self.strategy.decode_mode(m.base_mode, m.custom_mode)
            if mode != self._mode:
                self._mode = mode
                self._event("mode", mode)

    def _on_local(self, m) -> None:
        self._pos_ned = np.array([m.x, m.y, m.z], dtype=float)
        self._vel_ned = np.array([m.vx, m.vy, m.vz], dtype=float)
        self._pos_clock = m.time_boot_ms * 1e-3
        self._pos_hist.append(self._pos_clock, (m.x, m.y, m.z, m.vx, m.vy, m.vz))

    def _on_attitude(self, m) -> None:
        self._att = (m.roll, m.pitch, m.yaw)
        self._att_hist.append(m.time_boot_ms * 1e-3, (_tilt(m.roll, m.pitch),))

    def _on_ext_state(self, m) -> None:
        landed = _LANDED.get(m.landed_state, "UNDEFINED")
        if landed != self._landed:
            self._landed = landed
            self._event({"ON_GROUND": "landed", "IN_AIR": "in_air"}.get(landed, landed.lower()))

    def _on_sys_status(self, m) -> None:
        v = m.voltage_battery * 1e-3 if m.voltage_battery != 65535 else math.nan
        pct = float(m.battery_remaining) if m.battery_remaining >= 0 else math.nan
        self._batt = (v, pct)
        self._prearm = prearm_from_sys_status(m, self.strategy)

    def _on_battery(self, m) -> None:
        volts = [c for c in m.voltages if c != 65535]
        v = sum(volts) * 1e-3 if volts else self._batt[0]
        pct = float(m.battery_remaining) if m.battery_remaining >= 0 else self._batt[1]
        self._batt = (v, pct)

    def _on_gps(self, m) -> None:
        self._fix = int(m.fix_type)

    def _on_global(self, m) -> None:
        self._global = np.array([m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3])

    def _on_home(self, m) -> None:
        self._home = np.array([m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3])
        self._home_local = np.array([m.x, m.y, m.z], dtype=float)

    def _on_ack(self, m) -> None:
        if getattr(m, "target_system", 0) not in (0, self.cfg.gcs_sysid):
            return  # another GCS's command
        p = self._pending.get(m.command)
        if p is not None:
            if m.result == mavlink.MAV_RESULT_IN_PROGRESS:
                p.progress = True
            else:
                p.result = m.result

    def _on_param(self, m) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        self._params[name] = (m.param_value, m.param_type)
        self._param_waits.discard(name)

    def _on_statustext(self, m) -> None:
        self.statustext.add(time.monotonic(), m.severity, m.text, getattr(m, "id", 0), getattr(m, "chunk_seq", 0))

    def _check_lost(self, now: float) -> None:
        with self._cv:
            if (not self._lost and math.isfinite(self._last_hb)
                    and now - self._last_hb > self.cfg.heartbeat_timeout_s):
                self._lost = True
                self._event("lost", f"no HEARTBEAT for {now - self._last_hb:.1f} s")
                self._cv.notify_all()
                lost = True
            else:
                lost = False
        if lost:
            self._notify_listeners()

    # ------------------------------------------------------------------ state
    def telemetry(self) -> Telemetry:
        with self._cv:
            roll, pitch, yaw = self._att
            tilt = _tilt(roll, pitch)
            return Telemetry(
                sysid=self.sysid, autopilot=self._autopilot, mode=self._mode, armed=self._armed,
                landed_state=self._landed, pos_ned=self._pos_ned.copy(), vel_ned=self._vel_ned.copy(),
                pos_enu=ned_to_enu(self._pos_ned), vel_enu=ned_to_enu(self._vel_ned),
                roll=roll, pitch=pitch, yaw_ned=yaw, tilt=tilt,
                battery_v=self._batt[0], battery_pct=self._batt[1], gps_fix_type=self._fix,
                global_lla=self._global.copy(), home_lla=self._home.copy(),
                home_local_ned=self._home_local.copy(), clock_s=self._clock,
                pos_clock_s=self._pos_clock, last_heard=self._last_heard, lost=self._lost,
                prearm_ok=self._prearm)

    def sample_at(self, clock_s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(pos_enu, vel_enu, tilt, sample clock) of the latest samples at or before clock_s.

        The same rule as the tlog replay (1 us slack: clocks are whole milliseconds), so the
        live coordinator and a replay see identical data. NaNs if nothing that old is kept.
        """
        with self._cv:
            return sample_from(self._pos_hist, self._att_hist, clock_s)

    @property
    def streaming(self) -> bool:
        """True while a setpoint stream is kept alive for this vehicle."""
        return self._sp is not None

    def _require_strategy(self) -> AutopilotStrategy:
        if self.strategy is None:
            if self.strategy_error is not None:
                raise self.strategy_error
            raise LinkError(f"{self.name}: no HEARTBEAT heard yet, autopilot unknown")
        return self.strategy

    # ------------------------------------------------------------------ sending
    @property
    def mav(self):
        """The pymavlink encoder (use its *_encode methods, then send_msg)."""
        return self.conn.mav

    def send_msg(self, msg) -> None:
        self.conn.send(msg, self.sysid)
        self.stats.sent += 1

    def command(self, command: int, params: Sequence[float] = (), *, timeout_s: float | None = None,
                retries: int | None = None, component: int = 1,
                confirmed: Callable[[], bool] | None = None) -> None:
        """COMMAND_LONG with ACK; resends with confirmation+1 on silence. CommandError on failure.

        ``confirmed`` (checked under the telemetry lock on every frame) is the command's effect
        seen in telemetry, e.g. the HEARTBEAT's mode: once it holds the command succeeded even if
        its ACK was lost. Without it a lost ACK on a lossy link costs a full command_timeout_s
        (wall; K x that in a simulator's time at speedup K) and a resend. A resend refused
        because the first copy already acted (ArduCopter answers a second NAV_TAKEOFF with FAILED
        while the first one climbs) counts as done once ``confirmed`` holds within a round trip.

        TEMPORARILY_REJECTED (PX4 refuses to arm while its preflight checks settle; a busy
        autopilot) is asked again with back-off for up to cfg.busy_retry_s; DENIED, FAILED and the
        rest end at once, with the vehicle's own reason (its latest STATUSTEXT) in the error."""
        name = command_name(command)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"{name}: at most 7 params, got {len(params)}")
        fixed_timeout_s = timeout_s
        retries = self.cfg.command_retries if retries is None else retries
        with self._cmd_lock:
            started = time.monotonic()
            busy_until = started + self.cfg.busy_retry_s
            backoff = BUSY_BACKOFF_S
            attempt = 0
            waited = []
            while attempt <= retries:
                timeout_s = self._round_trip_timeout() if fixed_timeout_s is None else fixed_timeout_s
                waited.append(timeout_s)
                result = self._command_once(command, component, attempt, p, timeout_s, confirmed)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    return
                if result is None:
                    attempt += 1
                    continue
                if attempt and confirmed is not None and self._confirmed_within(confirmed, timeout_s):
                    return
                if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and time.monotonic() + backoff < busy_until:
                    self.note("busy", f"{name} temporarily rejected{self._last_text(started)}; asking again "
                              f"in {backoff:g} s")
                    time.sleep(backoff)
                    backoff = min(2.0 * backoff, BUSY_BACKOFF_MAX_S)
                    attempt = 0
                    continue
                self.stats.command_failures += 1
                raise CommandError(self.sysid, name, result_name(result),
                                   self._reason_since(started).removeprefix("; "))
            self.stats.command_failures += 1
            raise CommandError(self.sysid, name, "TIMEOUT",
                               f"no COMMAND_ACK after {retries + 1} attempts of {_durations(waited)}")

    def _command_once(self, command: int, component: int, attempt: int, p: list[float], timeout_s: float,
                      confirmed: Callable[[], bool] | None) -> int | None:
        """Send one COMMAND_LONG; its MAV_RESULT, ACCEPTED if ``confirmed`` held first, None on silence."""
        pending = _Pending()
        with self._cv:
            self._pending[command] = pending
        if attempt:
            self.stats.command_retries += 1
        sent = time.monotonic()
        self.send_msg(self.mav.command_long_encode(self.sysid, component, command, attempt, *p))
        deadline = sent + timeout_s
        with self._cv:
            try:
                while pending.result is None and not pending.progress:
                    if confirmed is not None and confirmed():
                        return mavlink.MAV_RESULT_ACCEPTED
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.round_trip.timed_out()
                        return None
                    self._cv.wait(left)
                if attempt == 0:   # the one copy sent answered it (Karn's rule)
                    self.round_trip.sample(time.monotonic() - sent)
                deadline = time.monotonic() + timeout_s
                while pending.result is None:
                    if confirmed is not None and confirmed():
                        return mavlink.MAV_RESULT_ACCEPTED
                    left = deadline - time.monotonic()
                    if left <= 0:
                        if not pending.progress:
                            return None
                        deadline = time.monotonic() + timeout_s  # IN_PROGRESS: keep waiting
                        pending.progress = False
                        continue
                    self._cv.wait(left)
                return pending.result
            finally:
                self._pending.pop(command, None)

    def _confirmed_within(self, confirmed: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not confirmed():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def _reason_since(self, started: float) -> str:
        """The vehicle's explanation of a refusal: autopilots send it as a STATUSTEXT around the
        ACK, sometimes just after it, so wait a moment for one that is not there yet."""
        deadline = time.monotonic() + REASON_WAIT_S
        with self._cv:
            while self.statustext.latest(started) is None and time.monotonic() < deadline:
                self._cv.wait(max(0.0, deadline - time.monotonic()))
        return self._last_text(started)

    def _round_trip_timeout(self) -> float:
        """command_timeout_s of the vehicle's time, in wall seconds: a simulator at speedup K
        answers K x sooner, and a lost frame must not cost it K x the retry time (on a lossy
        link, 4 s of vehicle time per retry at speedup 4 kept vehicles armed on the ground past
        PX4's COM_DISARM_PRFLT while the others were still being engaged). Longer when the
        vehicle is measured to answer slower than that, or has just left attempts unanswered
        (RoundTrip): a resend it had no time to answer only queues more work in front of it."""
        return self.round_trip.timeout(max(MIN_ROUND_TRIP_S, self.cfg.command_timeout_s / self._rate.rate))

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us])

    def request_streams(self, rate_hz: float | None = None) -> list[str]:
        """Ask for telemetry at rate_hz via the strategy; returns the refusals (not fatal)."""
        return self._require_strategy().request_streams(self, rate_hz or self.cfg.stream_rate_hz)

    # ------------------------------------------------------------------ params
    def get_param(self, name: str, timeout_s: float | None = None) -> float:
        """Read a parameter (decoded with the dialect's encoding)."""
        strategy = self._require_strategy()
        pid = self._param_id(name)
        waited = []
        for attempt in range(self.cfg.param_retries + 1):
            wait_s = self._round_trip_timeout() if timeout_s is None else timeout_s
            waited.append(wait_s)
            with self._cv:
                self._params.pop(name, None)
                self._param_waits.add(name)
            self.send_msg(self.mav.param_request_read_encode(self.sysid, 1, pid, -1))
            got = self._wait_param(name, wait_s, attempt)
            if got is not None:
                return strategy.decode_param(*got)
        raise CommandError(self.sysid, f"PARAM_REQUEST_READ {name}", "TIMEOUT",
                           f"no PARAM_VALUE after {len(waited)} attempts of {_durations(waited)}")

    def set_param(self, name: str, value: float, param_type: int | None = None,
                  timeout_s: float | None = None) -> float:
        """Write a parameter and confirm it from the echoed PARAM_VALUE; returns the new value."""
        strategy = self._require_strategy()
        if not math.isfinite(float(value)):
            raise ValueError(f"{self.name}: parameter {name} value must be finite, got {value!r}")
        if param_type is None:
            with self._cv:
                known = self._params.get(name)
            if known is None:
                self.get_param(name, timeout_s)
                with self._cv:
                    known = self._params[name]
            param_type = known[1]
        pid = self._param_id(name)
        raw = strategy.encode_param(value, param_type)
        kept = None
        for attempt in range(self.cfg.param_retries + 1):
            wait_s = self._round_trip_timeout() if timeout_s is None else timeout_s
            with self._cv:
                self._params.pop(name, None)
                self._param_waits.add(name)
            self.send_msg(self.mav.param_set_encode(self.sysid, 1, pid, raw, param_type))
            got = self._wait_param(name, wait_s, attempt)
            if got is None:
                continue
            now = strategy.decode_param(*got)
            if math.isclose(now, float(value), rel_tol=1e-6, abs_tol=1e-6):
                return now
            # The old value may be a late answer to an earlier read or write of ours (a slow
            # autopilot, a resend): only a vehicle that keeps answering it refused the value.
            kept = now
        if kept is not None:
            raise CommandError(self.sysid, f"PARAM_SET {name}={value}", "REJECTED",
                               f"the vehicle kept {kept}{self._last_text()}")
        raise CommandError(self.sysid, f"PARAM_SET {name}={value}", "TIMEOUT", "no PARAM_VALUE echo")

    def _param_id(self, name: str) -> bytes:
        pid = name.encode("ascii", errors="strict") if name.isascii() else b""
        if not pid or len(pid) > 16:
            raise ValueError(f"{self.name}: parameter name {name!r} must be 1-16 ASCII characters")
        return pid

    def _wait_param(self, name: str, timeout_s: float, attempt: int = 1) -> tuple[float, int] | None:
        """The PARAM_VALUE for name within timeout_s (None: silence); attempt 0 (the request sent
        once) measures the round trip."""
        sent = time.monotonic()
        deadline = sent + timeout_s
        with self._cv:
            while name in self._param_waits:
                left = deadline - time.monotonic()
                if left <= 0:
                    self._param_waits.discard(name)
                    self.round_trip.timed_out()
                    return None
                self._cv.wait(left)
            if attempt == 0:
                self.round_trip.sample(time.monotonic() - sent)
            return self._params.get(name)

    # ------------------------------------------------------------------ actions
    def set_mode(self, mode: str, timeout_s: float = 5.0) -> None:
        """DO_SET_MODE by name, confirmed by the HEARTBEAT."""
        params = self._require_strategy().mode_params(mode)
        self.commanded_mode = mode
        # confirmed by the HEARTBEAT, so resent as often as a parameter (a lost ACK is harmless)
        self.command(mavlink.MAV_CMD_DO_SET_MODE, params, retries=self.cfg.param_retries,
                     confirmed=lambda: self._mode == mode)
        self.wait_until(lambda t: t.mode == mode, timeout_s, f"mode {mode}")

    def arm(self, timeout_s: float = 5.0) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], retries=self.cfg.param_retries,
                     confirmed=lambda: self._armed)
        self.wait_until(lambda t: t.armed, timeout_s, "armed")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196 if force else 0])
        self.wait_until(lambda t: not t.armed, timeout_s, "disarmed")

    def takeoff(self, alt_m: float) -> None:
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"{self.name}: takeoff altitude must be a positive number, got {alt_m!r}")
        self._require_strategy().takeoff(self, alt_m)

    def land(self) -> None:
        """NAV_LAND here. The setpoint stream (if any) runs until the vehicle is in its land mode:
        stopped first, a LAND command lost on the way (a 1 s wall retry, K x that at speedup K)
        would leave PX4 without setpoints for COM_OF_LOSS_T and trip its offboard-loss failsafe."""
        strategy = self._require_strategy()
        self.commanded_mode = strategy.land_mode
        try:
            # resent as often as a parameter: at 20 % loss each way 4 attempts still fail 1 in 60
            self.command(mavlink.MAV_CMD_NAV_LAND, strategy.land_params, retries=self.cfg.param_retries,
                         confirmed=lambda: self._mode == strategy.land_mode)
        finally:
            self.stop_streaming()

    def hold(self, timeout_s: float = 5.0) -> None:
        """The hold mode; the setpoint stream stops once the vehicle is in it (see land)."""
        try:
            self.set_mode(self._require_strategy().hold_mode, timeout_s)
        finally:
            self.stop_streaming()

    def start_offboard(self, timeout_s: float = 10.0) -> None:
        """PX4: OFFBOARD (streams the current position first if nothing streams); ArduPilot: GUIDED."""
        self._require_strategy().start_offboard(self, timeout_s)

    def stop_offboard(self, timeout_s: float = 5.0) -> None:
        self.hold(timeout_s)

    def engage(self, takeoff_alt_m: float, timeout_s: float = 30.0) -> None:
        """The dialect's full sequence from the ground to following setpoints (see strategies)."""
        self._require_strategy().engage(self, takeoff_alt_m, timeout_s)

    # ------------------------------------------------------------------ setpoints
    def send_setpoint(self, pos_enu=None, vel_enu=None, acc_enu=None, yaw: float | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in the vehicle's local frame, given in ENU.

        Any of position / velocity feed-forward / acceleration may be None; yaw (ENU, rad) is
        optional. The type_mask comes from the strategy (ValueError if it cannot follow that
        combination). The setpoint is kept and resent at keepalive_hz until stop_streaming().
        """
        strategy = self._require_strategy()
        parts = []
        for label, v in (("pos_enu", pos_enu), ("vel_enu", vel_enu), ("acc_enu", acc_enu)):
            if v is None:
                parts.append(None)
                continue
            a = np.asarray(v, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{self.name}: setpoint {label} must be 3 finite numbers, got {v!r}")
            parts.append(tuple(float(x) for x in enu_to_ned(a)))
        if yaw is not None and not math.isfinite(yaw):
            raise ValueError(f"{self.name}: setpoint yaw must be finite, got {yaw!r}")
        mask = strategy.type_mask(parts[0] is not None, parts[1] is not None, parts[2] is not None,
                                  yaw is not None)
        sp = _Setpoint(mask=mask, pos=parts[0] or _NAN3, vel=parts[1] or _NAN3, acc=parts[2] or _NAN3,
                       yaw=float(yaw_enu_to_ned(yaw)) if yaw is not None else 0.0)
        now = time.monotonic()
        with self._cv:
            if self._sp is None:
                self._sp_stream_clock0 = self._clock
            elif math.isfinite(self._sp_user_wall):
                self.stats.max_setpoint_gap_s = max(self.stats.max_setpoint_gap_s, now - self._sp_user_wall)
            self._sp = sp
            self._sp_user_wall = now
        self.stats.setpoints += 1
        self._send_sp(sp)

    def stop_streaming(self) -> None:
        with self._cv:
            self._sp = None
            self._sp_user_wall = math.nan

    def wait_setpoint_stream(self, vehicle_s: float, timeout_s: float) -> None:
        """Wait until the setpoint stream has run for vehicle_s seconds of the vehicle's clock."""
        with self._cv:
            if self._sp is None:
                raise LinkError(f"{self.name}: no setpoint stream running")
            if not math.isfinite(self._sp_stream_clock0):
                self._sp_stream_clock0 = self._clock
        self.wait_until(lambda t: math.isfinite(self._sp_stream_clock0)
                        and t.clock_s - self._sp_stream_clock0 >= vehicle_s,
                        timeout_s, f"{vehicle_s:g} s of setpoint streaming")

    def _send_sp(self, sp: _Setpoint) -> None:
        ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        self.send_msg(self.mav.set_position_target_local_ned_encode(
            ms, self.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, sp.mask,
            *sp.pos, *sp.vel, *sp.acc, sp.yaw, 0.0))
        self._sp_last_wall = time.monotonic()

    def _keepalive(self, now: float) -> None:
        sp = self._sp
        if sp is None:
            return
        # a vehicle running K x faster than wall time needs K x the wall rate to see the same
        period = min(1.0 / self.cfg.keepalive_hz, 1.0 / (self.cfg.keepalive_vehicle_hz * self._rate.rate))
        if now - self._sp_last_wall >= period:
            self.stats.keepalives += 1
            self._send_sp(_carried(sp, (now - self._sp_user_wall) * self._rate.rate))


_HANDLERS: dict[str, Callable[[VehicleLink, object], None]] = {
    "HEARTBEAT": VehicleLink._on_heartbeat,
    "LOCAL_POSITION_NED": VehicleLink._on_local,
    "ATTITUDE": VehicleLink._on_attitude,
    "EXTENDED_SYS_STATE": VehicleLink._on_ext_state,
    "SYS_STATUS": VehicleLink._on_sys_status,
    "BATTERY_STATUS": VehicleLink._on_battery,
    "GPS_RAW_INT": VehicleLink._on_gps,
    "GLOBAL_POSITION_INT": VehicleLink._on_global,
    "HOME_POSITION": VehicleLink._on_home,
    "COMMAND_ACK": VehicleLink._on_ack,
    "PARAM_VALUE": VehicleLink._on_param,
    "STATUSTEXT": VehicleLink._on_statustext,
}


class MavConnection:
    """One pymavlink connection, one receive thread, demultiplexed by source system id."""

    def __init__(self, url: str, cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None):
        self.url = url
        self.cfg = cfg
        self.tlog = tlog
        try:
            self._conn = mavutil.mavlink_connection(url, source_system=cfg.gcs_sysid,
                                                    source_component=cfg.gcs_compid,
                                                    autoreconnect=True)
        except Exception as e:  # pymavlink raises bare exceptions of many kinds for bad URLs
            raise LinkError(f"cannot open MAVLink connection {url!r}: {e}") from e
        self.mav = self._conn.mav
        self.mav.robust_parsing = True
        if cfg.signing_key is not None:
            self._conn.setup_signing(cfg.signing_key, sign_outgoing=True)
        self._udp = isinstance(self._conn, mavutil.mavudp)
        self._udp_server = self._udp and self._conn.udp_server
        if self._udp and cfg.udp_rcvbuf_bytes:
            try:   # not fatal: the kernel's default buffer works, it only overflows sooner
                self._conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.udp_rcvbuf_bytes)
            except OSError:
                pass
        self._send_lock = threading.Lock()
        self._links: dict[int, VehicleLink] = {}
        self._addr: dict[int, tuple] = {}          # sysid -> UDP address last heard from
        self._addr_sysid: dict[tuple, int] = {}
        self.heard: dict[int, int] = {}            # sysid -> HEARTBEAT.autopilot, for discovery
        self._last_heartbeat: dict[int, object] = {}
        self.bad_frames = 0                        # malformed frames not attributable to a vehicle
        self.foreign_frames = 0                    # frames from sysids without a link
        self._heard_cv = threading.Condition()
        self._running = True
        self._thread = threading.Thread(target=self._run, name=f"mav-rx {url}", daemon=True)
        self._thread.start()

    # ---- vehicles
    def vehicle(self, sysid: int) -> VehicleLink:
        """The link for system id sysid on this connection (created on first use)."""
        if not 1 <= sysid <= 254:
            raise ValueError(f"system id must be 1..254, got {sysid}")
        link = self._links.get(sysid)
        if link is None:
            link = VehicleLink(self, sysid)
            hb = self._last_heartbeat.get(sysid)
            if hb is not None:
                link._handle(hb)  # discovered already: start from its last HEARTBEAT, not the next
            self._links[sysid] = link
        return link

    def discover(self, count: int, timeout_s: float) -> list[int]:
        """Wait until `count` autopilot system ids were heard; returns them sorted."""
        deadline = time.monotonic() + timeout_s
        with self._heard_cv:
            while len(self.heard) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"{self.url}: heard {len(self.heard)} of {count} vehicles "
                                      f"(system ids {sorted(self.heard)}) within {timeout_s:g} s")
                self._heard_cv.wait(min(left, 0.1))
            return sorted(self.heard)[:count] if len(self.heard) > count else sorted(self.heard)

    # ---- sending
    def send(self, msg, sysid: int = 0) -> None:
        """Pack (and sign) msg and send it to vehicle sysid (0 = every peer)."""
        with self._send_lock:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            self.mav.total_packets_sent += 1
            if self._udp_server:
                addrs = [self._addr[sysid]] if sysid in self._addr else list(set(self._addr.values()))
                for a in addrs:
                    try:
                        self._conn.port.sendto(buf, a)
                    except OSError:
                        pass  # a peer gone away; the heartbeat timeout will tell
            else:
                try:
                    self._conn.write(buf)
                except OSError:
                    pass
        if self.tlog is not None:
            self.tlog.write(buf)

    # ---- receiving
    def _run(self) -> None:
        next_hb = 0.0
        next_check = 0.0
        tick = min(0.05, 0.5 / self.cfg.keepalive_hz)  # select timeout: fine enough for keepalives
        while self._running:
            try:
                drained = self._poll(tick)
            except Exception:  # a broken datagram must never kill the receive thread
                self.bad_frames += 1
                drained = False
            now = time.monotonic()
            for link in list(self._links.values()):
                link._keepalive(now)
            # Judge heartbeat loss only with nothing left queued: after this thread was starved
            # of CPU the socket buffer still holds the heartbeats it has not read yet.
            if drained and now >= next_check:
                next_check = now + 0.1
                for link in list(self._links.values()):
                    link._check_lost(now)
            if now >= next_hb:
                next_hb = now + 1.0 / self.cfg.gcs_heartbeat_hz
                self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                    0, 0, mavlink.MAV_STATE_ACTIVE))

    def _poll(self, timeout: float) -> bool:
        """Receive what is queued (waiting up to timeout); True if nothing is left queued."""
        if self._udp:
            sock = self._conn.port
            r, _, _ = select.select([sock], [], [], timeout)
            if not r:
                return True
            for _ in range(256):  # at most this many, then let keepalives run
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    return True
                except OSError:
                    return True  # e.g. ECONNREFUSED on udpout before the peer is up
                self._feed(data, addr)
            return False
        msg = self._conn.recv_msg()
        if msg is None:
            self._conn.select(timeout)
            return True
        self._dispatch(msg, None)
        for _ in range(256):
            msg = self._conn.recv_msg()
            if msg is None:
                return True
            self._dispatch(msg, None)
        return False

    def _feed(self, data: bytes, addr) -> None:
        msgs = parse_datagram(self.mav, data)
        if msgs is None:
            self._bad(addr)
            return
        for m in msgs:
            self._dispatch(m, addr)

    def _bad(self, addr) -> None:
        sysid = self._addr_sysid.get(addr) if addr is not None else None
        if sysid is None and len(self._links) == 1:
            sysid = next(iter(self._links))
        if sysid is not None and sysid in self._links:
            self._links[sysid].stats.bad += 1
        else:
            self.bad_frames += 1

    def _dispatch(self, msg, addr) -> None:
        if msg.get_type() == "BAD_DATA":
            self._bad(addr)
            return
        sysid = msg.get_srcSystem()
        if sysid == self.cfg.gcs_sysid or sysid == 0:
            return  # our own echo or another GCS sharing our id
        if addr is not None and self._addr.get(sysid) != addr:
            self._addr[sysid] = addr
            self._addr_sysid[addr] = sysid
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        if msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            self._last_heartbeat[sysid] = msg
            if sysid not in self.heard:
                with self._heard_cv:
                    self.heard[sysid] = msg.autopilot
                    self._heard_cv.notify_all()
        link = self._links.get(sysid)
        if link is None:
            self.foreign_frames += 1
            return
        link._handle(msg)

    def close(self) -> None:
        self._running = False
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        try:
            self._conn.close()
        except OSError:
            pass

    def __enter__(self) -> "MavConnection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(url: str, sysid: int, cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None,
            timeout_s: float = 10.0) -> VehicleLink:
    """Open url, wait for vehicle sysid's HEARTBEAT, return its link (the connection is link.conn)."""
    conn = MavConnection(url, cfg, tlog)
    link = conn.vehicle(sysid)
    try:
        link.wait_heartbeat(timeout_s)
    except Exception:
        conn.close()
        raise
    return link
