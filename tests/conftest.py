"""Shared fixtures. `sim_vehicle` starts real sim-vehicle processes (see tests/simproc.py)."""
import contextlib
import os
import sys

import pytest

import contracts  # noqa: F401  (before numpy: one OpenBLAS thread, see contracts/__init__.py)

sys.path.insert(0, os.path.dirname(__file__))   # so tests can `from simproc import start_sim`

from simproc import start_sim  # noqa: E402


@pytest.fixture
def sim_vehicle():
    """Factory: sim_vehicle(count=1, persona='px4', speedup=5.0, extra=()) -> SimProcess.

    Every process started is killed when the test ends, pass or fail."""
    with contextlib.ExitStack() as stack:
        def start(count=1, persona="px4", speedup=5.0, extra=()):
            return stack.enter_context(start_sim(count=count, persona=persona, speedup=speedup, extra=extra))
        yield start


@pytest.fixture(scope="session", autouse=True)
def compiled_simulator():
    """Compile (or load from numba's cache) the simulator's kernels once, before any test: on a
    fresh checkout the first compile takes ~10 s, which must not land inside the start-up timeout
    of whichever sim-vehicle process happens to come first."""
    import numpy as np
    from sim_vehicle.controller import CascadedController, SetpointBatch
    from sim_vehicle.physics import QuadFleet
    fleet = QuadFleet(1)
    fleet.step(CascadedController(1).update(0.0, fleet, SetpointBatch.hold(np.zeros(3), np.zeros(1))))


@pytest.fixture(scope="session", autouse=True)
def compiled_coordinator():
    """Compile (or load from numba's cache) the coordinator's kernels (mission.kernels) once,
    before any test: a fresh checkout compiles them for ~70 s (measured on the loaded 2-core
    machine), which must not land inside a flight's timeout. mission.coordinator.warm_up of every
    controller on a scenario with an obstacle reaches each kernel (the baselines call the
    per-function entry points, the coordinator the fused ones)."""
    import dataclasses

    from mission.config import METHODS, ObstacleSpec, load_scenario
    from mission.coordinator import warm_up
    configs = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    sc = load_scenario(os.path.join(configs, "triangle.yaml"))
    sc = dataclasses.replace(sc, obstacles=(ObstacleSpec(kind="cylinder", center=(5.0, 0.0, 0.0), radii=(1.0, 1.0, 5.0)),))
    for method in METHODS:
        warm_up(dataclasses.replace(sc, method=method))
