"""Standard client flows against sim-vehicle over loopback UDP, as users of the real autopilots
run them (issue 9): DroneKit's / MAVROS's type_masks, MAVSDK's offboard start, MAVProxy's
`guided LAT LON ALT`, DO_REPOSITION, signing. Waits are on vehicle telemetry; wall timeouts are
only a safety net.
"""
import asyncio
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
        # one setpoint, then OFFBOARD: PX4 takes a setpoint younger than COM_OF_LOSS_T as the
        # offboard signal (offboardCheck.cpp), no stream needed before the switch
        # (the stream goes on behind the command, which the vehicle reads first, so a slow ACK on a
        # loaded machine cannot run into the offboard-loss failsafe)
        hold = lambda: gcs.set_target(DRONEKIT_POS_MASK, pos=(0.0, 0.0, -3.0))   # noqa: E731
        hold()
        n_acks = len(gcs.acks)
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
        ack = _stream_until(gcs, hold, lambda: next((a for a in gcs.acks[n_acks:]
                                                     if a.command == M.MAV_CMD_DO_SET_MODE), None), "DO_SET_MODE ACK")
        assert ack.result == M.MAV_RESULT_ACCEPTED, gcs.texts[-3:]
        _stream_until(gcs, lambda: gcs.set_target(DRONEKIT_POS_MASK, pos=(2.0, 0.0, -3.0)),
                      lambda: math.dist(gcs.pos(), (2.0, 0.0, -3.0)) < 0.2, "0x0FF8 position target")
        _stream_until(gcs, lambda: gcs.set_target(DRONEKIT_VEL_MASK, vel=(0.0, 1.5, 0.0)),
                      lambda: abs(gcs.vel()[1] - 1.5) < 0.15, "0x0FC7 velocity target")
        assert _rejected(gcs) == 0, gcs.texts[-3:]
    finally:
        gcs.close()


# ------------------------------------------------ flow 2: MAVSDK set_position_ned once, then start --
async def _mavsdk_offboard_after_one_setpoint(base_port: int):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import PositionNedYaw
    from mavsdk.plugins.telemetry import FlightMode

    async def until(probe, what, timeout=40.0):
        deadline = asyncio.get_running_loop().time() + timeout
        while asyncio.get_running_loop().time() < deadline:
            try:
                if await probe():
                    return
            except Exception:   # telemetry not there yet
                pass
            await asyncio.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}")

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{base_port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        async def near(n, e, d, tol=0.2):
            p = (await tel.position_velocity_ned()).position
            return math.dist((p.north_m, p.east_m, p.down_m), (n, e, d)) < tol

        async def armable():
            return (await tel.health()).is_armable

        await until(armable, "health.is_armable")
        await action.set_takeoff_altitude(3.0)
        await action.arm()
        await action.takeoff()
        await until(lambda: near(0.0, 0.0, -3.0), "takeoff to 3 m")
        # the flow of MAVSDK's own offboard example: one setpoint, then start straight away
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
        await offboard.start()

        async def in_offboard():
            return await tel.flight_mode() == FlightMode.OFFBOARD
        await until(in_offboard, "OFFBOARD in the heartbeat")
        await offboard.set_position_ned(PositionNedYaw(2.0, 1.0, -3.0, 0.0))
        await until(lambda: near(2.0, 1.0, -3.0), "offboard position 2 m N, 1 m E")


def test_mavsdk_offboard_start_after_one_setpoint_px4(sim_vehicle):
    """PX4 (offboardCheck.cpp) accepts OFFBOARD when the latest setpoint is younger than
    COM_OF_LOSS_T: MAVSDK's set_position_ned once, then offboard.start(), is accepted."""
    pytest.importorskip("mavsdk.asyncio")
    sim = sim_vehicle(persona="px4", speedup=5.0)
    asyncio.run(asyncio.wait_for(_mavsdk_offboard_after_one_setpoint(sim.base_port), timeout=150))


# ------------------------------------- flow 3: SET_POSITION_TARGET_GLOBAL_INT and DO_REPOSITION --
def _global_of(gcs: MavClient, north: float, east: float) -> tuple[int, int]:
    """degE7 lat/lon `north`/`east` metres from the vehicle's home (its local origin)."""
    from contracts.frames import ned_offset_to_geodetic
    h = gcs.latest["HOME_POSITION"]
    lat, lon, _ = ned_offset_to_geodetic(h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3, (north, east, 0.0))
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


def test_guided_global_targets_ardupilot(sim_vehicle):
    """MAVProxy's `guided LAT LON ALT` (DO_REPOSITION as COMMAND_INT with guided_use_reposition) and a
    SET_POSITION_TARGET_GLOBAL_INT, both above home, flown in GUIDED (GCS_MAVLink_Copter.cpp)."""
    sim = sim_vehicle(persona="ardupilot", speedup=8.0)
    gcs = _connect(sim)
    try:
        gcs.wait(lambda: gcs.latest.get("HOME_POSITION"), "HOME_POSITION")
        _ardupilot_guided_takeoff(gcs, 3.0)
        lat, lon = _global_of(gcs, 3.0, 2.0)
        n_acks = len(gcs.acks)
        gcs.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_DO_REPOSITION, 0, 0, -1,
                                 M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, 0, lat, lon, 4.0)
        ack = gcs.wait(lambda: next((a for a in gcs.acks[n_acks:] if a.command == M.MAV_CMD_DO_REPOSITION), None),
                       "DO_REPOSITION ACK")
        assert ack.result == M.MAV_RESULT_ACCEPTED, gcs.texts[-3:]
        gcs.wait(lambda: math.dist(gcs.pos(), (3.0, 2.0, -4.0)) < 0.2, "reposition 3 m N, 2 m E, 4 m up")
        lat, lon = _global_of(gcs, -1.0, 0.0)
        gcs.mav.set_position_target_global_int_send(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, DRONEKIT_POS_MASK,
                                                    lat, lon, 2.5, 0, 0, 0, 0, 0, 0, 0, 0)
        gcs.wait(lambda: math.dist(gcs.pos(), (-1.0, 0.0, -2.5)) < 0.2, "global target 1 m S, 2.5 m up")
        assert _rejected(gcs) == 0, gcs.texts[-3:]
    finally:
        gcs.close()


async def _mavsdk_goto(base_port: int):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.telemetry import FlightMode

    from contracts.frames import ned_offset_to_geodetic

    async def until(probe, what, timeout=40.0):
        deadline = asyncio.get_running_loop().time() + timeout
        while asyncio.get_running_loop().time() < deadline:
            try:
                if await probe():
                    return
            except Exception:   # telemetry not there yet
                pass
            await asyncio.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}")

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{base_port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action = TelemetryAsync(system), ActionAsync(system)

        async def near(n, e, d, tol=0.2):
            p = (await tel.position_velocity_ned()).position
            return math.dist((p.north_m, p.east_m, p.down_m), (n, e, d)) < tol

        async def armable():
            return (await tel.health()).is_armable

        await until(armable, "health.is_armable")
        home = await tel.home()
        await action.set_takeoff_altitude(3.0)
        await action.arm()
        await action.takeoff()
        await until(lambda: near(0.0, 0.0, -3.0), "takeoff to 3 m")
        lat, lon, _ = ned_offset_to_geodetic(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m,
                                             (4.0, -2.0, 0.0))
        # Action.goto_location: DO_REPOSITION (COMMAND_INT, AMSL altitude, change-mode flag)
        await action.goto_location(float(lat), float(lon), home.absolute_altitude_m + 5.0, 0.0)

        async def in_hold():
            return await tel.flight_mode() == FlightMode.HOLD
        await until(in_hold, "AUTO.LOITER (HOLD)")
        await until(lambda: near(4.0, -2.0, -5.0), "reposition 4 m N, 2 m W, 5 m up")


def test_mavsdk_goto_location_px4(sim_vehicle):
    """PX4: DO_REPOSITION switches to AUTO.LOITER (Commander.cpp) and the navigator flies there."""
    pytest.importorskip("mavsdk.asyncio")
    sim = sim_vehicle(persona="px4", speedup=5.0)
    asyncio.run(asyncio.wait_for(_mavsdk_goto(sim.base_port), timeout=150))
