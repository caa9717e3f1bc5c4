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


@contextlib.contextmanager
def start_sim(count: int = 1, persona: str = "px4", speedup: float = 5.0, extra=()):
    """Run sim-vehicle until the with-block ends (killed on exit, also on failure)."""
    for attempt in range(3):   # another test may grab the ports between our check and the bind
        base = free_base_port(count)
        cmd = [sys.executable, "-m", "sim_vehicle", "--count", str(count), "--persona", persona,
               "--speedup", str(speedup), "--base-port", str(base), *map(str, extra)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        output: list[str] = []
        deadline = time.monotonic() + READY_TIMEOUT_S
        ready = False
        while time.monotonic() < deadline and proc.poll() is None:
            r, _, _ = select.select([proc.stdout], [], [], 0.2)
            if r:
                line = proc.stdout.readline()
                output.append(line.rstrip("\n"))
                if line.startswith("sim-vehicle ready"):
                    ready = True
                    break
        if ready:
            break
        rest = proc.communicate(timeout=5)[0] if proc.poll() is not None else ""
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        text = "\n".join(output) + (rest or "")
        if "cannot listen" not in text or attempt == 2:
            raise RuntimeError(f"sim-vehicle did not start: {' '.join(cmd)}\n{text}")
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
        if proc.stdout:
            proc.stdout.close()
