"""Starts the built-in simulated vehicles a scenario asks for, as `sim-vehicle` processes.

The vehicles use the PX4 SITL port layout (vehicle i sends to base+i, listens on base+40+i,
system id i+1), ``vehicles_per_process`` to a process, each process told its first instance.
PX4's layout only holds 40 vehicles (vehicle 40 would send to vehicle 0's listen port), so larger
fleets listen from base+N on instead; the coordinator answers the address it hears from, so it
never needs the listen ports.

Each vehicle also has its persona's ground-station link, as the real SITLs: PX4 sends to UDP 14550
(QGroundControl shows every vehicle of the run live) from 18570+i, ArduPilot serves TCP 5760+10i
(mavproxy.py --master tcp:127.0.0.1:5760). Those ports move with the base port (the same offsets
from it as PX4's from 14540), so runs on different base ports - tests in parallel - do not
collide; only the GCS port 14550 is shared, as by a PX4 SITL fleet. A port that is taken anyway
costs that vehicle its GCS link, with a warning, not the run.

With a signing key in the scenario (``security``), the key reaches the processes through a file
only (``--signing-key-file``, mode 0600 in a private temporary directory, removed when the
vehicles stop): never on a command line, which anyone can read in ``ps``.
"""
from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections import deque
from dataclasses import dataclass

from contracts.constants import AP_TCP_BASE, AP_TCP_STEP, PX4_BASE_PORT, PX4_GCS_LOCAL_BASE, PX4_LISTEN_OFFSET
from mission.config.types import Scenario


@dataclass(frozen=True)
class Endpoint:
    """How the coordinator reaches one vehicle."""
    url: str             # pymavlink connection string
    sysid: int


def vehicle_endpoints(base_port: int, count: int) -> list[Endpoint]:
    # Like PX4 SITL: listen on the port the vehicle sends to; answer the address it came from.
    return [Endpoint(f"udpin:127.0.0.1:{base_port + i}", i + 1) for i in range(count)]


def gcs_link_args(base_port: int, persona: str, count: int) -> list[str]:
    """sim-vehicle's GCS-link options for a fleet of `count` on `base_port` (no link where the
    shifted ports would leave 1..65535)."""
    shift = base_port - PX4_BASE_PORT
    if persona == "ardupilot":
        option, base, last = "--tcp-port", AP_TCP_BASE + shift, AP_TCP_BASE + shift + AP_TCP_STEP * (count - 1)
    else:
        option, base, last = "--gcs-local-port", PX4_GCS_LOCAL_BASE + shift, PX4_GCS_LOCAL_BASE + shift + count - 1
    return [option, str(base)] if 1 <= base and last <= 65535 else ["--no-gcs-link"]


def _fmt(v) -> str:
    return ",".join(f"{float(x):.6g}" for x in v)


def _die_with_parent() -> None:
    """In the simulator's child before exec (Linux): SIGTERM when `formation run` dies, also by
    SIGKILL, which runs no clean-up: its vehicles would otherwise simulate on at full speed."""
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # 1: PR_SET_PDEATHSIG


class _StderrWatch:
    """Reads a simulator's stderr while it runs: its warnings (a GCS port already taken) reach the
    user at once, as `formation: sim-vehicle: warning: ...`; the last lines say why it died. Read
    continuously, the pipe never fills and stalls the simulator."""

    def __init__(self, proc: subprocess.Popen):
        self.tail: deque[str] = deque(maxlen=20)
        self._thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _read(self, pipe) -> None:
        for raw in iter(pipe.readline, b""):
            line = raw.decode(errors="replace").rstrip("\n")
            self.tail.append(line)
            if line.startswith("sim-vehicle: warning:"):
                print(f"formation: {line}", file=sys.stderr, flush=True)

    def join(self) -> None:
        """Once the simulator exited: wait until what it wrote last is read (the pipe's end)."""
        self._thread.join(timeout=2.0)

    def last_line(self) -> str:
        self.join()
        return next((line for line in reversed(self.tail) if line.strip()), "")


class SimVehicles:
    """Context manager owning the sim-vehicle processes of one `formation run`."""

    def __init__(self, scenario: Scenario, speedup: float, base_port: int | None = None,
                 extra_args: tuple[str, ...] = ()):
        self.scenario = scenario
        self.speedup = speedup
        self.base_port = scenario.sim.base_port if base_port is None else base_port
        self.extra_args = tuple(extra_args)
        self.procs: list[subprocess.Popen] = []
        self._stderr: list[_StderrWatch] = []
        self._key_dir: str | None = None
        self.key_file: str | None = None

    def _write_key_file(self) -> str | None:
        key = self.scenario.security.signing_key
        if key is None:
            return None
        if self.key_file is None:
            self._key_dir = tempfile.mkdtemp(prefix="formation-key-")      # 0700
            path = os.path.join(self._key_dir, "signing.key")
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w", encoding="ascii") as f:
                f.write(key.hex() + "\n")
            self.key_file = path
        return self.key_file

    def commands(self) -> list[list[str]]:
        sim, n = self.scenario.sim, self.scenario.vehicles.count
        per = max(1, sim.vehicles_per_process)
        cmds = []
        for first in range(0, n, per):
            count = min(per, n - first)
            cmd = [sys.executable, "-m", "sim_vehicle", "--count", str(count), "--instance", str(first),
                   "--base-port", str(self.base_port), "--persona", sim.persona,
                   "--speedup", f"{self.speedup:g}", "--home", _fmt(sim.home), "--seed", str(self.scenario.seed)]
            if n > PX4_LISTEN_OFFSET:
                cmd += ["--listen-port", str(self.base_port + n)]
            cmd += gcs_link_args(self.base_port, sim.persona, n)
            for spawn in self.scenario.vehicles.spawn[first:first + count]:
                cmd += ["--spawn", _fmt(spawn)]
            if sim.airframe != "auto":
                cmd += ["--airframe", sim.airframe]
            if any(sim.wind_enu_mps):
                cmd += ["--wind", _fmt(sim.wind_enu_mps)]
            if sim.gust_std_mps > 0:
                cmd += ["--gust", f"{sim.gust_std_mps:g}"]
            if sim.gust_length_m > 0:
                cmd += ["--gust-length", f"{sim.gust_length_m:g}"]
            if sim.airframe_spread > 0:
                cmd += ["--airframe-spread", f"{sim.airframe_spread:g}"]
            if sim.gps_noise_m > 0:
                cmd += ["--gps-noise", f"{sim.gps_noise_m:g}"]
            if self.scenario.security.signing_key is not None:
                cmd += ["--signing-key-file", self._write_key_file()]
            cmds.append(cmd + list(self.extra_args))
        return cmds

    def endpoints(self) -> list[Endpoint]:
        return vehicle_endpoints(self.base_port, self.scenario.vehicles.count)

    def start(self) -> "SimVehicles":
        try:
            for cmd in self.commands():
                # Own process group: a Ctrl-C in the terminal reaches the coordinator, which lands the
                # vehicles first and only then stops the simulators.
                self.procs.append(subprocess.Popen(
                    cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
                    preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None))
                self._stderr.append(_StderrWatch(self.procs[-1]))
        except BaseException:
            self.stop()
            raise
        return self

    def check_alive(self) -> None:
        for p, watch in zip(self.procs, self._stderr):
            if p.poll() is not None:
                raise RuntimeError(f"sim-vehicle exited with code {p.returncode}: {watch.last_line()}")

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for watch in self._stderr:
            watch.join()                   # then its pipe can close
        for p in self.procs:
            if p.stderr:
                p.stderr.close()
        self.procs.clear()
        self._stderr.clear()
        if self._key_dir is not None:
            shutil.rmtree(self._key_dir, ignore_errors=True)
            self._key_dir = self.key_file = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
