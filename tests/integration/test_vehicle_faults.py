"""Vehicle faults from the simulator during `formation fly` of the pentagon, over loopback UDP:

- vehicle 3's battery runs low (PX4 SITL's SIM_BAT_DRAIN, 13 s to drain: below the 20 % failsafe
  about 8 s into the mission): it leaves the formation and lands;
- vehicle 4 loses a motor at mission t = 8 s (MAV_CMD_INJECT_FAILURE from a second ground station,
  PX4's `failure motor off`; SYS_FAILURE_EN = 1): it keeps talking while it falls, so only the
  failure detector (tilt past 60 deg, or sinking faster than any descent limit, for 0.3 s) can
  tell; it is dropped and told to land.

The three others reconfigure twice (a rigid edge set each time) and fly on without collision.
"""
import contextlib
import json
import time

import numpy as np
import pytest
from pymavlink import mavutil

from mission.app.replay import FlightMeta
from mission.config.load import load_scenario
from simproc import CONFIGS, formation_popen, latest_mission_time, mission_setpoint_gaps, spawn_args, start_sim

pytestmark = pytest.mark.slow

PENTAGON = CONFIGS / "pentagon.yaml"
SPEEDUP = 2.0
FAIL_AT_S = 8.0
LOW, BROKEN = 3, 4
DURATION_S = 14.0


def test_low_battery_and_motor_failure_leave_the_formation(tmp_path):
    scenario = load_scenario(PENTAGON)
    spawn = scenario.vehicles.spawn
    with contextlib.ExitStack() as stack:
        crew = stack.enter_context(start_sim(count=3, speedup=SPEEDUP, extra=spawn_args(spawn[:3]), fast_landing=True))
        low = stack.enter_context(start_sim(count=1, speedup=SPEEDUP, extra=(
            "--instance", LOW, *spawn_args(spawn[LOW:LOW + 1]), "--param", "SIM_BAT_DRAIN=13",
            "--param", "SIM_BAT_MIN_PCT=5"), fast_landing=True))
        broken = stack.enter_context(start_sim(count=1, speedup=SPEEDUP, extra=(
            "--instance", BROKEN, *spawn_args(spawn[BROKEN:BROKEN + 1]), "--param", "SYS_FAILURE_EN=1")))
        endpoints = []
        for sim, i in [(crew, 0), (crew, 1), (crew, 2), (low, 0), (broken, 0)]:
            endpoints += ["--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}"]
        # the mission is cut at 14 s: both faults are handled by 10 s, and that the survivors finish a
        # mission after losing vehicles is test_vehicle_loss's (a full flight costs 15 s more)
        fly = formation_popen("fly", PENTAGON, "--no-assemble", "--speedup", SPEEDUP, "--duration", DURATION_S,
                              *endpoints, "--out", tmp_path)
        stack.callback(lambda: fly.poll() is None and fly.kill())
        deadline = time.monotonic() + 90
        while (t_fail_lo := latest_mission_time(tmp_path, BROKEN + 1)) < FAIL_AT_S:
            assert fly.poll() is None, fly.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "the mission never reached t = 8 s"
            time.sleep(0.1)    # polling a file (read whole each time: not too often); wall time only paces it
        # a second ground station on the vehicle's listen port, as MAVSDK's Failure plugin would be;
        # the vehicle answers it (and starts streaming to it) once it hears the command
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{broken.listen_port(0)}", source_system=254,
                                         source_component=190)
        stack.callback(gcs.close)
        gcs.mav.command_long_send(BROKEN + 1, 1, mavutil.mavlink.MAV_CMD_INJECT_FAILURE, 0,
                                  mavutil.mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavutil.mavlink.FAILURE_TYPE_OFF,
                                  1, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED, ack
        after = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
        t0 = json.loads((tmp_path / "flight.json").read_text())["t0_boot_s"][BROKEN]
        t_fail_hi = after.time_boot_ms * 1e-3 - t0      # the injection happened between lo and hi
        assert t_fail_hi - t_fail_lo < 1.0, (t_fail_lo, t_fail_hi)
        out, _ = fly.communicate(timeout=180)
        assert fly.returncode == 3, out[-3000:]     # 3: the mission ended before the goal (cut short)
    report = json.loads((tmp_path / "report.json").read_text())
    dropped = {e["vehicle"]: e for e in report["events"] if e["event"] == "dropped"}
    assert sorted(dropped) == [LOW, BROKEN], report["events"]
    assert dropped[LOW]["detail"].startswith("battery low")
    # on the vehicles' own clocks (a process that ran faster than the crew's was re-anchored:
    # mission time is then behind its clock; the injection times above are on its clock)
    meta = FlightMeta.load(tmp_path / "flight.json")
    low_clock, broken_clock = meta.clock_map(LOW), meta.clock_map(BROKEN)
    own_low_s = float(low_clock.clock(dropped[LOW]["t"])) - low_clock.t0_s
    assert 4.0 <= own_low_s <= 12.0, own_low_s       # 10.4 s armed; armed 1-4 s before t = 0
    t_dropped = float(broken_clock.clock(dropped[BROKEN]["t"])) - broken_clock.t0_s   # on its clock
    assert dropped[BROKEN]["detail"].startswith("failure: ")       # tumbling or sinking: both seen
    # ~0.7 s to tumble past 60 deg (the sim unit test) or ~1.1 s to sink at 4.5 m/s, then 0.3 s,
    # judged at a coordinator cycle: 1.5 s on an idle machine. t_fail_lo is the newest telemetry in
    # the tlog before the injection, and both that record and the judging cycle come late by however
    # long the ground station stalled: the bound adds the largest setpoint gap the crew saw in its
    # own clock (tests/simproc.py), as test_vehicle_loss does.
    stall_s = max(g for s, g in mission_setpoint_gaps(tmp_path).items() if s <= 3)
    detection_s = t_dropped - t_fail_lo
    assert t_dropped - t_fail_hi > 0.5 and detection_s <= 1.5 + stall_s, (
        t_fail_lo, t_fail_hi, t_dropped, dropped[BROKEN], stall_s)
    # both were told to land (the retired event); the survivors flew on, never too close
    retired = {e["sysid"] for e in report["events"] if e["event"] == "retired"}
    assert retired == {LOW + 1, BROKEN + 1}
    assert report["min_separation_m"] >= scenario.limits.min_separation_m
    traj = np.load(tmp_path / "trajectory.npz")
    assert traj["t"][-1] >= DURATION_S - 0.1 and traj["active"][-1].tolist() == [True, True, True, False, False]
    assert np.all(traj["pos"][-1, :3, 0] > scenario.vehicles.spawn[:3, 0] + 5.0)   # on their way east (~11 m)
    segments = json.loads((tmp_path / "flight.json").read_text())["segments"]
    # a reconfiguration per cycle that dropped vehicles (both in one cycle: one, measured once at t = 9.08 s)
    drop_cycles = {e["t"] for e in dropped.values()}
    assert len(segments) >= 1 + len(drop_cycles) and not {LOW, BROKEN} & set(np.ravel(segments[-1]["edges"]).tolist())
    assert len(segments[-1]["edges"]) == 3                  # 3 survivors: 3n - 6 = 3, a rigid triangle
    # the low-battery vehicle landed and disarmed (the broken one fell; it is not asked to)
    low_events = [e["event"] for e in report["events"] if e.get("sysid") == LOW + 1]
    assert "landed" in low_events[low_events.index("retired"):] and "disarmed" in low_events
    print(f"battery low at t={dropped[LOW]['t']:.2f} s; motor off at t={t_fail_lo:.2f}..{t_fail_hi:.2f} s, dropped at "
          f"t={t_dropped:.2f} s of its clock (detection {detection_s:.2f} s)")
