"""PX4 multicopter: custom_mode main/sub encoding, OFFBOARD entry, bytewise int parameters."""
from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from bridge.autopilots.base import AutopilotStrategy
from contracts.constants import px4_split_custom_mode

if TYPE_CHECKING:
    from bridge.link import VehicleLink
    from bridge.linkapi import VehicleLinkApi

# custom_mode main/sub modes (px4_custom_mode.h; packed by contracts.constants.px4_custom_mode)
_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
         7: "STABILIZED", 8: "RATTITUDE"}
_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
             7: "RTGS", 8: "FOLLOW_TARGET", 9: "PRECLAND"}
_MODES: dict[str, tuple[int, int]] = {name: (main, 0) for main, name in _MAIN.items() if main != 4}
_MODES.update({f"AUTO.{name}": (4, sub) for sub, name in _AUTO_SUB.items()})

# PX4 stores 32-bit ints bit for bit inside the float param_value ("bytewise" encoding).
_PX4_INT_TYPES = frozenset({mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32,
                            mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT16,
                            mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8})


class PX4Strategy(AutopilotStrategy):
    name = "PX4"
    autopilot_id = mavlink.MAV_AUTOPILOT_PX4
    offboard_mode = "OFFBOARD"
    hold_mode = "AUTO.LOITER"
    land_mode = "AUTO.LAND"
    rtl_mode = "AUTO.RTL"
    # AUTO.LOITER: COM_OBL_RC_ACT's default after offboard loss; OFFBOARD: within COM_OF_LOSS_T of it
    takeover_modes = frozenset({"AUTO.LOITER", "OFFBOARD"})
    arming_modes = frozenset(_MODES) - {"AUTO.LAND", "AUTO.RTL"}
    land_params = (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)  # NaN = current position
    setpoint_parts = frozenset({(True, False, False), (False, True, False), (False, False, True),
                                (True, True, False), (True, True, True)})
    setpoint_loss = "after COM_OF_LOSS_T without setpoints: failsafe per COM_OBL_RC_ACT (hold, then land)"

    def velocity_limit_params(self, xy_mps: float, up_mps: float, down_mps: float) -> dict[str, float]:
        return {"MPC_XY_VEL_MAX": xy_mps, "MPC_Z_VEL_MAX_UP": up_mps, "MPC_Z_VEL_MAX_DN": down_mps}

    # GF_ACTION: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land
    _FENCE_ACTIONS = {"hold": 2, "land": 5}

    def fence_params(self, max_alt_m: float, max_dist_m: float, action: str) -> dict[str, float]:
        # 0 would switch a limit off: keep at least 0.1 m; PX4's ranges end at 1000 m / 10 km
        return {"GF_ACTION": self._FENCE_ACTIONS[action],
                "GF_MAX_VER_DIST": min(max(max_alt_m, 0.1), 1000.0),
                "GF_MAX_HOR_DIST": min(max(max_dist_m, 0.1), 10000.0)}

    # COM_OBL_RC_ACT (v1.15 commander params): 0 Position, 1 Altitude, 2 Stabilized, 3 Return,
    # 4 Land, 5 Hold, 6 Terminate, 7 Disarm. Hold, not the default Position: that needs a pilot,
    # and AUTO.LOITER is what `formation fly --resume` takes over from.
    _OBL_ACTIONS = {"land": 4, "hold": 5}

    def coordinator_loss_params(self, action: str) -> dict[str, float]:
        # COM_OF_LOSS_T: PX4's default 1 s without setpoints, whatever the vehicle had
        return {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": self._OBL_ACTIONS[action]}

    # SYS_AUTOSTART of PX4's SIH quadrotor (10040 sihsim_quadx in SITL, 1100 rc_quad_x_sih on a
    # flight controller): SIH publishes its model's SIH_MASS and SIH_KDV (1 kg, 1 N/(m/s) by default),
    # a drag of 1 m/s^2 per m/s that mc_pos_control has no feed-forward for. Uncompensated, it held
    # the velocity loop ~1 m behind the reference at 5 m/s and cost 0.47 rad of tilt (real PX4 SITL
    # x3, triangle: tilt 0.51-0.55 rad; fed forward and budgeted in the tilt cone: 0.27-0.35 rad).
    _SIH_QUAD_AUTOSTART = frozenset({1100, 10040})

    def uncompensated_drag_per_s(self, get_param) -> float:
        if int(get_param("SYS_AUTOSTART")) not in self._SIH_QUAD_AUTOSTART:
            return 0.0   # a real airframe: its drag is not published (other PX4 params are not asked for it)
        return max(float(get_param("SIH_KDV")), 0.0) / max(float(get_param("SIH_MASS")), 1e-3)

    # v1.15 goes back to the mode the user had before a commanded AUTO.LAND once it auto-disarms:
    # OFFBOARD after our flights (measured on PX4 SITL: nav_state 18 -> 14 at "Disarmed by landing").
    # Disarmed in OFFBOARD without setpoints its PREARM_CHECK stays unhealthy (the offboard signal
    # is a mode requirement), so the next flight waited forever; its STATUSTEXTs meanwhile name
    # transient EKF innovation checks ("Yaw estimate error", "horizontal velocity unstable").
    disarmed_offboard_blocks_prearm = True

    def prearm_ok(self, present: bool, healthy: bool) -> bool | None:
        # PX4 (v1.14, v1.15 SITL) sets the PREARM_CHECK bit in health only, never in present
        return healthy

    # PX4's onboard link streams these at 7-50 Hz (323 frames/s per vehicle in all, measured on
    # PX4 SITL; x the speed factor in wall time): the coordinator needs LOCAL_POSITION_NED and
    # ATTITUDE of them. The ~7 Hz ones (v1.15's Onboard mode) were half of what a fleet of three
    # at speed factor 3 sent after the fast ones were switched off (~1000 of 2100 frames/s).
    unused_fast_streams = (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                           mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_TIMESYNC,
                           mavlink.MAVLINK_MSG_ID_ALTITUDE, mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR,
                           mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
                           mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mavlink.MAVLINK_MSG_ID_VFR_HUD)

    # PX4 wants the stream running for a while before it accepts OFFBOARD (vehicle seconds).
    offboard_prestream_s = 1.0

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN"
        main, sub = px4_split_custom_mode(custom_mode)
        if main == 4:
            return f"AUTO.{_AUTO_SUB.get(sub, f'SUB{sub}')}"
        return _MAIN.get(main, f"MAIN{main}")

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        try:
            main, sub = _MODES[mode]
        except KeyError:
            raise ValueError(f"PX4 has no mode {mode!r} (known: {', '.join(sorted(_MODES))})") from None
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)

    def encode_param(self, value: float, param_type: int) -> float:
        if param_type in _PX4_INT_TYPES:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def decode_param(self, raw: float, param_type: int) -> float:
        if param_type in _PX4_INT_TYPES:
            return struct.unpack("<i", struct.pack("<f", raw))[0]
        return float(raw)

    def takeoff(self, link: "VehicleLink", alt_m: float) -> None:
        # As MAVSDK does: the altitude goes through MIS_TAKEOFF_ALT; NaN params mean "current/default".
        link.set_param("MIS_TAKEOFF_ALT", float(alt_m))
        link.command(mavlink.MAV_CMD_NAV_TAKEOFF, [-1.0, 0, 0, math.nan, math.nan, math.nan, math.nan])

    def start_offboard(self, link: "VehicleLinkApi", timeout_s: float) -> None:
        if not link.streaming:
            link.hold_here()
        link.wait_setpoint_stream(self.offboard_prestream_s, timeout_s)
        link.enter_offboard(timeout_s)

    def engage(self, link: "VehicleLinkApi", takeoff_alt_m: float, timeout_s: float) -> None:
        """Stream the current position, arm on the ground, switch to OFFBOARD.

        The vehicle stays on the ground until the setpoints (the formation reference) lift it,
        so takeoff_alt_m is not used: PX4 takes off by following the setpoints.
        """
        if not link.streaming:
            link.hold_here()
        link.wait_setpoint_stream(self.offboard_prestream_s, timeout_s)
        if not link.telemetry().armed:
            link.arm()
        link.enter_offboard(timeout_s)
