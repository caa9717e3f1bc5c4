"""pymavlink flies the ArduPilot persona in GUIDED over loopback UDP; times are vehicle times."""
import math

import numpy as np
import pytest
from pymavlink import mavutil
from simproc import MavClient

from contracts.frames import geodetic_to_ned_offset, ned_to_enu

pytestmark = pytest.mark.slow
M = mavutil.mavlink
POS_MASK, VEL_MASK, POS_VEL_MASK = 3576, 3527, 3520
POS_ACC_MASK = 3128   # position + acceleration without velocity: ArduPilot does not take it
GUIDED, LAND = 4, 9


def _connect(sim) -> MavClient:
    gcs = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
    gcs.wait(lambda: gcs.latest.get("HEARTBEAT") and gcs.latest.get("LOCAL_POSITION_NED"), "heartbeat + position")
    return gcs


def _takeoff(gcs: MavClient, alt: float):
    gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, expect=M.MAV_RESULT_ACCEPTED)
    gcs.wait(lambda: gcs.latest["HEARTBEAT"].custom_mode == GUIDED, "GUIDED in heartbeat")
    gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
    gcs.wait(gcs.armed, "armed")
    gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt, expect=M.MAV_RESULT_ACCEPTED)
    gcs.wait(lambda: abs(gcs.pos()[2] + alt) < 0.2 and abs(gcs.vel()[2]) < 0.2, f"takeoff to {alt} m")


def test_guided_flight(sim_vehicle):
    sim = sim_vehicle(persona="ardupilot", speedup=8.0)
    gcs = _connect(sim)
    try:
        assert gcs.latest["HEARTBEAT"].autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert gcs.latest["HEARTBEAT"].type == M.MAV_TYPE_QUADROTOR
        # GUIDED setpoints before takeoff are not flown: ArduPilot needs NAV_TAKEOFF first
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, expect=M.MAV_RESULT_ACCEPTED)
        gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        gcs.set_target(POS_MASK, pos=(0.0, 0.0, -3.0))
        gcs.wait_sim(1.0)
        assert gcs.pos()[2] > -0.05, "flew a GUIDED target without NAV_TAKEOFF"
        gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 5.0, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(lambda: abs(gcs.pos()[2] + 5.0) < 0.2 and abs(gcs.vel()[2]) < 0.2, "takeoff to 5 m")

        # position target (3576), sent once: reached and held past GUID_TIMEOUT
        gcs.set_target(POS_MASK, pos=(3.0, 2.0, -5.0))
        gcs.wait(lambda: math.dist(gcs.pos(), (3.0, 2.0, -5.0)) < 0.2, "position target")
        gcs.wait_sim(4.0)
        assert math.dist(gcs.pos(), (3.0, 2.0, -5.0)) < 0.2, "position target not held"

        # velocity target (3527), sent once: flies it, then stops after GUID_TIMEOUT (3 s)
        t0 = gcs.t
        gcs.set_target(VEL_MASK, vel=(1.5, 0.0, 0.0))
        gcs.wait(lambda: abs(gcs.vel()[0] - 1.5) < 0.15, "velocity target")
        moving_at = gcs.t
        gcs.wait(lambda: gcs.t > moving_at and math.hypot(*gcs.vel()[:2]) < 0.1 and gcs.t - t0 > 3.0,
                 "stop after GUID_TIMEOUT")
        stop_t = gcs.t - t0
        assert 3.0 < stop_t < 5.5, f"velocity target stopped after {stop_t:.2f} s, GUID_TIMEOUT is 3 s"
        assert gcs.pos()[0] > 3.0 + 1.5 * 2.5, "did not fly the velocity target for ~3 s"

        # position + velocity feed-forward (3520)
        gcs.set_target(POS_VEL_MASK, pos=(8.0, 2.0, -4.0), vel=(0.0, 0.0, 0.0))
        gcs.wait(lambda: math.dist(gcs.pos(), (8.0, 2.0, -4.0)) < 0.2, "position+velocity target")

        # unsupported type_mask: ignored with a STATUSTEXT, the vehicle keeps its target
        here = gcs.pos()
        n_texts = len(gcs.texts)
        gcs.set_target(POS_ACC_MASK, pos=(0.0, 0.0, -10.0), acc=(1.0, 0.0, 0.0))
        gcs.wait(lambda: any("type_mask" in t for t in gcs.texts[n_texts:]), "STATUSTEXT for the unsupported mask")
        gcs.wait_sim(1.0)
        assert math.dist(gcs.pos(), here) < 0.2

        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(lambda: not gcs.armed(), "disarm after LAND")
        assert abs(gcs.pos()[2]) < 0.05
        assert gcs.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    finally:
        gcs.close()


def _param(gcs: MavClient, name: str):
    gcs.mav.param_request_read_send(1, 1, name.encode(), -1)
    m = gcs.wait(lambda: (pv := gcs.latest.get("PARAM_VALUE")) and pv.param_id == name and pv, f"PARAM_VALUE {name}")
    del gcs.latest["PARAM_VALUE"]
    return m


def test_param_changes_behaviour(sim_vehicle):
    sim = sim_vehicle(persona="ardupilot", speedup=8.0)
    gcs = _connect(sim)
    try:
        angle = _param(gcs, "ANGLE_MAX")
        assert angle.param_type == M.MAV_PARAM_TYPE_INT32 and angle.param_value == 2000.0   # C cast, not bytewise
        assert _param(gcs, "WPNAV_SPEED").param_value == 1000.0

        gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", 150.0, M.MAV_PARAM_TYPE_REAL32)
        gcs.wait(lambda: (pv := gcs.latest.get("PARAM_VALUE")) and pv.param_id == "WPNAV_SPEED"
                 and pv.param_value == 150.0, "PARAM_VALUE echo of the new WPNAV_SPEED")
        # out of range: refused, value unchanged, STATUSTEXT names the parameter
        gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", 1e6, M.MAV_PARAM_TYPE_REAL32)
        gcs.wait(lambda: any("WPNAV_SPEED" in t for t in gcs.texts), "STATUSTEXT for the bad value")
        assert _param(gcs, "WPNAV_SPEED").param_value == 150.0

        _takeoff(gcs, 3.0)
        gcs.set_target(VEL_MASK, vel=(5.0, 0.0, 0.0))
        top = 0.0
        t_end = gcs.t + 2.5
        while gcs.t < t_end:
            gcs.pump(0.02)
            top = max(top, math.hypot(*gcs.vel()[:2]))
        assert 1.2 < top < 1.6, f"top speed {top:.2f} m/s with WPNAV_SPEED 150 cm/s"
    finally:
        gcs.close()


def test_three_vehicles_in_one_process_ports_sysids_and_global_position(sim_vehicle):
    spawns = [(0.0, 0.0, 0.0), (10.0, -4.0, 0.0), (-3.0, 6.0, 0.0)]
    home = (47.0, 8.0, 500.0)
    extra = ["--home", ",".join(map(str, home))]
    for s in spawns:
        extra += ["--spawn", ",".join(map(str, s))]
    sim = sim_vehicle(count=3, persona="ardupilot", speedup=4.0, extra=extra)
    for i, spawn in enumerate(spawns):
        gcs = MavClient(f"udpin:127.0.0.1:{sim.send_port(i)}")
        try:
            gcs.wait(lambda: gcs.latest.get("GLOBAL_POSITION_INT") and gcs.latest.get("HOME_POSITION"), "positions")
            g = gcs.latest["GLOBAL_POSITION_INT"]
            assert g.get_srcSystem() == i + 1
            ned = geodetic_to_ned_offset(*home, np.array([g.lat / 1e7, g.lon / 1e7, g.alt / 1e3]))
            assert np.allclose(ned_to_enu(ned), spawn, atol=0.05)           # home + spawn + local (0, 0, 0)
            assert gcs.pos() == (0.0, 0.0, 0.0)                             # own local origin at its spawn
            h = gcs.latest["HOME_POSITION"]
            assert abs(h.latitude - g.lat) <= 1 and abs(h.longitude - g.lon) <= 1
        finally:
            gcs.close()
