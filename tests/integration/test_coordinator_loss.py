"""The coordinator lost mid-flight: `formation fly` killed with SIGKILL while the formation climbs.

Three sim-vehicles (speedup 4, PX4 and ArduPilot personas) stand on configs/triangle.yaml's start
slots; `formation fly --no-assemble` flies them with the default `failsafe.coordinator_lost: land`;
a separate pymavlink ground station (MavClient, on the vehicles' listen ports, system id 250)
watches. Once every vehicle is above 5 m the coordinator is killed. Then, in vehicle time
(time_boot_ms), every vehicle leaves OFFBOARD/GUIDED for its land mode on its own, lands and
disarms - none keeps flying:

- PX4: within COM_OF_LOSS_T (1 s) + 0.5 s of the last setpoint it was sent (COM_OBL_RC_ACT = 4,
  set by `fly`; PX4's default 0 hovers until the battery is empty);
- ArduPilot: GUIDED holds a position target for ever, so its GCS failsafe lands it
  FS_GCS_TIMEOUT (5 s) after the last ground-station HEARTBEAT (FS_GCS_ENABLE = 5, set by `fly`).

The tlog written up to the kill (flushed per record) stays readable and replays.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from bridge.autopilots import ArduCopterStrategy, PX4Strategy
from bridge.tlog import direction_of, read_tlog
from simproc import MavClient, start_sim, watch_vehicles

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = str(REPO / "configs" / "triangle.yaml")
SPEEDUP = 4.0
SLOTS = ("0,4,0", "4,4,0", "4,0,0")      # triangle.yaml's vehicles.spawn (ENU)
AIRBORNE_M = 5.0
mav = mavutil.mavlink
# per persona: the strategy, what stops (setpoints / GCS heartbeats) and how long the vehicle waits
# for them (COM_OF_LOSS_T / FS_GCS_TIMEOUT, both set by `fly`), its STATUSTEXT then, and its final
# landing speed (MPC_LAND_SPEED / LAND_SPEED, the personas' defaults)
PERSONAS = {
    "px4": (PX4Strategy(), "SET_POSITION_TARGET_LOCAL_NED", 1.0, "offboard setpoints lost", 0.7),
    "ardupilot": (ArduCopterStrategy(), "HEARTBEAT", 5.0, "GCS lost", 0.5),
}


@pytest.mark.parametrize("persona", PERSONAS)
def test_killed_coordinator_vehicles_fail_safe_and_land(tmp_path, persona):
    strategy, stream, loss_t, text, land_speed = PERSONAS[persona]

    def mode_of(client: MavClient) -> str:
        hb = client.latest.get("HEARTBEAT")
        return "UNKNOWN" if hb is None else strategy.decode_mode(hb.base_mode, hb.custom_mode)
    out = tmp_path / "fly"
    wall0 = time.monotonic()
    extra = [a for s in SLOTS for a in ("--spawn", s)]
    with start_sim(count=3, persona=persona, speedup=SPEEDUP, extra=extra) as sim, watch_vehicles(sim, 3) as clients:
        for c in clients:
            # HEARTBEAT at 20 Hz (vehicle time), so the mode change is timed to 50 ms
            c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HEARTBEAT, 50_000,
                      expect=mav.MAV_RESULT_ACCEPTED)

        endpoints = [a for i in range(3) for a in ("--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}")]
        proc = subprocess.Popen([sys.executable, "-m", "mission.app.cli", "fly", "--no-plots", TRIANGLE, "--no-assemble",
                                 "--speedup", str(SPEEDUP), *endpoints, "--out", str(out)],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            def airborne():
                if proc.poll() is not None:
                    raise AssertionError(f"formation fly exited early: {proc.stdout.read().decode()[-2000:]}")
                return all("LOCAL_POSITION_NED" in c.latest and -c.latest["LOCAL_POSITION_NED"].z > AIRBORNE_M
                           for c in clients)
            end = time.monotonic() + 60.0
            while not airborne():
                assert time.monotonic() < end, "vehicles not airborne within 60 s wall"
                for c in clients:
                    c.pump(0.01)
            assert all(mode_of(c) == strategy.offboard_mode for c in clients)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            # each vehicle's clock once the coordinator is dead: what queued up for the watcher
            # read first (a loaded host left it 0.1 s of vehicle time behind the coordinator's view)
            for c in clients:
                c.drain()
            kill_clock = [c.t for c in clients]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        kill_alt = [-c.latest["LOCAL_POSITION_NED"].z for c in clients]

        # watch in vehicle time: the failsafe, the landing, the disarm
        left_offboard = [None] * 3
        touched = [None] * 3
        disarmed = [None] * 3
        peak_alt = list(kill_alt)
        end = time.monotonic() + 90.0     # a loaded machine runs the sims slower than SPEEDUP
        while not all(disarmed):
            assert time.monotonic() < end, (f"not all disarmed: {disarmed}, modes {[mode_of(c) for c in clients]}, "
                                            f"altitudes {[round(-c.latest['LOCAL_POSITION_NED'].z, 2) for c in clients]}, "
                                            f"peaks {peak_alt}, left at {left_offboard}, clock {[c.t for c in clients]}")
            for i, c in enumerate(clients):
                c.pump(0.005)
                peak_alt[i] = max(peak_alt[i], -c.latest["LOCAL_POSITION_NED"].z)
                if left_offboard[i] is None and mode_of(c) != strategy.offboard_mode:
                    left_offboard[i] = (c.t, mode_of(c))
                ext = c.latest.get("EXTENDED_SYS_STATE")
                if touched[i] is None and ext is not None and ext.landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
                    touched[i] = c.t
                if disarmed[i] is None and not c.armed():
                    disarmed[i] = c.t
                    # ArduPilot disarms at touchdown in LAND, maybe before its next landed state
                    touched[i] = touched[i] if touched[i] is not None else c.t
                    assert -c.latest["LOCAL_POSITION_NED"].z < 0.3, "disarmed in the air"
        texts = [list(c.texts) for c in clients]

    # the last setpoint (PX4) or GCS heartbeat (ArduPilot, to every vehicle) each vehicle was sent,
    # in its clock: the tlog (flushed per record) pairs each outgoing message with the latest
    # telemetry from that vehicle before it
    meta = json.loads((out / "flight.json").read_text())
    assert meta["t_end_s"] is None                    # written at mission start, never finished
    clock = {}
    last_sp = {}
    for rec in read_tlog(out / "flight.tlog"):
        m = rec.msg
        if direction_of(m) == "in" and hasattr(m, "time_boot_ms"):
            clock[m.get_srcSystem()] = m.time_boot_ms * 1e-3
        elif direction_of(m) == "out" and m.get_type() == stream:
            for sysid in [m.target_system] if stream != "HEARTBEAT" else list(clock):
                if sysid in clock:
                    last_sp[sysid] = clock[sysid]
    figures = []
    for i in range(3):
        sysid = i + 1
        t_fs, mode = left_offboard[i]
        delay = t_fs - last_sp[sysid]
        figures.append({"sysid": sysid, "kill_alt_m": round(kill_alt[i], 2), "peak_alt_m": round(peak_alt[i], 2), "last_setpoint_s": last_sp[sysid],
                        "kill_clock_s": kill_clock[i], "failsafe_after_s": round(delay, 3), "mode": mode,
                        "touchdown_after_s": round(touched[i] - t_fs, 2) if touched[i] else None,
                        "disarmed_after_s": round(disarmed[i] - t_fs, 2)})
    print(f"coordinator loss ({persona}):", json.dumps(figures), f"wall {time.monotonic() - wall0:.1f} s")
    for f, t in zip(figures, texts):
        assert f["last_setpoint_s"] <= f["kill_clock_s"] + 0.1
        # failsafe at the vehicle's timeout after the last message: both ends are paired with
        # vehicle clocks read by other processes (the tlog's latest telemetry, the watcher's), which
        # a loaded machine puts a few hundred ms apart (4.7 s for FS_GCS_TIMEOUT 5 measured with a
        # CPU-bound job beside the suite)
        # The GCS heartbeats of the three links are alike in the tlog: "the last one" is the
        # last sent on any link, and a vehicle's own may be up to one heartbeat period earlier
        # (11 from the 3 links in 3 s of vehicle time measured: < 1 s each): a vehicle failed safe
        # 4.42 s after another link's last one, with a busy process beside the suite.
        early = 1.0 if stream == "HEARTBEAT" else 0.0
        assert loss_t - 0.4 - early <= f["failsafe_after_s"] <= loss_t + 0.5, figures
        assert f["mode"] == strategy.land_mode, figures
        assert any(text in x for x in t), t
        # it came down from where its climb took it (the final landing speed, plus braking the
        # climb and the land detector) and disarmed
        assert f["touchdown_after_s"] is not None and f["touchdown_after_s"] <= f["peak_alt_m"] / land_speed + 5.0, figures
        assert f["disarmed_after_s"] >= f["touchdown_after_s"]

    # the tlog up to the kill replays: a report with samples, marked incomplete
    res = subprocess.run([sys.executable, "-m", "mission.app.cli", "replay", str(out / "flight.tlog"),
                          "--out", str(tmp_path / "replay")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((tmp_path / "replay" / "report.json").read_text())
    assert report["samples"] > 0 and report["mode"] == "replay" and report["complete"] is False
    assert report["duration_s"] > 0
