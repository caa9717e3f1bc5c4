"""The vehicle-link contract: what the autopilot strategies (bridge.autopilots), the fleet
(bridge.fleet) and mission.app.live call on a link, whichever transport carries it.

Every link - bridge.link.VehicleLink over pymavlink, bridge.mavsdk_link.MavsdkLink over MAVSDK,
both built on bridge.linkcore.LinkCore - has everything in ``VehicleLinkApi``. What only some
transports offer is a capability: the link lists the ones it has in ``capabilities`` (a frozenset
of the names below), and each one's methods are the Protocol of the same name. Callers test the
capability, never the attribute:

- ``PARAMS`` (``ParamAccess``): get_param / set_param by name (pymavlink: PARAM_REQUEST_READ /
  PARAM_SET in the dialect's encoding; MAVSDK: its Param plugin). Both transports.
- ``MODES_BY_NAME`` (``ModesByName``): set_mode(mode) for any mode of the dialect (DO_SET_MODE).
  pymavlink only: MAVSDK switches modes through its action and offboard plugins, so a MAVSDK link
  has the modes behind hold(), land() and enter_offboard() and no other.
- ``COMMANDS`` (``Commands``): command(MAV_CMD, params) with COMMAND_ACK, retries and
  confirmation, and set_message_interval. pymavlink only.

The sequences from the ground to following setpoints (engage, start_offboard) are the strategy's
(AutopilotStrategy.engage / start_offboard) and use VehicleLinkApi alone; what differs between
the transports sits behind its primitives: ``takeoff`` (pymavlink: the dialect's NAV_TAKEOFF via
the strategy; MAVSDK: its action plugin) and ``enter_offboard`` (pymavlink: DO_SET_MODE to the
strategy's offboard_mode; MAVSDK: its offboard plugin, which needs a setpoint first and then
resends the last one by itself).
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from bridge.autopilots import AutopilotStrategy, UnsupportedAutopilot
    from bridge.stats import LinkStats
    from bridge.statustext import StatusTexts
    from bridge.telemetry import Event, Telemetry

PARAMS = "params"
MODES_BY_NAME = "modes_by_name"
COMMANDS = "commands"


class VehicleLinkApi(Protocol):
    """What every link offers (bridge.linkcore.LinkCore implements all but the transport's part)."""
    sysid: int
    name: str
    capabilities: frozenset[str]
    strategy: AutopilotStrategy | None          # from the first HEARTBEAT
    strategy_error: UnsupportedAutopilot | None
    commanded_mode: str | None                  # the mode we last asked for (land, hold, set_mode)
    events: list[Event]
    stats: LinkStats
    statustext: StatusTexts

    @property
    def endpoint_url(self) -> str: ...
    @property
    def pos_clock_s(self) -> float: ...         # vehicle clock of the latest position sample
    @property
    def lost(self) -> bool: ...
    @property
    def battery_fraction(self) -> float: ...    # remaining charge 0..1, NaN if not reported
    @property
    def sensors_failing(self) -> tuple[str, ...]: ...   # critical sensors reported unhealthy
    @property
    def streaming(self) -> bool: ...            # a setpoint stream is kept alive

    # telemetry, time, events
    def telemetry(self) -> Telemetry: ...
    def sample_at(self, clock_s: float) -> tuple[np.ndarray, np.ndarray, float, float]: ...
    def clock_now(self) -> float: ...
    def clock_aligned_now(self) -> float: ...
    def add_listener(self, cv: threading.Condition) -> None: ...
    def note(self, name: str, detail: str = "") -> None: ...
    def last_text(self, since: float = ...) -> str: ...
    def request_streams(self, rate_hz: float | None = None) -> list[str]: ...

    # waits
    def wait_until(self, pred: Callable[[Telemetry], bool], timeout_s: float, what: str) -> Telemetry: ...
    def wait_heartbeat(self, timeout_s: float) -> AutopilotStrategy: ...
    def wait_setpoint_stream(self, vehicle_s: float, timeout_s: float) -> None: ...

    # setpoints (local frame, ENU)
    def send_setpoint(self, pos_enu=None, vel_enu=None, acc_enu=None, yaw: float | None = None) -> None: ...
    def hold_here(self) -> None: ...
    def stop_streaming(self) -> None: ...
    def reset_setpoint_gap(self) -> None: ...

    # actions
    def arm(self, timeout_s: float = 5.0) -> None: ...
    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None: ...
    def takeoff(self, alt_m: float) -> None: ...
    def land(self) -> None: ...
    def hold(self, timeout_s: float = 5.0) -> None: ...
    def enter_offboard(self, timeout_s: float = 10.0) -> None: ...
    def start_offboard(self, timeout_s: float = 10.0) -> None: ...
    def stop_offboard(self, timeout_s: float = 5.0) -> None: ...
    def engage(self, takeoff_alt_m: float, timeout_s: float = 30.0) -> None: ...


class ParamAccess(Protocol):
    """Capability PARAMS."""
    def get_param(self, name: str, timeout_s: float | None = None) -> float: ...
    def set_param(self, name: str, value: float, param_type: int | None = None,
                  timeout_s: float | None = None) -> float: ...


class ModesByName(Protocol):
    """Capability MODES_BY_NAME."""
    def set_mode(self, mode: str, timeout_s: float = 5.0) -> None: ...


class Commands(Protocol):
    """Capability COMMANDS."""
    def command(self, command: int, params: Sequence[float] = (), *, timeout_s: float | None = None,
                retries: int | None = None, component: int = 1,
                confirmed: Callable[[], bool] | None = None) -> None: ...
    def set_message_interval(self, msg_id: int, rate_hz: float) -> None: ...
