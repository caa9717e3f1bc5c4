"""The mission store, protocol and flight in process (sim_vehicle/mission.py, mission_flight.py):
what the client flows over UDP (tests/integration/test_mission_protocol.py) do not reach - uploads
while flying, clearing, the current item, RTL items, the end of a mission, refused input."""
import math
import os
import sys

import pytest
from pymavlink.dialects.v20 import common as mav

sys.path.insert(0, os.path.dirname(__file__))
from test_autopilot import Rig  # noqa: E402

from sim_vehicle.personas import Mode  # noqa: E402

REL = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
TAKEOFF, WAYPOINT, LAND, RTL = (mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LAND,
                                mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)


def item(rig, seq, cmd, north=0.0, east=0.0, alt=5.0, params=(0, 0, 0, 0), frame=REL):
    lat0, lon0, _ = rig.ap.vehicle_home_lla[0]
    lat = lat0 + north / 111_320.0
    lon = lon0 + east / (111_320.0 * math.cos(math.radians(lat0)))
    return mav.MAVLink_mission_item_int_message(1, 1, seq, frame, cmd, 0, 1, *params, int(round(lat * 1e7)),
                                                int(round(lon * 1e7)), alt, 0)


def mission(rig, *specs):
    """Items (cmd, north, east, alt[, params]) with ArduPilot's home placeholder first."""
    specs = ([(WAYPOINT, 0, 0, 0)] if rig.ap.persona.mission.home_item else []) + list(specs)
    return [item(rig, s, *spec) for s, spec in enumerate(specs)]


def upload(rig, items, src=255):
    """Answer the vehicle's requests until its MISSION_ACK; returns the ACK type."""
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_count_message(1, 1, len(items), 0), src=src)
    for _ in range(len(items) + 1):
        got = [m for _, m in rig.out if m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK")]
        rig.out.clear()
        if not got:
            return None
        if got[-1].get_type() == "MISSION_ACK":
            return got[-1].type
        rig.feed(items[got[-1].seq], src=src)
    raise AssertionError("upload did not end")


def acks(rig):
    return [m.type for _, m in rig.out if m.get_type() == "MISSION_ACK"]


def reached(rig):
    return [m.seq for _, m in rig.out if m.get_type() == "MISSION_ITEM_REACHED"]


def start(rig):
    """PX4: AUTO.MISSION and arm; ArduCopter: GUIDED, arm, MISSION_START."""
    if rig.ap.persona.name == "px4":
        assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4) == mav.MAV_RESULT_ACCEPTED
        assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    else:
        assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert rig.cmd(mav.MAV_CMD_MISSION_START, 0, 0) == mav.MAV_RESULT_ACCEPTED
    rig.out.clear()


def first(rig):
    return 1 if rig.ap.persona.mission.home_item else 0


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_vehicles_without_a_mission_cost_the_mission_flight_nothing(persona, monkeypatch):
    rig = Rig(persona)
    calls = []
    monkeypatch.setattr(rig.ap.flight, "tick", lambda *a: calls.append(a))
    if persona == "px4":
        rig.takeoff(3.0)
    rig.run(2.0)
    assert calls == [] and not rig.ap.missions.transfers


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_mission_mode_needs_a_mission(persona):
    rig = Rig(persona)
    expect = mav.MAV_RESULT_TEMPORARILY_REJECTED if persona == "px4" else mav.MAV_RESULT_FAILED
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, *((4, 4) if persona == "px4" else (3,))) == expect
    assert rig.cmd(mav.MAV_CMD_MISSION_START, 0, 0) != mav.MAV_RESULT_ACCEPTED
    assert rig.ap.mode[0] != Mode.MISSION and not rig.ap.armed[0]


def test_ardupilot_auto_from_the_ground_needs_a_takeoff_first():
    rig = Rig("ardupilot")
    assert upload(rig, mission(rig, (WAYPOINT, 5, 0, 5))) == mav.MAV_MISSION_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_MISSION_START, 0, 0) == mav.MAV_RESULT_FAILED
    assert "Auto: Missing Takeoff Cmd" in rig.texts()


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_end_of_mission_without_a_landing(persona):
    """PX4 holds the last waypoint in AUTO.LOITER; ArduCopter stays in AUTO, its mission COMPLETE."""
    rig = Rig(persona)
    assert upload(rig, mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 6, 0, 4))) == mav.MAV_MISSION_ACCEPTED
    start(rig)
    rig.run_until(lambda: len(reached(rig)) == 2, 40.0)
    rig.run(3.0)
    assert reached(rig) == [first(rig), first(rig) + 1]
    assert math.dist(rig.pos, (6.0, 0.0, -4.0)) < 0.5
    assert rig.ap.mode_name(0) == ("AUTO.LOITER" if persona == "px4" else "AUTO")
    if persona == "ardupilot":
        assert rig.ap.missions.current_message(0).mission_state == mav.MISSION_STATE_COMPLETE
        # MISSION_START flies a finished mission again from its first item
        rig.out.clear()
        assert rig.cmd(mav.MAV_CMD_MISSION_START, 0, 0) == mav.MAV_RESULT_ACCEPTED
        assert rig.ap.missions.current[0] == 1


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_upload_while_flying(persona):
    """PX4 flies a new mission from its first item at once; ArduCopter finishes the item it is
    flying, then goes on with the new list."""
    rig = Rig(persona)
    assert upload(rig, mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 20, 0, 4), (WAYPOINT, 20, 5, 4))) == 0
    start(rig)
    rig.run_until(lambda: rig.ap.missions.current[0] == first(rig) + 1 and rig.pos[0] > 2.0, 30.0)
    new = mission(rig, (WAYPOINT, 0, 0, 4), (WAYPOINT, 0, -6, 5), (LAND, 0, -6, 0))
    assert upload(rig, new) == mav.MAV_MISSION_ACCEPTED
    rig.run(0.2)
    assert (rig.ap.goal[0][0] > 15.0) == (persona == "ardupilot"), rig.ap.goal[0]   # still bound 20 m north?
    rig.run_until(lambda: not rig.ap.armed[0], 90.0)
    assert math.hypot(rig.pos[0], rig.pos[1] + 6.0) < 1.0, rig.pos
    if persona == "ardupilot":
        assert reached(rig)[0] == 2       # the old item 2 (20 m north), flown to its end


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_clear_while_flying(persona):
    rig = Rig(persona)
    assert upload(rig, mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 15, 0, 4))) == 0
    start(rig)
    rig.run_until(lambda: rig.ap.missions.current[0] == first(rig) + 1, 30.0)
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_clear_all_message(1, 1, 0))
    if persona == "ardupilot":   # AP_Mission::clear refuses the mission it is flying
        assert acks(rig) == [mav.MAV_MISSION_ERROR] and len(rig.ap.missions.mission(0)) == 3
    else:
        assert acks(rig) == [mav.MAV_MISSION_ACCEPTED]
        rig.run(0.5)
        assert rig.ap.mode_name(0) == "AUTO.LOITER" and rig.ap.missions.mission(0) == []


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_set_current_while_flying(persona):
    rig = Rig(persona)
    assert upload(rig, mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 15, 0, 4), (WAYPOINT, 0, 8, 4),
                               (LAND, 0, 8, 0))) == 0
    start(rig)
    rig.run_until(lambda: rig.ap.missions.current[0] == first(rig) + 1, 30.0)
    skip_to = first(rig) + 2
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_set_current_message(1, 1, 40))     # not in the mission: ignored
    assert rig.ap.missions.current[0] == first(rig) + 1 and acks(rig) == []
    rig.feed(mav.MAVLink_mission_set_current_message(1, 1, skip_to))
    assert [m.seq for _, m in rig.out if m.get_type() == "MISSION_CURRENT"] == [skip_to]
    rig.run_until(lambda: not rig.ap.armed[0], 60.0)
    assert first(rig) + 1 not in reached(rig)
    assert math.hypot(rig.pos[0], rig.pos[1] - 8.0) < 1.0
    expect = mav.MAV_RESULT_ACCEPTED if persona == "ardupilot" else mav.MAV_RESULT_UNSUPPORTED
    assert rig.cmd(mav.MAV_CMD_DO_SET_MISSION_CURRENT, first(rig)) == expect
    if persona == "ardupilot":
        assert rig.cmd(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 40) == mav.MAV_RESULT_DENIED


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_return_to_launch_item(persona):
    """PX4 hands a mission RTL to AUTO.RTL; ArduCopter flies it in AUTO. Both land at home."""
    rtl_alt = ("RTL_RETURN_ALT", 6.0) if persona == "px4" else ("RTL_ALT", 600.0)
    rig = Rig(persona, params=(rtl_alt,))
    rtl = (RTL, 0, 0, 0, (0, 0, 0, 0), mav.MAV_FRAME_MISSION)
    assert upload(rig, mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 8, 4, 4), rtl)) == 0
    start(rig)
    rig.run_until(lambda: rig.ap.mode[0] == Mode.RTL or rig.ap.flight.returning[0], 40.0)
    assert rig.ap.mode_name(0) == ("AUTO.RTL" if persona == "px4" else "AUTO")
    rig.run_until(lambda: not rig.ap.armed[0], 90.0)
    assert math.hypot(rig.pos[0], rig.pos[1]) < 0.5 and rig.ap.landed[0]


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_refused_items_are_answered_and_counted(persona):
    rig = Rig(persona, gcs_sysid=255)
    good = mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 5, 0, 4))
    assert upload(rig, good) == mav.MAV_MISSION_ACCEPTED
    refused = rig.ap.missions.refused[0]
    bad_lat = mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 5, 0, 4))
    bad_lat[-1].x = 2_000_000_000
    assert upload(rig, bad_lat) == mav.MAV_MISSION_INVALID_PARAM5_X
    bad_param = mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 5, 0, 4, (math.inf, 0, 0, 0)))
    assert upload(rig, bad_param) == mav.MAV_MISSION_ERROR
    local = mission(rig, (TAKEOFF, 0, 0, 4), (WAYPOINT, 5, 0, 4, (0, 0, 0, 0), mav.MAV_FRAME_LOCAL_NED))
    assert upload(rig, local) == mav.MAV_MISSION_UNSUPPORTED_FRAME
    assert upload(rig, mission(rig, (31010, 0, 0, 4))) == mav.MAV_MISSION_UNSUPPORTED
    assert upload(rig, good, src=77) is None            # not the controlling ground station: dropped
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_item_int_message(1, 1, 0, REL, WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0, 5, 0))
    assert acks(rig) == [mav.MAV_MISSION_ERROR]         # an item outside any upload
    assert rig.ap.missions.refused[0] >= refused + 6
    # a failed upload: PX4 keeps the old mission whole; ArduPilot truncates it to the new count and
    # writes over it up to the failure (the last, one item long, left it takeoff only)
    stored = rig.ap.missions.mission(0)
    assert [it.command for it in stored][first(rig):] == ([TAKEOFF, WAYPOINT] if persona == "px4" else [TAKEOFF])


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_other_mission_types(persona):
    rig = Rig(persona)
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_request_list_message(1, 1, mav.MAV_MISSION_TYPE_ALL))
    if persona == "px4":
        assert [m.count for _, m in rig.out if m.get_type() == "MISSION_COUNT"] == [0]
    else:
        assert acks(rig) == [mav.MAV_MISSION_UNSUPPORTED]
    fence = [mav.MAVLink_mission_item_int_message(1, 1, s, mav.MAV_FRAME_GLOBAL_INT,
                                                  mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1, 3, 0, 0, 0,
                                                  473977420 + 100 * s, 85455940 + 100 * (s % 2), 0, 1)
             for s in range(3)]
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_count_message(1, 1, 3, mav.MAV_MISSION_TYPE_FENCE))
    for _ in range(3):
        req = [m for _, m in rig.out if m.get_type().startswith("MISSION_REQUEST")][-1]
        rig.out.clear()
        rig.feed(fence[req.seq])
    assert acks(rig) == [mav.MAV_MISSION_ACCEPTED]
    assert [it.x for it in rig.ap.missions.lists[0][mav.MAV_MISSION_TYPE_FENCE]] == [f.x for f in fence]
    assert len(rig.ap.missions.mission(0)) == first(rig)      # the mission list untouched
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_count_message(1, 1, 800, 0))
    assert acks(rig) == ([mav.MAV_MISSION_NO_SPACE] if persona == "ardupilot" else [])


def test_ardupilot_upload_timeout_in_vehicle_time():
    """Re-requested every second, cancelled after 8 s without an item (MissionItemProtocol.cpp)."""
    rig = Rig("ardupilot")
    rig.feed(mav.MAVLink_mission_count_message(1, 1, 3, 0))
    rig.out.clear()
    rig.run(7.5)
    assert len([m for _, m in rig.out if m.get_type() == "MISSION_REQUEST"]) == 7 and acks(rig) == []
    rig.run(1.0)
    assert acks(rig) == [mav.MAV_MISSION_OPERATION_CANCELLED] and not rig.ap.missions.transfers
