"""What a link reports: the frozen telemetry snapshot of one vehicle and its events."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Telemetry:
    """A snapshot of one vehicle. NaN = not heard yet. Local frame = the vehicle's own origin."""
    sysid: int
    autopilot: str
    mode: str
    armed: bool
    landed_state: str
    pos_ned: np.ndarray           # (3,) m, LOCAL_POSITION_NED
    vel_ned: np.ndarray
    pos_enu: np.ndarray           # (3,) m, the same in ENU
    vel_enu: np.ndarray
    roll: float                   # rad (NED body attitude)
    pitch: float
    yaw_ned: float                # rad, clockwise from north
    tilt: float                   # rad, angle between body z and vertical
    battery_v: float
    battery_pct: float
    gps_fix_type: int
    global_lla: np.ndarray        # (3,) lat deg, lon deg, alt m AMSL (GLOBAL_POSITION_INT)
    home_lla: np.ndarray          # (3,) HOME_POSITION
    home_local_ned: np.ndarray    # (3,) HOME_POSITION x, y, z: home in the vehicle's local frame
    clock_s: float                # vehicle clock, s since its boot (latest time_boot_ms)
    pos_clock_s: float            # vehicle clock of the latest LOCAL_POSITION_NED
    last_heard: float             # wall time.monotonic() of the last frame
    lost: bool                    # no HEARTBEAT for heartbeat_timeout_s
    # SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK: the autopilot's own pre-arm checks pass (what
    # QGroundControl shows as "Ready To Fly"); None while the vehicle does not report it
    prearm_ok: bool | None = None
    # critical sensors SYS_STATUS reports present and enabled but unhealthy (linkcore.failing_sensors)
    sensors_failing: tuple[str, ...] = ()

    @property
    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.pos_ned)) and np.all(np.isfinite(self.vel_ned))
                    and math.isfinite(self.tilt))


@dataclass(frozen=True)
class Event:
    t_wall: float                 # time.time()
    clock_s: float                # vehicle clock at the event (NaN if unknown)
    sysid: int
    name: str                     # armed, disarmed, mode, lost, regained, landed, in_air, ...
    detail: str = ""

