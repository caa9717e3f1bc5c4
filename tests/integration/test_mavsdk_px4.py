"""MAVSDK 4.x (native binding) flies the PX4 persona of sim-vehicle over loopback UDP.

Waits are on telemetry conditions with wall-clock timeouts only as a safety net; nothing
assumes sim time equals wall time.
"""
import asyncio
import math

import pytest

import asyncwait

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState  # noqa: E402

pytestmark = pytest.mark.slow
WAIT_S = 40.0


async def wait_until(probe, what: str, timeout: float = WAIT_S):
    return await asyncwait.wait_until(probe, what, timeout)


async def fly(base_port: int):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{base_port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        async def pv():
            return await tel.position_velocity_ned()

        async def near(n, e, d, tol=0.3):
            p = (await pv()).position
            return math.dist((p.north_m, p.east_m, p.down_m), (n, e, d)) < tol

        async def mode_is(mode):
            return await tel.flight_mode() == mode

        await wait_until(lambda: _health_armable(tel), "health.is_armable")
        await action.set_takeoff_altitude(5.0)
        assert abs(await action.get_takeoff_altitude() - 5.0) < 1e-3

        await action.arm()
        await wait_until(tel.armed, "armed")
        await action.takeoff()
        await wait_until(lambda: near(0.0, 0.0, -5.0), "takeoff to 5 m")
        await wait_until(lambda: mode_is(FlightMode.HOLD), "HOLD after takeoff")
        await wait_until(lambda: _landed_state_is(tel, LandedState.IN_AIR), "landed state IN_AIR")

        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -5.0, 0.0))
        # the simulator wants a stream (>= 2 Hz) before OFFBOARD, stricter than PX4's single recent
        # setpoint; MAVSDK resends on its own wall-clock 20 Hz timer, so give it a few periods
        await asyncio.sleep(0.3)
        await offboard.start()
        await wait_until(lambda: mode_is(FlightMode.OFFBOARD), "OFFBOARD")
        await offboard.set_position_ned(PositionNedYaw(4.0, 0.0, -5.0, 0.0))
        await wait_until(lambda: near(4.0, 0.0, -5.0, tol=0.2), "position setpoint 4 m north")

        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 2.0, 0.0, 0.0))

        async def moving_east():
            s = await pv()
            return s.position.east_m > 3.0 and abs(s.velocity.east_m_s - 2.0) < 0.3
        await wait_until(moving_east, "velocity setpoint 2 m/s east")

        await offboard.stop()
        await wait_until(lambda: mode_is(FlightMode.HOLD), "HOLD after offboard stop")
        held = (await pv()).position

        async def stopped():
            return abs((await pv()).velocity.east_m_s) < 0.1
        await wait_until(stopped, "hold stops the vehicle")
        p = (await pv()).position
        assert abs(p.down_m - held.down_m) < 0.5, "altitude kept in hold"

        await action.land()

        async def disarmed():
            return not await tel.armed()
        await wait_until(disarmed, "auto-disarm after landing")
        await wait_until(lambda: _landed_state_is(tel, LandedState.ON_GROUND), "landed state ON_GROUND")
        assert abs((await pv()).position.down_m) < 0.05


async def _landed_state_is(tel, state):
    return await tel.landed_state() == state


async def _health_armable(tel):
    return (await tel.health()).is_armable


def test_mavsdk_flies_px4_persona(sim_vehicle):
    sim = sim_vehicle(count=1, persona="px4", speedup=5.0)
    asyncio.run(asyncio.wait_for(fly(sim.base_port), timeout=150))


async def params(base_port: int):
    """MAVSDK's parameter client agrees with the PX4 bytewise int encoding, and a set sticks."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{base_port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None
        param = ParamAsync(system)
        assert await param.get_param_int("MAV_SYS_ID") == 1
        assert await param.get_param_int("GF_ACTION") == 2
        await param.set_param_int("COM_OBL_RC_ACT", 4)
        assert await param.get_param_int("COM_OBL_RC_ACT") == 4
        await param.set_param_float("MPC_XY_VEL_MAX", 3.5)
        assert abs(await param.get_param_float("MPC_XY_VEL_MAX") - 3.5) < 1e-6
        names = {p.name for p in (await param.get_all_params()).int_params}
        assert {"COM_OBL_RC_ACT", "GF_ACTION", "MAV_SYS_ID"} <= names


def test_mavsdk_params_bytewise(sim_vehicle):
    sim = sim_vehicle(count=1, persona="px4", speedup=2.0)
    asyncio.run(asyncio.wait_for(params(sim.base_port), timeout=60))
