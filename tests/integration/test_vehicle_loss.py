"""A vehicle lost mid-flight (its sim-vehicle process killed) during `formation fly` of the pentagon:
the coordinator detects it, drops it, rebuilds a rigid edge set for the rest, and the survivors
fly on towards their new slots with no collision; the report lists the event and its time.

The mission is cut at 16 s (detection at ~9.3 s, then the survivors close ranks): that they then
reach their slots is the same coordinator's job in-process
(tests/mission/method/test_coordinator.py::test_pentagon_loses_a_vehicle_survivors_close_ranks_and_arrive).
"""
import contextlib
import json
import os
import signal
import time

import numpy as np
import pytest

from mission.app.live import STALE_S
from mission.app.runner import LOST_AFTER_S
from mission.app.replay import FlightMeta
from mission.config.load import load_scenario
from mission.method.formation import rigidity_rank
from simproc import (CONFIGS, formation_popen, latest_mission_time, mission_setpoint_gaps, mission_time_of_last_word,
                     spawn_args, start_sim)

pytestmark = pytest.mark.slow

PENTAGON = CONFIGS / "pentagon.yaml"
SPEEDUP = 2.0   # five sim processes: kept low so their clocks do not drift apart on 2 cores
KILL_AT_S = 8.0     # mission time (vehicle clock), as the reliability issue asks
LOST_VEHICLE = 4    # alone in its process; the other four share one (less clock drift under load)
DURATION_S = 16.0


def test_killed_vehicle_is_dropped_and_the_rest_finish(tmp_path):
    scenario = load_scenario(PENTAGON)
    with contextlib.ExitStack() as stack:
        spawn = scenario.vehicles.spawn
        crew = stack.enter_context(start_sim(count=4, speedup=SPEEDUP, extra=spawn_args(spawn[:4]), fast_landing=True))
        doomed = stack.enter_context(start_sim(count=1, speedup=SPEEDUP, extra=(
            "--instance", LOST_VEHICLE, *spawn_args(spawn[LOST_VEHICLE:]))))
        endpoints = []
        for sim, i in [(crew, k) for k in range(4)] + [(doomed, 0)]:
            endpoints += ["--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}"]
        fly = formation_popen("fly", PENTAGON, "--no-assemble", "--speedup", SPEEDUP, "--duration", DURATION_S,
                              *endpoints, "--out", tmp_path)
        stack.callback(lambda: fly.poll() is None and fly.kill())
        deadline = time.monotonic() + 90
        while latest_mission_time(tmp_path) < KILL_AT_S:
            assert fly.poll() is None, fly.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "the mission never reached t = 8 s"
            time.sleep(0.2)    # polling a file (read whole each time: not too often); wall time only paces it
        os.kill(doomed.process.pid, signal.SIGKILL)
        out, _ = fly.communicate(timeout=180)
        assert fly.returncode == 3, out[-3000:]     # 3: the mission ended before the goal (cut short)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["landing_error"] is None
    lost = [e for e in report["events"] if e["event"] == "dropped"]
    assert [e["vehicle"] for e in lost] == [LOST_VEHICLE]
    # measured from when the tlog last heard the killed vehicle (on the mission clock), not from
    # when the test got round to sending the kill
    t_silent = mission_time_of_last_word(tmp_path, LOST_VEHICLE + 1)
    # the kill came once vehicle 1's raw clock (latest_mission_time) passed KILL_AT_S; the mission
    # clock is that less vehicle 1's re-anchoring offset, when its process ran ahead of the doomed one's
    steps = FlightMeta.load(tmp_path / "flight.json").clock_map(0).steps
    offset_1 = steps[-1][1] if steps else 0.0
    assert t_silent + offset_1 >= KILL_AT_S - 0.5, (t_silent, offset_1)
    detection_s = lost[0]["t"] - t_silent
    # silent STALE_S of its own clock: unhealthy; LOST_AFTER_S later: dropped (1.25 s), judged at a
    # coordinator cycle; 1.5 s on an idle machine. The judging cycle comes late by however long the
    # ground station stalled (1.525 s measured with one CPU-bound job beside the suite): the bound
    # adds the largest setpoint gap the survivors saw in their own clock (tests/simproc.py). Never
    # before it fell silent for most of that (the clocks of two processes drift a little apart).
    stall_s = max(g for s, g in mission_setpoint_gaps(tmp_path).items() if s != LOST_VEHICLE + 1)
    assert 0.5 * (STALE_S + LOST_AFTER_S) < detection_s <= STALE_S + LOST_AFTER_S + 0.25 + stall_s, \
        (detection_s, stall_s)
    # the survivors flew on towards their new slots without coming closer than the minimum separation
    assert report["min_separation_m"] >= scenario.limits.min_separation_m
    traj = np.load(tmp_path / "trajectory.npz")
    survivors = [i for i in range(scenario.vehicles.count) if i != LOST_VEHICLE]
    assert traj["t"][-1] >= DURATION_S - 0.1 and traj["active"][-1].tolist() == [True] * 4 + [False]
    assert np.all(traj["pos"][-1, survivors, 0] > scenario.vehicles.spawn[survivors, 0] + 5.0)   # on their way east
    # a rigid edge set was rebuilt for the four survivors (3n - 6 = 6 independent constraints)
    segments = json.loads((tmp_path / "flight.json").read_text())["segments"]
    assert len(segments) >= 2
    last = segments[-1]
    edges = np.asarray(last["edges"])
    assert LOST_VEHICLE not in edges
    goals = np.asarray(last["goals"])
    remap = {v: k for k, v in enumerate(survivors)}
    sub = np.vectorize(remap.get)(edges)
    pts = goals[survivors] + np.random.default_rng(0).normal(scale=1e-3, size=(4, 3))
    assert rigidity_rank(pts, sub) == 3 * 4 - 6
    print(f"last heard at t={t_silent:.2f} s, lost at t={lost[0]['t']:.2f} s (detection {detection_s:.2f} s), "
          f"largest survivor setpoint gap {stall_s:.3f} s, min separation {report['min_separation_m']:.2f} m")
