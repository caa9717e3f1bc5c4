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
