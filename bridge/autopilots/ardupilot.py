"""ArduPilot Copter: mode numbers, GUIDED entry with NAV_TAKEOFF, float parameters, stream requests."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.autopilots.base import AutopilotStrategy

if TYPE_CHECKING:
    from bridge.link import VehicleLink
    from bridge.linkapi import VehicleLinkApi

_COPTER_MODES: dict[int, str] = dict(mavutil.mode_mapping_acm)
_COPTER_NUMBERS = {name: num for num, name in _COPTER_MODES.items()}


class ArduCopterStrategy(AutopilotStrategy):
    name = "ArduPilot Copter"
    autopilot_id = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    offboard_mode = "GUIDED"
    hold_mode = "BRAKE"
    land_mode = "LAND"
    rtl_mode = "RTL"
    # GUIDED holds its last position target when the coordinator is gone; BRAKE/LOITER: a pilot's or
    # a failsafe's hold
    takeover_modes = frozenset({"BRAKE", "LOITER", "GUIDED"})
    arming_modes = frozenset({"STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD", "SPORT", "DRIFT", "GUIDED"})
    land_params = (0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0)  # lat/lon 0 = current position
    # GUIDED type_masks 3576 (pos), 3527 (vel), 3520 (pos+vel), 3072 (pos+vel+acc)
    setpoint_parts = frozenset({(True, False, False), (False, True, False), (True, True, False),
                                (True, True, True)})
    # GUIDED takes pos+vel+acc as a trajectory its own kinematic shaping (AC_PosControl
    # input_pos_vel_accel_*) converges onto under WPNAV/PSC acceleration limits, advancing the
    # target by its acceleration between setpoints: the reference's 5 m/s^2 climb feed-forward
    # made ArduCopter SITL overshoot to 9.7 m/s against a 4-5 m/s target. Position + velocity only.
    acceleration_feedforward = False
    setpoint_loss = "position targets are held; velocity/acceleration targets stop after GUID_TIMEOUT"

    def velocity_limit_params(self, xy_mps: float, up_mps: float, down_mps: float) -> dict[str, float]:
        # Copter's WPNAV speeds are in cm/s
        return {"WPNAV_SPEED": 100.0 * xy_mps, "WPNAV_SPEED_UP": 100.0 * up_mps, "WPNAV_SPEED_DN": 100.0 * down_mps}

    # FENCE_ACTION: 0 report, 1 RTL, 2 land, 3 SmartRTL, 4 brake, 5 SmartRTL or land
    _FENCE_ACTIONS = {"hold": 4, "land": 2}

    def fence_params(self, max_alt_m: float, max_dist_m: float, action: str) -> dict[str, float]:
        # Copter's ranges: FENCE_ALT_MAX 10-1000 m, FENCE_RADIUS 30-10000 m; enable last
        return {"FENCE_ACTION": self._FENCE_ACTIONS[action],
                "FENCE_ALT_MAX": min(max(max_alt_m, 10.0), 1000.0),
                "FENCE_RADIUS": min(max(max_dist_m, 30.0), 10000.0),
                "FENCE_ENABLE": 1}

    # FS_GCS_ENABLE (Copter 4.x): 0 off, 1 RTL, 3 SmartRTL or RTL, 4 SmartRTL or land, 5 land,
    # 6 DO_LAND_START or RTL, 7 brake or land; FS_GCS_TIMEOUT 2-120 s (default 5)
    def coordinator_loss_params(self, action: str) -> dict[str, float]:
        # GUIDED holds a position target for ever, so the GCS failsafe is what notices a lost
        # coordinator: its heartbeats (from SYSID_MYGCS, 255: the link's) stop. Off, GUIDED holds.
        if action == "hold":
            return {"FS_GCS_ENABLE": 0}
        return {"FS_GCS_TIMEOUT": 5.0, "FS_GCS_ENABLE": 5}

    takeoff_tolerance = 0.9   # take-off done at this fraction of the commanded altitude

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        return _COPTER_MODES.get(custom_mode, f"MODE{custom_mode}")

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        try:
            num = _COPTER_NUMBERS[mode]
        except KeyError:
            raise ValueError(f"ArduPilot Copter has no mode {mode!r} "
                             f"(known: {', '.join(sorted(_COPTER_NUMBERS))})") from None
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(num), 0.0

    def encode_param(self, value: float, param_type: int) -> float:
        return float(value)  # ArduPilot casts ints to float on the wire

    def decode_param(self, raw: float, param_type: int) -> float:
        return float(round(raw)) if param_type in self._INT_TYPES else float(raw)

    # REQUEST_DATA_STREAM rate of everything else, as a ground station's log wants it.
    background_stream_hz = 1

    def request_streams(self, link: "VehicleLink", rate_hz: float) -> list[str]:
        # ArduPilot streams nothing but HEARTBEAT until asked. The messages the coordinator uses
        # come by SET_MESSAGE_INTERVAL (Copter >= 4.0); the stream groups only at a ground
        # station's 1 Hz: all groups at the coordinator's rate are ~25 messages x 50 Hz per
        # vehicle (x the SITL speedup in wall time), and decoding them starved the coordinator
        # (3-4 setpoints per wall second for three ArduCopter SITL at speedup 3).
        link.send_msg(link.mav.request_data_stream_encode(
            link.sysid, 1, mavlink.MAV_DATA_STREAM_ALL, self.background_stream_hz, 1))
        return super().request_streams(link, rate_hz)

    def takeoff(self, link: "VehicleLink", alt_m: float) -> None:
        # Climbing is the command's effect: a resend after a slow ACK is answered FAILED while
        # the first copy already lifts the vehicle ("can't takeoff again").
        z0 = link.telemetry().pos_enu[2]
        link.command(mavlink.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, 0, 0, float(alt_m)],
                     confirmed=lambda: (link.telemetry().landed_state in ("TAKEOFF", "IN_AIR")
                                        or link.telemetry().pos_enu[2] - z0 > 0.2 * alt_m))

    def start_offboard(self, link: "VehicleLinkApi", timeout_s: float) -> None:
        link.enter_offboard(timeout_s)

    def engage(self, link: "VehicleLinkApi", takeoff_alt_m: float, timeout_s: float) -> None:
        """GUIDED, arm, NAV_TAKEOFF to takeoff_alt_m, wait for it, then hold there by setpoint.

        A link already streaming a setpoint (MAVSDK's offboard plugin needs one to enter GUIDED,
        and resends the last one by itself) streams the take-off point from then on, not the
        ground it would pull the vehicle back to."""
        link.enter_offboard(timeout_s)
        if not link.telemetry().armed:
            link.arm()
        if link.streaming:
            link.send_setpoint(pos_enu=link.telemetry().pos_enu + [0.0, 0.0, takeoff_alt_m])
        link.takeoff(takeoff_alt_m)
        z0 = link.telemetry().pos_enu[2]
        link.wait_until(lambda t: t.pos_enu[2] - z0 >= self.takeoff_tolerance * takeoff_alt_m,
                        timeout_s, f"take-off to {takeoff_alt_m:.1f} m")
        link.hold_here()
