"""Start `python -m sim_vehicle` as a real subprocess on free loopback ports, for tests.

    with start_sim(count=2, persona="px4", speedup=5.0) as sim:
        sim.base_port   # vehicle i sends to base_port+i, listens on base_port+40+i

Base ports are picked at random in 20000-40000 (steps of 100, never PX4's 14540, so tests can run
next to each other and next to a real SITL) and checked free by binding all 2 x count ports.
"""
from __future__ import annotations

import contextlib
import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

READY_TIMEOUT_S = 15.0


@dataclass
class SimProcess:
    base_port: int
    count: int
    process: subprocess.Popen
    output: list[str]

    def listen_port(self, i: int = 0) -> int:
        return self.base_port + 40 + i

    def send_port(self, i: int = 0) -> int:
        return self.base_port + i


def _ports_free(base: int, count: int) -> bool:
    socks = []
    try:
        for port in [base + i for i in range(count)] + [base + 40 + i for i in range(count)]:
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
    if count > 40:
        raise ValueError(f"count {count}: at most 40 vehicles per base port")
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


@contextlib.contextmanager
def start_sim(count: int = 1, persona: str = "px4", speedup: float = 5.0, extra=()):
    """Run sim-vehicle until the with-block ends (killed on exit, also on failure)."""
    for attempt in range(3):   # another test may grab the ports between our check and the bind
        base = free_base_port(count)
        cmd = [sys.executable, "-m", "sim_vehicle", "--count", str(count), "--persona", persona,
               "--speedup", str(speedup), "--base-port", str(base), *map(str, extra)]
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
