"""Physics + controller throughput of sim_vehicle for N = 1, 10, 100, 1000 (run by hand).

Prints steps per second and the real-time factor at the fleet's step rate (250 Hz):
RTF = (sim seconds advanced) / (wall seconds spent), so RTF >= 1 means N vehicles
can be hosted in real time by one process (before MAVLink is added on top).
CPU time is printed next to wall time: on a shared machine the wall figures include
time other processes held the core, the CPU figures do not.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from sim_vehicle.controller import CascadedController, SetpointBatch
from sim_vehicle.physics import QuadFleet


# issue 10's targets for physics + controller per 250 Hz step (CPU ms), by fleet size
TARGET_MS = {1: 0.05, 3: 0.05, 10: 0.05, 1000: 1.0}


def bench(n: int, min_wall_s: float) -> tuple[float, float]:
    """(wall s, CPU s) per physics+controller step for n vehicles tracking a moving setpoint.

    Only the controller update and the physics step are timed: the setpoint batch is built
    outside the timed part (the server builds it at the autopilot rate, not per step)."""
    fleet = QuadFleet(n)
    ctrl = CascadedController(n)
    fleet.pos[:, 2] = -5.0  # start airborne so every code path (not the ground clamp) is timed
    fleet.on_ground[:] = False
    fleet.motor[:] = fleet.airframe.hover_command
    nan3 = np.full((n, 3), np.nan)
    offsets = np.column_stack([np.arange(n) * 0.1, np.zeros(n), np.full(n, -5.0)])
    steps, wall, cpu = 0, 0.0, 0.0
    while wall < min_wall_s:
        # A 3 m/s north ramp with velocity feed-forward, as the coordinator streams it.
        sp = SetpointBatch(pos=offsets + [3.0 * fleet.t, 0.0, 0.0], vel=np.tile([3.0, 0.0, 0.0], (n, 1)),
                           acc=nan3, yaw=np.zeros(n), yaw_rate=np.full(n, np.nan))
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(50):
            fleet.step(ctrl.update(fleet.t, fleet, sp))
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        steps += 50
    if not np.all(np.isfinite(fleet.pos)):
        raise RuntimeError(f"N={n}: state went non-finite during the benchmark")
    return wall / steps, cpu / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="wall time per fleet size (default 2)")
    parser.add_argument("--sizes", type=str, default="1,10,100,1000", help="comma-separated fleet sizes")
    args = parser.parse_args()
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        parser.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if any(s < 1 for s in sizes) or not args.seconds > 0:
        parser.error("--sizes must be positive and --seconds > 0")
    dt = QuadFleet(1).dt
    print(f"{'N':>6} {'steps/s':>9} {'ms/step':>8} {'RTF@250Hz':>9} | {'cpu steps/s':>11} {'cpu ms/step':>11} "
          f"{'cpu RTF':>8} | {'vehicle-steps/s':>15} | {'target ms':>9} {'ratio':>6}")
    bench(1, 0.05)   # load the compiled kernels (numba's cache) before anything is timed
    for n in sizes:
        wall, cpu = bench(n, args.seconds)
        target = TARGET_MS.get(n)
        versus = f"{target:>9.3f} {cpu * 1e3 / target:>6.2f}" if target else f"{'-':>9} {'-':>6}"
        print(f"{n:>6} {1 / wall:>9.0f} {wall * 1e3:>8.3f} {dt / wall:>9.2f} | {1 / cpu:>11.0f} {cpu * 1e3:>11.3f} "
              f"{dt / cpu:>8.2f} | {n / wall:>15.0f} | {versus}  (ratio = CPU ms / target; <= 1 meets it)")


if __name__ == "__main__":
    main()
