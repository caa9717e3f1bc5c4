"""Shared fixtures. `sim_vehicle` starts real sim-vehicle processes (see tests/simproc.py)."""
import contextlib
import os
import sys

import pytest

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
