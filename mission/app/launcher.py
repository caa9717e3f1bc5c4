"""Starts the built-in simulated vehicles a scenario asks for, as `sim-vehicle` processes.

The vehicles use the PX4 SITL port layout (vehicle i sends to base+i, listens on base+40+i,
system id i+1), ``vehicles_per_process`` to a process, each process told its first instance.
PX4's layout only holds 40 vehicles (vehicle 40 would send to vehicle 0's listen port), so larger
fleets listen from base+N on instead; the coordinator answers the address it hears from, so it
never needs the listen ports.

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
from dataclasses import dataclass

from contracts.constants import PX4_LISTEN_OFFSET
from mission.config.types import Scenario


@dataclass(frozen=True)
class Endpoint:
    """How the coordinator reaches one vehicle."""
    url: str             # pymavlink connection string
    sysid: int


def vehicle_endpoints(base_port: int, count: int) -> list[Endpoint]:
    # Like PX4 SITL: listen on the port the vehicle sends to; answer the address it came from.
    return [Endpoint(f"udpin:127.0.0.1:{base_port + i}", i + 1) for i in range(count)]


def _fmt(v) -> str:
    return ",".join(f"{float(x):.6g}" for x in v)


def _die_with_parent() -> None:
    """In the simulator's child before exec (Linux): SIGTERM when `formation run` dies, also by
    SIGKILL, which runs no clean-up: its vehicles would otherwise simulate on at full speed."""
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # 1: PR_SET_PDEATHSIG


class SimVehicles:
    """Context manager owning the sim-vehicle processes of one `formation run`."""

    def __init__(self, scenario: Scenario, speedup: float, base_port: int | None = None,
                 extra_args: tuple[str, ...] = ()):
        self.scenario = scenario
        self.speedup = speedup
        self.base_port = scenario.sim.base_port if base_port is None else base_port
        self.extra_args = tuple(extra_args)
        self.procs: list[subprocess.Popen] = []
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
            for spawn in self.scenario.vehicles.spawn[first:first + count]:
                cmd += ["--spawn", _fmt(spawn)]
            if sim.airframe != "auto":
                cmd += ["--airframe", sim.airframe]
            if any(sim.wind_enu_mps):
                cmd += ["--wind", _fmt(sim.wind_enu_mps)]
            if sim.gust_std_mps > 0:
                cmd += ["--gust", f"{sim.gust_std_mps:g}"]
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
        except BaseException:
            self.stop()
            raise
        return self

    def check_alive(self) -> None:
        for p in self.procs:
            if p.poll() is not None:
                err = p.stderr.read().decode(errors="replace").strip() if p.stderr else ""
                raise RuntimeError(f"sim-vehicle exited with code {p.returncode}: {err.splitlines()[-1] if err else ''}")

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
            if p.stderr:
                p.stderr.close()
        self.procs.clear()
        if self._key_dir is not None:
            shutil.rmtree(self._key_dir, ignore_errors=True)
            self._key_dir = self.key_file = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
