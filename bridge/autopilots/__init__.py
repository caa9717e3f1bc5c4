"""Autopilot strategies, chosen from the vehicle's HEARTBEAT.autopilot."""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from bridge.autopilots.ardupilot import ArduCopterStrategy
from bridge.autopilots.base import AutopilotStrategy, type_mask_for
from bridge.autopilots.px4 import PX4Strategy

__all__ = ["AutopilotStrategy", "PX4Strategy", "ArduCopterStrategy", "UnsupportedAutopilot",
           "strategy_for", "type_mask_for"]

_BY_ID = {PX4Strategy.autopilot_id: PX4Strategy, ArduCopterStrategy.autopilot_id: ArduCopterStrategy}


class UnsupportedAutopilot(ValueError):
    """The HEARTBEAT names an autopilot we have no strategy for."""


def strategy_for(autopilot: int, sysid: int) -> AutopilotStrategy:
    """The strategy for a HEARTBEAT.autopilot value; UnsupportedAutopilot names the vehicle."""
    cls = _BY_ID.get(autopilot)
    if cls is None:
        entry = mavlink.enums["MAV_AUTOPILOT"].get(autopilot)
        name = entry.name if entry is not None else f"autopilot id {autopilot}"
        raise UnsupportedAutopilot(f"vehicle {sysid}: autopilot {name} is not supported "
                                   f"(PX4 and ArduPilot Copter are)")
    return cls()
