"""The vehicle-link core both transports share (bridge.link over pymavlink, bridge.mavsdk_link
over MAVSDK): what a link knows and does whatever carries its frames.

- the telemetry cache (``telemetry()`` returns a frozen snapshot) and the sample history by
  vehicle clock (``sample_at``), fed by the transport through the frame handlers and setters here;
- events (armed, mode, lost, regained, reboot ...) and listeners (the fleet waits on one condition);
- loss detection: no HEARTBEAT for cfg.heartbeat_timeout_s (``_check_lost``, run by the
  transport's receive thread with nothing left queued);
- the vehicle's clock (time_boot_ms, its rate against wall time: ClockRate);
- setpoints: validation in ENU, conversion to NED, the strategy's type_mask (``Setpoint``), the
  stream's bookkeeping (its start on the vehicle clock, the largest gap between two) and the
  keepalive carry along the feed-forward (``Setpoint.carried``);
- the waits (``wait_until``, ``wait_heartbeat``, ``wait_setpoint_stream``) and the sequences that
  belong to the autopilot strategy (``engage``, ``start_offboard``).

A transport subclasses LinkCore and supplies what goes over its wire: ``endpoint_url``,
``_transmit_setpoint``, ``_takeoff``, the actions (arm, disarm, land, hold, enter_offboard,
stop_offboard), ``request_streams`` and ``close`` (see bridge.linkapi for the whole contract).
Every cache field is written under ``_cv`` (the transport's receive thread holds it while it feeds
a frame in).
"""
from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.autopilots import AutopilotStrategy, UnsupportedAutopilot, strategy_for
from bridge.errors import LinkError, LinkTimeout
from bridge.stats import ClockRate, LinkStats, SampleRing, SeqLossCounter, sample_from
from bridge.statustext import StatusTexts
from bridge.telemetry import Event, Telemetry
from bridge.tlog import GCS_COMPID, GCS_SYSID
from contracts.feedforward import carry
from contracts.frames import enu_to_ned, ned_to_enu, yaw_enu_to_ned

# Longest a keepalive carries the last setpoint along its feed-forward (vehicle s): see Setpoint.carried.
KEEPALIVE_CARRY_MAX_S = 0.5
# EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE) by name
_LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
_NAN3 = (math.nan, math.nan, math.nan)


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


def _tilt(roll: float, pitch: float) -> float:
    """Angle between the body z axis and the vertical."""
    if not (math.isfinite(roll) and math.isfinite(pitch)):
        return math.nan
    return math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))


# Sensors without which a flying vehicle's position or attitude cannot be trusted (or it cannot
# stay up): SYS_STATUS reporting one present and enabled but unhealthy means land it. (Real
# PX4 SIH under CPU starvation: "No valid data from Baro 0", then its position ran away by km.)
_CRITICAL_SENSORS = {
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO: "gyro",
    mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL: "accelerometer",
    mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG: "compass",
    mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE: "barometer",
    mavlink.MAV_SYS_STATUS_SENSOR_GPS: "GPS",
    mavlink.MAV_SYS_STATUS_AHRS: "estimator (AHRS)",
    mavlink.MAV_SYS_STATUS_SENSOR_BATTERY: "battery",
}


def failing_sensors(m) -> tuple[str, ...]:
    """The critical sensors a SYS_STATUS reports present and enabled but not healthy."""
    bad = m.onboard_control_sensors_present & m.onboard_control_sensors_enabled & ~m.onboard_control_sensors_health
    return tuple(name for bit, name in _CRITICAL_SENSORS.items() if bad & bit)


def prearm_from_sys_status(m, strategy: AutopilotStrategy | None) -> bool | None:
    """SYS_STATUS's pre-arm bit as the vehicle's dialect reports it (None: not reported)."""
    bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    present = bool(m.onboard_control_sensors_present & bit)
    healthy = bool(m.onboard_control_sensors_health & bit)
    if strategy is None:
        return healthy if present else None
    return strategy.prearm_ok(present, healthy)


@dataclass(frozen=True)
class Setpoint:
    """One setpoint as it goes to the vehicle: NED, NaN = not given, ``mask`` its type_mask."""
    mask: int
    pos: tuple = _NAN3
    vel: tuple = _NAN3
    acc: tuple = _NAN3
    yaw: float = 0.0              # rad NED; 0.0 when not given (the mask says so)

    def carried(self, age_s: float) -> Setpoint:
        """This setpoint moved along its own feed-forward by age_s of vehicle time.

        A keepalive resent as it was would pull the vehicle back by its velocity times the pause
        (a stalled ground station at 5 m/s: 1 m per 0.2 s), each vehicle by its own pause, and bend
        the formation. Past KEEPALIVE_CARRY_MAX_S the setpoint stops where the carry ended: a
        coordinator that stays silent gets its vehicles held, not flown on. Only a setpoint with a
        position and a velocity is carried; any other is returned as it is."""
        vel = np.array(self.vel)
        if not (np.all(np.isfinite(self.pos)) and np.all(np.isfinite(vel))) or not age_s > 0:
            return self
        acc_given = bool(np.all(np.isfinite(self.acc)))
        acc = np.array(self.acc) if acc_given else np.zeros(3)
        pos, vel = carry(np.array(self.pos), vel, acc, age_s, KEEPALIVE_CARRY_MAX_S)
        pos = tuple(float(x) for x in pos)
        if age_s >= KEEPALIVE_CARRY_MAX_S:
            stop = (0.0, 0.0, 0.0)
            return replace(self, pos=pos, vel=stop, acc=stop if acc_given else self.acc)
        return replace(self, pos=pos, vel=tuple(float(x) for x in vel))


class LinkCore(ABC):
    """One vehicle's link state and logic (see the module doc); a transport subclasses it."""

    # What this transport offers beyond VehicleLinkApi (bridge.linkapi: PARAMS, MODES_BY_NAME, COMMANDS).
    capabilities: frozenset[str] = frozenset()

    def __init__(self, cfg: LinkConfig, sysid: int, name: str):
        self.cfg = cfg
        self.sysid = sysid
        self.name = name
        self.strategy: AutopilotStrategy | None = None
        self.strategy_error: UnsupportedAutopilot | None = None
        self.stats = LinkStats()
        self.events: list[Event] = []
        self.statustext = StatusTexts()
        self._cv = threading.Condition()
        self._listeners: list[threading.Condition] = []
        self._seq = SeqLossCounter()
        # recent samples by vehicle clock, so the fleet can sample every vehicle at one instant
        self._pos_hist = SampleRing(6)     # x y z vx vy vz NED
        self._att_hist = SampleRing(1)     # tilt
        # telemetry cache (written under _cv)
        self._mode = "UNKNOWN"
        self._armed = False
        self._landed = "UNDEFINED"
        self._pos_ned = np.full(3, np.nan)
        self._vel_ned = np.full(3, np.nan)
        self._att = (math.nan, math.nan, math.nan)
        self._batt = (math.nan, math.nan)
        self._fix = 0
        self._prearm: bool | None = None
        self._sensors_failing: tuple[str, ...] = ()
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
        self._sp: Setpoint | None = None
        self._sp_user_wall = math.nan       # last send_setpoint() call
        self._sp_stream_clock0 = math.nan   # vehicle clock when the current stream started
        self.commanded_mode: str | None = None   # the mode we last asked for (set_mode, land, hold)

    # ------------------------------------------------------------------ what the transport supplies
    @property
    @abstractmethod
    def endpoint_url(self) -> str:
        """Where the vehicle is reached (for error messages)."""

    @abstractmethod
    def _transmit_setpoint(self, sp: Setpoint, yaw_given: bool) -> None:
        """Send one validated setpoint (send_setpoint did the bookkeeping)."""

    @abstractmethod
    def _takeoff(self, strategy: AutopilotStrategy, alt_m: float) -> None:
        """Command a take-off to alt_m (validated) above the ground."""

    @abstractmethod
    def enter_offboard(self, timeout_s: float = 10.0) -> None:
        """Switch into the strategy's offboard_mode this transport's way, confirmed by HEARTBEAT."""

    # ------------------------------------------------------------------ events and listeners
    def _event(self, name: str, detail: str = "") -> None:
        self.events.append(Event(time.time(), self._clock, self.sysid, name, detail))

    def note(self, name: str, detail: str = "") -> None:
        """Record an event from outside the receive thread (fleet, strategies)."""
        with self._cv:
            self._event(name, detail)

    def add_listener(self, cv: threading.Condition) -> None:
        """Notify cv whenever new telemetry arrived (the fleet waits on one condition)."""
        self._listeners.append(cv)

    def _notify_listeners(self) -> None:
        for cv in self._listeners:
            with cv:
                cv.notify_all()

    # ------------------------------------------------------------------ receive side (under _cv)
    def _frame(self, m, now: float) -> None:
        """Bookkeeping of every frame heard from the vehicle: counters, frames lost by sequence
        number (per sending component), the vehicle clock from time_boot_ms (a clock gone back by
        more than 1 s is a reboot: its rate is measured afresh)."""
        self.stats.received += 1
        self._seq.count((m.get_srcSystem(), m.get_srcComponent()), m.get_seq())
        self.stats.lost = self._seq.lost
        self._last_heard = now
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None and m.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
            c = tb * 1e-3
            if math.isfinite(self._clock) and c < self._clock - 1.0:
                self._event("reboot", f"clock went back from {self._clock:.1f} s to {c:.1f} s")
                self._rate.restart(now, c)
            self._clock = c
            self._rate.update(now, c)

    def _on_heartbeat(self, m) -> None:
        """The autopilot's HEARTBEAT: alive (regained after a loss), its strategy on the first one
        (UnsupportedAutopilot kept for wait_heartbeat), armed, the mode in the dialect's names."""
        if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a GCS, camera or gimbal sharing the system id
        self._last_hb = time.monotonic()
        if self._lost:
            self._lost = False
            self._event("regained")
        if self.strategy is None and self.strategy_error is None:
            try:
                self.strategy = strategy_for(m.autopilot, self.sysid)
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

    def _on_statustext(self, m) -> None:
        self.statustext.add(time.monotonic(), m.severity, m.text, getattr(m, "id", 0), getattr(m, "chunk_seq", 0))

    def _on_sys_status_health(self, m) -> None:
        """SYS_STATUS: the autopilot's own pre-arm verdict and its critical sensors' health (a
        change is an event)."""
        self._prearm = prearm_from_sys_status(m, self.strategy)
        failing = failing_sensors(m)
        if failing != self._sensors_failing:
            self._sensors_failing = failing
            self._event("sensors_failing" if failing else "sensors_healthy", ", ".join(failing))

    def _set_position(self, clock: float, pos_ned, vel_ned) -> None:
        """A local position and velocity (NED), kept in the history at its vehicle clock (when known)."""
        self._pos_ned = np.array(pos_ned, dtype=float)
        self._vel_ned = np.array(vel_ned, dtype=float)
        if math.isfinite(clock):
            self._pos_hist.append(clock, (*self._pos_ned, *self._vel_ned))

    def _set_attitude(self, clock: float, roll: float, pitch: float, yaw: float) -> None:
        """Attitude (rad, NED); its tilt kept in the history at its vehicle clock (when known)."""
        self._att = (roll, pitch, yaw)
        if math.isfinite(clock):
            self._att_hist.append(clock, (_tilt(roll, pitch),))

    def _set_landed(self, state: int) -> None:
        """MAV_LANDED_STATE; a change is an event (landed, in_air, takeoff, landing, undefined)."""
        landed = _LANDED.get(int(state), "UNDEFINED")
        if landed != self._landed:
            self._landed = landed
            self._event({"ON_GROUND": "landed", "IN_AIR": "in_air"}.get(landed, landed.lower()))

    def _check_lost(self, now: float) -> None:
        """Lost after cfg.heartbeat_timeout_s without a HEARTBEAT (the transport calls it with
        nothing left queued: after its thread was starved of CPU the socket still holds them)."""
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
            return Telemetry(
                sysid=self.sysid, autopilot=self.strategy.name if self.strategy is not None else "unknown",
                mode=self._mode, armed=self._armed,
                landed_state=self._landed, pos_ned=self._pos_ned.copy(), vel_ned=self._vel_ned.copy(),
                pos_enu=ned_to_enu(self._pos_ned), vel_enu=ned_to_enu(self._vel_ned),
                roll=roll, pitch=pitch, yaw_ned=yaw, tilt=_tilt(roll, pitch),
                battery_v=self._batt[0], battery_pct=self._batt[1], gps_fix_type=self._fix,
                global_lla=self._global.copy(), home_lla=self._home.copy(),
                home_local_ned=self._home_local.copy(), clock_s=self._clock,
                pos_clock_s=self._pos_clock, last_heard=self._last_heard, lost=self._lost,
                prearm_ok=self._prearm, sensors_failing=self._sensors_failing)

    def sample_at(self, clock_s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(pos_enu, vel_enu, tilt, sample clock) of the latest samples at or before clock_s.

        The same rule as the tlog replay (1 us slack: clocks are whole milliseconds), so the
        live coordinator and a replay see identical data. NaNs if nothing that old is kept.
        """
        with self._cv:
            return sample_from(self._pos_hist, self._att_hist, clock_s)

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

    @property
    def sensors_failing(self) -> tuple[str, ...]:
        """Critical sensors the latest SYS_STATUS reports unhealthy (see failing_sensors)."""
        return self._sensors_failing

    @property
    def streaming(self) -> bool:
        """True while a setpoint stream is kept alive for this vehicle."""
        return self._sp is not None

    def clock_now(self) -> float:
        """Estimate of the vehicle's clock at this instant (NaN before its first message)."""
        with self._cv:
            return self._rate.estimate(time.monotonic())

    def clock_aligned_now(self) -> float:
        """The clock at this instant from the fastest recent frame (ClockRate.estimate_fastest):
        the same for vehicles sharing a clock, whatever each link's delays."""
        with self._cv:
            return self._rate.estimate_fastest(time.monotonic())

    def last_text(self, since: float = -math.inf) -> str:
        """"; vehicle said: '...'" with its latest STATUSTEXT since then (wall), else ""."""
        with self._cv:
            st = self.statustext.latest(since)
        return f"; vehicle said: {st.text!r}" if st is not None else ""

    def _require_strategy(self) -> AutopilotStrategy:
        if self.strategy is None:
            if self.strategy_error is not None:
                raise self.strategy_error
            raise LinkError(f"{self.name}: no HEARTBEAT heard yet, autopilot unknown")
        return self.strategy

    # ------------------------------------------------------------------ waits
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
                                      f"z_enu {tel.pos_enu[2]:.2f} m{self.last_text()})")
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

    # ------------------------------------------------------------------ setpoints
    def send_setpoint(self, pos_enu=None, vel_enu=None, acc_enu=None, yaw: float | None = None) -> None:
        """A setpoint in the vehicle's local frame, given in ENU.

        Any of position / velocity feed-forward / acceleration may be None; yaw (ENU, rad) is
        optional. The type_mask comes from the strategy (ValueError if it cannot follow that
        combination). The transport keeps the stream alive until stop_streaming()."""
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
        sp = Setpoint(mask=mask, pos=parts[0] or _NAN3, vel=parts[1] or _NAN3, acc=parts[2] or _NAN3,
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
        self._transmit_setpoint(sp, yaw is not None)

    def stop_streaming(self) -> None:
        with self._cv:
            self._sp = None
            self._sp_user_wall = math.nan

    def hold_here(self) -> None:
        """Stream the current local position as the setpoint."""
        tel = self.wait_until(lambda t: np.all(np.isfinite(t.pos_enu)), 5.0, "a local position")
        self.send_setpoint(pos_enu=tel.pos_enu)

    def reset_setpoint_gap(self) -> None:
        """Measure max_setpoint_gap_s from the next setpoint on (the fleet calls it at mission start)."""
        with self._cv:
            self.stats.max_setpoint_gap_s = 0.0
            self._sp_user_wall = math.nan

    # ------------------------------------------------------------------ sequences (the strategy's)
    def takeoff(self, alt_m: float) -> None:
        """Take off to alt_m above the ground (armed, in a mode that takes off)."""
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"{self.name}: takeoff altitude must be a positive number, got {alt_m!r}")
        self._takeoff(self._require_strategy(), alt_m)

    def start_offboard(self, timeout_s: float = 10.0) -> None:
        """Into the mode that follows setpoints, as the dialect wants it entered (PX4: the
        current position streamed first if nothing streams; ArduPilot: GUIDED)."""
        self._require_strategy().start_offboard(self, timeout_s)

    def engage(self, takeoff_alt_m: float, timeout_s: float = 30.0) -> None:
        """The dialect's full sequence from the ground to following setpoints (see strategies)."""
        self._require_strategy().engage(self, takeoff_alt_m, timeout_s)
