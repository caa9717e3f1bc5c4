"""Real-time factor of one sim-vehicle server hosting N vehicles (run by hand).

The server runs its real loop (physics + controller at 250 Hz, autopilot, MAVLink encoding and
UDP sends) as fast as it can (speedup inf) with LOCAL_POSITION_NED and ATTITUDE at 50 Hz plus the
default streams, all vehicles hovering. RTF = sim seconds / wall seconds; >= 1 means the process
keeps up in real time. Telemetry goes to loopback ports nobody listens on (the kernel drops it),
so only the sender's cost is measured. With --gcs-link every vehicle also has its persona's GCS
link (PX4: the normal-mode set to a GCS port nobody listens on). The CPU real-time factor (sim
seconds per CPU second of the process) is what the RTF would be on a core of its own: on a machine
other work loads, the wall RTF understates it.

    python bench/bench_server.py --count 100 --seconds 10 [--gcs-link]
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from simproc import free_base_port, free_port  # noqa: E402

from contracts.constants import PX4_LISTEN_OFFSET  # noqa: E402
from sim_vehicle.personas import Mode  # noqa: E402
from sim_vehicle.server import SimConfig, SimServer  # noqa: E402


def bench(count: int, wall_s: float, rate_hz: float, gcs_link: bool = False) -> None:
    base = free_base_port(min(count, PX4_LISTEN_OFFSET))
    # more vehicles than the offset: base+offset.. would overlap the send ports
    listen = base + PX4_LISTEN_OFFSET if count <= PX4_LISTEN_OFFSET else 45000
    config = SimConfig(count=count, base_port=base, listen_base=listen, speedup=math.inf,
                       rates_hz=(("LOCAL_POSITION_NED", rate_hz), ("ATTITUDE", rate_hz)),
                       **(dict(gcs_link=True, gcs_local_base=free_base_port(min(count, PX4_LISTEN_OFFSET)),
                               gcs_port=free_port()) if gcs_link else {}))
    server = SimServer(config)
    ap = server.autopilot
    for i in range(count):
        ap.arm(i)
        ap.set_mode(i, Mode.TAKEOFF)
    server.step(250 * 6)     # everyone airborne and holding before timing
    def sent_total() -> int:
        return sum(link.counters.tx for link in server.endpoints + server.gcs_links if link is not None)
    sent0 = sent_total()
    sim0 = server.fleet.t
    runner = threading.Thread(target=server.run)
    t0, cpu0 = time.perf_counter(), time.process_time()
    runner.start()
    time.sleep(wall_s)
    server.stop()
    runner.join()
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    sim = server.fleet.t - sim0
    sent = sent_total() - sent0
    server.close()
    airborne = int((server.fleet.pos[:, 2] < -1.0).sum())
    print(f"N={count:4d}{' +GCS link' if gcs_link else ''}: {sim:6.2f} s sim in {wall:5.2f} s wall -> real-time "
          f"factor {sim / wall:5.2f} (CPU {sim / cpu:5.2f}); {sent / sim:8.0f} datagrams per sim second; "
          f"{airborne}/{count} airborne")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--count", type=int, action="append", help="fleet size (repeatable; default 1, 10, 100)")
    p.add_argument("--seconds", type=float, default=10.0, help="wall seconds per fleet size")
    p.add_argument("--rate", type=float, default=50.0, help="LOCAL_POSITION_NED and ATTITUDE rate, Hz")
    p.add_argument("--gcs-link", action="store_true", help="every vehicle with its persona's GCS link too")
    a = p.parse_args()
    for n in a.count or [1, 10, 100]:
        bench(n, a.seconds, a.rate, a.gcs_link)


if __name__ == "__main__":
    main()
