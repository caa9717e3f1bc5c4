"""Real PX4 SITL (SIH) and ArduCopter SITL instances for the `sitl` test tier.

They come from ``../shared/sitl`` next to the repository (or ``$FORMATION_SITL_DIR``): its
start-px4 / start-arducopter scripts start detached instances whose pid files go to a SITL_RUN
folder of our own, and its stop-sitl ends exactly those (by pid file), never anything by name.
Instance numbers and ports are our own: PX4 instances 4-8 (API link 14544-14548; PX4 maps
instances above 9 onto one port), ArduCopter -I 40+ on UDP 15960+.
"""
from __future__ import annotations

import ctypes
import json
import os
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SITL_DIR = Path(os.environ.get("FORMATION_SITL_DIR", REPO.parent / "shared" / "sitl"))
PX4_HOME = (47.397742, 8.545594, 488.0)     # start-px4's default home of its first instance
PX4_EAST_DEG = 0.000073                       # start-px4: instance k this much further east (5.5 m)


_PR_CAPBSET_DROP = 24     # prctl(2)
_CAP_SYS_NICE = 23        # capability(7)


def _without_realtime() -> None:
    """Run in the child before it execs the start script (as root here): drop CAP_SYS_NICE from its
    capability bounding set, so neither the script nor PX4 can take real-time scheduling.

    PX4 SITL started by root runs its threads SCHED_FIFO (measured: sih, the estimator and rate
    work queues at priority 99, commander 90, logger 74, MAVLink 50): three of them at speed factor 3
    took ~1.4 of this host's 2 cores ahead of every ordinary process, and `formation fly` (with
    another test suite on the rest) fell behind its own sockets: 7 MB of telemetry queued on each,
    COMMAND_ACKs and PARAM_VALUEs read seconds after they came, parameter reads failed after 8
    attempts. Without the capability (and with RLIMIT_RTPRIO 0) PX4 starts ordinary threads, as a
    SITL started without root does: ACKs came back in 1-20 ms on the same loaded host. The cost:
    PX4's sensor pipeline is no longer ahead of everything else; once (speed factor 2, host
    saturated) one instance reported "No valid data from Baro 0" after arming and failed safe."""
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        return      # no capability to drop: PX4 cannot take real-time priority anyway
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_CAPBSET_DROP, _CAP_SYS_NICE, 0, 0, 0)   # best effort: a failure only keeps RT


def available() -> str | None:
    """None when real SITL can be started here, else why not (the skip reason)."""
    for name in ("start-px4", "start-arducopter", "stop-sitl", "px4/px4", "arducopter/arducopter"):
        if not (SITL_DIR / name).exists():
            return f"real SITL not found: {SITL_DIR / name} is missing (set FORMATION_SITL_DIR)"
    return None


@dataclass
class SitlFleet:
    """Instances started by one start-* call, stopped together (by their pid files)."""
    kind: str                      # "px4" | "arducopter"
    count: int
    speedup: float
    endpoints: list[str]
    run_dir: Path
    log: list[str] = field(default_factory=list)

    def stop(self) -> None:
        subprocess.run([str(SITL_DIR / "stop-sitl")], env={**os.environ, "SITL_RUN": str(self.run_dir)},
                       check=False, timeout=30, capture_output=True)

    def pids(self) -> list[int]:
        pattern = "px4/*/px4.pid" if self.kind == "px4" else "arducopter/*/ap.pid"
        return [int(p.read_text()) for p in sorted(self.run_dir.glob(pattern)) if p.read_text().strip()]


def start(kind: str, count: int, speedup: float = 1.0, *, first: int | None = None,
          homes: list[tuple[float, ...]] | None = None, run_dir: Path | None = None) -> SitlFleet:
    """Start `count` instances of PX4 ("px4") or ArduCopter ("arducopter") at the given speedup."""
    run_dir = Path(run_dir or tempfile.mkdtemp(prefix=f"sitl-{kind}-"))
    env = {**os.environ, "SITL_RUN": str(run_dir)}
    if kind == "px4":
        first = 4 if first is None else first
        if first + count - 1 > 9:
            raise ValueError("PX4 SITL instances above 9 all send to one port: use 0-9")
        env.update(PX4_I0=str(first), PX4_SIM_SPEED_FACTOR=f"{speedup:g}")
        if homes:
            env["PX4_HOMES"] = ";".join(",".join(f"{v:.7f}" for v in h) for h in homes)
        endpoints = [f"udpin:127.0.0.1:{14540 + first + k}" for k in range(count)]
        script = "start-px4"
    elif kind == "arducopter":
        first = 40 if first is None else first
        base = 15960 + (first - 40)
        env.update(AP_I0=str(first), AP_UDP_BASE=str(base), AP_SPEEDUP=f"{speedup:g}")
        if homes:
            env["AP_HOMES"] = ";".join(",".join(f"{v:.7f}" for v in h) for h in homes)
        endpoints = [f"udpin:127.0.0.1:{base + k}" for k in range(count)]
        script = "start-arducopter"
    else:
        raise ValueError(f"kind must be 'px4' or 'arducopter', got {kind!r}")
    # output to a file: the instances it leaves running hold on to its stdout
    started = run_dir / "started.txt"
    with open(started, "w") as f:
        subprocess.run([str(SITL_DIR / script), str(count)], env=env, stdout=f, stderr=subprocess.STDOUT,
                       stdin=subprocess.DEVNULL, timeout=60, check=True, preexec_fn=_without_realtime)
    fleet = SitlFleet(kind, count, speedup, endpoints, run_dir, started.read_text().splitlines())
    if len(fleet.pids()) != count:
        fleet.stop()
        raise RuntimeError(f"{script} {count}: {len(fleet.pids())} instance(s) started: {fleet.log}")
    return fleet


def report(out_dir: Path) -> dict:
    return json.loads((Path(out_dir) / "report.json").read_text())
