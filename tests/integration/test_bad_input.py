"""A flying sim-vehicle hit with bad input keeps heartbeating, keeps its position, and counts.

The vehicle reports its drop counters in SYS_STATUS (errors_comm = bad frames, errors_count1 =
signing rejects, errors_count2 = setpoints rejected, errors_count3 = commands rejected,
errors_count4 = unknown message ids). All times are vehicle (sim) time.
"""
import math
import os
import random
import socket
import subprocess
import sys

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav2
from simproc import MavClient

from sim_vehicle.cli import config_from_args

pytestmark = pytest.mark.slow
M = mavutil.mavlink
HOVER = (0.0, 0.0, -5.0)


def _frame(msg, src=77, mavlink1=False) -> bytes:
    return msg.pack(mav2.MAVLink(None, srcSystem=src, srcComponent=1), force_mavlink1=mavlink1)


def _sys_status(gcs):
    gcs.wait_sim(1.0)   # SYS_STATUS streams at 2 Hz: a fresh one
    return gcs.latest["SYS_STATUS"]


def _fly_offboard(gcs: MavClient):
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 5.0, M.MAV_PARAM_TYPE_REAL32)
    # the attack below may make the kernel drop good setpoints too: give the loss failsafe room
    gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 5.0, M.MAV_PARAM_TYPE_REAL32)
    gcs.wait_sim(0.5)
    gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
    gcs.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7, expect=M.MAV_RESULT_ACCEPTED)
    gcs.wait(lambda: math.dist(gcs.pos(), HOVER) < 0.2, "takeoff to 5 m")
    gcs.set_target(3576, pos=HOVER)
    gcs.wait_sim(0.3)
    gcs.set_target(3576, pos=HOVER)
    gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, expect=M.MAV_RESULT_ACCEPTED)


def _attack_while_watching(gcs: MavClient, attack, sim_seconds: float):
    """Run attack() repeatedly while streaming the good hover setpoint; returns max deviation."""
    worst = 0.0
    t_end = gcs.t + sim_seconds
    hb_before = len(gcs.heartbeat_times)
    t_start = gcs.t
    while gcs.t < t_end:
        attack()
        gcs.set_target(3576, pos=HOVER)
        gcs.pump(0.02)
        worst = max(worst, math.dist(gcs.pos(), HOVER))
    beats = gcs.heartbeat_times[hb_before:]
    gaps = [b - a for a, b in zip(beats, beats[1:])]
    assert len(beats) >= int(gcs.t - t_start) - 1, f"{len(beats)} heartbeats in {gcs.t - t_start:.1f} s"
    assert max(gaps, default=0.0) < 1.6, f"heartbeat gap {max(gaps):.2f} s"
    return worst


def test_malformed_frames_floods_and_bad_values(sim_vehicle):
    sim = sim_vehicle(persona="px4", speedup=5.0)
    gcs = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", sim.listen_port(0))
    rng = random.Random(1)
    try:
        gcs.wait(lambda: gcs.latest.get("LOCAL_POSITION_NED"), "telemetry")
        _fly_offboard(gcs)
        before = _sys_status(gcs)

        hb = _frame(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        unknown = bytes([0xFD, 8, 0, 0, 1, 77, 1]) + (60000).to_bytes(3, "little") + os.urandom(8) + b"\x00\x00"

        def frames():
            raw.sendto(os.urandom(rng.randint(1, 300)), target)                        # random bytes
            raw.sendto(hb[: rng.randint(1, len(hb) - 1)], target)                       # truncated
            raw.sendto(hb[:-1] + bytes([hb[-1] ^ 0xFF]), target)                        # bad CRC
            raw.sendto(unknown, target)                                                 # unknown msg id
            v1 = _frame(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), mavlink1=True)
            raw.sendto(v1 + os.urandom(5) + hb + hb[:7], target)                        # MAVLink 1/2 mixed + junk
        worst = _attack_while_watching(gcs, frames, 4.0)
        assert worst < 0.3, f"position disturbed by {worst:.2f} m"

        def flood():
            for _ in range(500):
                raw.sendto(os.urandom(64), target)
        worst = _attack_while_watching(gcs, flood, 3.0)
        assert worst < 0.3, f"position disturbed by {worst:.2f} m during a flood"

        def bad_values():
            gcs.set_target(3576, pos=(math.nan, 0.0, -5.0))
            gcs.set_target(3576, pos=(0.0, math.inf, -5.0))
            gcs.set_target(3527, vel=(1e4, 0.0, 0.0))
            gcs.set_target(3576, pos=(5e4, 0.0, -5.0))
            gcs.mav.command_long_send(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, *[math.nan] * 6, 1e7)
            gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, math.nan, 0, 0, 0, 0, 0, 0)
            gcs.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, -5, 0, 0, 0, 0, 0)
        worst = _attack_while_watching(gcs, bad_values, 3.0)
        assert worst < 0.3, f"position disturbed by {worst:.2f} m by rejected setpoints"
        assert any("Setpoint rejected" in t for t in gcs.texts)
        denied = [a for a in gcs.acks if a.result == M.MAV_RESULT_DENIED]
        assert {a.command for a in denied} >= {M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_COMPONENT_ARM_DISARM,
                                               M.MAV_CMD_SET_MESSAGE_INTERVAL}

        after = _sys_status(gcs)
        assert after.errors_comm - before.errors_comm > 100, "bad frames not counted"
        assert after.errors_count4 > before.errors_count4, "unknown message ids not counted"
        assert after.errors_count2 - before.errors_count2 > 10, "rejected setpoints not counted"
        assert after.errors_count3 - before.errors_count3 >= 3, "rejected commands not counted"
        hb_msg = gcs.latest["HEARTBEAT"]
        assert hb_msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb_msg.custom_mode == 6 << 16, "left OFFBOARD"
    finally:
        raw.close()
        gcs.close()


def test_signing_rejects_unsigned_and_wrong_key(sim_vehicle):
    key = bytes(range(32))
    sim = sim_vehicle(persona="px4", speedup=5.0, extra=("--signing-key", key.hex()))
    url = f"udpin:127.0.0.1:{sim.base_port}"
    good = MavClient(url, signing_key=key)
    try:
        good.wait(lambda: good.latest.get("HEARTBEAT"), "signed heartbeat")
        listen = ("127.0.0.1", sim.listen_port(0))
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        wrong = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        wrong.signing.secret_key, wrong.signing.sign_outgoing = bytes(32), True
        wrong.signing.timestamp = good.mav.signing.timestamp
        unsigned = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        arm = mav2.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        sp = mav2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3576, 0, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0)
        before = _sys_status(good)
        for _ in range(10):
            for enc in (wrong, unsigned):
                raw.sendto(arm.pack(enc), listen)
                raw.sendto(sp.pack(enc), listen)
            good.wait_sim(0.1)
        raw.close()
        after = _sys_status(good)
        assert after.errors_count1 - before.errors_count1 == 40, "unsigned/wrongly signed frames not all rejected"
        assert not good.armed(), "armed by an unsigned or wrongly signed command"
        assert not good.acks, "an impostor's command was acknowledged"
        good.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        good.wait(good.armed, "armed by the signed command")
    finally:
        good.close()


@pytest.mark.parametrize("args, option", [
    (["--count", "0"], "--count"), (["--count", "3", "--spawn", "1,2,0"], "--spawn"),
    (["--signing-key", "abc"], "--signing-key"), (["--signing-key", "zz" * 32], "--signing-key"),
    (["--base-port", "70000"], "--base-port"), (["--speedup", "-1"], "--speedup"), (["--home", "1,2"], "--home"),
    (["--home", "95,0,0"], "--home"), (["--persona", "inav"], "--persona"), (["--count", "100"], "--listen-port"),
    (["--gcs-sysid", "300"], "--gcs-sysid"), (["--spawn", "1,2,nan"], "--spawn"), (["--rate", "FOO=3"], "--rate"),
    (["--wind", "50,0,0"], "--wind"), (["--instance", "249", "--count", "2"], "--instance"),
    (["--target-addr", "nowhere"], "--target-addr"), (["--motor-fail", "0,7,1"], "--motor-fail"),
])
def test_bad_cli_arguments_one_line_naming_the_option(args, option, capsys):
    with pytest.raises(SystemExit) as exit_info:
        config_from_args(args)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert err.count("\n") == 1 and err.startswith("sim-vehicle: error: argument " + option), err


def test_port_in_use_is_a_clear_error(sim_vehicle):
    sim = sim_vehicle(persona="px4", speedup=1.0)
    second = subprocess.run([sys.executable, "-m", "sim_vehicle", "--base-port", str(sim.base_port)],
                            capture_output=True, text=True, timeout=30)
    assert second.returncode == 1
    assert f"cannot listen on 127.0.0.1:{sim.listen_port(0)}" in second.stderr
    assert sim.process.poll() is None, "the running simulator was disturbed"


def test_sigterm_stops_cleanly_with_counters(sim_vehicle):
    sim = sim_vehicle(count=2, persona="px4", speedup=5.0)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.sendto(b"\xfd\x09garbage", ("127.0.0.1", sim.listen_port(1)))
    gcs = MavClient(f"udpin:127.0.0.1:{sim.send_port(1)}")
    gcs.wait_sim(0.5)   # the garbage was read by now: telemetry comes after it on the same loop
    gcs.close()
    raw.close()
    sim.process.terminate()
    assert sim.process.wait(timeout=10) == 0
    gcs_lines = "\n".join(sim.output)
    assert "sim-vehicle stopped" in gcs_lines
    assert "vehicle 1: rx_datagrams=1 rx_ok=0 rx_bad=1" in gcs_lines, gcs_lines
