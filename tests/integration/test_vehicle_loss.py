"""A vehicle lost mid-flight (its sim-vehicle process killed) during `formation fly` of the pentagon:
the coordinator detects it, drops it, rebuilds a rigid edge set for the rest, and the survivors
finish with no collision; the report lists the event and its time."""
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mission.config import load_scenario
from mission.formation import rigidity_rank
from simproc import latest_mission_time, start_sim

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
PENTAGON = REPO / "configs" / "pentagon.yaml"
SPEEDUP = 2.0   # five sim processes: kept low so their clocks do not drift apart on 2 cores
KILL_AT_S = 8.0     # mission time (vehicle clock), as the reliability issue asks
LOST_VEHICLE = 4    # alone in its process; the other four share one (less clock drift under load)


def test_killed_vehicle_is_dropped_and_the_rest_finish(tmp_path):
    scenario = load_scenario(PENTAGON)
    with contextlib.ExitStack() as stack:
        spawn = [",".join(f"{v:.6g}" for v in p) for p in scenario.vehicles.spawn]
        crew = stack.enter_context(start_sim(count=4, speedup=SPEEDUP, extra=[
            a for k in range(4) for a in ("--spawn", spawn[k])]))
        doomed = stack.enter_context(start_sim(count=1, speedup=SPEEDUP, extra=(
            "--instance", LOST_VEHICLE, "--spawn", spawn[LOST_VEHICLE])))
        endpoints = []
        for sim, i in [(crew, k) for k in range(4)] + [(doomed, 0)]:
            endpoints += ["--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}"]
        fly = subprocess.Popen([sys.executable, "-m", "mission.cli", "fly", str(PENTAGON), "--no-assemble",
                                "--speedup", str(SPEEDUP), *endpoints, "--out", str(tmp_path)],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stack.callback(lambda: fly.poll() is None and fly.kill())
        deadline = time.monotonic() + 90
        while (t_now := latest_mission_time(tmp_path)) < KILL_AT_S:
            assert fly.poll() is None, fly.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "the mission never reached t = 8 s"
            time.sleep(0.05)   # polling a file: wall time only paces the polling
        os.kill(doomed.process.pid, signal.SIGKILL)
        t_kill = latest_mission_time(tmp_path)
        out, _ = fly.communicate(timeout=180)
        assert fly.returncode == 0, out[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    lost = [e for e in report["events"] if e["event"] == "dropped"]
    assert [e["vehicle"] for e in lost] == [LOST_VEHICLE]
    detection_s = lost[0]["t"] - t_kill
    assert 0.0 < detection_s <= 1.5, detection_s
    # the survivors reached their new slots without coming closer than the minimum separation
    assert report["reached"]
    assert report["min_separation_m"] >= scenario.limits.min_separation_m
    # a rigid edge set was rebuilt for the four survivors (3n - 6 = 6 independent constraints)
    segments = json.loads((tmp_path / "flight.json").read_text())["segments"]
    assert len(segments) >= 2
    last = segments[-1]
    edges = np.asarray(last["edges"])
    assert LOST_VEHICLE not in edges
    survivors = [i for i in range(scenario.vehicles.count) if i != LOST_VEHICLE]
    goals = np.asarray(last["goals"])
    remap = {v: k for k, v in enumerate(survivors)}
    sub = np.vectorize(remap.get)(edges)
    pts = goals[survivors] + np.random.default_rng(0).normal(scale=1e-3, size=(4, 3))
    assert rigidity_rank(pts, sub) == 3 * 4 - 6
    print(f"kill at t={t_kill:.2f} s, lost at t={lost[0]['t']:.2f} s (detection {detection_s:.2f} s), "
          f"settle {report['settle_time_s']} s, min separation {report['min_separation_m']:.2f} m")
