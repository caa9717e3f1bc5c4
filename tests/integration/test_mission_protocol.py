"""The mission protocol of sim-vehicle with the clients users fly missions with: pymavlink (as
QGroundControl / MAVProxy run it) on both personas, MAVSDK's mission plugin on the PX4 persona.
The pymavlink flows are tests/missionflows.py's, also run against the real SITL
(tests/sitl/test_mission_sitl.py). Waits are on vehicle telemetry."""
import asyncio
import math

import pytest

import asyncwait

import missionflows

pytestmark = pytest.mark.slow
PERSONAS = ("px4", "ardupilot")


def _gcs(sim_vehicle, persona, speedup=5.0, extra=()):
    sim = sim_vehicle(persona=persona, speedup=speedup, extra=extra)
    return missionflows.connect(f"udpin:127.0.0.1:{sim.base_port}", persona)


@pytest.mark.parametrize("persona", PERSONAS)
def test_upload_download_round_trip_and_clear(sim_vehicle, persona):
    gcs = _gcs(sim_vehicle, persona)
    try:
        # QGroundControl downloads on connect: ArduPilot has home, PX4 nothing
        assert len(missionflows.download(gcs)) == (1 if persona == "ardupilot" else 0)
        missionflows.round_trip(gcs, persona)
        missionflows.clear(gcs, persona)
    finally:
        gcs.close()


@pytest.mark.parametrize("persona", PERSONAS)
def test_partial_and_duplicate_requests(sim_vehicle, persona):
    gcs = _gcs(sim_vehicle, persona, speedup=2.0)
    try:
        missionflows.partial_and_duplicate(gcs, persona)
    finally:
        gcs.close()


@pytest.mark.parametrize("persona", PERSONAS)
def test_fly_takeoff_two_waypoints_land(sim_vehicle, persona):
    gcs = _gcs(sim_vehicle, persona)
    try:
        out = missionflows.fly(gcs, persona)
        # the hold at the first waypoint (param1 1 s) is flown: reached after it
        assert out["disarmed_s"] < 60.0, out
    finally:
        gcs.close()


# ------------------------------------------------------------------ MAVSDK mission plugin, PX4 --
mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.mission import MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState  # noqa: E402

NAN = math.nan
WAIT_S = 60.0


async def _until(probe, what, timeout=WAIT_S):
    return await asyncwait.wait_until(probe, what, timeout)


def _item(lat, lon, alt, action=MissionItem.VehicleAction.NONE, hold=NAN, radius=NAN):
    return MissionItem(lat, lon, alt, NAN, False, NAN, NAN, MissionItem.CameraAction.NONE, hold, NAN, radius, NAN,
                       NAN, action)


async def mavsdk_mission(url: str):
    """MAVSDK's mission flow: upload a plan (takeoff, two waypoints, land), download it back,
    arm, start: progress goes through every item, the vehicle lands at the land item and disarms."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(url)
        system = await sdk.first_autopilot(timeout_s=60.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action, mission, param = TelemetryAsync(system), ActionAsync(system), MissionAsync(system), ParamAsync(system)
        pos = await _until(lambda: _finite_position(tel), "a position (PX4 SITL's is NaN at first)", timeout=90.0)
        lat0, lon0 = pos.latitude_deg, pos.longitude_deg
        dlat, dlon = 10.0 / missionflows.EARTH_M_PER_DEG, 8.0 / (missionflows.EARTH_M_PER_DEG * math.cos(math.radians(lat0)))
        items = [_item(lat0, lon0, 5.0, MissionItem.VehicleAction.TAKEOFF),
                 _item(lat0 + dlat, lon0, 5.0, hold=1.0, radius=1.0),
                 _item(lat0 + dlat, lon0 + dlon, 6.0, radius=1.0),
                 _item(lat0 + dlat, lon0 + dlon, 0.0, MissionItem.VehicleAction.LAND)]
        await mission.set_return_to_launch_after_mission(False)
        await mission.upload_mission(MissionPlan(items))
        back = (await mission.download_mission()).mission_items
        assert len(back) == len(items)
        for a, b in zip(items, back):
            assert b.vehicle_action == a.vehicle_action
            assert abs(b.latitude_deg - a.latitude_deg) < 1e-6 and abs(b.longitude_deg - a.longitude_deg) < 1e-6
            assert abs(b.relative_altitude_m - a.relative_altitude_m) < 1e-3
        assert (await param.get_param_float("NAV_ACC_RAD")) > 0
        await _until(lambda: _armable(tel), "health.is_armable", timeout=120.0)
        await action.arm()
        await mission.start_mission()
        await _until(lambda: _mode_is(tel, FlightMode.MISSION), "MISSION flight mode")
        seen = set()

        async def at_land_item():
            p = await mission.mission_progress()
            seen.add(p.current)
            return p.total == len(items) and p.current >= len(items) - 1
        await _until(at_land_item, "mission progress at the land item", timeout=120.0)
        assert {1, 2, 3} <= seen, seen        # it went through the waypoints, not straight to the end
        await _until(lambda: _not(tel.armed), "disarmed after the land item", timeout=120.0)
        assert await tel.landed_state() == LandedState.ON_GROUND
        # (is_mission_finished needs the land item's MISSION_ITEM_REACHED, which PX4 SITL sends at
        # touchdown: MAVSDK saw it in two of four runs there, so it is not asserted)
        p = await tel.position()
        north = (p.latitude_deg - lat0) * missionflows.EARTH_M_PER_DEG
        assert abs(north - 10.0) < 2.0 and p.relative_altitude_m < 1.0


async def _finite_position(tel):
    p = await tel.position()
    return p if math.isfinite(p.latitude_deg) and math.isfinite(p.longitude_deg) else None


async def _armable(tel):
    return (await tel.health()).is_armable


async def _mode_is(tel, mode):
    return await tel.flight_mode() == mode


async def _not(probe):
    return not await probe()


def test_mavsdk_mission_px4_persona(sim_vehicle):
    sim = sim_vehicle(count=1, persona="px4", speedup=4.0)
    asyncio.run(asyncio.wait_for(mavsdk_mission(f"udpin://127.0.0.1:{sim.base_port}"), timeout=240))
