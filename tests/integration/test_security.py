"""MAVLink 2 signing end to end (issue 5, "Inputs it must refuse"): real sim-vehicle processes.

`formation run` with `security.key_file` starts the vehicles with the key (through a 0600 file,
never on a command line) and signs everything it sends; a rogue sender on the vehicles' own
listen ports - unsigned MAVLink 2, MAVLink 1, and MAVLink 2 signed with a wrong key, even with the
coordinator's system id - cannot arm, disarm, move or change the mode of a vehicle, while the
coordinator flies the mission. The vehicles count every rejected frame (SYS_STATUS errors_count1,
recorded in the tlog). The key appears nowhere: report.json, flight.json, flight.tlog, output.
"""
import json
import math
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav2
from simproc import (REPO, TRIANGLE_SLOTS, MavClient, formation, formation_popen, free_base_port, spawn_args,
                     start_sim, stop)

from bridge.tlog import direction_of, read_tlog

pytestmark = pytest.mark.slow
M = mavutil.mavlink
SPEEDUP = 4.0
# The signed `formation run` is cut at 12 s of mission (climbing out, then around the obstacle):
# that the rogue cannot arm, disarm, move or mode-switch a vehicle is shown from engaging to
# landing either way; that the triangle is reached is test_formation_run's (signing changes no
# setpoint), a full flight costs ~15 s more here.
SIGNED_RUN_S = 12.0
FAR_NED = (80.0, -60.0, -45.0)          # where the rogue wants the vehicles (outside the mission)


def _encoders(sysid: int = 255):
    """(name, pack) for every way a rogue without the key can frame a message."""
    unsigned = mav2.MAVLink(None, srcSystem=sysid, srcComponent=190)
    wrong = mav2.MAVLink(None, srcSystem=sysid, srcComponent=190)
    wrong.signing.secret_key, wrong.signing.sign_outgoing, wrong.signing.link_id = os.urandom(32), True, 0
    wrong.signing.timestamp = int((time.time() - 1420070400) * 1e5) + 10**9   # far "future": must not lock out
    return [("unsigned", lambda m: m.pack(unsigned)),
            ("mavlink1", lambda m: m.pack(unsigned, force_mavlink1=True)),
            ("wrong_key", lambda m: m.pack(wrong))]


def _rogue_messages(target: int):
    """Arm / force-disarm, mode changes (command and SET_MODE), land, and a far setpoint."""
    return [
        mav2.MAVLink_command_long_message(target, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        mav2.MAVLink_command_long_message(target, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        mav2.MAVLink_command_long_message(target, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0),   # AUTO.LAND
        mav2.MAVLink_set_mode_message(target, 1, 3 << 16),                                        # POSCTL
        mav2.MAVLink_command_long_message(target, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, 0, 0, 0),
        mav2.MAVLink_set_position_target_local_ned_message(0, target, 1, M.MAV_FRAME_LOCAL_NED, 3576,
                                                           *FAR_NED, 0, 0, 0, 0, 0, 0, 0, 0),
    ]


class Rogue(threading.Thread):
    """Sprays every rogue message in every framing at the vehicles' listen ports until stopped."""

    def __init__(self, ports_by_sysid: dict[int, int], period_s: float = 0.05):
        super().__init__(daemon=True)
        self.ports, self.period = ports_by_sysid, period_s
        self.sent = {s: 0 for s in ports_by_sysid}
        self.halt = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def burst(self) -> None:
        for sysid, port in self.ports.items():
            for _, pack in _encoders():
                for msg in _rogue_messages(sysid):
                    try:
                        self.sock.sendto(pack(msg), ("127.0.0.1", port))
                        self.sent[sysid] += 1
                    except OSError:
                        pass

    def run(self) -> None:
        while not self.halt.wait(self.period):
            self.burst()

    def stop(self) -> None:
        self.halt.set()
        self.join(5)
        self.sock.close()


def _key_file(tmp_path: Path) -> tuple[Path, bytes]:
    key = os.urandom(32)
    path = tmp_path / "fleet.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return path, key


def _sim_cmdlines(base_port: int) -> list[tuple[int, str]]:
    """(pid, command line) of every running sim_vehicle process on this base port (what ps shows)."""
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = " ".join(a.decode(errors="replace") for a in argv)
        if "sim_vehicle" in text and f"--base-port {base_port}" in text:
            out.append((int(pid), text))
    return out


def test_signed_formation_flies_and_a_rogue_cannot_touch_it(tmp_path):
    key_path, key = _key_file(tmp_path)
    cfg = tmp_path / "signed_triangle.yaml"
    cfg.write_text((REPO / "configs" / "triangle.yaml").read_text() + "security: {key_file: fleet.key}\n")
    base = free_base_port(3)
    out = tmp_path / "out"
    proc = formation_popen("run", cfg, "--speedup", SPEEDUP, "--base-port", base, "--duration", SIGNED_RUN_S,
                           "--out", out, merge_stderr=False)
    rogue = Rogue({i + 1: base + 40 + i for i in range(3)})
    cmdlines: list[tuple[int, str]] = []
    try:
        # what anyone on the machine sees of the vehicles, while they run
        deadline = time.monotonic() + 20
        while len(cmdlines) == 0 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            cmdlines = _sim_cmdlines(base)
        assert cmdlines, "no sim_vehicle process seen"
        key_files = set()
        for _, text in cmdlines:
            assert key.hex() not in text.lower() and "--signing-key " not in text
            key_files.add(text.split("--signing-key-file ", 1)[1].split(" ", 1)[0])
        for kf in key_files:
            assert stat.S_IMODE(os.stat(kf).st_mode) == 0o600
            assert stat.S_IMODE(os.stat(os.path.dirname(kf)).st_mode) == 0o700
        rogue.start()
        stdout, stderr = proc.communicate(timeout=150)
    finally:
        rogue.stop()
        stop(proc)          # interrupted, so it stops the vehicles it started (tests/simproc.py)
    assert proc.returncode == 3, stderr[-3000:]        # 3: cut short of the goal, landed and disarmed
    assert all(not os.path.exists(kf) for kf in key_files), "temporary key file left behind"

    report = json.loads((out / "report.json").read_text())
    meta = json.loads((out / "flight.json").read_text())
    assert report["landing_error"] is None and report["min_separation_m"] >= 1.0
    assert report["duration_s"] >= SIGNED_RUN_S - 0.1
    traj = np.load(out / "trajectory.npz")
    assert np.all(traj["pos"][-1, :, 2] > 10.0), traj["pos"][-1]      # flew the mission's climb out
    t_end = meta["t_end_s"]
    # no rogue-driven mode change or disarm during the mission; the coordinator did arm, engage,
    # fly and land every vehicle (its own commands and setpoints were signed and accepted)
    for sysid in (1, 2, 3):
        evs = [e for e in report["events"] if e.get("sysid") == sysid]
        assert any(e["event"] == "armed" for e in evs) and any(e["event"] == "disarmed" for e in evs)
        for e in evs:
            if e["t"] is not None and 0.0 <= e["t"] <= t_end:
                assert e["event"] != "disarmed", e
                assert not (e["event"] == "mode" and e["detail"] != "OFFBOARD"), e
        assert report["link_stats"][str(sysid)]["command_failures"] == 0
        assert report["link_stats"][str(sysid)]["bad"] == 0
    # nobody went towards the rogue's point: the whole flight stays in the mission's box
    far = 0.0
    status = {}
    for rec in read_tlog(out / "flight.tlog", types={"LOCAL_POSITION_NED", "SYS_STATUS"}):
        if direction_of(rec.msg) != "in":
            continue
        if rec.msg.get_type() == "SYS_STATUS":
            status[rec.msg.get_srcSystem()] = rec.msg
        else:
            far = max(far, math.dist((rec.msg.x, rec.msg.y, rec.msg.z), FAR_NED))
    assert far > 40.0
    # every rogue frame that reached a vehicle was counted as a signing reject, none got further
    for sysid, sent in rogue.sent.items():
        st = status[sysid]
        assert sent > 500
        assert 0.5 * sent <= st.errors_count1 <= sent, (sysid, st.errors_count1, sent)
        assert st.errors_count2 == 0 and st.errors_count3 == 0, "a rogue setpoint/command reached the autopilot"
    # the key is nowhere
    for text in (stdout, stderr, (out / "report.json").read_text(), (out / "flight.json").read_text()):
        assert key.hex() not in text.lower() and key.hex().upper() not in text
    assert key not in (out / "flight.tlog").read_bytes()
    print(f"rogue frames sent {rogue.sent}, rejected {[status[s].errors_count1 for s in (1, 2, 3)]}")


def test_vehicle_with_key_file_obeys_only_the_key_holder(sim_vehicle, tmp_path):
    key_path, key = _key_file(tmp_path)
    sim = sim_vehicle(persona="px4", speedup=SPEEDUP, extra=("--signing-key-file", str(key_path)))
    assert not any(key.hex() in line.lower() for line in sim.output)
    good = MavClient(f"udpin:127.0.0.1:{sim.base_port}", signing_key=key)
    rogue = Rogue({1: sim.listen_port(0)})
    hover = (0.0, 0.0, -5.0)
    try:
        good.wait(lambda: good.latest.get("LOCAL_POSITION_NED"), "signed telemetry")
        # on the ground: the rogue cannot arm it or change its mode
        for _ in range(20):
            rogue.burst()
            good.wait_sim(0.05)
        assert not good.armed(), "armed by a rogue"
        assert not good.acks, "a rogue command was acknowledged"
        assert good.latest["HEARTBEAT"].custom_mode == 3 << 16, "mode changed by a rogue (POSCTL expected)"
        # the key holder can: arm, take off, OFFBOARD
        good.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        good.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7, expect=M.MAV_RESULT_ACCEPTED)
        good.wait(lambda: good.pos()[2] < -2.0, "takeoff")
        for _ in range(10):
            good.set_target(3576, pos=hover)
            good.wait_sim(0.05)
        good.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, expect=M.MAV_RESULT_ACCEPTED)
        n_acks = len(good.acks)
        # in OFFBOARD at the hover point: 3 s of vehicle time under attack
        worst, t_end = 0.0, good.t + 3.0
        while good.t < t_end:
            rogue.burst()
            good.set_target(3576, pos=hover)
            good.pump(0.02)
            if good.t > t_end - 2.0:
                worst = max(worst, math.dist(good.pos(), hover))
        assert good.armed(), "disarmed by a rogue"
        assert good.latest["HEARTBEAT"].custom_mode == 6 << 16, "left OFFBOARD for a rogue"
        assert worst < 0.5, f"moved {worst:.2f} m by a rogue setpoint"
        assert len(good.acks) == n_acks, "a rogue command was acknowledged"
        t_end = good.t + 1.0            # a fresh SYS_STATUS (2 Hz), setpoints still streaming
        while good.t < t_end:
            good.set_target(3576, pos=hover)
            good.pump(0.02)
        st = good.latest["SYS_STATUS"]
        assert st.errors_count1 >= 0.9 * rogue.sent[1] - 50 and st.errors_count2 == 0 and st.errors_count3 == 0
        # and the key holder still moves it
        target = (3.0, 0.0, -5.0)
        good.wait(lambda: (good.set_target(3576, pos=target), math.dist(good.pos(), target) < 0.3)[-1],
                  "signed setpoint followed", wall_timeout=20)
        print(f"rogue frames {rogue.sent[1]}, rejected {st.errors_count1}, worst deviation {worst:.3f} m")
    finally:
        rogue.sock.close()
        good.close()


def test_bad_key_file_is_refused_without_showing_it(tmp_path):
    secret = "not-a-key-" + os.urandom(8).hex()
    bad = tmp_path / "bad.key"
    bad.write_text(secret)
    res = subprocess.run([sys.executable, "-m", "sim_vehicle", "--signing-key-file", str(bad)],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "--signing-key-file" in res.stderr and "contents not shown" in res.stderr
    assert secret not in res.stderr + res.stdout


def test_formation_fly_takes_the_key_from_the_scenario(tmp_path):
    """`formation fly` signs with the scenario's key too (vehicles started by hand with the key file)."""
    key_path, key = _key_file(tmp_path)
    signed = tmp_path / "signed_triangle.yaml"
    signed.write_text((REPO / "configs" / "triangle.yaml").read_text() + "security: {key_file: fleet.key}\n")
    with start_sim(count=3, persona="px4", speedup=SPEEDUP,
                   extra=("--signing-key-file", str(key_path), *spawn_args(TRIANGLE_SLOTS)), fast_landing=True) as sim:
        endpoints = []
        for i in range(3):
            endpoints += ["--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}"]
        # 6 s of mission: the signed link is the point here, the flight to the goal is the test above's
        res = formation("fly", signed, *endpoints, "--speedup", SPEEDUP, "--no-assemble", "--duration", 6,
                        "--out", tmp_path / "out", timeout=150)
        assert res.returncode == 3, res.stderr[-3000:]      # 3: cut short of the goal, landed and disarmed
    r = json.loads((tmp_path / "out" / "report.json").read_text())
    assert r["mode"] == "fly" and r["landing_error"] is None
    assert all(s["command_failures"] == 0 for s in r["link_stats"].values())
    # every vehicle obeyed the signed commands and setpoints: armed, OFFBOARD, flew, disarmed
    kinds = {(e["sysid"], e["event"], e.get("detail", "")) for e in r["events"]}
    for sysid in (1, 2, 3):
        assert {(sysid, "armed", ""), (sysid, "mode", "OFFBOARD"), (sysid, "disarmed", "")} <= kinds, kinds
    traj = np.load(tmp_path / "out" / "trajectory.npz")
    assert np.all(traj["pos"][:, :, 2].max(axis=0) > 5.0)
    for text in (res.stdout, res.stderr, (tmp_path / "out" / "report.json").read_text(),
                 (tmp_path / "out" / "flight.json").read_text()):
        assert key.hex() not in text.lower()
