"""Per-autopilot strategies: what makes the simulated autopilot look like PX4 or ArduPilot Copter.

The autopilot state machine (autopilot.py) works with persona-independent internal modes and
failsafe actions; a persona maps them to and from the wire (HEARTBEAT custom_mode, DO_SET_MODE
params, SET_MODE), declares its parameter table (real names and units) with the mapping of each
behaviour-relevant parameter to SI, decides which SET_POSITION_TARGET_LOCAL_NED type_masks and
frames it accepts, how NAV_TAKEOFF's altitude is given, and how its mission protocol answers
(MissionRules, mission_item).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from pymavlink.dialects.v20 import common as mav

from contracts.constants import px4_custom_mode, px4_split_custom_mode
from sim_vehicle.params import ParamDef, ParamStore
from sim_vehicle.streams import HEARTBEAT_ONLY_HZ, PX4_NORMAL_RATES_HZ, StreamSet


class Mode(IntEnum):
    """Internal flight modes. MANUAL/ALTCTL/POSCTL have no stick input here, so they hold."""
    MANUAL = 0
    ALTCTL = 1
    POSCTL = 2
    TAKEOFF = 3
    LOITER = 4
    RTL = 5
    LAND = 6
    OFFBOARD = 7
    GUIDED = 8
    BRAKE = 9
    MISSION = 10    # PX4 AUTO.MISSION, ArduCopter AUTO


class Action(IntEnum):
    """What a failsafe or a fence breach does."""
    NONE = 0
    WARN = 1
    HOLD = 2
    RTL = 3
    LAND = 4
    TERMINATE = 5


class SetpointError(ValueError):
    """A SET_POSITION_TARGET_* the persona does not take (message says why)."""


class MissionItemError(ValueError):
    """A mission item the persona does not store; `result` is the MAV_MISSION_RESULT it answers."""

    def __init__(self, result: int, text: str):
        super().__init__(text)
        self.result = result


@dataclass(frozen=True)
class MissionRules:
    """How the persona's mission protocol (upload, download, clear, current) answers. Measured on
    PX4 SITL 1.15-alpha and ArduCopter SITL 4.7-dev (tests/sitl/test_mission_sitl.py)."""
    home_item: bool            # ArduPilot: item 0 is home (what is uploaded there is not kept)
    max_items: int
    int_frames_down: bool      # PX4 answers a MISSION_REQUEST_INT with _INT frames; ArduPilot never
    legacy_requests_up: bool   # ArduPilot requests uploaded items with MISSION_REQUEST
    resend_s: float            # re-request an item the ground station has not sent within this
    timeout_s: float           # give a transfer up after this long without a message from the partner
    timeout_ack: bool          # ArduPilot ACKs OPERATION_CANCELLED on that timeout; PX4 only goes idle
    wrong_seq_ack: bool        # ArduPilot ACKs INVALID_SEQUENCE to an unexpected item; PX4 ignores it
    download_state: bool       # PX4 tracks a download (requests in order, ended by MISSION_ACK)
    failed_upload_keeps_old: bool   # PX4 uploads into a second buffer; ArduPilot writes in place
    other_types_answer: str    # mission types it does not store: "count0" (PX4) or "unsupported"
    clear_running_refused: bool  # ArduPilot will not clear the mission it is flying
    total_offset: int          # MISSION_CURRENT.total = count - offset (ArduPilot leaves out home)
    reports_state: bool        # MISSION_CURRENT.mission_state filled in (ArduPilot)
    reached_land: bool         # MISSION_ITEM_REACHED for a NAV_LAND (PX4, at touchdown)
    set_current_command: bool  # MAV_CMD_DO_SET_MISSION_CURRENT supported (ArduPilot; PX4 1.15: no)
    end_mode: Mode | None      # mode at the end of a mission without a landing (None: stays)
    start_needs_command: bool  # ArduCopter AUTO on the ground waits for MAV_CMD_MISSION_START
    rtl_item_mode: bool        # PX4 flies a NAV_RETURN_TO_LAUNCH item in AUTO.RTL


Axes = tuple[bool, bool, bool]


@dataclass(frozen=True)
class SetpointUse:
    """Which fields of a SET_POSITION_TARGET_* are used, per axis (x, y, z)."""
    pos: Axes
    vel: Axes
    acc: Axes
    yaw: bool
    yaw_rate: bool


@dataclass(frozen=True)
class FrameRule:
    """How a MAV_FRAME is read: position relative to the vehicle, vectors (and yaw) by heading."""
    pos_offset: bool
    rotate: bool
    yaw_relative: bool = False


_FORCE = mav.POSITION_TARGET_TYPEMASK_FORCE_SET
_YAW_IGNORE = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_YAW_RATE_IGNORE = mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
_NONE: Axes = (False, False, False)
_ALL: Axes = (True, True, True)


def _axes(mask: int, shift: int) -> Axes:
    """Per-axis use of the group whose x ignore bit is 1 << shift."""
    return tuple(not mask & (1 << (shift + k)) for k in range(3))


def _check_range(mask: int) -> None:
    if not 0 <= mask <= 0xFFFF:
        raise SetpointError(f"type_mask {mask} out of range")


def _p(name, kind, default, lo, hi, unit, doc):
    return ParamDef(name, kind, float(default), float(lo), float(hi), unit, doc)


class Persona(ABC):
    """Common interface; subclasses fill the tables."""
    name: str
    autopilot: int
    bytewise: bool
    capabilities: int
    flight_sw_version: int
    params: tuple[ParamDef, ...]
    # semantic key -> (parameter name, factor to SI); None: the persona has no such behaviour (inf)
    si_map: dict[str, tuple[str, float] | None]
    external_mode: Mode
    default_mode: Mode
    hold_mode: Mode
    armable_modes: frozenset
    frames: dict[int, FrameRule]
    setpoints_need_takeoff: bool   # ArduPilot flies GUIDED setpoints only after NAV_TAKEOFF
    takeoff_in_external_mode: bool  # ArduPilot: NAV_TAKEOFF only in GUIDED, on the ground, stays GUIDED
    data_streams: bool             # honours REQUEST_DATA_STREAM (ArduPilot)
    setpoints_any_mode: bool       # PX4 takes setpoints in any mode (the stream must precede OFFBOARD)
    bad_setpoint_stops: bool       # ArduPilot: a setpoint it cannot use stops the vehicle (GUIDED re-init)
    # SET_POSITION_TARGET_GLOBAL_INT frame -> what its altitude is above: "amsl", "home" or "terrain"
    # (the simulated ground is flat at each vehicle's home)
    global_frames: dict[int, str]
    reposition_mode: Mode          # where MAV_CMD_DO_REPOSITION flies
    guided_mission_item: bool      # a MISSION_ITEM(_INT) with current = 2 is a GUIDED destination (ArduPilot)
    sysid_param: str
    mission: MissionRules

    @abstractmethod
    def mission_item(self, command: int, frame: int, params: tuple[float, float, float, float],
                     x: int, y: int, z: float) -> tuple[int, tuple[float, float, float, float], int, int, float]:
        """An uploaded MAV_MISSION_TYPE_MISSION item as the autopilot stores it: (frame, params, x,
        y, z), frames without _INT (x, y: degE7 for global frames); raises MissionItemError."""
    gcs_streams: StreamSet         # its ground-station link's default streams
    gcs_over_tcp: bool             # that link: a TCP listener (ArduPilot SERIAL0), else UDP to the GCS port (PX4)
    default_airframe: str          # the sim_vehicle.models model calibrated on this autopilot's real SITL

    def si(self, store: ParamStore, key: str) -> np.ndarray:
        entry = self.si_map[key]
        if entry is None:
            return np.full(store.values.shape[0], np.inf)
        name, factor = entry
        return store.col(name) * factor

    @abstractmethod
    def decode_type_mask(self, mask: int, frame: int) -> SetpointUse:
        """The fields a SET_POSITION_TARGET_* type_mask (in that frame) uses; raises SetpointError
        where the real autopilot drops the message."""

    def global_alt_ref(self, frame: int, use: SetpointUse) -> str:
        """Altitude reference of a SET_POSITION_TARGET_GLOBAL_INT position in this frame."""
        try:
            return self.global_frames[frame]
        except KeyError:
            raise SetpointError(f"coordinate_frame {frame} not supported for a global position "
                                f"(use {', '.join(str(f) for f in sorted(self.global_frames))})") from None

    @abstractmethod
    def reposition_refusal(self, flags: int, mode: Mode) -> tuple[int, str] | None:
        """(MAV_RESULT, reason) when DO_REPOSITION with these param2 flags is refused in `mode`."""

    @abstractmethod
    def reposition_alt_ref(self, frame: int | None) -> str:
        """DO_REPOSITION altitude reference (frame None: COMMAND_LONG); raises SetpointError."""

    def frame_rule(self, frame: int) -> FrameRule:
        try:
            return self.frames[frame]
        except KeyError:
            raise SetpointError(f"coordinate_frame {frame} not supported "
                                f"(use {', '.join(str(f) for f in sorted(self.frames))})") from None

    def action_mode(self, action: Action) -> Mode | None:
        return {Action.HOLD: self.hold_mode, Action.RTL: Mode.RTL, Action.LAND: Mode.LAND}.get(action)

    @abstractmethod
    def encode_mode(self, mode: Mode) -> int:
        """HEARTBEAT custom_mode of an internal mode."""

    @abstractmethod
    def base_mode_flags(self, mode: Mode) -> int:
        """MAV_MODE_FLAG bits (besides CUSTOM_MODE_ENABLED and SAFETY_ARMED) for a mode."""

    @abstractmethod
    def decode_custom_mode(self, custom_mode: int) -> Mode | None:
        """SET_MODE.custom_mode -> internal mode (None: unsupported)."""

    @abstractmethod
    def decode_set_mode_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        """MAV_CMD_DO_SET_MODE params 1-3 -> internal mode (None: unsupported)."""

    @abstractmethod
    def mode_name(self, mode: Mode) -> str:
        """The name the real autopilot uses."""

    @abstractmethod
    def takeoff_altitude(self, param7: float, home_alt_amsl: float, default_rel: float) -> float:
        """NAV_TAKEOFF param7 -> altitude above home (m)."""

    @abstractmethod
    def offboard_loss_actions(self, store: ParamStore) -> np.ndarray:
        """(n,) Action when offboard setpoints stop."""

    @abstractmethod
    def fence(self, store: ParamStore) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n,) max altitude (m, inf = off), max horizontal distance from home (m), Action."""

    @abstractmethod
    def gcs_loss(self, store: ParamStore) -> tuple[np.ndarray, np.ndarray]:
        """(n,) GCS heartbeat timeout (s, inf = off) and Action."""

    @abstractmethod
    def is_gcs_heartbeat(self, store: ParamStore, i: int, msg) -> bool:
        """Whether HEARTBEAT `msg` to vehicle i counts as its ground station's (the GCS-loss clock)."""

    @abstractmethod
    def disarm_delays(self, store: ParamStore, mode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) auto-disarm delays (s, inf = never): landed after a flight, and armed without taking off."""


def _lookup(table: tuple[Action, ...], values: np.ndarray) -> np.ndarray:
    return np.asarray(table)[np.clip(values.astype(int), 0, len(table) - 1)]


# ---------------------------------------------------------------- PX4 ----
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "OFFBOARD": 6}
PX4_SUB_AUTO = {"TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
_PX4_ENC = {
    Mode.MANUAL: (1, 0), Mode.ALTCTL: (2, 0), Mode.POSCTL: (3, 0), Mode.TAKEOFF: (4, 2),
    Mode.LOITER: (4, 3), Mode.MISSION: (4, 4), Mode.RTL: (4, 5), Mode.LAND: (4, 6), Mode.OFFBOARD: (6, 0),
}
_PX4_DEC = {v: k for k, v in _PX4_ENC.items()}
_PX4_NAMES = {Mode.MANUAL: "MANUAL", Mode.ALTCTL: "ALTCTL", Mode.POSCTL: "POSCTL",
              Mode.TAKEOFF: "AUTO.TAKEOFF", Mode.LOITER: "AUTO.LOITER", Mode.RTL: "AUTO.RTL",
              Mode.LAND: "AUTO.LAND", Mode.OFFBOARD: "OFFBOARD", Mode.MISSION: "AUTO.MISSION"}

# frames a mission item may come in, and how each is stored (without _INT)
_GLOBAL_FRAMES = {mav.MAV_FRAME_GLOBAL: mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT: mav.MAV_FRAME_GLOBAL,
                  mav.MAV_FRAME_GLOBAL_RELATIVE_ALT: mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                  mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mav.MAV_FRAME_GLOBAL_RELATIVE_ALT}


def _yaw_deg(p4: float) -> float:
    # PX4 keeps a mission yaw as radians wrapped to [0, 2 pi) and answers it in degrees
    return math.degrees(math.radians(p4) % (2.0 * math.pi)) if math.isfinite(p4) else p4


class PX4(Persona):
    name = "px4"
    autopilot = mav.MAV_AUTOPILOT_PX4
    bytewise = True
    capabilities = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
    flight_sw_version = (1 << 24) | (14 << 16) | (0 << 8) | 255   # v1.14.0 official
    params = (
        _p("MIS_TAKEOFF_ALT", "f", 2.5, 0.0, 1000.0, "m", "takeoff altitude above home"),
        _p("NAV_ACC_RAD", "f", 2.0, 0.05, 200.0, "m", "mission waypoint acceptance radius (item param2 <= 0)"),
        _p("NAV_MC_ALT_RAD", "f", 0.8, 0.05, 5.0, "m", "mission waypoint altitude acceptance"),
        _p("MPC_ACC_HOR", "f", 3.0, 2.0, 15.0, "m/s^2", "acceleration in auto modes (mission legs)"),
        _p("MPC_TKO_SPEED", "f", 1.5, 0.5, 5.0, "m/s", "takeoff climb rate"),
        _p("MPC_LAND_SPEED", "f", 0.7, 0.2, 3.0, "m/s", "landing descent rate below MPC_LAND_ALT2"),
        _p("MPC_Z_V_AUTO_DN", "f", 1.5, 0.5, 4.0, "m/s", "auto-mode descent rate (land above MPC_LAND_ALT1)"),
        _p("MPC_LAND_ALT1", "f", 10.0, 0.0, 122.0, "m", "below it landing slows towards MPC_LAND_SPEED"),
        _p("MPC_LAND_ALT2", "f", 5.0, 0.0, 122.0, "m", "below it landing descends at MPC_LAND_SPEED"),
        _p("MPC_XY_VEL_MAX", "f", 12.0, 0.5, 20.0, "m/s", "max horizontal speed"),
        _p("MPC_XY_CRUISE", "f", 5.0, 3.0, 20.0, "m/s", "horizontal speed in auto modes (reposition)"),
        _p("MPC_Z_VEL_MAX_UP", "f", 3.0, 0.5, 8.0, "m/s", "max climb rate"),
        _p("MPC_Z_VEL_MAX_DN", "f", 1.5, 0.5, 4.0, "m/s", "max descent rate"),
        _p("MPC_TILTMAX_AIR", "f", 45.0, 20.0, 89.0, "deg", "max tilt in air"),
        _p("COM_OF_LOSS_T", "f", 1.0, 0.0, 60.0, "s", "offboard setpoint loss timeout"),
        _p("COM_OBL_RC_ACT", "i", 0, 0, 7, "", "offboard loss action: 0-2,5 hold, 3 return, 4 land, 6 terminate, 7 disarm"),
        _p("COM_DISARM_LAND", "f", 2.0, -1.0, 20.0, "s", "auto-disarm delay after landing (<0 off)"),
        _p("COM_DISARM_PRFLT", "f", 10.0, -1.0, 60.0, "s", "auto-disarm if no takeoff after arming (<0 off)"),
        _p("RTL_RETURN_ALT", "f", 30.0, 0.0, 150.0, "m", "return altitude above home"),
        _p("GF_MAX_HOR_DIST", "f", 0.0, 0.0, 10000.0, "m", "max horizontal distance from home (0 off)"),
        _p("GF_MAX_VER_DIST", "f", 0.0, 0.0, 1000.0, "m", "max altitude above home (0 off)"),
        _p("GF_ACTION", "i", 2, 0, 5, "", "fence action: 0 none, 1 warn, 2 hold, 3 return, 4 terminate, 5 land"),
        _p("BAT1_CAPACITY", "f", 5000.0, 100.0, 100000.0, "mAh", "battery capacity"),
        # PX4 SITL's battery simulation (its defaults are 60 s / 50 %; 0 here keeps the
        # current-draw model unless a test or user asks for a fast drain)
        _p("SIM_BAT_DRAIN", "f", 0.0, 0.0, 86400.0, "s", "drain to SIM_BAT_MIN_PCT in this time armed (0 off)"),
        _p("SIM_BAT_MIN_PCT", "f", 50.0, 0.0, 100.0, "%", "floor of the simulated drain"),
        _p("SYS_FAILURE_EN", "i", 0, 0, 1, "", "allow MAV_CMD_INJECT_FAILURE"),
        _p("MAV_SYS_ID", "i", 1, 1, 250, "", "system id (read only here)"),
        # the airframe PX4 was started with (4001 gz_x500, PX4 SITL's default; 10040 its SIH quad)
        _p("SYS_AUTOSTART", "i", 4001, 0, 9999999, "", "airframe (read only here)"),
    )
    si_map = {
        "takeoff_alt": ("MIS_TAKEOFF_ALT", 1.0), "takeoff_speed": ("MPC_TKO_SPEED", 1.0),
        "land_speed": ("MPC_LAND_SPEED", 1.0), "land_speed_high": ("MPC_Z_V_AUTO_DN", 1.0),
        "land_alt_high": ("MPC_LAND_ALT1", 1.0), "land_alt_low": ("MPC_LAND_ALT2", 1.0),
        "xy_vel_max": ("MPC_XY_VEL_MAX", 1.0), "cruise_speed": ("MPC_XY_CRUISE", 1.0),
        "z_vel_max_up": ("MPC_Z_VEL_MAX_UP", 1.0), "z_vel_max_dn": ("MPC_Z_VEL_MAX_DN", 1.0),
        "tilt_max": ("MPC_TILTMAX_AIR", math.pi / 180.0), "offboard_loss_t": ("COM_OF_LOSS_T", 1.0),
        "guided_timeout": None, "disarm_land": ("COM_DISARM_LAND", 1.0),
        "disarm_preflight": ("COM_DISARM_PRFLT", 1.0), "rtl_alt": ("RTL_RETURN_ALT", 1.0),
        "battery_mah": ("BAT1_CAPACITY", 1.0), "bat_drain_s": ("SIM_BAT_DRAIN", 1.0),
        "bat_min": ("SIM_BAT_MIN_PCT", 0.01), "failure_injection": ("SYS_FAILURE_EN", 1.0),
        "wp_radius": ("NAV_ACC_RAD", 1.0), "wp_alt_radius": ("NAV_MC_ALT_RAD", 1.0), "wp_accel": ("MPC_ACC_HOR", 1.0),
    }
    external_mode = Mode.OFFBOARD
    default_mode = Mode.POSCTL
    hold_mode = Mode.LOITER
    armable_modes = frozenset(Mode) - {Mode.RTL, Mode.LAND}
    frames = {mav.MAV_FRAME_LOCAL_NED: FrameRule(False, False), mav.MAV_FRAME_BODY_NED: FrameRule(False, True)}
    setpoints_need_takeoff = False
    takeoff_in_external_mode = False
    data_streams = False
    setpoints_any_mode = True
    bad_setpoint_stops = False
    # mavlink_receiver.cpp handle_message_set_position_target_global_int: GLOBAL_INT is AMSL,
    # GLOBAL_RELATIVE_ALT_INT above home; GLOBAL_TERRAIN_ALT_INT needs a valid terrain estimate,
    # which SIH without a distance sensor never has, so it is dropped like any other frame
    global_frames = {mav.MAV_FRAME_GLOBAL_INT: "amsl", mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: "home"}
    reposition_mode = Mode.LOITER
    guided_mission_item = False
    # mavlink_mission.cpp: re-request every ~0.27 s (measured), protocol timeout 5 s
    mission = MissionRules(home_item=False, max_items=65535, int_frames_down=True, legacy_requests_up=False,
                           resend_s=0.25, timeout_s=5.0, timeout_ack=False, wrong_seq_ack=False, download_state=True,
                           failed_upload_keeps_old=True, other_types_answer="count0", clear_running_refused=False,
                           total_offset=0, reports_state=False, reached_land=True, set_current_command=False,
                           end_mode=Mode.LOITER, start_needs_command=False, rtl_item_mode=True)

    def mission_item(self, command, frame, params, x, y, z):
        # mavlink_mission.cpp parse_mavlink_mission_item / format_mavlink_mission_item: what each
        # command keeps (the rest comes back as 0); RTL only in MAV_FRAME_MISSION
        p1, p2, p3, p4 = params
        if frame == mav.MAV_FRAME_MISSION:
            if command not in (mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_CMD_NAV_DELAY):
                raise MissionItemError(mav.MAV_MISSION_UNSUPPORTED, f"command {command} unsupported")
            return frame, params, x, y, z
        if frame not in _GLOBAL_FRAMES:
            raise MissionItemError(mav.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {frame} unsupported")
        kept = {mav.MAV_CMD_NAV_WAYPOINT: (p1, p2, 0.0, _yaw_deg(p4)),
                mav.MAV_CMD_NAV_LOITER_TIME: (p1, float(p2 > 0), p3, float(p4 > 0)),
                mav.MAV_CMD_NAV_LAND: (0.0, p2, 0.0, _yaw_deg(p4)),
                mav.MAV_CMD_NAV_TAKEOFF: (0.0, 0.0, 0.0, _yaw_deg(p4))}.get(command)
        if kept is None:
            raise MissionItemError(mav.MAV_MISSION_UNSUPPORTED, f"command {command} unsupported")
        return _GLOBAL_FRAMES[frame], kept, x, y, z
    # PX4 SITL's GCS mavlink instance (px4-rc.mavlink: -u 18570+i, normal mode, to 14550)
    gcs_streams = StreamSet.of("px4 normal", PX4_NORMAL_RATES_HZ)
    gcs_over_tcp = False

    def reposition_refusal(self, flags, mode):
        # Commander.cpp VEHICLE_CMD_DO_REPOSITION: only "change mode" (bit 0) is supported
        if flags != mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            return mav.MAV_RESULT_UNSUPPORTED, f"Reposition: flags {flags} unsupported (1 = change mode)"
        return None

    def reposition_alt_ref(self, frame):
        return "amsl"   # navigator_main.cpp takes param7 as AMSL whatever the frame
    sysid_param = "MAV_SYS_ID"
    default_airframe = "px4-sih"

    def decode_type_mask(self, mask, frame):
        # mavlink_receiver.cpp handle_message_set_position_target_local_ned: in LOCAL_NED every
        # ignore bit makes its own axis NaN (an axis left with nothing is held at zero velocity, as
        # mc_pos_control's failsafe does); BODY_NED has no position and takes velocity and
        # acceleration whole or not at all; FORCE_SET is refused only with an acceleration in use
        _check_range(mask)
        pos, vel, acc = _axes(mask, 0), _axes(mask, 3), _axes(mask, 6)
        if frame in self.global_frames or frame == mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT:
            pos = _ALL if all(pos) else _NONE     # a global position is taken whole (lat, lon, alt)
        if frame == mav.MAV_FRAME_BODY_NED:
            pos, vel, acc = _NONE, _ALL if all(vel) else _NONE, _ALL if all(acc) else _NONE
        if any(acc) and mask & _FORCE:
            raise SetpointError(f"type_mask {mask}: force not supported")
        if not any(pos + vel + acc):
            raise SetpointError(f"type_mask {mask}: no position, velocity or acceleration given")
        return SetpointUse(pos, vel, acc, not mask & _YAW_IGNORE, not mask & _YAW_RATE_IGNORE)

    def encode_mode(self, mode):
        return px4_custom_mode(*_PX4_ENC[mode])

    def base_mode_flags(self, mode):
        if mode in (Mode.MANUAL, Mode.ALTCTL):
            return mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode == Mode.POSCTL:
            return (mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
                    | mav.MAV_MODE_FLAG_GUIDED_ENABLED)
        return mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED

    def decode_custom_mode(self, custom_mode):
        return _PX4_DEC.get(px4_split_custom_mode(int(custom_mode)))

    def decode_set_mode_command(self, p1, p2, p3):
        if not all(math.isfinite(p) for p in (p1, p2, p3)) or not int(p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = int(p2), int(p3)
        return _PX4_DEC.get((main, sub if main == 4 else 0))

    def mode_name(self, mode):
        return _PX4_NAMES.get(mode, mode.name)

    def takeoff_altitude(self, param7, home_alt_amsl, default_rel):
        # PX4 reads NAV_TAKEOFF param7 as an AMSL altitude; NaN means MIS_TAKEOFF_ALT above home
        return default_rel if math.isnan(param7) else param7 - home_alt_amsl

    def offboard_loss_actions(self, store):
        # no RC in the simulator: position/altitude/stabilized fall back to hold; disarming in the
        # air (7) is a termination here as there
        return _lookup((Action.HOLD, Action.HOLD, Action.HOLD, Action.RTL, Action.LAND, Action.HOLD,
                        Action.TERMINATE, Action.TERMINATE), store.col("COM_OBL_RC_ACT"))

    def fence(self, store):
        alt = store.col("GF_MAX_VER_DIST")
        rad = store.col("GF_MAX_HOR_DIST")
        act = _lookup((Action.NONE, Action.WARN, Action.HOLD, Action.RTL, Action.TERMINATE, Action.LAND),
                      store.col("GF_ACTION"))
        return np.where(alt > 0, alt, np.inf), np.where(rad > 0, rad, np.inf), act

    def gcs_loss(self, store):
        n = store.values.shape[0]
        return np.full(n, np.inf), np.full(n, int(Action.NONE))

    def is_gcs_heartbeat(self, store, i, msg):
        # mavlink_receiver.cpp handle_message_heartbeat: any sender whose type is MAV_TYPE_GCS
        return msg.type == mav.MAV_TYPE_GCS

    def disarm_delays(self, store, mode):
        land, pre = store.col("COM_DISARM_LAND"), store.col("COM_DISARM_PRFLT")
        return np.where(land >= 0, land, np.inf), np.where(pre >= 0, pre, np.inf)


# ---------------------------------------------------------- ArduPilot ----
AP_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
            "POSHOLD": 16, "BRAKE": 17}
_AP_ENC = {Mode.MANUAL: 0, Mode.ALTCTL: 2, Mode.MISSION: 3, Mode.GUIDED: 4, Mode.LOITER: 5, Mode.RTL: 6,
           Mode.LAND: 9, Mode.POSCTL: 16, Mode.BRAKE: 17}
_AP_FRAMES = {**_GLOBAL_FRAMES, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT: mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
              mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mav.MAV_FRAME_GLOBAL_TERRAIN_ALT}


def _u16(p: float) -> float:
    # AP_Mission keeps times in whole seconds (uint16)
    return float(min(max(int(p), 0), 65535)) if math.isfinite(p) else 0.0
_AP_DEC = {v: k for k, v in _AP_ENC.items()}
_AP_NAMES = {v: k for k, v in AP_MODES.items()}


class ArduPilot(Persona):
    name = "ardupilot"
    autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise = False
    capabilities = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
    flight_sw_version = (4 << 24) | (5 << 16) | (0 << 8) | 255   # Copter 4.5.0 official
    params = (
        _p("PILOT_TKOFF_ALT", "f", 250.0, 0.0, 100000.0, "cm", "takeoff altitude when NAV_TAKEOFF gives none"),
        _p("WPNAV_SPEED", "f", 1000.0, 20.0, 2000.0, "cm/s", "max horizontal speed"),
        _p("WPNAV_RADIUS", "f", 200.0, 5.0, 1000.0, "cm", "AUTO waypoint radius"),
        _p("WPNAV_ACCEL", "f", 250.0, 50.0, 500.0, "cm/s^2", "AUTO horizontal acceleration"),
        _p("WPNAV_SPEED_UP", "f", 250.0, 10.0, 1000.0, "cm/s", "max climb rate"),
        _p("WPNAV_SPEED_DN", "f", 150.0, 10.0, 500.0, "cm/s", "max descent rate"),
        _p("LAND_SPEED", "f", 50.0, 30.0, 200.0, "cm/s", "final landing descent rate"),
        _p("LAND_SPEED_HIGH", "f", 0.0, 0.0, 2500.0, "cm/s", "landing descent rate above LAND_ALT_LOW (0: WPNAV_SPEED_DN)"),
        _p("LAND_ALT_LOW", "f", 1000.0, 100.0, 10000.0, "cm", "below it landing descends at LAND_SPEED"),
        _p("ANGLE_MAX", "i", 3000, 1000, 8000, "cdeg", "max lean angle"),
        _p("GUID_TIMEOUT", "f", 3.0, 0.1, 5.0, "s", "GUIDED velocity/acceleration target timeout"),
        _p("RTL_ALT", "f", 1500.0, 0.0, 30000.0, "cm", "return altitude"),
        _p("DISARM_DELAY", "i", 10, 0, 127, "s", "auto-disarm delay when landed (0 off)"),
        _p("FENCE_ENABLE", "i", 0, 0, 1, "", "fence on/off"),
        _p("FENCE_ALT_MAX", "f", 100.0, 10.0, 1000.0, "m", "fence max altitude"),
        _p("FENCE_RADIUS", "f", 300.0, 30.0, 10000.0, "m", "fence radius around home"),
        _p("FENCE_ACTION", "i", 1, 0, 5, "", "0 report, 1 RTL, 2 land, 3 RTL, 4 brake, 5 RTL"),
        _p("FS_GCS_ENABLE", "i", 0, 0, 7, "", "GCS heartbeat loss: 0 off, 1-4 and 6 RTL, 5 land, 7 brake"),
        _p("FS_GCS_TIMEOUT", "f", 5.0, 2.0, 120.0, "s", "GCS heartbeat loss timeout"),
        _p("BATT_CAPACITY", "i", 5000, 100, 100000, "mAh", "battery capacity"),
        _p("SYSID_THISMAV", "i", 1, 1, 255, "", "system id (read only here)"),
        _p("SYSID_MYGCS", "i", 255, 1, 255, "", "the ground station's system id: its heartbeat holds off FS_GCS"),
    )
    si_map = {
        "takeoff_alt": ("PILOT_TKOFF_ALT", 0.01), "takeoff_speed": ("WPNAV_SPEED_UP", 0.01),
        "land_speed": ("LAND_SPEED", 0.01), "land_speed_high": ("LAND_SPEED_HIGH", 0.01),
        "land_alt_high": ("LAND_ALT_LOW", 0.01), "land_alt_low": ("LAND_ALT_LOW", 0.01),
        "xy_vel_max": ("WPNAV_SPEED", 0.01),
        "z_vel_max_up": ("WPNAV_SPEED_UP", 0.01), "z_vel_max_dn": ("WPNAV_SPEED_DN", 0.01),
        "tilt_max": ("ANGLE_MAX", math.pi / 18000.0), "offboard_loss_t": None,
        "guided_timeout": ("GUID_TIMEOUT", 1.0), "disarm_land": ("DISARM_DELAY", 1.0),
        "disarm_preflight": ("DISARM_DELAY", 1.0), "rtl_alt": ("RTL_ALT", 0.01),
        "battery_mah": ("BATT_CAPACITY", 1.0), "bat_drain_s": None, "bat_min": None,
        "failure_injection": None, "cruise_speed": ("WPNAV_SPEED", 0.01),
        "wp_radius": ("WPNAV_RADIUS", 0.01), "wp_alt_radius": ("WPNAV_RADIUS", 0.01), "wp_accel": ("WPNAV_ACCEL", 0.01),
    }
    external_mode = Mode.GUIDED
    default_mode = Mode.MANUAL
    hold_mode = Mode.BRAKE
    armable_modes = frozenset({Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.LOITER, Mode.GUIDED})
    # body frames: yaw relative to the heading too (GCS_Mavlink.cpp yaw_relative)
    frames = {mav.MAV_FRAME_LOCAL_NED: FrameRule(False, False), mav.MAV_FRAME_LOCAL_OFFSET_NED: FrameRule(True, False),
              mav.MAV_FRAME_BODY_NED: FrameRule(True, True, True), mav.MAV_FRAME_BODY_OFFSET_NED: FrameRule(True, True, True)}
    setpoints_need_takeoff = True
    takeoff_in_external_mode = True
    data_streams = True
    setpoints_any_mode = False
    bad_setpoint_stops = True
    # GCS_Mavlink.cpp mavlink_coordinate_frame_to_location_alt_frame: absolute, above home, above terrain
    global_frames = {mav.MAV_FRAME_GLOBAL: "amsl", mav.MAV_FRAME_GLOBAL_INT: "amsl",
                     mav.MAV_FRAME_GLOBAL_RELATIVE_ALT: "home", mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: "home",
                     mav.MAV_FRAME_GLOBAL_TERRAIN_ALT: "terrain", mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: "terrain"}
    reposition_mode = Mode.GUIDED
    guided_mission_item = True
    # MissionItemProtocol.cpp: re-request after 1 s, give up after 8 s; the mission holds what the
    # SITL's storage does (NO_SPACE for more)
    mission = MissionRules(home_item=True, max_items=700, int_frames_down=False, legacy_requests_up=True,
                           resend_s=1.0, timeout_s=8.0, timeout_ack=True, wrong_seq_ack=True, download_state=False,
                           failed_upload_keeps_old=False, other_types_answer="unsupported", clear_running_refused=True,
                           total_offset=1, reports_state=True, reached_land=False, set_current_command=True,
                           end_mode=None, start_needs_command=True, rtl_item_mode=False)

    def mission_item(self, command, frame, params, x, y, z):
        # AP_Mission mavlink_int_to_mission_cmd / mission_cmd_to_mavlink_int, as measured: hold and
        # loiter times in whole seconds, a return to launch stored without a position
        p1, p2, p3, p4 = params
        if command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH and frame in (mav.MAV_FRAME_MISSION, *_AP_FRAMES):
            return mav.MAV_FRAME_GLOBAL, (0.0, 0.0, 0.0, 0.0), 0, 0, 0.0
        if command in (mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_CMD_NAV_DELAY):
            return mav.MAV_FRAME_MISSION, params, 0, 0, 0.0
        if command == mav.MAV_CMD_NAV_LOITER_TIME and math.isnan(p4):
            raise MissionItemError(mav.MAV_MISSION_INVALID_PARAM4, "loiter param4 NaN")
        kept = {mav.MAV_CMD_NAV_WAYPOINT: (_u16(p1), 0.0, 0.0, 0.0),
                mav.MAV_CMD_NAV_LOITER_TIME: (_u16(p1), 0.0, -1.0 if p3 < 0 else 1.0, float(p4 > 0)),
                mav.MAV_CMD_NAV_LAND: (0.0, 0.0, 0.0, 1.0),
                mav.MAV_CMD_NAV_TAKEOFF: (p1, 0.0, 0.0, 0.0)}.get(command)
        if kept is None:
            raise MissionItemError(mav.MAV_MISSION_UNSUPPORTED, f"command {command} unsupported")
        if frame not in _AP_FRAMES:
            raise MissionItemError(mav.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {frame} unsupported")
        return _AP_FRAMES[frame], kept, x, y, z
    # SITL's SERIAL0 (tcp:5760+10*I): SR0_* are 0 until a ground station asks, HEARTBEAT always
    gcs_streams = StreamSet.of("ardupilot serial0", HEARTBEAT_ONLY_HZ)
    gcs_over_tcp = True

    def reposition_refusal(self, flags, mode):
        # GCS_MAVLink_Copter.cpp handle_command_int_do_reposition
        if mode != Mode.GUIDED and not flags & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            return mav.MAV_RESULT_DENIED, "Reposition denied: not in GUIDED and no change-mode flag"
        return None

    def reposition_alt_ref(self, frame):
        # a COMMAND_LONG location is taken as MAV_FRAME_GLOBAL (GCS_Common.cpp try_command_long_as_command_int)
        return "amsl" if frame is None else self.global_alt_ref(frame, SetpointUse(_ALL, _NONE, _NONE, False, False))
    sysid_param = "SYSID_THISMAV"
    default_airframe = "arducopter-sitl"

    def decode_type_mask(self, mask, frame):
        # GCS_Mavlink.cpp handle_message_set_position_target_local_ned / _global_int: a group is
        # ignored when any of its three bits is set; FORCE_SET is refused only with acceleration
        # used; it flies position, velocity, acceleration, pos+vel(+acc) and vel+acc, and re-inits
        # GUIDED (stops) on anything else
        _check_range(mask)
        pos, vel, acc = (all(_axes(mask, shift)) for shift in (0, 3, 6))
        if mask & _FORCE and acc:
            raise SetpointError(f"type_mask {mask}: force not supported")
        if not (vel or pos != acc):
            what = "position+acceleration without velocity" if pos else "no position, velocity or acceleration"
            raise SetpointError(f"type_mask {mask}: {what}")
        axes = lambda used: _ALL if used else _NONE   # noqa: E731
        return SetpointUse(axes(pos), axes(vel), axes(acc), not mask & _YAW_IGNORE, not mask & _YAW_RATE_IGNORE)

    def global_alt_ref(self, frame, use):
        ref = super().global_alt_ref(frame, use)
        if ref == "terrain" and any(use.vel):
            # its position+velocity controller has no terrain following: GUIDED re-init (stop)
            raise SetpointError(f"coordinate_frame {frame}: position+velocity above terrain not supported")
        return ref

    def encode_mode(self, mode):
        return _AP_ENC[Mode.GUIDED if mode == Mode.TAKEOFF else mode]

    def base_mode_flags(self, mode):
        flags = mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode in (Mode.GUIDED, Mode.TAKEOFF):
            flags |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode in (Mode.RTL, Mode.LAND, Mode.MISSION):
            flags |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    def decode_custom_mode(self, custom_mode):
        return _AP_DEC.get(int(custom_mode))

    def decode_set_mode_command(self, p1, p2, p3):
        if not (math.isfinite(p1) and math.isfinite(p2)) or not int(p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return _AP_DEC.get(int(p2))

    def mode_name(self, mode):
        return _AP_NAMES[self.encode_mode(mode)]

    def takeoff_altitude(self, param7, home_alt_amsl, default_rel):
        # ArduPilot reads NAV_TAKEOFF param7 as metres above home
        return default_rel if math.isnan(param7) else param7

    def offboard_loss_actions(self, store):
        return np.full(store.values.shape[0], int(Action.NONE))

    def fence(self, store):
        on = store.col("FENCE_ENABLE") > 0
        act = _lookup((Action.WARN, Action.RTL, Action.LAND, Action.RTL, Action.HOLD, Action.RTL),
                      store.col("FENCE_ACTION"))
        return (np.where(on, store.col("FENCE_ALT_MAX"), np.inf),
                np.where(on, store.col("FENCE_RADIUS"), np.inf), act)

    def gcs_loss(self, store):
        en = store.col("FS_GCS_ENABLE")
        # 3/4 SmartRTL and 6 DO_LAND_START fall back to RTL without a path or a mission
        act = _lookup((Action.NONE, Action.RTL, Action.RTL, Action.RTL, Action.RTL, Action.LAND, Action.RTL,
                       Action.HOLD), en)
        return np.where(en > 0, store.col("FS_GCS_TIMEOUT"), np.inf), act

    def is_gcs_heartbeat(self, store, i, msg):
        # GCS_Common.cpp handle_heartbeat: only the heartbeat of system SYSID_MYGCS (whatever its
        # type) keeps FS_GCS off; a second ground station or a companion does not
        return msg.get_srcSystem() == int(store.get(i, "SYSID_MYGCS"))

    def disarm_delays(self, store, mode):
        # LAND disarms on touchdown; otherwise DISARM_DELAY, where 0 means never
        delay = store.col("DISARM_DELAY")
        delay = np.where(delay > 0, delay, np.inf)
        return np.where(mode == Mode.LAND, 0.0, delay), delay


PERSONAS: dict[str, type[Persona]] = {"px4": PX4, "ardupilot": ArduPilot}


def make_persona(name: str) -> Persona:
    try:
        return PERSONAS[name]()
    except KeyError:
        raise ValueError(f"persona must be one of {', '.join(PERSONAS)}, got {name!r}") from None
