"""Start `python -m sim_vehicle` as a real subprocess on free loopback ports, for tests.

    with start_sim(count=2, persona="px4", speedup=5.0) as sim:
        sim.base_port   # vehicle i sends to base_port+i, listens on base_port+40+i

`MavClient` is a minimal pymavlink ground station for tests that wait in vehicle time.
`formation(...)` / `formation_popen(...)` run the `formation` command (python -m mission.app.cli) from
the repository root, as every integration test does.

Base ports are picked at random in 20000-40000 (steps of 100, never PX4's 14540, so tests can run
next to each other and next to a real SITL) and checked free by binding all 2 x count ports.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import random
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink import mavutil

from bridge.tlog import read_tlog
from contracts.constants import PX4_LISTEN_OFFSET
from mission.app.live import setpoint_timing
from mission.app.replay import FlightMeta
from mission.config.load import load_scenario

READY_TIMEOUT_S = 15.0
REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
TRIANGLE = str(CONFIGS / "triangle.yaml")
TRIANGLE_SLOTS = ("0,4,0", "4,4,0", "4,0,0")      # triangle.yaml's vehicles.spawn (ENU)
# The integration tests check the coordinator, the links and the autopilot logic on vehicles that
# do what they are told: `formation run` and sim-vehicle are started with this airframe unless a
# test asks for another (tests/sim_vehicle/test_calibration.py flies the calibrated ones).
IDEAL = "ideal"
# Landing as each persona lands, only quicker from height: 2.5 m/s, tapering (PX4) or stepping
# (ArduCopter) down to the persona's own final landing speed over the last 4 m. A UDP flight ends
# in a landing from 10-30 m that its test needs to end landed and disarmed, and the default profile
# (PX4 1.5 m/s, slowing to 0.7 m/s below 10 m; ArduCopter 0.5 m/s below 10 m) spent up to 28 s of
# vehicle time on it. Not steeper: with 3 m/s stepping down to 0.7 m/s at 2 m, one PX4 vehicle of
# a loaded suite run sat on the ground in AUTO.LAND, hopping, and never detected its landing (not
# reproduced alone). `formation run` gets it unless a test gives its own --sim-param;
# start_sim(fast_landing=True). The default profile is tests/sim_vehicle/test_autopilot.py's and
# test_coordinator_loss.py's (its failsafe landing).
FAST_LANDING = {"px4": ("MPC_Z_V_AUTO_DN=2.5", "MPC_LAND_ALT1=4", "MPC_LAND_ALT2=1.5"),
                "ardupilot": ("LAND_SPEED_HIGH=250", "LAND_ALT_LOW=400")}


def formation(*args, timeout: float = 240.0, plots: bool = False) -> subprocess.CompletedProcess:
    """`formation ARGS...` to completion (text output captured); TimeoutExpired past `timeout` s wall.

    On the timeout it is interrupted (SIGINT: `formation run` stops the sim-vehicle processes it
    started, in their own sessions) before it is killed: a SIGKILLed `formation run` leaves its
    vehicles simulating at full speed, loading the machine for every test after it."""
    proc = formation_popen(*args, merge_stderr=False, plots=plots)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        stop(proc)
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def stop(proc: subprocess.Popen, grace_s: float = 15.0) -> None:
    """Interrupt a `formation` process (it lands, then stops what it started; a second interrupt
    cuts the landing short, the clean-up still runs), then kill it."""
    for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGINT, 5.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            break
        proc.send_signal(sig)
        try:
            proc.communicate(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue


def formation_popen(*args, merge_stderr: bool = True, plots: bool = False) -> subprocess.Popen:
    """`formation ARGS...` started in the background (text pipes; stderr into stdout unless told).
    A run or fly writes no PNG plots unless asked (matplotlib costs ~6 s of CPU per flight); a
    run's vehicles are IDEAL and land FAST_LANDING unless the arguments say otherwise."""
    if args and args[0] in ("run", "fly") and not plots:
        args = (*args, "--no-plots")
    if args and args[0] == "run" and "--airframe" not in args:
        args = (*args, "--airframe", IDEAL)
    if args and args[0] == "run" and "--fast" not in args and "--sim-param" not in args:
        strs = [str(a) for a in args]
        persona = strs[strs.index("--persona") + 1] if "--persona" in strs else load_scenario(strs[1]).sim.persona
        args = (*args, *(a for p in FAST_LANDING[persona] for a in ("--sim-param", p)))
    return subprocess.Popen([sys.executable, "-m", "mission.app.cli", *map(str, args)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT if merge_stderr else subprocess.PIPE,
                            text=True)


def spawn_args(slots) -> list[str]:
    """sim-vehicle --spawn arguments for ENU slots given as "e,n,u" strings or (e, n, u) rows."""
    out = []
    for s in slots:
        out += ["--spawn", s if isinstance(s, str) else ",".join(f"{float(v):.6g}" for v in s)]
    return out


# sim-vehicle's startup line per vehicle
_VEHICLE_LINE = re.compile(r"vehicle \d+: sysid (\d+) \S+ sends to [\d.]+:(\d+) listens on [\d.]+:(\d+)")


@dataclass
class SimProcess:
    base_port: int
    count: int
    process: subprocess.Popen
    output: list[str]

    def _ports(self, i: int) -> tuple[int, int, int]:
        """(sysid, send port, listen port) of the process's i-th vehicle, as it announced them
        (so --instance / --target-port / --listen-port in extra are taken into account)."""
        found = [m.groups() for m in map(_VEHICLE_LINE.match, self.output) if m]
        return tuple(int(v) for v in found[i])

    def sysid(self, i: int = 0) -> int:
        return self._ports(i)[0]

    def send_port(self, i: int = 0) -> int:
        return self._ports(i)[1]

    def listen_port(self, i: int = 0) -> int:
        return self._ports(i)[2]


def _ports_free(base: int, count: int) -> bool:
    socks = []
    try:
        for port in [base + i for i in range(count)] + [base + PX4_LISTEN_OFFSET + i for i in range(count)]:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def free_base_port(count: int = 1) -> int:
    if count > PX4_LISTEN_OFFSET:
        raise ValueError(f"count {count}: at most {PX4_LISTEN_OFFSET} vehicles per base port")
    bases = list(range(20000, 40000, 100))
    random.shuffle(bases)
    for base in bases:
        if _ports_free(base, count):
            return base
    raise RuntimeError("no free UDP base port in 20000-40000")


def _wait_ready(proc: subprocess.Popen, output: list[str]) -> bool:
    """Read startup lines (raw fd reads: select and buffered readline do not mix) until ready."""
    fd = proc.stdout.fileno()
    buf = b""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.2)
        if not r:
            if proc.poll() is not None:
                return False
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            return False
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            output.append(line.decode(errors="replace"))
            if line.startswith(b"sim-vehicle ready"):
                return True
    return False


def _drain(proc: subprocess.Popen, output: list[str]) -> None:
    for line in iter(proc.stdout.readline, b""):
        output.append(line.decode(errors="replace").rstrip("\n"))


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port nothing holds right now (UDP, or TCP with SOCK_STREAM)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def start_sim(count: int = 1, persona: str = "px4", speedup: float = 5.0, extra=(), gcs_link: bool = False,
              airframe: str | None = IDEAL, fast_landing: bool = False):
    """Run sim-vehicle until the with-block ends (killed on exit, also on failure). The tests fly
    `--airframe ideal` unless they ask for another (None: the persona's calibrated default);
    fast_landing: the FAST_LANDING profile, for flights that land from height.
    Without gcs_link it has the API link only: its default GCS ports (18570+i, 5760+10i) are
    fixed, and tests run in parallel; a test that wants the GCS link passes free ports in `extra`."""
    for attempt in range(3):   # another test may grab the ports between our check and the bind
        base = free_base_port(count)
        cmd = [sys.executable, "-m", "sim_vehicle", "--count", str(count), "--persona", persona,
               "--speedup", str(speedup), "--base-port", str(base), *([] if gcs_link else ["--no-gcs-link"]),
               *map(str, extra)]
        if airframe is not None:
            cmd += ["--airframe", airframe]
        if fast_landing:
            cmd += [a for p in FAST_LANDING[persona] for a in ("--param", p)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        output: list[str] = []
        ready = _wait_ready(proc, output)
        if ready:
            break
        if proc.poll() is None:
            proc.kill()
        rest = proc.communicate(timeout=5)[0].decode(errors="replace")
        text = "\n".join(output) + "\n" + rest
        if "cannot listen" not in text or attempt == 2:
            raise RuntimeError(f"sim-vehicle did not start: {' '.join(cmd)}\n{text}")
    # keep draining its output so a chatty process never blocks on a full pipe
    threading.Thread(target=_drain, args=(proc, output), daemon=True).start()
    sim = SimProcess(base, count, proc, output)
    try:
        yield sim
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


# ---------------------------------------------------------------------------------------------
# A small synchronous pymavlink ground station: keeps the latest of each message, the vehicle's
# clock (time_boot_ms, sim time) and every STATUSTEXT / COMMAND_ACK, so tests wait in vehicle time.
WALL_TIMEOUT_S = 60.0


class MavClient:
    def __init__(self, url: str, source_system: int = 255, signing_key: bytes | None = None):
        self.conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=190,
                                               dialect="common", autoreconnect=False)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.latest: dict[str, object] = {}
        self.texts: list[str] = []
        self.acks: list[object] = []
        self.boot_ms = 0
        self.heartbeat_times: list[float] = []   # vehicle time (s) of each HEARTBEAT received
        self.target_system = 1

    @property
    def mav(self):
        return self.conn.mav

    @property
    def t(self) -> float:
        """Vehicle sim time in seconds, from the latest time_boot_ms."""
        return self.boot_ms / 1000.0

    def _take(self, m) -> None:
        kind = m.get_type()
        self.latest[kind] = m
        if hasattr(m, "time_boot_ms"):
            self.boot_ms = max(self.boot_ms, m.time_boot_ms)
        if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.heartbeat_times.append(self.t)
        elif kind == "STATUSTEXT":
            self.texts.append(m.text)
        elif kind == "COMMAND_ACK":
            self.acks.append(m)

    def pump(self, wall_s: float = 0.05) -> None:
        end = time.monotonic() + wall_s
        while True:
            m = self.conn.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if m is None:
                return
            self._take(m)
            if time.monotonic() >= end:
                return

    def drain(self, max_s: float = math.inf) -> None:
        """Read whatever queued up without waiting: a socket left unread fills, and the kernel then
        drops what arrives next (a COMMAND_ACK waited for in vain). At most `max_s` of wall time:
        a client starved of CPU may take in frames slower than the vehicle sends them, and then a
        drain without a bound never returns."""
        end = time.monotonic() + max_s
        while (m := self.conn.recv_msg()) is not None:
            self._take(m)
            if time.monotonic() >= end:
                return

    def wait(self, pred, what: str, wall_timeout: float = WALL_TIMEOUT_S):
        end = time.monotonic() + wall_timeout
        while time.monotonic() < end:
            self.pump(0.02)
            value = pred()
            if value:
                return value
        raise AssertionError(f"timed out waiting for {what}; last texts {self.texts[-5:]}")

    def wait_sim(self, seconds: float) -> None:
        """Let `seconds` of vehicle time pass (by telemetry, not by sleeping)."""
        self.wait(lambda: self.latest.get("LOCAL_POSITION_NED"), "telemetry")
        t_end = self.t + seconds
        self.wait(lambda: self.t >= t_end, f"{seconds} s of vehicle time")

    def pos(self):
        m = self.latest["LOCAL_POSITION_NED"]
        return m.x, m.y, m.z

    def vel(self):
        m = self.latest["LOCAL_POSITION_NED"]
        return m.vx, m.vy, m.vz

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def command(self, cmd: int, *params: float, expect=None) -> int:
        """COMMAND_LONG, wait for its ACK; returns MAV_RESULT (asserts `expect` if given)."""
        p = list(params) + [0.0] * (7 - len(params))
        n_before = len(self.acks)
        self.mav.command_long_send(self.target_system, 1, cmd, 0, *p)
        ack = self.wait(lambda: next((a for a in self.acks[n_before:] if a.command == cmd), None), f"ACK of {cmd}")
        if expect is not None:
            assert ack.result == expect, f"command {cmd}: result {ack.result}, expected {expect}; {self.texts[-3:]}"
        return ack.result

    def set_target(self, type_mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
                   yaw: float = 0.0, yaw_rate: float = 0.0, frame: int = mavutil.mavlink.MAV_FRAME_LOCAL_NED):
        self.mav.set_position_target_local_ned_send(self.boot_ms, self.target_system, 1, frame, type_mask,
                                                    *pos, *vel, *acc, yaw, yaw_rate)

    def close(self) -> None:
        self.conn.close()


@contextlib.contextmanager
def watch_vehicles(sim: SimProcess, count: int, need=("LOCAL_POSITION_NED", "HEARTBEAT"), source_system: int = 250):
    """A MavClient per vehicle of `sim` on its listen port, announced with a GCS heartbeat (which
    makes it a peer: the vehicle streams to it too), each having heard the `need` messages."""
    clients = []
    try:
        for i in range(count):
            c = MavClient(f"udpout:127.0.0.1:{sim.listen_port(i)}", source_system=source_system)
            c.target_system = sim.sysid(i)
            clients.append(c)
        for c in clients:
            c.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                 mavutil.mavlink.MAV_STATE_ACTIVE)
            c.wait(lambda c=c: set(need) <= c.latest.keys(), "telemetry")
        yield clients
    finally:
        for c in clients:
            c.close()


_followed: dict[tuple[Path, int], tuple[int, float]] = {}   # (tlog, sysid) -> (read up to, latest boot s)


def latest_mission_time(out, sysid: int = 1) -> float:
    """Latest mission time of vehicle `sysid` in a running flight's DIR/flight.tlog (flushed per
    record; mission time from DIR/flight.json's clock at mission start: a clock re-anchored during
    the flight is known only once it is over), or -inf before the mission started.
    Polled while the flight runs: each call reads only what was written since the last one."""
    out = Path(out)
    meta_path = out / "flight.json"
    if not meta_path.exists():
        return -math.inf
    meta = json.loads(meta_path.read_text())
    t0 = meta["t0_boot_s"][meta["sysids"].index(sysid)]
    key = (out / "flight.tlog", sysid)
    offset, latest_boot = _followed.get(key, (0, -math.inf))
    for rec in read_tlog(key[0], types={"LOCAL_POSITION_NED"}, start=offset):
        if rec.msg.get_srcSystem() == sysid:
            latest_boot = rec.msg.time_boot_ms * 1e-3
        offset = rec.end
    _followed[key] = (offset, latest_boot)
    return latest_boot - t0


def mission_time_of_last_word(out, sysid: int) -> float:
    """Mission time when vehicle `sysid` was last heard, on the coordinator's clock: the slowest
    other vehicle's latest mission time when its last LOCAL_POSITION_NED arrived (the mission clock
    follows the slowest vehicle; a vehicle alone in its process may run seconds ahead of it)."""
    out = Path(out)
    meta = FlightMeta.load(out / "flight.json")
    clocks = {s: meta.clock_map(i) for i, s in enumerate(meta.sysids)}
    latest: dict[int, float] = {}
    at_last = -math.inf
    for rec in read_tlog(out / "flight.tlog", types={"LOCAL_POSITION_NED"}):
        src = rec.msg.get_srcSystem()
        if src not in clocks:
            continue
        latest[src] = float(clocks[src].mission(rec.msg.time_boot_ms * 1e-3))
        others = [t for s, t in latest.items() if s != sysid]
        if src == sysid and others:
            at_last = min(others)
    return at_last


def mission_setpoint_gaps(out) -> dict[int, float]:
    """Per system id: the largest gap between two setpoints sent to that vehicle during the mission
    of the flight in DIR `out`, in the vehicle's own clock (mission.app.live.setpoint_timing, from the
    tlog and flight.json)."""
    out = Path(out)
    meta = FlightMeta.load(out / "flight.json")
    timing = setpoint_timing(out / "flight.tlog", meta, meta.t_end_s)
    return {int(s): v["max_gap_s_vehicle"] for s, v in timing.items()}
