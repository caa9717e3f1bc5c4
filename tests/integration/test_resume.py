"""A restarted coordinator takes over airborne vehicles (`formation fly --resume`), or lands them.

One set of three PX4-persona sim-vehicles (speedup 4, triangle.yaml's start slots) serves every
test, flown with triangle.yaml plus `failsafe: {coordinator_lost: hold}` (`formation fly` sets
COM_OBL_RC_ACT = 5 on each vehicle: hold after offboard loss, for a restart to take over); a pymavlink ground station
(MavClient, system id 250, on the vehicles' listen ports) watches them and, for the short tests,
puts them in the air itself (arm + NAV_TAKEOFF: AUTO.LOITER at MIS_TAKEOFF_ALT).

- resume: `formation fly --no-assemble` is SIGKILLed mid-climb; the vehicles fail safe into
  AUTO.LOITER and hover; `formation fly --resume` on the same endpoints switches each back to
  OFFBOARD without arming it, flies the mission from there, and lands them all.
- refused: with one vehicle on the ground, `--resume` flies no formation: it lands the airborne
  ones and exits 5, and the grounded one is never armed.
- land-only: `--land-only` lands every airborne vehicle; they end disarmed.
"""
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from bridge.autopilots.px4 import PX4Strategy
from bridge.tlog import direction_of, read_tlog
from simproc import MavClient, start_sim, watch_vehicles

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = str(REPO / "configs" / "triangle.yaml")
SPEEDUP = 4.0
SLOTS = ("0,4,0", "4,4,0", "4,0,0")      # triangle.yaml's vehicles.spawn (ENU)
KILL_ALT_M = 8.0                        # mid-climb to the target at 30 m
mav = mavutil.mavlink
PX4 = PX4Strategy()
OFFBOARD_MAIN = 6                       # PX4 custom main mode (DO_SET_MODE param2)


def mode_of(c: MavClient) -> str:
    hb = c.latest.get("HEARTBEAT")
    return "UNKNOWN" if hb is None else PX4.decode_mode(hb.base_mode, hb.custom_mode)


def alt_of(c: MavClient) -> float:
    return -c.latest["LOCAL_POSITION_NED"].z


def pump_until(clients, pred, what: str, wall_s: float = 60.0):
    end = time.monotonic() + wall_s
    while not pred():
        assert time.monotonic() < end, f"{what} not within {wall_s:g} s wall: modes {[mode_of(c) for c in clients]}, " \
                                       f"armed {[c.armed() for c in clients]}"
        for c in clients:
            c.pump(0.005)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    hold = tmp_path_factory.mktemp("config") / "triangle_hold.yaml"
    hold.write_text(Path(TRIANGLE).read_text() + "failsafe: {coordinator_lost: hold}\n")
    extra = [a for s in SLOTS for a in ("--spawn", s)]
    with start_sim(count=3, persona="px4", speedup=SPEEDUP, extra=extra, fast_landing=True) as proc, \
            watch_vehicles(proc, 3, need=("LOCAL_POSITION_NED", "HEARTBEAT", "EXTENDED_SYS_STATE")) as clients:
        endpoints = [a for i in range(3) for a in ("--endpoint", f"udpin:127.0.0.1:{proc.send_port(i)}")]
        yield clients, endpoints, hold


def formation(config: Path, *args: str, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mission.app.cli", "fly", "--no-plots", str(config), "--speedup", str(SPEEDUP),
                             *args, "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def finish(proc: subprocess.Popen, clients, wall_s: float = 90.0) -> str:
    """Wait for a formation process while the watchers keep reading (their sockets must not fill)."""
    end = time.monotonic() + wall_s
    while proc.poll() is None:
        if time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"formation did not finish within {wall_s:g} s: {proc.communicate()[0][-3000:]}")
        for c in clients:
            c.pump(0.01)
    return proc.communicate()[0]


def take_off(clients) -> None:
    """Arm and NAV_TAKEOFF (MIS_TAKEOFF_ALT) from the watcher: the vehicles end in AUTO.LOITER, no
    coordinator involved."""
    for c in clients:
        c.drain()   # unread since the last test: a full socket would drop the ACKs
    for c in clients:
        c.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0,
                  expect=mav.MAV_RESULT_ACCEPTED)     # POSCTL: a landed vehicle sits in AUTO.LAND
        c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=mav.MAV_RESULT_ACCEPTED)
        c.command(mav.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, math.nan, math.nan, math.nan, math.nan,
                  expect=mav.MAV_RESULT_ACCEPTED)
    pump_until(clients, lambda: all(mode_of(c) == "AUTO.LOITER" and alt_of(c) > 2.0 for c in clients),
               "take-off into AUTO.LOITER", 30.0)


def commands_sent(records) -> list:
    return [r for r in records if r.msg.get_type() == "COMMAND_LONG" and direction_of(r.msg) == "out"]


def test_resume_takes_over_hovering_vehicles_and_flies_the_mission(sim, tmp_path):
    clients, endpoints, config = sim
    wall0 = time.monotonic()
    first = formation(config, "--no-assemble", *endpoints, out=tmp_path / "lost")
    try:
        def climbing():
            assert first.poll() is None, first.stdout.read()[-3000:]
            return all(alt_of(c) > KILL_ALT_M for c in clients)
        pump_until(clients, climbing, f"the formation above {KILL_ALT_M:g} m", 60.0)
        assert all(mode_of(c) == "OFFBOARD" for c in clients)
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=10)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    wall_kill = time.monotonic()
    # coordinator_lost: hold - PX4's offboard-loss hold, hovering (until the battery runs out)
    pump_until(clients, lambda: all(mode_of(c) == "AUTO.LOITER" for c in clients), "the failsafe hold", 10.0)
    assert all(c.armed() and alt_of(c) > KILL_ALT_M - 1.0 for c in clients), [alt_of(c) for c in clients]
    assert all(c.latest["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_IN_AIR for c in clients)
    hold_alt = [round(alt_of(c), 2) for c in clients]

    wall_resume, epoch_resume = time.monotonic(), time.time()
    out = tmp_path / "resumed"
    resumed = formation(config, "--resume", *endpoints, out=out)
    output = finish(resumed, clients)
    wall_done = time.monotonic()
    assert resumed.returncode == 0, output[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["reached"]
    assert report["resumed"] and report["landing_error"] is None
    assert report["min_separation_m"] >= 1.0, report["min_separation_m"]
    pump_until(clients, lambda: not any(c.armed() for c in clients), "every vehicle disarmed", 10.0)

    # the resumed coordinator's tlog: it found each vehicle armed in AUTO.LOITER, switched it to
    # OFFBOARD itself, never armed anything, and each ended disarmed
    records = list(read_tlog(out / "flight.tlog", types={"COMMAND_LONG", "HEARTBEAT", "LOCAL_POSITION_NED",
                                                        "SET_POSITION_TARGET_LOCAL_NED"}))
    cmds = commands_sent(records)
    assert not [r for r in cmds if r.msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and r.msg.param1 == 1]
    assert not [r for r in cmds if r.msg.command == mav.MAV_CMD_NAV_TAKEOFF]
    takeover = {}
    for sysid in (1, 2, 3):
        hbs = [(r.t, PX4.decode_mode(r.msg.base_mode, r.msg.custom_mode),
                bool(r.msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED))
               for r in records if r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == sysid]
        assert hbs[0][1:] == ("AUTO.LOITER", True), hbs[:3]
        asked = [r.t for r in cmds if r.msg.target_system == sysid and r.msg.command == mav.MAV_CMD_DO_SET_MODE
                 and int(r.msg.param2) == OFFBOARD_MAIN]
        offboard = next(t for t, mode, armed in hbs if mode == "OFFBOARD" and armed)
        assert asked and asked[0] <= offboard
        assert hbs[-1][2] is False, hbs[-3:]
        # vehicle clock from the coordinator's first setpoint (its hold) to the OFFBOARD heartbeat
        clock, first_sp, at_offboard = math.nan, math.nan, math.nan
        for r in records:
            m = r.msg
            if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == sysid:
                clock = m.time_boot_ms * 1e-3
            elif m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == sysid and math.isnan(first_sp):
                first_sp = clock
            elif r.t == offboard and m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid:
                at_offboard = clock
        takeover[sysid] = {"wall_from_launch_s": round(offboard - epoch_resume, 2),
                           "vehicle_from_first_setpoint_s": round(at_offboard - first_sp, 2)}
    assert [e["vehicle"] for e in report["events"] if e["event"] == "take_over"] == [0, 1, 2]
    figures = {"hold_alt_m": hold_alt, "kill_to_hold_s_wall": round(wall_resume - wall_kill, 2),
               "takeover": takeover, "resume_run_s_wall": round(wall_done - wall_resume, 1),
               "settle_time_s": report["settle_time_s"], "formation_error_max_m": report["formation_error_max_m"],
               "formation_error_mean_m": report["formation_error_mean_m"],
               "min_separation_m": report["min_separation_m"], "test_wall_s": round(time.monotonic() - wall0, 1)}
    print("resume:", json.dumps(figures))


def test_resume_with_a_vehicle_on_the_ground_lands_the_others(sim, tmp_path):
    clients, endpoints, config = sim
    flying, grounded = clients[:2], clients[2]
    take_off(flying)
    assert not grounded.armed()
    proc = formation(config, "--resume", *endpoints, out=tmp_path)
    output = finish(proc, clients)
    assert proc.returncode == 5, output[-3000:]
    assert "vehicle 3: disarmed" in output and "landed vehicle(s) [1, 2]" in output, output[-3000:]
    assert not (tmp_path / "report.json").exists()
    assert not any(c.armed() for c in clients)
    assert all(c.latest["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_ON_GROUND for c in clients)
    cmds = commands_sent(read_tlog(tmp_path / "flight.tlog", types={"COMMAND_LONG"}))
    assert sorted({r.msg.target_system for r in cmds if r.msg.command == mav.MAV_CMD_NAV_LAND}) == [1, 2]
    assert not [r for r in cmds if r.msg.command in (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE)]


def test_land_only_lands_airborne_vehicles(sim, tmp_path):
    clients, endpoints, config = sim
    take_off(clients)
    proc = formation(config, "--land-only", *endpoints, out=tmp_path)
    output = finish(proc, clients)
    assert proc.returncode == 0, output[-3000:]
    assert "landed [1, 2, 3]: every vehicle disarmed" in output, output[-3000:]
    assert not any(c.armed() for c in clients)
    cmds = commands_sent(read_tlog(tmp_path / "flight.tlog", types={"COMMAND_LONG"}))
    assert sorted({r.msg.target_system for r in cmds if r.msg.command == mav.MAV_CMD_NAV_LAND}) == [1, 2, 3]
    assert not [r for r in cmds if r.msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM]
