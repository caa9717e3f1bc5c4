"""Median coordinator step (field + constraints + integration + setpoints) for 10 / 100 / 1000
drones in a grid formation with 10 obstacles. Run by hand: python bench/bench_coordinator.py.

Targets (issue 10): <= 0.2 ms, 0.5 ms, 5 ms a step, measured on a machine ~4x faster than the
2-core CI host; each line prints the step against its target as a ratio (> 1: slower). The
reference formation is fed back as the measured state (no physics), so only the coordinator is
timed. The step's kernels are compiled (mission.method.kernels): an untimed step of a separate
coordinator first loads them from numba's cache (or compiles them, ~1 min on a fresh checkout).
Both wall time (perf_counter) and the process's CPU time (process_time, so LAPACK's threads
count too) are reported: on a shared machine the CPU time is the figure that does not
depend on the other processes.

From 100 drones a second line splits the step's CPU time by stage (medians a step, from a
second run with each stage's entry point wrapped in a timer): forces (field, separation,
leash, caps), assembly of the constraint system, its factorisation and solve (LAPACK's dense
Cholesky or the sparse one), integration (limits, separation enforcement), the hard leash, and
the rest (the Python between them).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from contracts.fleet import FleetState
from mission.config.types import (ConstraintParams, FieldParams, FormationSpec, LimitParams, ObstacleSpec, Scenario,
                                  VehicleSpec)
from mission.method import dynamics, kernels
from mission.method.coordinator import Coordinator
from mission.method.formation import slot_offsets

SPACING_M = 4.0
TARGETS_MS = {10: 0.2, 100: 0.5, 1000: 5.0}    # issue 10, on a ~4x faster machine than CI's
BREAKDOWN_FROM = 100
# stage: the entry points (module, name) whose CPU time it is
STAGES = {"forces": [(kernels, "coordinator_forces")], "assembly": [(kernels, "constraint_system")],
          "factor": [(kernels, "sparse_cholesky"), (dynamics, "dpotrf")],
          "solve": [(kernels, "sparse_solve"), (dynamics, "dpotrs")],
          "integrate": [(kernels, "coordinator_integrate")], "leash": [(kernels, "hard_leash")]}


def grid_scenario(n: int) -> Scenario:
    offsets = slot_offsets("grid", n, SPACING_M)
    side = float(np.ptp(offsets[:, 0]) + SPACING_M)
    # 10 obstacles spread along the way to a target 3 formation-widths ahead
    xs = np.linspace(0.5, 2.5, 10) * side
    obstacles = tuple(
        ObstacleSpec(kind=("cylinder", "ellipsoid", "hemisphere")[k % 3],
                     center=(float(x), float((-1) ** k * 0.3 * side), 0.0),
                     radii=(3.0, 3.0, 3.0 if k % 3 == 2 else 25.0))
        for k, x in enumerate(xs))
    return Scenario(name=f"bench-grid-{n}", source="bench", method="apf-cd", param_set="tuned",
                    vehicles=VehicleSpec(count=n, spawn=offsets.copy()),
                    formation=FormationSpec(shape="grid", offsets=offsets, spacing_m=SPACING_M),
                    target=(3.0 * side, 0.0, 15.0), obstacles=obstacles,
                    field=FieldParams(eta=1000.0, vertical_gain=2.0, vortex_gain=1.0),
                    constraints=ConstraintParams(ks=1000.0, kd=100.0), limits=LimitParams(),
                    duration_s=60.0)


def bench(n: int, steps: int, on_step=None) -> tuple[float, float]:
    """Median (wall, CPU) ms of a step; on_step() is called after each timed step."""
    sc = grid_scenario(n)
    coord = Coordinator(sc, sc.vehicles.spawn)
    healthy = np.ones(n, bool)
    tilt = np.zeros(n)
    wall, cpu = [], []
    period = 1.0 / sc.rate_hz
    warm = Coordinator(sc, sc.vehicles.spawn)      # compile / load the kernels, untimed
    warm.step(0.0, FleetState(t=0.0, pos=warm.ref_pos.copy(), vel=warm.ref_vel.copy(), tilt=tilt, healthy=healthy))
    for k in range(steps):
        t = k * period
        state = FleetState(t=t, pos=coord.ref_pos.copy(), vel=coord.ref_vel.copy(), tilt=tilt, healthy=healthy)
        t0, c0 = time.perf_counter(), time.process_time()
        coord.step(t, state)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if on_step is not None:
            on_step(cpu[-1])
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def breakdown(n: int, steps: int) -> dict[str, float]:
    """Median CPU ms a step by stage (STAGES, and "rest": the step's time outside them)."""
    spent = dict.fromkeys(STAGES, 0.0)
    per_step = {name: [] for name in [*STAGES, "rest"]}

    def timed(stage, fn):
        def call(*args, **kw):
            c0 = time.process_time()
            try:
                return fn(*args, **kw)
            finally:
                spent[stage] += time.process_time() - c0
        return call

    def on_step(step_cpu):
        for name in STAGES:
            per_step[name].append(spent[name])
        per_step["rest"].append(step_cpu - sum(spent.values()))
        spent.update(dict.fromkeys(STAGES, 0.0))

    saved = [(mod, name, getattr(mod, name)) for entries in STAGES.values() for mod, name in entries]
    try:
        for stage, entries in STAGES.items():
            for mod, name in entries:
                setattr(mod, name, timed(stage, getattr(mod, name)))
        bench(n, steps, on_step)
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)
    return {name: float(np.median(v) * 1e3) for name, v in per_step.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", type=int, nargs="*", default=[10, 100, 1000])
    args = ap.parse_args()
    for n in args.sizes:
        steps = args.steps if n < 1000 else max(args.steps // 4, 20)
        wall, cpu = bench(n, steps)
        target = TARGETS_MS.get(n)
        print(f"{n:5d} drones, 10 obstacles: median coordinator step {wall:8.3f} ms wall, {cpu:8.3f} ms CPU"
              + (f"; target {target} ms, CPU / target {cpu / target:6.1f}" if target else ""))
        if n >= BREAKDOWN_FROM:
            print("        CPU by stage (medians, ms): "
                  + ", ".join(f"{name} {ms:.3f}" for name, ms in breakdown(n, steps).items()))


if __name__ == "__main__":
    main()
