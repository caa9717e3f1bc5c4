"""Standard client flows against sim-vehicle over loopback UDP, as users of the real autopilots
run them (issue 9): DroneKit's / MAVROS's type_masks, MAVSDK's offboard start, MAVProxy's
`guided LAT LON ALT`, DO_REPOSITION, signing. Waits are on vehicle telemetry; wall timeouts are
only a safety net.
"""
import math
import time

import pytest
from pymavlink import mavutil
from simproc import MavClient

pytestmark = pytest.mark.slow
M = mavutil.mavlink
GUIDED = 4
DRONEKIT_POS_MASK, DRONEKIT_VEL_MASK = 0x0FF8, 0x0FC7   # both carry FORCE_SET with acceleration ignored


def _connect(sim) -> MavClient:
    gcs = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
    gcs.wait(lambda: gcs.latest.get("HEARTBEAT") and gcs.latest.get("LOCAL_POSITION_NED")
             and gcs.latest.get("SYS_STATUS"), "heartbeat, position and SYS_STATUS")
    return gcs


def _stream_until(gcs: MavClient, send, done, what: str, period_s: float = 0.05):
    """Call `send()` every period_s of wall time (a client's setpoint timer) until `done()`."""
    last = [-math.inf]

    def step():
        if time.monotonic() - last[0] >= period_s:
            send()
            last[0] = time.monotonic()
        return done()
    return gcs.wait(step, what)


def _rejected(gcs: MavClient) -> int:
    return gcs.latest["SYS_STATUS"].errors_count2     # sim-vehicle's count of rejected setpoints


def _ardupilot_guided_takeoff(gcs: MavClient, alt: float):
    gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, expect=M.MAV_RESULT_ACCEPTED)
    gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
    gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt, expect=M.MAV_RESULT_ACCEPTED)
    gcs.wait(lambda: abs(gcs.pos()[2] + alt) < 0.2 and abs(gcs.vel()[2]) < 0.2, f"takeoff to {alt} m")


def _px4_takeoff(gcs: MavClient, alt: float):
    gcs.wait(lambda: gcs.latest["SYS_STATUS"].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK,
             "pre-arm checks")
    gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
    home_amsl = gcs.latest["GLOBAL_POSITION_INT"].alt / 1000.0 + gcs.pos()[2]
    gcs.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, home_amsl + alt, expect=M.MAV_RESULT_ACCEPTED)
    gcs.wait(lambda: abs(gcs.pos()[2] + alt) < 0.2 and abs(gcs.vel()[2]) < 0.2, f"takeoff to {alt} m")


# ---------------------------------------------------------------- flow 1: DroneKit / MAVROS masks --
def test_dronekit_masks_fly_ardupilot_guided(sim_vehicle):
    """ArduCopter ignores FORCE_SET unless an acceleration is used (GCS_Mavlink.cpp)."""
    sim = sim_vehicle(persona="ardupilot", speedup=8.0)
    gcs = _connect(sim)
    try:
        _ardupilot_guided_takeoff(gcs, 3.0)
        gcs.set_target(DRONEKIT_POS_MASK, pos=(3.0, 1.0, -3.0))
        gcs.wait(lambda: math.dist(gcs.pos(), (3.0, 1.0, -3.0)) < 0.2, "0x0FF8 position target")
        gcs.set_target(DRONEKIT_VEL_MASK, vel=(0.0, 1.5, 0.0))
        gcs.wait(lambda: abs(gcs.vel()[1] - 1.5) < 0.15, "0x0FC7 velocity target")
        gcs.wait_sim(0.5)
        assert _rejected(gcs) == 0, gcs.texts[-3:]
    finally:
        gcs.close()


def test_dronekit_masks_fly_px4_offboard(sim_vehicle):
    """PX4 ignores FORCE_SET unless an acceleration is used (mavlink_receiver.cpp)."""
    sim = sim_vehicle(persona="px4", speedup=5.0)
    gcs = _connect(sim)
    try:
        _px4_takeoff(gcs, 3.0)
        hold = lambda: gcs.set_target(DRONEKIT_POS_MASK, pos=(0.0, 0.0, -3.0))   # noqa: E731
        t0 = gcs.t
        _stream_until(gcs, hold, lambda: gcs.t > t0 + 0.3, "0.3 s of setpoints")
        n_acks = len(gcs.acks)
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
        _stream_until(gcs, hold, lambda: any(a.command == M.MAV_CMD_DO_SET_MODE for a in gcs.acks[n_acks:]), "ACK")
        ack = next(a for a in gcs.acks[n_acks:] if a.command == M.MAV_CMD_DO_SET_MODE)
        assert ack.result == M.MAV_RESULT_ACCEPTED, gcs.texts[-3:]
        _stream_until(gcs, lambda: gcs.set_target(DRONEKIT_POS_MASK, pos=(2.0, 0.0, -3.0)),
                      lambda: math.dist(gcs.pos(), (2.0, 0.0, -3.0)) < 0.2, "0x0FF8 position target")
        _stream_until(gcs, lambda: gcs.set_target(DRONEKIT_VEL_MASK, vel=(0.0, 1.5, 0.0)),
                      lambda: abs(gcs.vel()[1] - 1.5) < 0.15, "0x0FC7 velocity target")
        assert _rejected(gcs) == 0, gcs.texts[-3:]
    finally:
        gcs.close()
