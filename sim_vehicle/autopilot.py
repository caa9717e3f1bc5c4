"""The simulated autopilot for N vehicles: modes, commands, setpoints, failsafes, land detector,
battery, parameters and telemetry streams.

State is one array row per vehicle and the periodic logic (`tick`, `setpoints`) is vectorised;
Python runs per vehicle only for incoming messages and for state-machine events (a takeoff that
completes, a failsafe that triggers), which are rare. Everything is in each vehicle's local NED
frame (origin at its spawn point on the ground, z = 0 is the ground). Time is sim time.

Internal modes fly through one "moving target" per vehicle: `tgt` moves towards `goal` at
`speed`, and the controller tracks `tgt` with the motion as velocity feed-forward. Takeoff, land
(goal below the ground), RTL legs, holds (goal = tgt) and mission items (mission_flight.py) are
all this one mechanism; external setpoints (OFFBOARD / GUIDED) bypass it. The mission protocol is
mission.py's.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mav

from contracts.frames import geodetic_to_ned_offset, ned_offset_to_geodetic
from sim_vehicle.controller import FlightLimits, SetpointBatch
from sim_vehicle.mission import MESSAGES as MISSION_MESSAGES
from sim_vehicle.mission import Missions
from sim_vehicle.mission_flight import MissionFlight
from sim_vehicle.params import ParamStore, decode_value, encode_value
from sim_vehicle.personas import Action, FrameRule, Mode, Persona, SetpointError, SetpointUse
from sim_vehicle.streams import ONBOARD_RATES_HZ, STREAM_IDS, STREAM_NAMES, StreamSet, StreamTable

FORCE_MAGIC = 21196          # COMPONENT_ARM_DISARM param2: force (skip checks)
IDLE_THROTTLE = 0.05         # motor command of an armed vehicle waiting on the ground
MAX_POS_M = 10_000.0         # setpoints beyond these are absurd and rejected
MAX_VEL_MPS = 100.0
MAX_ACC_MPS2 = 100.0
MAX_YAW_RATE = 20.0
MAX_TAKEOFF_M = 1000.0
LAND_ALT_M = 0.3             # land detector thresholds
LAND_VZ_MPS = 0.3
LAND_HOLD_S = 0.5
TAKEOFF_ACCEPT_M = 0.3
LOW_BATTERY = 0.15           # arming refused / warned below this remaining fraction
CELLS = 4                    # 4S LiPo: 3.5..4.2 V per cell, internal resistance in ohm
R_INTERNAL = 0.02
CURRENT_IDLE_A = 0.4
CURRENT_K_A = 45.0           # current = idle + K * mean(motor^2): ~12 A in hover
STATUSTEXT_MIN_GAP_S = 1.0   # per vehicle and reason, so floods of bad input do not flood back

SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS
           | mav.MAV_SYS_STATUS_SENSOR_BATTERY)
# MAV_CMD_INJECT_FAILURE's sensor units -> the SYS_STATUS bit they clear
_SENSOR_OF_FAILURE_UNIT = {
    mav.FAILURE_UNIT_SENSOR_GYRO: (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO, "gyro"),
    mav.FAILURE_UNIT_SENSOR_ACCEL: (mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL, "accel"),
    mav.FAILURE_UNIT_SENSOR_MAG: (mav.MAV_SYS_STATUS_SENSOR_3D_MAG, "mag"),
    mav.FAILURE_UNIT_SENSOR_BARO: (mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, "baro"),
    mav.FAILURE_UNIT_SENSOR_GPS: (mav.MAV_SYS_STATUS_SENSOR_GPS, "gps"),
}

_ID_TO_STREAM = {v: k for k, v in STREAM_IDS.items()}
_GLOBAL_RULE = FrameRule(False, False)   # a global target is converted to local NED, vectors are NED
# ArduPilot's REQUEST_DATA_STREAM groups (GCS_Mavlink stream ids).
AP_STREAM_GROUPS = {
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE", "MISSION_CURRENT"),
    mav.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mav.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mav.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mav.MAV_DATA_STREAM_EXTRA3: ("BATTERY_STATUS",),
}
AP_STREAM_GROUPS[mav.MAV_DATA_STREAM_ALL] = tuple(s for g in AP_STREAM_GROUPS.values() for s in g)

TEMPORARILY_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
ACCEPTED, DENIED, UNSUPPORTED, FAILED = (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED,
                                         mav.MAV_RESULT_UNSUPPORTED, mav.MAV_RESULT_FAILED)
Sender = Callable[[int, object], None]   # (vehicle index, pymavlink message) -> sent on one link kind


class CommandRejected(Exception):
    """A command that is refused; the message goes out as a STATUSTEXT with the ACK."""

    def __init__(self, text: str, result: int = DENIED):
        super().__init__(text)
        self.result = result


def _yaw_rotate(vec: np.ndarray, yaw: float) -> np.ndarray:
    """Heading frame (x forward, y right, z down) -> NED."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2]])


class Autopilot:
    """Autopilot logic for a fleet; `send(i, msg)` puts a message on vehicle i's API link (link 0),
    `add_link` adds a link kind (its own sender and stream table)."""

    def __init__(self, persona: Persona, fleet, limits: FlightLimits, sysids: np.ndarray,
                 home_lla: tuple[float, float, float], spawn_ned: np.ndarray, send: Sender,
                 gcs_sysid: int | None = None, rates_hz: dict[str, float] | None = None,
                 gps_noise_m: float = 0.0, seed: int = 0, airframe_params: tuple = ()):
        n = fleet.n
        self.n, self.persona, self.fleet, self.limits = n, persona, fleet, limits
        self.sysids = np.asarray(sysids, dtype=int)
        self.gcs_sysid = gcs_sysid
        self.home_lla = tuple(float(v) for v in home_lla)
        self.spawn_ned = np.asarray(spawn_ned, dtype=float).reshape(n, 3)
        self.vehicle_home_lla = ned_offset_to_geodetic(*self.home_lla, self.spawn_ned)   # (n, 3)
        self.hover = fleet.airframe.hover_command
        self.gps_noise_m = float(gps_noise_m)
        self._rng = np.random.default_rng(seed)
        self.t = 0.0

        own = {p.name for p in airframe_params}
        self.params = ParamStore(n, tuple(p for p in persona.params if p.name not in own) + tuple(airframe_params))
        self.params.values[:, self.params.index[persona.sysid_param]] = self.sysids
        self._apply_limits()

        self.armed = np.zeros(n, bool)
        self.mode = np.full(n, int(persona.default_mode))
        self.landed = np.ones(n, bool)
        self.cand_since = np.zeros(n)            # land-detector candidate since
        self.landed_since = np.zeros(n)
        self.armed_at = np.zeros(n)
        self.flying = np.zeros(n, bool)          # has left the ground since arming
        self.taking_off = np.zeros(n, bool)
        self.takeoff_started = np.full(n, -np.inf)
        self.rtl_phase = np.zeros(n, int)        # 0 climb, 1 return, then LAND
        self.tgt = np.zeros((n, 3))
        self.goal = np.zeros((n, 3))
        self.speed = np.zeros(n)
        self.hold_yaw = np.zeros(n)
        self._ff = np.zeros((n, 3))

        self.ext_pos = np.full((n, 3), np.nan)
        self.ext_vel = np.full((n, 3), np.nan)
        self.ext_acc = np.full((n, 3), np.nan)
        self.ext_yaw = np.full(n, np.nan)
        self.ext_yaw_rate = np.full(n, np.nan)
        self.ext_t = np.full(n, -np.inf)
        self.ext_no_pos = np.zeros(n, bool)       # velocity/acceleration only (GUIDED timeout applies)
        self.ext_active = np.zeros(n, bool)       # GUIDED follows the external target

        self.consumed_mah = np.zeros(n)
        self.timed_drain = np.zeros(n)      # fraction drained by SIM_BAT_DRAIN (PX4 SITL's battery)
        self.current_a = np.zeros(n)
        self.remaining = np.ones(n)
        self.voltage = np.full(n, CELLS * 4.2)
        self.low_batt_warned = np.zeros(n, bool)
        self.fence_breached = np.zeros(n, bool)
        self.sensors_failed = np.zeros(n, np.int64)   # SYS_STATUS sensor bits a failure injection turned off
        self.last_gcs_hb = np.full(n, -np.inf)
        self.gcs_lost = np.zeros(n, bool)

        self.setpoints_changed = False          # a new external setpoint since the last setpoints()
        self.link_counters: list | None = None   # the server's per-vehicle LinkCounters, if any
        self.setpoints_rejected = np.zeros(n, int)
        self.commands_rejected = np.zeros(n, int)
        self._text_t: dict[tuple[int, str], float] = {}

        # stagger vehicles so a big fleet does not burst all its streams in the same step
        self._stagger = self._rng.uniform(0.0, 0.02, n)
        # per link kind: its stream table and sender; link is the one the message being handled
        # came in on (handle_on), where its replies and its stream-rate requests go
        self.streams = [StreamTable(n, StreamSet.of("api", dict(ONBOARD_RATES_HZ, **(rates_hz or {}))), self._stagger)]
        self._senders: list[Sender] = [send]
        self.link = 0
        self._builders = {name: getattr(self, "_msg_" + name.lower()) for name in STREAM_NAMES}
        self._on_demand = dict(self._builders, AUTOPILOT_VERSION=self._msg_autopilot_version)
        self._snap_t = -1.0
        self.flight = MissionFlight(self)
        self.missions = Missions(persona, n, send, self.text, self.vehicle_home_lla, self.flight.status,
                                 self.flight.changed)
        for i in range(n):
            self._enter_mode(i, persona.default_mode)

    # ------------------------------------------------------------ params --
    def _apply_limits(self):
        """Push the flight-limit parameters into the controller's limits (they change behaviour)."""
        p, s = self.persona, self.params
        self.limits.xy_vel_max[:] = p.si(s, "xy_vel_max")
        self.limits.z_vel_max_up[:] = p.si(s, "z_vel_max_up")
        self.limits.z_vel_max_dn[:] = p.si(s, "z_vel_max_dn")
        self.limits.tilt_max[:] = p.si(s, "tilt_max")

    def si(self, key: str) -> np.ndarray:
        return self.persona.si(self.params, key)

    # -------------------------------------------------------------- modes --
    def mode_name(self, i: int) -> str:
        return self.persona.mode_name(Mode(self.mode[i]))

    def _heading(self, i: int) -> float:
        """Vehicle i's yaw (rad, NED) from its quaternion, without converting the whole fleet."""
        w, x, y, z = self.fleet.quat[i]
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def _hold_here(self, i: int):
        pos = self.fleet.pos[i]
        self.tgt[i] = pos if not self.landed[i] else (pos[0], pos[1], 0.0)
        self.goal[i] = self.tgt[i]
        self.speed[i] = 0.0
        self.hold_yaw[i] = self._heading(i)

    def _land_speed(self, alt: np.ndarray) -> np.ndarray:
        """(n,) landing descent rate at height alt (m) over the local origin."""
        low, high = self.si("land_speed"), self.si("land_speed_high")
        high = np.where(high > 0, high, self.si("z_vel_max_dn"))
        a_hi, a_lo = self.si("land_alt_high"), self.si("land_alt_low")
        frac = np.clip((alt - a_lo) / np.maximum(a_hi - a_lo, 1e-9), 0.0, 1.0)
        return np.where(alt > a_hi, high, low + frac * (high - low))

    def _enter_mode(self, i: int, mode: Mode):
        self.mode[i] = int(mode)
        self.taking_off[i] = False
        self.ext_active[i] = mode == Mode.OFFBOARD
        self._hold_here(i)
        if mode == Mode.LAND:
            self.start_descent(i)
        elif mode == Mode.RTL:
            self.start_return(i)
        elif mode == Mode.TAKEOFF:
            self.start_takeoff(i, self.si("takeoff_alt")[i])
        if mode == Mode.MISSION:
            self.flight.enter(i)
        else:
            self.flight.leave(i)

    def start_descent(self, i: int):
        self.goal[i, 2] = 0.5      # below the ground: keeps pushing down until touchdown
        self.speed[i] = self._land_speed(-self.fleet.pos[:, 2])[i]

    def start_return(self, i: int):
        """The RTL legs (tick): climb to the return altitude, go over home, land."""
        self.rtl_phase[i] = 0
        self.goal[i, 2] = min(self.tgt[i, 2], -self.si("rtl_alt")[i])
        self.speed[i] = self.si("z_vel_max_up")[i]

    def start_takeoff(self, i: int, alt: float):
        self.taking_off[i] = True
        self.takeoff_started[i] = self.t
        self.goal[i, 2] = -alt
        self.speed[i] = self.si("takeoff_speed")[i]

    def _offboard_signal_ok(self, i: int) -> bool:
        # PX4 offboardCheck.cpp: the offboard signal is there while the latest setpoint is younger
        # than COM_OF_LOSS_T; one setpoint is enough (MAVSDK sends one, then starts offboard)
        return self.t - self.ext_t[i] < self.si("offboard_loss_t")[i]

    def set_mode(self, i: int, mode: Mode):
        """A mode change requested over MAVLink (raises CommandRejected)."""
        if mode == Mode.OFFBOARD and not self._offboard_signal_ok(i):
            # PX4's commander answers every refused DO_SET_MODE with TEMPORARILY_REJECTED (the
            # offboard signal may come): a ground station retries rather than gives up
            raise CommandRejected("Offboard denied: no setpoint within COM_OF_LOSS_T", TEMPORARILY_REJECTED)
        if mode == Mode.MISSION and (why := self.flight.refusal(i)):
            # PX4 answers a refused mode TEMPORARILY_REJECTED (as above), ArduCopter FAILED
            raise CommandRejected(why, FAILED if self.persona.mission.home_item else TEMPORARILY_REJECTED)
        if mode == Mode(self.mode[i]):
            return
        self._enter_mode(i, mode)
        self.text(i, f"Mode {self.mode_name(i)}", mav.MAV_SEVERITY_INFO)

    # ----------------------------------------------------------- arming ----
    def arm(self, i: int, force: bool = False):
        if self.armed[i]:
            return
        if not force:
            if not self.landed[i]:
                raise CommandRejected("Arming denied: not landed")
            if Mode(self.mode[i]) not in self.persona.armable_modes:
                raise CommandRejected(f"Arming denied: mode {self.mode_name(i)} not armable")
            if self.remaining[i] < LOW_BATTERY:
                raise CommandRejected("Arming denied: battery low")
        self.armed[i] = True
        self.armed_at[i] = self.t
        self.flying[i] = False
        self._enter_mode(i, Mode(self.mode[i]))
        self.text(i, "Armed", mav.MAV_SEVERITY_INFO)

    def disarm(self, i: int, force: bool = False, reason: str = ""):
        if not self.armed[i]:
            return
        if not force and not self.landed[i]:
            raise CommandRejected("Disarming denied: not landed")
        self.armed[i] = False
        self.flying[i] = False
        self.taking_off[i] = False
        self.ext_active[i] = self.mode[i] == Mode.OFFBOARD
        self.text(i, "Disarmed" + (f" ({reason})" if reason else ""), mav.MAV_SEVERITY_INFO)

    def prearm_ok(self) -> np.ndarray:
        armable = np.isin(self.mode, [int(m) for m in self.persona.armable_modes])
        return self.landed & armable & (self.remaining >= LOW_BATTERY) & (self.sensors_failed == 0)

    # ---------------------------------------------------------- failsafe ---
    def _do_action(self, i: int, action: Action, why: str):
        if action == Action.NONE:
            return
        if action == Action.TERMINATE:
            self.text(i, f"{why}: terminating", mav.MAV_SEVERITY_CRITICAL)
            self.disarm(i, force=True, reason="terminated")
            return
        mode = self.persona.action_mode(action)
        if mode is None:
            self.text(i, why, mav.MAV_SEVERITY_WARNING)
            return
        self._enter_mode(i, mode)
        self.text(i, f"{why}: {self.mode_name(i)}", mav.MAV_SEVERITY_CRITICAL)

    # ------------------------------------------------------- periodic ------
    def tick(self, t: float, dt: float):
        """Vectorised state machine step: land detector, auto-disarm, targets, failsafes, battery."""
        self.t = t
        f = self.fleet
        pos, vel = f.pos, f.vel
        alt = -pos[:, 2]

        # Land detector: low, not moving vertically, and either touching or not producing thrust.
        thrust = f.motor.mean(axis=1)
        cand = (alt < LAND_ALT_M) & (np.abs(vel[:, 2]) < LAND_VZ_MPS) & (f.on_ground | (thrust < 0.8 * self.hover) | ~self.armed)
        self.cand_since = np.where(cand, self.cand_since, t)
        landed_now = cand & (self.landed | (t - self.cand_since >= LAND_HOLD_S))
        touched = landed_now & ~self.landed
        lifted = ~landed_now & self.landed
        self.landed = landed_now
        self.landed_since[touched] = t
        self.flying |= lifted & self.armed
        for i in np.flatnonzero(touched & self.armed & self.flying):
            self.text(i, "Landing detected", mav.MAV_SEVERITY_INFO)

        # Auto-disarm: after landing (flew) or when it never took off after arming.
        # a mission's landing disarms as LAND does
        land_delay, preflight_delay = self.persona.disarm_delays(
            self.params, np.where(self.flight.landing, int(Mode.LAND), self.mode))
        since = np.where(self.flying, t - self.landed_since, t - np.maximum(self.armed_at, self.landed_since))
        due = self.armed & self.landed & ~self.taking_off & (since >= np.where(self.flying, land_delay, preflight_delay))
        for i in np.flatnonzero(due):
            self.disarm(i, force=True, reason="auto-disarm")

        # Landing descends fast high up and slows near the ground, as PX4 (MPC_Z_V_AUTO_DN above
        # MPC_LAND_ALT1, down to MPC_LAND_SPEED at MPC_LAND_ALT2) and ArduPilot (LAND_SPEED_HIGH
        # or WPNAV_SPEED_DN above LAND_ALT_LOW, then LAND_SPEED).
        landing = (self.mode == int(Mode.LAND)) | self.flight.landing
        if landing.any():
            self.speed = np.where(landing, self._land_speed(-pos[:, 2]), self.speed)

        # Moving target towards goal (disarmed vehicles just track where they are).
        self.tgt[~self.armed] = pos[~self.armed]
        self.goal[~self.armed] = pos[~self.armed]
        delta = self.goal - self.tgt
        dist = np.linalg.norm(delta, axis=1)
        step = np.minimum(dist, self.speed * dt)
        unit = delta / np.maximum(dist, 1e-9)[:, None]
        self.tgt += unit * step[:, None]
        self._ff = np.where((dist > self.speed * dt)[:, None], unit * self.speed[:, None], 0.0)
        arrived = dist <= self.speed * dt

        # Takeoff complete.
        done = self.taking_off & arrived & (np.abs(pos[:, 2] - self.goal[:, 2]) < TAKEOFF_ACCEPT_M)
        for i in np.flatnonzero(done):
            self.taking_off[i] = False
            self.text(i, "Takeoff complete", mav.MAV_SEVERITY_INFO)
            if self.mode[i] == Mode.TAKEOFF:
                reached = self.goal[i].copy()
                self._enter_mode(i, Mode.LOITER)
                self.tgt[i] = self.goal[i] = reached    # hold the takeoff point, not where it was
            elif self.ext_t[i] > self.takeoff_started[i]:
                self.ext_active[i] = True   # GUIDED: a target sent during the climb takes over now

        # RTL legs: climb, return over home (the local origin), then land.
        # (ArduCopter flies a mission's RTL item in AUTO, through the same legs)
        rtl = (((self.mode == Mode.RTL) | self.flight.returning) & self.armed & arrived
               & (np.linalg.norm(pos - self.goal, axis=1) < 0.5))
        for i in np.flatnonzero(rtl):
            if self.rtl_phase[i] == 0:
                self.rtl_phase[i] = 1
                self.goal[i, :2] = 0.0
                self.speed[i] = min(5.0, self.limits.xy_vel_max[i])
            else:
                if self.mode[i] == Mode.RTL:
                    self._enter_mode(i, Mode.LAND)
                else:
                    self.flight.land_after_return(i)
                self.tgt[i, :2] = self.goal[i, :2] = 0.0     # land on home, not where the lag left it

        # Mission items and open mission transfers (nothing to do for vehicles without them).
        flying_missions = np.flatnonzero(self.mode == Mode.MISSION)
        if flying_missions.size:
            self.flight.tick(flying_missions, arrived, dt)
        if self.missions.transfers:
            self.missions.tick(t)

        # Offboard setpoint loss (PX4) and GUIDED velocity/acceleration timeout (ArduPilot).
        age = t - self.ext_t
        lost = self.armed & (self.mode == Mode.OFFBOARD) & (age > self.si("offboard_loss_t"))
        if lost.any():
            actions = self.persona.offboard_loss_actions(self.params)
            for i in np.flatnonzero(lost):
                self._do_action(i, Action(actions[i]), "Failsafe: offboard setpoints lost")
        stale = self.ext_active & (self.mode == Mode.GUIDED) & self.ext_no_pos & (age > self.si("guided_timeout"))
        for i in np.flatnonzero(stale):
            self.ext_active[i] = False
            self._hold_here(i)

        # Geofence: max altitude and max distance from home (breach latched until back inside).
        max_alt, max_rad, fence_act = self.persona.fence(self.params)
        outside = (alt > max_alt) | (np.hypot(pos[:, 0], pos[:, 1]) > max_rad)
        self.fence_breached &= outside
        for i in np.flatnonzero(outside & ~self.fence_breached & self.armed & self.flying):
            self.fence_breached[i] = True
            self._do_action(i, Action(fence_act[i]), "Geofence breached")

        # GCS heartbeat loss (ArduPilot FS_GCS_ENABLE), only once a GCS has been heard.
        gcs_t, gcs_act = self.persona.gcs_loss(self.params)
        gone = np.isfinite(self.last_gcs_hb) & (t - self.last_gcs_hb > gcs_t) & self.armed & self.flying
        for i in np.flatnonzero(gone & ~self.gcs_lost):
            self.gcs_lost[i] = True
            self._do_action(i, Action(gcs_act[i]), "GCS lost")

        # Battery drains with thrust.
        self.current_a = np.where(self.armed, CURRENT_IDLE_A + CURRENT_K_A * np.mean(f.motor ** 2, axis=1), 0.1)
        self.consumed_mah += self.current_a * dt / 3.6
        drain_s = self.si("bat_drain_s")
        timed = np.isfinite(drain_s) & (drain_s > 0)
        self.timed_drain += np.where(timed & self.armed, dt / np.where(timed, drain_s, 1.0), 0.0)
        self.remaining = np.where(timed, np.maximum(1.0 - self.timed_drain, np.minimum(self.si("bat_min"), 1.0)),
                                  np.clip(1.0 - self.consumed_mah / self.si("battery_mah"), 0.0, 1.0))
        self.voltage = CELLS * (3.5 + 0.7 * self.remaining) - R_INTERNAL * self.current_a
        for i in np.flatnonzero((self.remaining < LOW_BATTERY) & ~self.low_batt_warned):
            self.low_batt_warned[i] = True
            self.text(i, f"Low battery: {100 * self.remaining[i]:.0f}% remaining", mav.MAV_SEVERITY_WARNING)

    def setpoints(self) -> tuple[SetpointBatch, np.ndarray]:
        """Controller setpoints and (n,) motor override (NaN = use the controller's output)."""
        self.setpoints_changed = False
        ext = (self.armed & self.ext_active & ~self.taking_off
               & ((self.mode == Mode.OFFBOARD) | (self.mode == Mode.GUIDED)))
        e3 = ext[:, None]
        pos = np.where(e3, self.ext_pos, self.tgt)
        vel = np.where(e3, self.ext_vel, self._ff)
        acc = np.where(e3, self.ext_acc, np.nan)
        yaw = np.where(ext, self.ext_yaw, self.hold_yaw)
        yaw_rate = np.where(ext, self.ext_yaw_rate, np.nan)
        with np.errstate(invalid="ignore"):
            climb = np.where(ext, (pos[:, 2] < -LAND_ALT_M) | (vel[:, 2] < -0.1) | (acc[:, 2] < -0.5),
                             self.goal[:, 2] < -LAND_ALT_M)
        # at the ground and not asked to climb: stop chasing a horizontal target (a tilt demand on
        # the ground rocks the vehicle and keeps the land detector from settling), as PX4 does
        touching = (self.fleet.pos[:, 2] > -LAND_ALT_M) & ~climb
        pos[touching, :2] = np.nan
        vel[touching, :2] = 0.0
        acc[touching, :2] = np.nan
        idle = self.landed & ~climb
        spin = np.where(~self.armed, 0.0, np.where(idle, IDLE_THROTTLE, np.nan))
        # A streamed setpoint is carried along its feed-forward until the next one arrives (the
        # controller caps that at 0.5 s), so a ground station's jitter - magnified by sim speedup -
        # does not turn into a position sawtooth and tilt spikes.
        stamp = np.where(ext, self.ext_t, np.nan)
        return SetpointBatch(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate, stamp=stamp), spin

    # ------------------------------------------------------------ links ----
    def add_link(self, defaults: StreamSet, send: Sender, streaming: bool = True) -> int:
        """A link kind every vehicle may have; its rows stream from the start if `streaming`, else
        from `streams[k].open(i, t)` (a TCP client came). Returns its index k."""
        self.streams.append(StreamTable(self.n, defaults, self._stagger, open_rows=streaming))
        self._senders.append(send)
        return len(self._senders) - 1

    def send(self, i: int, msg) -> None:
        """A reply: on the link the request came in on (link 0 outside handle_on)."""
        self._senders[self.link](i, msg)

    def handle_on(self, link: int, i: int, msg) -> None:
        """handle() for a message that came in on link kind `link`."""
        self.link = link
        try:
            self.handle(i, msg)
        finally:
            self.link = 0

    # ------------------------------------------------------------ input ----
    def text(self, i: int, text: str, severity: int = mav.MAV_SEVERITY_WARNING, key: str | None = None):
        """STATUSTEXT on all of vehicle i's links; with a key, at most one per STATUSTEXT_MIN_GAP_S."""
        if key is not None:
            last = self._text_t.get((i, key), -np.inf)
            if self.t - last < STATUSTEXT_MIN_GAP_S:
                return
            self._text_t[(i, key)] = self.t
        msg = mav.MAVLink_statustext_message(severity, text[:50].encode())
        for send in self._senders:   # to every link, as both autopilots do
            send(i, msg)

    def _from_controller(self, i: int, src_sys: int) -> bool:
        return self.gcs_sysid is None or src_sys == self.gcs_sysid

    def _for_me(self, i: int, target_system: int) -> bool:
        return target_system in (0, self.sysids[i])

    def handle(self, i: int, msg) -> None:
        """One decoded, signature-checked message for vehicle i."""
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if self.persona.is_gcs_heartbeat(self.params, i, msg):
                self.last_gcs_hb[i] = self.t
                self.gcs_lost[i] = False
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(i, msg.target_system) and msg.target_component in (0, 1):
                self._on_command(i, msg, src)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            if self._for_me(i, msg.target_system):
                if not self._from_controller(i, src):
                    self._reject_setpoint(i, f"setpoint from sysid {src} ignored (gcs {self.gcs_sysid})")
                else:
                    self._on_setpoint(i, msg, kind == "SET_POSITION_TARGET_GLOBAL_INT")
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and msg.current == 2 and self.persona.guided_mission_item:
            if self._for_me(i, msg.target_system):
                self._on_guided_item(i, msg, kind == "MISSION_ITEM_INT")
        elif kind in MISSION_MESSAGES:
            if self._for_me(i, msg.target_system) and msg.target_component in (0, 1, mav.MAV_COMP_ID_MISSIONPLANNER):
                self.missions.t = self.t
                self.missions.handle(i, msg, self._from_controller(i, src))
        elif kind == "SET_MODE":
            if self._for_me(i, msg.target_system):
                self._on_set_mode_msg(i, msg, src)
        elif kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if self._for_me(i, msg.target_system):
                self._on_param(i, msg, kind, src)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self.send(i, mav.MAVLink_timesync_message(int(self.t * 1e9), msg.ts1))
        elif kind == "REQUEST_DATA_STREAM" and self.persona.data_streams:
            if self._for_me(i, msg.target_system):
                self._on_request_data_stream(i, msg)

    def _reject_setpoint(self, i: int, why: str, stop: bool = False):
        self.setpoints_rejected[i] += 1
        self.text(i, "Setpoint rejected: " + why, key="setpoint")
        if stop and self.persona.bad_setpoint_stops and self.ext_active[i] and self.mode[i] == Mode.GUIDED:
            # ArduCopter answers a setpoint it cannot use with ModeGuided::init: it stops where it is
            self.ext_active[i] = False
            self._hold_here(i)

    def local_of_global(self, i: int, lat: float, lon: float, alt: float, alt_ref: str) -> np.ndarray:
        """Vehicle i's local NED of a geodetic point; alt above "amsl", "home" or "terrain"."""
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0 and math.isfinite(alt)):
            raise SetpointError(f"lat {lat} lon {lon} alt {alt} invalid")
        ned = geodetic_to_ned_offset(*self.home_lla, np.array([lat, lon, alt])) - self.spawn_ned[i]
        if alt_ref != "amsl":
            ned[2] = -alt   # home is the local origin and the simulated ground is flat there
        return ned

    def _on_setpoint(self, i: int, m, is_global: bool = False):
        try:
            use = self.persona.decode_type_mask(m.type_mask, m.coordinate_frame)
            if is_global:
                rule = _GLOBAL_RULE
                xyz = (self.local_of_global(i, m.lat_int * 1e-7, m.lon_int * 1e-7, m.alt,
                                            self.persona.global_alt_ref(m.coordinate_frame, use))
                       if any(use.pos) else np.full(3, np.nan))
            else:
                rule = self.persona.frame_rule(m.coordinate_frame)
                xyz = np.array([m.x, m.y, m.z])
        except SetpointError as e:
            self._reject_setpoint(i, str(e), stop=self.mode[i] == self.persona.external_mode)
            return
        if not self.persona.setpoints_any_mode and self.mode[i] != self.persona.external_mode:
            self._reject_setpoint(i, f"not in {self.persona.mode_name(self.persona.external_mode)}")
            return
        self._take_setpoint(i, use, rule, xyz, (m.vx, m.vy, m.vz), (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate)

    def _take_setpoint(self, i: int, use: SetpointUse, rule: FrameRule, xyz, vel, acc, yaw: float, yaw_rate: float):
        """A decoded setpoint (vectors in the frame `rule` describes) becomes the external target."""
        p = np.where(use.pos, xyz, np.nan)
        v = np.where(use.vel, vel, np.nan)
        a = np.where(use.acc, acc, np.nan)
        yaw = yaw if use.yaw else math.nan
        yaw_rate = yaw_rate if use.yaw_rate else math.nan
        for name, value, used, lim in (("position", p, use.pos, MAX_POS_M), ("velocity", v, use.vel, MAX_VEL_MPS),
                                       ("acceleration", a, use.acc, MAX_ACC_MPS2)):
            given = value[list(used)]
            if not (np.all(np.isfinite(given)) and np.linalg.norm(given) <= lim):
                self._reject_setpoint(i, f"{name} {value.round(1).tolist()} not finite or > {lim:g}", stop=True)
                return
        if (use.yaw and not (math.isfinite(yaw) and abs(yaw) <= 4 * math.pi)) or \
                (use.yaw_rate and not (math.isfinite(yaw_rate) and abs(yaw_rate) <= MAX_YAW_RATE)):
            self._reject_setpoint(i, f"yaw {yaw} / yaw_rate {yaw_rate} invalid", stop=True)
            return
        heading = self._heading(i)
        if rule.rotate:
            v, a = _yaw_rotate(v, heading), _yaw_rotate(a, heading)
            if rule.pos_offset:
                p = _yaw_rotate(p, heading)
        if rule.pos_offset:
            p = p + self.fleet.pos[i]
        if use.yaw and rule.yaw_relative:
            yaw += heading
        self.ext_pos[i], self.ext_vel[i], self.ext_acc[i] = p, v, a
        if not (use.yaw or use.yaw_rate):
            # no heading given: keep the one it had (PX4/ArduPilot keep the current yaw)
            yaw = self.ext_yaw[i] if math.isfinite(self.ext_yaw[i]) else heading
        self.ext_yaw[i], self.ext_yaw_rate[i] = yaw, yaw_rate
        self.ext_t[i] = self.t
        self.ext_no_pos[i] = not any(use.pos)
        self.setpoints_changed = True
        if self.mode[i] == Mode.GUIDED and self.armed[i] and not self.taking_off[i] \
                and (self.flying[i] or not self.persona.setpoints_need_takeoff):
            self.ext_active[i] = True

    def _on_set_mode_msg(self, i: int, m, src: int):
        mode = self.persona.decode_custom_mode(m.custom_mode) if m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
        try:
            if not self._from_controller(i, src):
                raise CommandRejected(f"SET_MODE from sysid {src} ignored")
            if mode is None:
                raise CommandRejected(f"unsupported mode base={m.base_mode} custom={m.custom_mode}")
            self.set_mode(i, mode)
            result = ACCEPTED
        except CommandRejected as e:
            self.commands_rejected[i] += 1
            self.text(i, str(e), key="cmd")
            result = e.result
        self.send(i, mav.MAVLink_command_ack_message(mav.MAV_CMD_DO_SET_MODE, result, 0, 0, src, m.get_srcComponent()))

    # --------------------------------------------------------- commands ----
    def _on_command(self, i: int, m, src: int):
        cmd = m.command
        if m.get_type() == "COMMAND_INT":
            # x/y carry degE7 (or local metres *1e4); only NAV_* use them here and we ignore lat/lon
            params = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
            frame = m.frame
        else:
            params = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            frame = None
        follow_up = None
        try:
            if not self._from_controller(i, src):
                raise CommandRejected(f"command from sysid {src} ignored (gcs {self.gcs_sysid})")
            result, follow_up = self._command(i, cmd, params, frame)
        except CommandRejected as e:
            result = e.result
            self.commands_rejected[i] += 1
            self.text(i, str(e), key=f"cmd{cmd}")
        self.send(i, mav.MAVLink_command_ack_message(cmd, result, 0, 0, src, m.get_srcComponent()))
        if follow_up is not None:
            self.send(i, follow_up)

    def _command(self, i: int, cmd: int, p: list[float], frame: int | None = None):
        """Returns (MAV_RESULT, message to send after the ACK or None); raises CommandRejected.
        frame: COMMAND_INT's frame (p[4], p[5] are then degE7), None for COMMAND_LONG."""
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                raise CommandRejected(f"ARM_DISARM param1 must be 0 or 1, got {p[0]}")
            force = p[1] == FORCE_MAGIC
            (self.arm if p[0] == 1.0 else self.disarm)(i, force=force)
            return ACCEPTED, None
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            return self._cmd_takeoff(i, p[6]), None
        if cmd == mav.MAV_CMD_NAV_LAND:
            if not self.armed[i]:
                raise CommandRejected("Land denied: not armed")
            self.set_mode(i, Mode.LAND)
            return ACCEPTED, None
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed[i]:
                raise CommandRejected("RTL denied: not armed")
            self.set_mode(i, Mode.RTL)
            return ACCEPTED, None
        if cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            self.set_mode(i, Mode.LOITER)
            return ACCEPTED, None
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            mode = self.persona.decode_set_mode_command(p[0], p[1], p[2])
            if mode is None:
                raise CommandRejected(f"unsupported mode {p[0]:g}/{p[1]:g}/{p[2]:g}")
            self.set_mode(i, mode)
            return ACCEPTED, None
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_interval(i, p[0], p[1]), None
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            name = _ID_TO_STREAM.get(msg_id) or ("AUTOPILOT_VERSION" if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION else None)
            if name is None:
                raise CommandRejected(f"REQUEST_MESSAGE {p[0]:g} not available", UNSUPPORTED)
            return ACCEPTED, self._build(i, name)
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ACCEPTED, self._msg_autopilot_version(i)
        if cmd == mav.MAV_CMD_GET_HOME_POSITION:
            return ACCEPTED, self._build(i, "HOME_POSITION")
        if cmd == mav.MAV_CMD_INJECT_FAILURE:
            return self._cmd_inject_failure(i, p[0], p[1], p[2]), None
        if cmd == mav.MAV_CMD_DO_REPOSITION:
            return self._cmd_reposition(i, p, frame), None
        if cmd == mav.MAV_CMD_MISSION_START:
            return self._cmd_mission_start(i, p[0]), None
        if cmd == mav.MAV_CMD_DO_SET_MISSION_CURRENT and self.persona.mission.set_current_command:
            if not self.missions.valid_current(i, p[0]):
                raise CommandRejected(f"Mission item {p[0]:g} not in the mission")
            self.missions.set_current(i, int(p[0]))
            self.flight.changed(i, "current")
            return ACCEPTED, None
        return UNSUPPORTED, None

    def _cmd_mission_start(self, i: int, first: float) -> int:
        """PX4 commander: AUTO.MISSION and arm; ArduCopter: AUTO and go (GCS_MAVLink_Copter.cpp,
        its only way to start from the ground without a throttle)."""
        if math.isfinite(first) and first > 0:
            if not self.missions.valid_current(i, first):
                raise CommandRejected(f"Mission start denied: item {first:g} not in the mission")
            self.missions.set_current(i, int(first))
        self.set_mode(i, Mode.MISSION)
        if self.persona.mission.start_needs_command:
            self.flight.start(i)
        else:
            self.arm(i)
        return ACCEPTED

    def _cmd_reposition(self, i: int, p: list[float], frame: int | None) -> int:
        persona = self.persona
        refusal = persona.reposition_refusal(int(p[1]) if math.isfinite(p[1]) else 0, Mode(self.mode[i]))
        if refusal is not None:
            raise CommandRejected(refusal[1], refusal[0])
        if frame is None:
            lat, lon = p[4], p[5]
        else:   # COMMAND_INT degE7, INT32_MAX meaning "not given"
            lat, lon = (math.nan, math.nan) if p[4] == p[5] == 2**31 - 1 else (p[4] * 1e-7, p[5] * 1e-7)
        alt = p[6]
        if persona.reposition_mode == Mode.GUIDED:
            # ArduCopter handle_command_int_do_reposition: a GUIDED destination (set_destination)
            try:
                target = self.local_of_global(i, lat, lon, alt, persona.reposition_alt_ref(frame))
            except SetpointError as e:
                raise CommandRejected(f"Reposition denied: {e}") from None
            self.set_mode(i, Mode.GUIDED)
            self._take_setpoint(i, SetpointUse((True,) * 3, (False,) * 3, (False,) * 3, False, False), _GLOBAL_RULE,
                                target, (0.0,) * 3, (0.0,) * 3, 0.0, 0.0)
            return ACCEPTED
        # PX4: commander switches to AUTO.LOITER, navigator_main.cpp flies there when armed (param7
        # AMSL; NaN lat/lon or alt keep the current target; param1 > 0 the speed, else MPC_XY_CRUISE)
        self.set_mode(i, persona.reposition_mode)
        if self.armed[i] and not self.landed[i]:
            if math.isfinite(lat) and math.isfinite(lon):
                self.goal[i, :2] = self.local_of_global(i, lat, lon, 0.0, "amsl")[:2]
            if math.isfinite(alt):
                self.goal[i, 2] = self.vehicle_home_lla[i, 2] - alt
            self.speed[i] = p[0] if math.isfinite(p[0]) and p[0] > 0 else self.si("cruise_speed")[i]
            if math.isfinite(p[3]):
                self.hold_yaw[i] = p[3]
        return ACCEPTED

    def _on_guided_item(self, i: int, m, degE7: bool) -> None:
        """ArduCopter's guided waypoint (MAVProxy `guided LAT LON ALT`, Mission Planner's "fly to
        here"): a NAV_WAYPOINT MISSION_ITEM(_INT) with current = 2 becomes the GUIDED destination
        while in GUIDED, answered with MISSION_ACK (GCS_Common.cpp handle_mission_item ->
        ModeAuto::do_guided); in another mode, or unusable, MAV_MISSION_ERROR and nothing moves."""
        result = mav.MAV_MISSION_ACCEPTED
        try:
            if self.mode[i] != Mode.GUIDED:
                raise SetpointError(f"guided waypoint refused in {Mode(self.mode[i]).name}")
            if m.command != mav.MAV_CMD_NAV_WAYPOINT:
                raise SetpointError(f"guided item command {m.command} not supported")
            scale = 1e-7 if degE7 else 1.0
            target = self.local_of_global(i, m.x * scale, m.y * scale, m.z, self.persona.reposition_alt_ref(m.frame))
        except SetpointError as e:
            result = mav.MAV_MISSION_ERROR
            self.text(i, str(e), key="guided_item")
        else:
            self._take_setpoint(i, SetpointUse((True,) * 3, (False,) * 3, (False,) * 3, False, False), _GLOBAL_RULE,
                                target, (0.0,) * 3, (0.0,) * 3, 0.0, 0.0)
        self.send(i, mav.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(), result,
                                                     getattr(m, "mission_type", 0)))

    def _cmd_inject_failure(self, i: int, unit: float, kind: float, instance: float) -> int:
        """PX4's failure injection (the `failure` shell command, MAVSDK's Failure plugin): only
        with SYS_FAILURE_EN = 1; here motors on or off (instance 1..4, 0 = all), and a sensor
        (gyro, accel, mag, baro, GPS) off or ok: reported unhealthy in SYS_STATUS, as PX4's
        commander does once a sensor stops ("No valid data from Baro 0")."""
        if self.persona.si_map.get("failure_injection") is None:
            return UNSUPPORTED
        if self.si("failure_injection")[i] != 1.0:
            raise CommandRejected("Failure injection disabled (SYS_FAILURE_EN = 0)")
        if kind not in (mav.FAILURE_TYPE_OK, mav.FAILURE_TYPE_OFF) or (
                unit != mav.FAILURE_UNIT_SYSTEM_MOTOR and unit not in _SENSOR_OF_FAILURE_UNIT):
            raise CommandRejected(f"Failure unit {unit:g} type {kind:g} not supported", UNSUPPORTED)
        ok = kind == mav.FAILURE_TYPE_OK
        if unit in _SENSOR_OF_FAILURE_UNIT:
            bit, name = _SENSOR_OF_FAILURE_UNIT[unit]
            self.sensors_failed[i] = self.sensors_failed[i] & ~bit if ok else self.sensors_failed[i] | bit
            self.text(i, f"Failure injected: {name} {'ok' if ok else 'off'}")
            return ACCEPTED
        if instance not in (0, 1, 2, 3, 4):
            raise CommandRejected(f"Motor instance {instance:g} not in 0..4")
        motors = slice(None) if instance == 0 else int(instance) - 1
        self.fleet.motor_health[i, motors] = 1.0 if ok else 0.0
        self.text(i, f"Failure injected: motor {'all' if instance == 0 else int(instance)} "
                     f"{'ok' if ok else 'off'}")
        return ACCEPTED

    def _cmd_takeoff(self, i: int, param7: float) -> int:
        if not self.armed[i]:
            raise CommandRejected("Takeoff denied: not armed")
        if self.persona.takeoff_in_external_mode:
            if self.mode[i] != self.persona.external_mode:
                raise CommandRejected(f"Takeoff denied: not in {self.persona.mode_name(self.persona.external_mode)}")
            if not self.landed[i]:
                raise CommandRejected("Takeoff denied: already flying", FAILED)
        alt = self.persona.takeoff_altitude(param7, float(self.vehicle_home_lla[i, 2]), float(self.si("takeoff_alt")[i]))
        if not (math.isfinite(alt) and 0.0 < alt <= MAX_TAKEOFF_M):
            raise CommandRejected(f"Takeoff denied: altitude {alt:g} m not in (0, {MAX_TAKEOFF_M:g}]")
        if self.persona.takeoff_in_external_mode:
            self._hold_here(i)
            self.ext_active[i] = False
            self.start_takeoff(i, alt)
        else:
            self._enter_mode(i, Mode.LOITER)   # reset targets, then climb in AUTO.TAKEOFF
            self.mode[i] = int(Mode.TAKEOFF)
            self.start_takeoff(i, alt)
            self.text(i, f"Takeoff to {alt:.1f} m", mav.MAV_SEVERITY_INFO)
        return ACCEPTED

    def _cmd_interval(self, i: int, msg_id: float, interval_us: float) -> int:
        name = _ID_TO_STREAM.get(int(msg_id)) if math.isfinite(msg_id) else None
        if name is None and interval_us == -1 and int(msg_id) in mav.mavlink_map:
            return ACCEPTED   # switching off a message it never sends: nothing to do (a GCS trims PX4's streams)
        if name is None:
            raise CommandRejected(f"SET_MESSAGE_INTERVAL: message {msg_id:g} not streamable", UNSUPPORTED)
        if not math.isfinite(interval_us) or (interval_us < 0 and interval_us != -1):
            raise CommandRejected(f"SET_MESSAGE_INTERVAL: interval {interval_us:g} us invalid")
        self.set_rate(i, name, None if interval_us == 0 else (0.0 if interval_us == -1 else 1e6 / max(interval_us, 1000.0)))
        return ACCEPTED

    def set_rate(self, i: int, name: str, hz: float | None):
        """Stream rate in Hz of sim time (None: the link's default, 0: off) on the current link."""
        self.streams[self.link].set_rate(i, name, hz, self.t)

    def _on_request_data_stream(self, i: int, m):
        names = AP_STREAM_GROUPS.get(m.req_stream_id)
        if names is None:
            return
        hz = float(m.req_message_rate) if m.start_stop else 0.0
        for name in names:
            self.set_rate(i, name, hz)

    # ----------------------------------------------------------- params ----
    def _param_value(self, i: int, k: int):
        pdef = self.params.defs[k]
        wire = encode_value(self.params.values[i, k], pdef, self.persona.bytewise)
        return mav.MAVLink_param_value_message(pdef.name.encode(), wire, pdef.mav_type, len(self.params), k)

    def _on_param(self, i: int, m, kind: str, src: int):
        if kind == "PARAM_REQUEST_LIST":
            for k in range(len(self.params)):
                self.send(i, self._param_value(i, k))
            return
        name = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
        if kind == "PARAM_REQUEST_READ" and m.param_index >= 0:
            if m.param_index < len(self.params):
                self.send(i, self._param_value(i, m.param_index))
            else:
                self.text(i, f"param index {m.param_index} unknown", key="param")
            return
        k = self.params.index.get(name)
        if k is None:
            self.commands_rejected[i] += int(kind == "PARAM_SET")
            self.text(i, f"param {name} unknown", key="param")
            return
        if kind == "PARAM_SET":
            try:
                if not self._from_controller(i, src):
                    raise ValueError(f"PARAM_SET from sysid {src} ignored")
                if name == self.persona.sysid_param:
                    raise ValueError(f"{name} is read only here")
                if self.persona.bytewise and m.param_type != self.params.defs[k].mav_type:
                    # bytewise encoding: the float field's bits mean different things per type
                    raise ValueError(f"{name}: param_type {m.param_type}, expected {self.params.defs[k].mav_type}")
                value = decode_value(m.param_value, self.params.defs[k], self.persona.bytewise)
                self.params.set(i, name, value)
                self._apply_limits()
            except ValueError as e:
                self.commands_rejected[i] += 1
                self.text(i, f"Param rejected: {e}", key="param")
        self.send(i, self._param_value(i, k))

    # -------------------------------------------------------- telemetry ----
    def pump_streams(self, t: float):
        """Send every stream that is due at sim time t, on every link."""
        for table, send in zip(self.streams, self._senders):
            table.pump(t, self._build, send)

    def _build(self, i: int, name: str):
        if self._snap_t != self.t:
            self._snapshot()
        return self._on_demand[name](i)

    def _snapshot(self):
        """Telemetry values for the whole fleet, computed once per sim time and turned into lists."""
        f = self.fleet
        self._snap_t = self.t
        pos, vel = f.pos_estimate(), f.vel_estimate()   # what its estimator believes, as an EKF reports
        if self.gps_noise_m > 0:
            pos = pos + self._rng.normal(0.0, self.gps_noise_m, pos.shape)
        lla = ned_offset_to_geodetic(*self.home_lla, self.spawn_ned + pos)
        eul = f.euler()
        s = {}
        s["pos"] = pos.tolist()
        s["vel"] = vel.tolist()
        s["eul"] = eul.tolist()
        s["omega"] = f.omega.tolist()
        s["quat"] = f.quat.tolist()
        s["lat"] = np.round(lla[:, 0] * 1e7).astype(np.int64).tolist()
        s["lon"] = np.round(lla[:, 1] * 1e7).astype(np.int64).tolist()
        s["alt_mm"] = np.clip(np.round(lla[:, 2] * 1000), -2**31, 2**31 - 1).astype(np.int64).tolist()
        s["rel_mm"] = np.clip(np.round(-pos[:, 2] * 1000), -2**31, 2**31 - 1).astype(np.int64).tolist()
        s["vcm"] = np.clip(np.round(vel * 100), -32767, 32767).astype(int).tolist()
        gs = np.hypot(f.vel[:, 0], f.vel[:, 1])
        s["gs"] = gs.tolist()
        s["gs_cm"] = np.clip(np.round(gs * 100), 0, 65534).astype(int).tolist()
        s["hdg_cdeg"] = (np.round(np.degrees(eul[:, 2]) * 100).astype(int) % 36000).tolist()
        cog = np.degrees(np.arctan2(f.vel[:, 1], f.vel[:, 0]))
        s["cog_cdeg"] = (np.round(cog * 100).astype(int) % 36000).tolist()
        s["thr"] = np.clip(np.round(f.motor.mean(axis=1) * 100), 0, 100).astype(int).tolist()
        self._s = s

    def _time_ms(self) -> int:
        return int(self.t * 1000) & 0xFFFFFFFF

    def _msg_heartbeat(self, i):
        mode = Mode(self.mode[i])
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.persona.base_mode_flags(mode)
        if self.armed[i]:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if self.armed[i] else mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, self.persona.autopilot, base,
                                             self.persona.encode_mode(mode), status, 3)

    def _msg_sys_status(self, i):
        health = (SENSORS & ~int(self.sensors_failed[i])) | (mav.MAV_SYS_STATUS_PREARM_CHECK if self.prearm_ok()[i] else 0)
        present = SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK
        if self.fence_breached[i]:
            health &= ~mav.MAV_SYS_STATUS_GEOFENCE
        # error counters on the wire, so a client can watch bad input being dropped:
        # errors_comm = bad frames, count1 = signing rejects, count2/3 = setpoints/commands rejected,
        # count4 = unknown message ids (all saturate at 65535)
        c = self.link_counters[i] if self.link_counters else None
        errs = [c.rx_bad if c else 0, c.rx_rejected_signing if c else 0, self.setpoints_rejected[i],
                self.commands_rejected[i], c.rx_unknown if c else 0]
        errs = [min(int(e), 65535) for e in errs]
        return mav.MAVLink_sys_status_message(present, present, health, 200, int(self.voltage[i] * 1000),
                                              int(self.current_a[i] * 100), int(round(self.remaining[i] * 100)),
                                              0, *errs)

    def _msg_extended_sys_state(self, i):
        if self.landed[i]:
            state = mav.MAV_LANDED_STATE_ON_GROUND
        elif self.taking_off[i]:
            state = mav.MAV_LANDED_STATE_TAKEOFF
        elif self.mode[i] == Mode.LAND or self.flight.landing[i]:
            state = mav.MAV_LANDED_STATE_LANDING
        else:
            state = mav.MAV_LANDED_STATE_IN_AIR
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_MC, state)

    def _msg_local_position_ned(self, i):
        p, v = self._s["pos"][i], self._s["vel"][i]
        return mav.MAVLink_local_position_ned_message(self._time_ms(), p[0], p[1], p[2], v[0], v[1], v[2])

    def _msg_attitude(self, i):
        e, w = self._s["eul"][i], self._s["omega"][i]
        return mav.MAVLink_attitude_message(self._time_ms(), e[0], e[1], e[2], w[0], w[1], w[2])

    def _msg_attitude_quaternion(self, i):
        q, w = self._s["quat"][i], self._s["omega"][i]
        return mav.MAVLink_attitude_quaternion_message(self._time_ms(), q[0], q[1], q[2], q[3], w[0], w[1], w[2])

    def _msg_global_position_int(self, i):
        s, v = self._s, self._s["vcm"][i]
        return mav.MAVLink_global_position_int_message(self._time_ms(), s["lat"][i], s["lon"][i], s["alt_mm"][i],
                                                       s["rel_mm"][i], v[0], v[1], v[2], s["hdg_cdeg"][i])

    def _msg_gps_raw_int(self, i):
        s = self._s
        return mav.MAVLink_gps_raw_int_message(int(self.t * 1e6), mav.GPS_FIX_TYPE_3D_FIX, s["lat"][i], s["lon"][i],
                                               s["alt_mm"][i], 80, 120, s["gs_cm"][i], s["cog_cdeg"][i], 12)

    def _msg_battery_status(self, i):
        cell_mv = int(self.voltage[i] * 1000 / CELLS)
        cells = [cell_mv] * CELLS + [65535] * (10 - CELLS)
        return mav.MAVLink_battery_status_message(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 32767,
                                                  cells, int(self.current_a[i] * 100), int(self.consumed_mah[i]), -1,
                                                  int(round(self.remaining[i] * 100)))

    def _msg_home_position(self, i):
        h = self.vehicle_home_lla[i]
        return mav.MAVLink_home_position_message(int(round(h[0] * 1e7)), int(round(h[1] * 1e7)), int(round(h[2] * 1000)),
                                                 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.t * 1e6))

    def _msg_vfr_hud(self, i):
        s = self._s
        return mav.MAVLink_vfr_hud_message(s["gs"][i], s["gs"][i], s["hdg_cdeg"][i] // 100, s["thr"][i],
                                           s["alt_mm"][i] / 1000.0, -s["vel"][i][2])

    def _msg_mission_current(self, i):
        return self.missions.current_message(i)

    def _msg_autopilot_version(self, i):
        uid = 0x5155_0000_0000 + int(self.sysids[i])
        return mav.MAVLink_autopilot_version_message(self.persona.capabilities, self.persona.flight_sw_version, 0, 0, 0,
                                                     [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, uid)
