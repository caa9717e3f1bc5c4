"""What differs between autopilot dialects, behind one interface.

A strategy knows how a dialect encodes flight modes and parameters, which
SET_POSITION_TARGET_LOCAL_NED type_masks it accepts, how it wants telemetry streams requested,
when a vehicle counts as ready (position fix), and the command sequences that take a vehicle
from the ground to external setpoint control. It talks to the vehicle only through the link's
public methods. The sequences (``engage``, ``start_offboard``) use bridge.linkapi.VehicleLinkApi
alone (``arm``, ``takeoff``, ``enter_offboard``, ``send_setpoint``, ``wait_until`` ...), so the
same strategy serves either transport; the wire-level pieces (``takeoff``'s NAV_TAKEOFF,
``request_streams``) are what the pymavlink transport calls them for (bridge.link.VehicleLink,
capabilities COMMANDS and PARAMS); MAVSDK does those itself.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, ClassVar

from pymavlink.dialects.v20 import common as mavlink

from bridge.errors import CommandError

if TYPE_CHECKING:  # the links import the strategies; strategies only call back into them
    from bridge.link import VehicleLink
    from bridge.linkapi import VehicleLinkApi
    from bridge.telemetry import Telemetry

# SET_POSITION_TARGET_LOCAL_NED.type_mask bits (POSITION_TARGET_TYPEMASK): a set bit = ignore.
_POS_BITS = 0b111
_VEL_BITS = 0b111 << 3
_ACC_BITS = 0b111 << 6
_YAW_BIT = 1 << 10
_YAW_RATE_BIT = 1 << 11


def type_mask_for(pos: bool, vel: bool, acc: bool, yaw: bool) -> int:
    """The type_mask that uses exactly the given setpoint parts (yaw rate always ignored)."""
    mask = _YAW_RATE_BIT
    if not pos:
        mask |= _POS_BITS
    if not vel:
        mask |= _VEL_BITS
    if not acc:
        mask |= _ACC_BITS
    if not yaw:
        mask |= _YAW_BIT
    return mask


def parts_name(pos: bool, vel: bool, acc: bool) -> str:
    return "+".join(n for n, on in (("position", pos), ("velocity", vel), ("acceleration", acc)) if on) or "nothing"


class AutopilotStrategy(ABC):
    """Subclasses fill the class attributes and the dialect-specific methods."""

    name: ClassVar[str]
    autopilot_id: ClassVar[int]
    offboard_mode: ClassVar[str]          # the mode in which external setpoints are followed
    hold_mode: ClassVar[str]
    land_mode: ClassVar[str]
    rtl_mode: ClassVar[str]
    # Modes `formation fly --resume` takes an airborne vehicle over from: the holds a lost
    # coordinator leaves it in, and the offboard mode itself. Never LAND, RTL or a manual mode:
    # there the autopilot or a pilot decided.
    takeover_modes: ClassVar[frozenset[str]]
    land_params: ClassVar[tuple[float, ...]]   # MAV_CMD_NAV_LAND param1..7 for 'here'
    # (pos, vel, acc) combinations the dialect follows; yaw can be added to each when yaw_ok
    setpoint_parts: ClassVar[frozenset[tuple[bool, bool, bool]]]
    yaw_ok: ClassVar[bool] = True
    # Whether the coordinator's acceleration feed-forward goes into the setpoints it streams.
    acceleration_feedforward: ClassVar[bool] = True
    min_setpoint_rate_hz: ClassVar[float] = 2.0
    setpoint_loss: ClassVar[str]          # what the autopilot does when setpoints stop (for reports)
    # High-rate messages the dialect streams unasked that nobody here reads: switched off, as
    # decoding them (x the SITL speedup in wall time) takes the coordinator's CPU.
    unused_fast_streams: ClassVar[tuple[int, ...]] = ()
    # Int parameters are sent as floats on the wire; how is dialect-specific.
    _INT_TYPES = frozenset({mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8,
                            mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT16,
                            mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32})

    # ---- modes ---------------------------------------------------------------------------
    @abstractmethod
    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        """HEARTBEAT base_mode/custom_mode to a mode name (e.g. 'OFFBOARD', 'GUIDED')."""

    @abstractmethod
    def mode_params(self, mode: str) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for a mode name; ValueError for an unknown name."""

    # ---- setpoints -----------------------------------------------------------------------
    def type_mask(self, pos: bool, vel: bool, acc: bool, yaw: bool) -> int:
        if (pos, vel, acc) not in self.setpoint_parts:
            ok = ", ".join(sorted(parts_name(*p) for p in self.setpoint_parts))
            raise ValueError(f"{self.name} does not follow a {parts_name(pos, vel, acc)} setpoint "
                             f"(supported: {ok})")
        return type_mask_for(pos, vel, acc, yaw and self.yaw_ok)

    # ---- parameters ----------------------------------------------------------------------
    @abstractmethod
    def velocity_limit_params(self, xy_mps: float, up_mps: float, down_mps: float) -> dict[str, float]:
        """The dialect's parameters (name -> wire value) for its onboard velocity limits."""

    @abstractmethod
    def fence_params(self, max_alt_m: float, max_dist_m: float, action: str) -> dict[str, float]:
        """The dialect's parameters (name -> value, in the order to set them) for its own geofence:
        max altitude above its home, max horizontal distance from its home, and the breach action
        ("hold" | "land"). Values are clipped into the dialect's parameter ranges."""

    @abstractmethod
    def coordinator_loss_params(self, action: str) -> dict[str, float]:
        """The dialect's parameters (name -> value, in the order to set them) that make the vehicle
        itself "land" or "hold" once the coordinator is gone (its setpoints or heartbeats stop)."""

    def uncompensated_drag_per_s(self, get_param: Callable[[str], float]) -> float:
        """The airframe's linear drag over mass (1/s) that the autopilot's velocity control leaves
        to its integrator, where the vehicle says what it is (0: unknown, or compensated onboard).
        The coordinator feeds it forward in the setpoints' acceleration and budgets the tilt it
        costs at speed (mission.method.reference). get_param reads one of the vehicle's parameters."""
        return 0.0

    @abstractmethod
    def encode_param(self, value: float, param_type: int) -> float:
        """A parameter value as the float that goes into PARAM_SET.param_value."""

    @abstractmethod
    def decode_param(self, raw: float, param_type: int) -> float:
        """PARAM_VALUE.param_value back to the parameter's value."""

    # ---- streams and readiness -----------------------------------------------------------
    def request_streams(self, link: "VehicleLink", rate_hz: float) -> list[str]:
        """Ask for local position/attitude at rate_hz, global position at <= 5 Hz, status at <= 2 Hz.

        A refused interval is not fatal (the vehicle may stream it anyway); the refusals are
        returned and recorded as link events.
        """
        fast = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE)
        # global position only aligns frames and feeds ground stations: a few Hz is plenty
        medium = (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,)
        slow = (mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        plan = ([(m, rate_hz) for m in fast] + [(m, min(rate_hz, 5.0)) for m in medium]
                + [(m, min(rate_hz, 2.0)) for m in slow])
        # The unused streams go first: until they stop, the receiver decodes (and the vehicle
        # sends) up to 3 x what the coordinator needs, on a loaded host more than it keeps up with.
        for msg_id in self.unused_fast_streams:
            try:   # the coordinator reads none of them; an autopilot that does not send it may refuse
                link.set_message_interval(msg_id, 0.0)
            except CommandError:
                pass
        refused = []
        for msg_id, hz in plan:
            try:
                link.set_message_interval(msg_id, hz)
            except CommandError as e:
                refused.append(str(e))
                link.note("stream_refused", str(e))
        return refused

    # Modes the autopilot arms in: elsewhere (LAND after a flight) its pre-arm verdict says only
    # "not in this mode", which the engage sequence's own mode change resolves.
    arming_modes: ClassVar[frozenset[str]]

    # Whether a vehicle left disarmed in the offboard mode (no setpoint stream) fails its pre-arm
    # checks for that reason alone, so a ground station switches it to hold_mode before waiting.
    disarmed_offboard_blocks_prearm: ClassVar[bool] = False

    def leave_offboard_before_arming(self, tel: "Telemetry", streaming: bool) -> bool:
        """True for a disarmed vehicle parked in the offboard mode without our setpoint stream,
        whose pre-arm verdict is then only "offboard signal lost" (see disarmed_offboard_blocks_prearm)."""
        return (self.disarmed_offboard_blocks_prearm and not tel.armed and not streaming
                and tel.mode == self.offboard_mode)

    def prearm_blocks(self, tel: "Telemetry") -> bool:
        """True while the vehicle's own pre-arm checks say it cannot be armed yet."""
        return not tel.armed and tel.prearm_ok is False and tel.mode in self.arming_modes

    def prearm_ok(self, present: bool, healthy: bool) -> bool | None:
        """The autopilot's own pre-arm verdict from SYS_STATUS's PREARM_CHECK bits (None: not
        reported). MAVLink's rule: present says the check exists, health says it passes."""
        return healthy if present else None

    def is_ready(self, tel: "Telemetry") -> bool:
        """A position fix: local position and a 3D GPS fix (or a global position) are known."""
        have_local = math.isfinite(tel.pos_ned[0])
        have_fix = tel.gps_fix_type >= 3 or math.isfinite(tel.global_lla[0])
        return have_local and have_fix

    # ---- sequences -----------------------------------------------------------------------
    @abstractmethod
    def takeoff(self, link: "VehicleLink", alt_m: float) -> None:
        """Command a take-off to alt_m above the ground (vehicle armed, in the right mode): the
        dialect's NAV_TAKEOFF, for the pymavlink transport's ``takeoff``."""

    @abstractmethod
    def start_offboard(self, link: "VehicleLinkApi", timeout_s: float) -> None:
        """Switch into the mode that follows external setpoints and confirm it from HEARTBEAT."""

    @abstractmethod
    def engage(self, link: "VehicleLinkApi", takeoff_alt_m: float, timeout_s: float) -> None:
        """From armed-able on the ground to following setpoints (the fleet's start sequence)."""
