"""`formation fly` never arms a fleet set up about the wrong origin, and never leaves an armed one
without a plan. Three sim-vehicles (speedup 5) per test, watched by a pymavlink ground station
(MavClient, system id 250, on the vehicles' listen ports) that reads their heartbeats throughout.

- far origin: ArduPilot-persona vehicles at ArduPilot SITL's home (-35.36, 149.17), a config
  whose sim.home is PX4's Zurich: exit 2, one line naming vehicle 1 and its distance, nothing
  armed (no ARM command sent, every heartbeat disarmed);
- origin from the vehicles: PX4-persona vehicles there and triangle.yaml (no home): the origin is
  vehicle 1's HOME_POSITION, said at start; the fleet assembles and flies (cut at 3 s, so exit 3);
- an error after arming: the assembly times out (ArduPilot, --assemble-timeout 0.1 s), Ctrl-C
  mid-assembly (PX4), or one vehicle reports its barometer failing mid-assembly (PX4, failure
  injection): every vehicle that was in the air is landed and disarmed when `fly` exits (1, 130,
  1), and stderr says per vehicle what was done.
"""
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from bridge.autopilots import strategy_for
from bridge.tlog import direction_of, read_tlog
from simproc import start_sim, watch_vehicles

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "configs" / "triangle.yaml"
SPEEDUP = 5.0
ARDUPILOT_HOME = "-35.363262,149.165237,584"   # ArduPilot SITL's default home (CMAC, Canberra)
mav = mavutil.mavlink


def fly(config, sim, *args: str, out: Path) -> subprocess.Popen:
    endpoints = [a for i in range(3) for a in ("--endpoint", f"udpin:127.0.0.1:{sim.send_port(i)}")]
    return subprocess.Popen([sys.executable, "-m", "mission.app.cli", "fly", "--no-plots", str(config), *endpoints,
                             "--speedup", str(SPEEDUP), "--out", str(out), *args],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Watch:
    """Every heartbeat's armed flag and the highest altitude seen, per vehicle, while pumping."""

    def __init__(self, clients):
        self.clients = clients
        self.armed_ever = [False] * len(clients)
        self.peak_alt = [0.0] * len(clients)

    def pump(self, wall_s: float = 0.005) -> None:
        # everything queued, then a short sleep: time slices per client fell behind the vehicles'
        # streams at speedup 5 (the watcher saw the climb only after the whole mission). Each
        # drain bounded: a watcher starved of CPU parsed slower than the vehicles streamed (at the
        # coordinator's 50 Hz x speedup 5), its first drain never returned, and `until` never
        # looked at its condition again - the Ctrl-C came after the landing
        for i, c in enumerate(self.clients):
            c.drain(max_s=0.05)
            self.armed_ever[i] |= c.armed()
            self.peak_alt[i] = max(self.peak_alt[i], -c.latest["LOCAL_POSITION_NED"].z)
        time.sleep(wall_s)

    def until(self, pred, what: str, wall_s: float) -> None:
        end = time.monotonic() + wall_s
        while not pred():
            assert time.monotonic() < end, f"{what} not within {wall_s:g} s wall"
            self.pump()

    def finish(self, proc: subprocess.Popen, wall_s: float = 120.0, stderr=None) -> tuple[str, str]:
        """Wait for `fly` while reading the vehicles (their sockets must not fill), then read the
        heartbeats the vehicles sent after it exited. `stderr`: a StderrLines already reading it."""
        self.until(lambda: proc.poll() is not None, "formation fly exiting", wall_s)
        out, err = proc.communicate() if stderr is None else (proc.stdout.read(), stderr.text())
        for c in self.clients:
            c.drain(max_s=30.0)     # what queued up before the exit: the heartbeat awaited next is fresh
            c.latest.pop("HEARTBEAT", None)
        self.until(lambda: all("HEARTBEAT" in c.latest for c in self.clients), "a heartbeat after the exit", 10.0)
        return out, err


class StderrLines:
    """`fly`'s stderr read line by line while it runs (its progress: "assembly phase 1/3 done")."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self.thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self.thread.start()

    def _read(self, f) -> None:
        for line in iter(f.readline, ""):
            self.lines.append(line)

    def said(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def text(self) -> str:
        self.thread.join(10)
        return "".join(self.lines)


def test_far_origin_exits_2_with_nothing_armed(tmp_path):
    config = tmp_path / "zurich_triangle.yaml"
    config.write_text(TRIANGLE.read_text() + "sim: {home: [47.397742, 8.545594, 488]}\n")
    with start_sim(count=3, persona="ardupilot", speedup=SPEEDUP, extra=("--home", ARDUPILOT_HOME)) as sim, \
            watch_vehicles(sim, 3) as clients:
        watch = Watch(clients)
        out, err = watch.finish(fly(config, sim, out=tmp_path / "out"))
    refusal = [line for line in err.splitlines() if "nothing armed" in line]
    assert len(refusal) == 1 and refusal[0] == err.strip().splitlines()[-1], err
    assert refusal[0].startswith("formation: vehicle 1 is "), err
    assert "m from the origin (47.40,8.55,488) - beyond geofence.max_distance 1000 m; nothing armed" in refusal[0]
    assert int(refusal[0].split()[4]) > 16_000_000       # Canberra to Zurich, 16,500 km
    assert not any(watch.armed_ever), "a vehicle was armed"
    sent = [r.msg for r in read_tlog(tmp_path / "out" / "flight.tlog", types={"COMMAND_LONG"})
            if direction_of(r.msg) == "out"]
    assert not [m for m in sent if m.command in (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE,
                                                 mav.MAV_CMD_NAV_TAKEOFF)], sent


def test_origin_from_the_first_vehicles_home(tmp_path):
    out = tmp_path / "out"
    with start_sim(count=3, persona="px4", speedup=SPEEDUP, extra=("--home", ARDUPILOT_HOME),
                   fast_landing=True) as sim, \
            watch_vehicles(sim, 3) as clients:
        watch = Watch(clients)
        home = clients[0].latest.get("HOME_POSITION") or clients[0].wait(
            lambda: clients[0].latest.get("HOME_POSITION"), "vehicle 1's HOME_POSITION")
        proc = fly(TRIANGLE, sim, "--duration", "3", out=out)
        _, err = watch.finish(proc)
    assert proc.returncode == 3, err[-3000:]       # cut short of the goal at 3 s, landed and disarmed
    said = [line for line in err.splitlines() if line.startswith("formation: origin ")]
    assert len(said) == 1 and said[0].endswith("from vehicle 1's HOME_POSITION"), err[-3000:]
    report = json.loads((out / "report.json").read_text())
    lat, lon, alt = report["origin"]["lla"]
    assert report["origin"]["from"] == "vehicle 1's HOME_POSITION"
    assert (lat, lon, alt) == pytest.approx((home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3),
                                            abs=1e-6)
    assert report["landing_error"] is None and all(watch.armed_ever) and min(watch.peak_alt) > 4.0
    assert not any(c.armed() for c in clients)


@pytest.mark.parametrize("persona,how,code", [("ardupilot", "assembly timeout", 1), ("px4", "Ctrl-C", 130),
                                               ("px4", "a sensor failure", 1)])
def test_an_error_after_arming_lands_every_vehicle(tmp_path, persona, how, code):
    spawn = [a for p in ("0,0,0", "3,0,0", "6,0,0") for a in ("--spawn", p)]   # in a row, off the slots
    extra = ("--param", "SYS_FAILURE_EN=1") if how == "a sensor failure" else ()
    with start_sim(count=3, persona=persona, speedup=SPEEDUP, extra=(*spawn, *extra), fast_landing=True) as sim, \
            watch_vehicles(sim, 3) as clients:
        watch = Watch(clients)
        if how == "assembly timeout":
            # the first phase climbs >= 3 m: >= 1 s of vehicle time, >= 0.2 s wall at speedup 5
            # however fast the host (0.5 s was met by a quiet one: 0.3-0.4 s a phase)
            proc = fly(TRIANGLE, sim, "--assemble-timeout", "0.1", out=tmp_path)
        else:
            proc = fly(TRIANGLE, sim, out=tmp_path)
            stderr = StderrLines(proc)
            # mid-assembly: every vehicle in the air, the first phase under way - or, by `fly`'s
            # own word, the first phase (the climb) done and the second under way: a watcher
            # starved of CPU (two test workers and a busy process on 2 cores) read the climb from
            # its socket only after the whole mission, and the interrupt came after the landing
            watch.until(lambda: min(watch.peak_alt) > 3.0 or stderr.said("assembly phase 1/3 done")
                        or proc.poll() is not None, "the climb", 60.0)
            if how == "Ctrl-C":
                proc.send_signal(signal.SIGINT)
            else:   # vehicle 2's barometer stops (PX4's `failure baro off`), from our ground station
                clients[1].mav.command_long_send(2, 1, mav.MAV_CMD_INJECT_FAILURE, 0, mav.FAILURE_UNIT_SENSOR_BARO,
                                                 mav.FAILURE_TYPE_OFF, 0, 0, 0, 0, 0)
        _, err = watch.finish(proc, stderr=None if how == "assembly timeout" else stderr)
    assert proc.returncode == code, err[-3000:]
    strategy = strategy_for(clients[0].latest["HEARTBEAT"].autopilot, 1)
    assert all(watch.armed_ever) and min(watch.peak_alt) > 1.0, (watch.peak_alt, err[-3000:])
    # every vehicle down and disarmed when `fly` exits
    assert not any(c.armed() for c in clients), [strategy.decode_mode(c.latest["HEARTBEAT"].base_mode,
                                                                      c.latest["HEARTBEAT"].custom_mode)
                                                 for c in clients]
    assert all(-c.latest["LOCAL_POSITION_NED"].z < 0.3 for c in clients)
    assert {"Ctrl-C": "interrupted; landing every armed vehicle", "assembly timeout": "not reached within 0.1 s",
            "a sensor failure": "aborted: vehicle 2: sensors failing: barometer"}[how] in err, err[-3000:]
    for sysid in (1, 2, 3):
        assert f"formation: vehicle {sysid}: LAND; disarmed" in err, err[-3000:]
    lands = {r.msg.target_system for r in read_tlog(tmp_path / "flight.tlog", types={"COMMAND_LONG"})
             if direction_of(r.msg) == "out" and r.msg.command == mav.MAV_CMD_NAV_LAND}
    assert lands == {1, 2, 3}
