"""mission/app/live.py's flight report pieces that need no vehicles: setpoint timing from a tlog."""
from pymavlink.dialects.v20 import common as mavlink

from bridge.tlog import GCS_COMPID, GCS_SYSID, TlogWriter
from mission.app.live import setpoint_timing
from mission.app.replay import FlightMeta


def _frame(msg, sysid: int, compid: int) -> bytes:
    return msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid))


def test_setpoint_gaps_are_measured_on_the_vehicle_clock_not_wall_x_speedup(tmp_path):
    """A vehicle asked for speedup 4 that ran at 2x (a loaded host): 20 setpoints 0.1 s of wall
    apart, one stall of 0.5 s wall. On its clock the gaps are 0.2 s and 1.0 s; wall x the requested
    4 would say 2.0 s. Setpoints before the mission's t0 or after its end are not counted."""
    path = tmp_path / "flight.tlog"
    t0_boot = 10.0
    with TlogWriter(path) as tlog:
        wall = 1000.0
        for k in range(22):
            wall += 0.5 if k == 10 else 0.1
            boot_ms = round((t0_boot - 0.2 + 2.0 * (wall - 1000.1)) * 1000)   # the vehicle clock: 2x wall
            pos = mavlink.MAVLink_local_position_ned_message(boot_ms, 0, 0, -5, 0, 0, 0)
            tlog.write(_frame(pos, 1, 1), t_wall=wall)
            sp = mavlink.MAVLink_set_position_target_local_ned_message(boot_ms, 1, 1, 1, 0x0FF8, 0, 0, -5,
                                                                      0, 0, 0, 0, 0, 0, 0, 0)
            tlog.write(_frame(sp, GCS_SYSID, GCS_COMPID), t_wall=wall + 0.001)
    meta = FlightMeta(config="x.yaml", overrides={}, sysids=[1], origins_enu=[[0, 0, 0]], t0_boot_s=[t0_boot],
                      rate_hz=50.0, offsets=[[0, 0, 0]])
    timing = setpoint_timing(path, meta, t_end_s=4.7)["1"]
    assert timing["setpoints_sent"] == 20     # the first (t = -0.2 s) and the last (t = 4.8 s) are out
    assert abs(timing["max_gap_s_vehicle"] - 1.0) < 1e-3
    assert abs(timing["max_gap_s_wall"] - 0.5) < 1e-6
