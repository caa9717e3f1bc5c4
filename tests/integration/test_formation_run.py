"""`formation run` end to end: real sim-vehicle processes, real MAVLink over loopback UDP.

One UDP flight of configs/triangle.yaml (sim speedup 4, as the bridge issue states) and one --fast run are shared by the
tests of this module; each test checks one promise of the bridge issue against them.

Two tiers: here, that the UDP flight happened correctly (reached, armed, landed, events, link and
setpoint statistics in vehicle time, artifacts, replay); the triangle's quality targets (settle
<= 21 s, formation error <= 0.08 m, tilt <= 0.22 rad, speed <= 5.2 m/s) are asserted on the
in-process flight (tests/mission/method/test_coordinator.py::test_triangle_tuned_meets_the_targets),
where the machine's load cannot move them. Over UDP at speedup 4 every wall-clock stall of the
ground station is magnified 4x in vehicle time, so on a loaded 2-core machine the same numbers
measure the machine (settle 18-28 s, formation error 0.01-0.1 m): the bounds below are those
load cannot exceed, each saying why.
"""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

from mission.config.load import load_scenario
from simproc import TRIANGLE, formation, free_base_port, start_sim

pytestmark = pytest.mark.slow

SPEEDUP = 4.0
COM_OF_LOSS_T = 1.0       # the PX4 persona's offboard-loss timeout (vehicle time)


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    out = tmp_path_factory.mktemp("flights")
    udp = formation("run", TRIANGLE, "--speedup", SPEEDUP, "--base-port", free_base_port(3), "--out", out / "udp",
                    plots=True)
    assert udp.returncode == 0, udp.stderr[-3000:]
    fast = formation("run", TRIANGLE, "--fast", "--out", out / "fast")
    assert fast.returncode == 0, fast.stderr[-3000:]
    return {name: (out / name, json.loads((out / name / "report.json").read_text())) for name in ("udp", "fast")}


def test_udp_run_flies_the_triangle(flights):
    out, r = flights["udp"]
    assert r["mode"] == "udp" and r["reached"] and r["landing_error"] is None
    assert r["min_clearance_m"] >= 0.5
    assert r["min_separation_m"] >= 1.0
    # The formation is kept over the link (without constraints the error grows past 1 m:
    # test_coordinator's no-constraints flight). Not the 0.08 m target (asserted in-process):
    # 0.004-0.02 m measured over UDP on an idle machine and at an achieved speedup of 0.4 under
    # heavy load, up to ~0.1 m when the coordinator alone is starved and steers in catch-up steps.
    assert r["formation_error_max_m"] <= 0.25
    # The vehicle's own tilt limit (MPC_TILTMAX_AIR 0.35 rad, its controller runs in sim time, so
    # load cannot move it); the 0.22 rad target is the in-process flight's (0.16 there), here the
    # ground station's timing jitter, magnified K times in vehicle time, costs tilt (0.19-0.36).
    assert r["max_tilt_rad"] <= 0.35 + 0.02
    # The vehicles' own horizontal speed limit, which formation run sets (MPC_XY_VEL_MAX = 1.5 x
    # the reference's cap + 1): 5.05 in --fast; here a vehicle catching up a reference it lagged
    # overshoots the 5 m/s cap (5.04-5.52 m/s measured), by more the busier the machine.
    xy_limit, _, _ = load_scenario(TRIANGLE).limits.onboard_velocity_limits()
    assert r["max_speed_mps"] <= xy_limit + 0.25
    for name in ("flight.tlog", "report.json", "trajectories_3d.png", "formation_error.png", "tilt.png",
                 "clearance.png"):
        assert (out / name).stat().st_size > 0
    # every vehicle armed, flew in OFFBOARD and disarmed; never failed safe; link statistics per vehicle
    kinds = {(e["sysid"], e["event"]) for e in r["events"]}
    assert not [e for e in r["events"] if e["event"] in ("failsafe", "dropped", "unhealthy")], r["events"]
    for sysid in (1, 2, 3):
        assert (sysid, "armed") in kinds and (sysid, "disarmed") in kinds
        assert r["link_stats"][str(sysid)]["received"] > 100
        assert r["link_stats"][str(sysid)]["command_failures"] == 0
        assert r["setpoints"][str(sysid)]["setpoints_sent"] > 200
        # setpoints (with the link's keepalives) reached every vehicle far inside COM_OF_LOSS_T of
        # its own clock: 0.06-0.08 s measured, also at an achieved speedup of 0.4 (a wall gap x
        # requested speedup said 0.57 s there)
        assert r["setpoints"][str(sysid)]["max_gap_s_vehicle"] < 0.5 * COM_OF_LOSS_T, r["setpoints"]


def test_fast_and_udp_agree(flights):
    out, udp = flights["udp"]
    _, fast = flights["fast"]
    assert udp["reached"] and fast["reached"]
    # Over UDP the reference is integrated on the vehicles' clock, in catch-up steps whenever the
    # coordinator lags them, so its avoidance manoeuvre differs a little from --fast's and the
    # arrival shifts: UDP settle 17.98-19.16 s measured, --fast 18.1 s. The UDP flight cannot be
    # faster than the physics: never much earlier than --fast.
    assert udp["settle_time_s"] >= fast["settle_time_s"] - 1.5
    # How much later it arrives depends on how the ground station was paced: each catch-up step
    # flies a different reference (28.4 s settle measured with one other CPU-bound job beside the
    # suite). The tight agreement is asserted when the coordinator kept pace with the vehicles (it
    # stepped at least 95 % of its cycles in vehicle time; a coordinator more than two cycles
    # behind skips to the vehicles' latest instant); otherwise the arrival must still come inside
    # the mission (reached, above).
    meta = json.loads((out / "flight.json").read_text())
    stepped = len(meta["step_ms"]) / (meta["rate_hz"] * meta["t_end_s"])
    paced = stepped >= 0.95
    print(f"settle udp {udp['settle_time_s']} s, fast {fast['settle_time_s']} s; achieved speedup "
          f"{udp['realtime']['achieved_speedup']:.2f}, coordinator stepped {100 * stepped:.0f} % of its cycles: "
          f"{'paced' if paced else 'not paced: tight bounds not applied'}")
    if paced:
        assert abs(udp["settle_time_s"] - fast["settle_time_s"]) <= 1.5
        assert abs(udp["formation_error_max_m"] - fast["formation_error_max_m"]) <= 0.03
    else:
        assert udp["formation_error_max_m"] <= 0.25    # the bound of the test above


def test_replay_reproduces_the_live_report(flights, tmp_path):
    out, live = flights["udp"]
    res = formation("replay", out / "flight.tlog", "--out", tmp_path)
    assert res.returncode == 0, res.stderr
    replay = json.loads((tmp_path / "report.json").read_text())
    assert replay["mode"] == "replay" and replay["reached"] == live["reached"]
    for key in ("settle_time_s", "formation_error_max_m", "formation_error_mean_m", "edge_error_max_m",
                "min_clearance_m", "min_separation_m", "max_tilt_rad", "max_speed_mps"):
        assert replay[key] == pytest.approx(live[key], rel=0.01), key


def test_tlog_is_read_by_pymavlink_and_mavlogdump(flights):
    out, _ = flights["udp"]
    log = mavutil.mavlink_connection(str(out / "flight.tlog"))
    sources, targets = set(), set()
    while (msg := log.recv_match(type=["LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"])) is not None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            sources.add(msg.get_srcSystem())
        else:
            assert msg.get_srcSystem() == 255          # ours, outgoing
            targets.add(msg.target_system)
    assert sources == {1, 2, 3} and targets == {1, 2, 3}
    dump = shutil.which("mavlogdump.py") or str(Path(sys.executable).parent / "mavlogdump.py")
    res = subprocess.run([sys.executable, dump, "--types", "HEARTBEAT", str(out / "flight.tlog")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.count("HEARTBEAT") > 10


def test_truncated_tlog_replays_up_to_the_cut(flights, tmp_path):
    out, live = flights["udp"]
    data = (out / "flight.tlog").read_bytes()
    cut = tmp_path / "flight.tlog"
    cut.write_bytes(data[: len(data) // 3 + 5])          # mid-record, as a crash would leave it
    sidecar = json.loads((out / "flight.json").read_text())
    sidecar["t_end_s"] = None                             # as written before the flight ended
    (tmp_path / "flight.json").write_text(json.dumps(sidecar))
    res = formation("replay", cut, "--out", tmp_path / "r")
    assert res.returncode == 0, res.stderr
    partial = json.loads((tmp_path / "r" / "report.json").read_text())
    assert 0 < partial["duration_s"] < live["duration_s"]
    assert partial["samples"] > 10


def test_fly_ardupilot_vehicles_in_guided(tmp_path):
    """`formation fly` against three already-running ArduPilot-persona vehicles standing in a row:
    assemble onto the triangle's slots, fly the mission in GUIDED, land.

    The mission is cut at 8 s: assembling and GUIDED are the point here; that the triangle is
    reached over UDP is the shared flight's (test_udp_run_flies_the_triangle), in-process the
    targets' (a full mission costs ~15 s more here)."""
    import numpy as np
    with start_sim(count=3, persona="ardupilot", speedup=SPEEDUP, fast_landing=True) as sim:
        endpoints = []
        for i in range(3):
            endpoints += ["--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}"]
        res = formation("fly", TRIANGLE, *endpoints, "--speedup", SPEEDUP, "--duration", 8, "--out", tmp_path)
        assert res.returncode == 3, res.stderr[-3000:]     # 3: cut short of the goal, landed and disarmed
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["mode"] == "fly" and r["landing_error"] is None
    assert r["min_clearance_m"] >= 0.5 and r["min_separation_m"] >= 1.0
    modes = {e["detail"] for e in r["events"] if e["event"] == "mode"}
    assert "GUIDED" in modes
    kinds = {(e["sysid"], e["event"]) for e in r["events"]}
    assert all({(s, "armed"), (s, "disarmed")} <= kinds for s in (1, 2, 3)), kinds
    # the mission started from the triangle's slots (assembled there from the row), then climbed
    traj = np.load(tmp_path / "trajectory.npz")
    slots = load_scenario(TRIANGLE).vehicles.spawn[:, :2]
    d = np.linalg.norm(traj["pos"][0, :, None, :2] - slots[None], axis=-1)      # vehicle x slot
    assert sorted(d.argmin(axis=1)) == [0, 1, 2] and d.min(axis=1).max() < 0.5, traj["pos"][0]
    assert np.all(traj["pos"][-1, :, 2] > traj["pos"][0, :, 2] + 3.0)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_killed_formation_run_takes_its_simulators_with_it(tmp_path):
    """SIGKILL runs no clean-up in `formation run`: its sim-vehicle processes (own sessions, so a
    Ctrl-C lands first) still end with it, instead of simulating on at full speed."""
    import contextlib
    import os
    import signal
    import time
    from simproc import formation_popen
    run = formation_popen("run", TRIANGLE, "--speedup", SPEEDUP, "--base-port", free_base_port(3), "--out", tmp_path)
    sims: list[int] = []
    try:
        for line in run.stdout:                   # the simulators are up once it connects to them
            if "connecting to 3 vehicle(s)" in line:
                break
        children = Path(f"/proc/{run.pid}/task/{run.pid}/children").read_text().split()
        sims = [int(p) for p in children if "sim_vehicle" in Path(f"/proc/{p}/cmdline").read_text()]
        assert sims, children
        os.kill(run.pid, signal.SIGKILL)
        run.wait(timeout=10)
        end = time.monotonic() + 10
        while any(Path(f"/proc/{p}").exists() and "Z" not in Path(f"/proc/{p}/stat").read_text().split()[2]
                  for p in sims):
            assert time.monotonic() < end, f"sim-vehicle {sims} still running 10 s after formation was killed"
            time.sleep(0.1)
    finally:
        if run.poll() is None:
            run.kill()
        for p in sims:                            # never leave them loading the machine
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
