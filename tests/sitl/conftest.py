"""The `sitl` tier: flights against real PX4 and ArduCopter SITL (see sitlproc.py).

Not part of the main suite: these tests run only when `-m sitl` is asked for (tests/conftest.py
TIERS; CI does, after the main suite), and skip with the reason when ../shared/sitl is not there.

A module starts its fleet once (an EKF needs ~40 s / ~30 s of vehicle time before it flies) and
flies it through several tests, each ending landed and disarmed; it is stopped before the next
module starts its own, so two fleets never share the 2 cores."""
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))   # the sitl tests import sitlproc

import sitlproc  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _sitl_available():
    if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
        pytest.skip("the sitl tier runs in one process (python -m pytest -n 0 -m sitl ...): two real SITL "
                    "fleets must not share the cores")
    why = sitlproc.available()
    if why:
        pytest.skip(why)
