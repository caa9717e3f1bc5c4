"""Shared fixtures. `sim_vehicle` starts real sim-vehicle processes (see tests/simproc.py)."""
import contextlib
import os
import subprocess
import sys

import pytest

import contracts  # noqa: F401  (before numpy: one OpenBLAS thread, see contracts/__init__.py)

sys.path.insert(0, os.path.dirname(__file__))   # so tests can `from simproc import start_sim`

from simproc import start_sim  # noqa: E402


# Tiers that run only when asked for by marker (-m NAME): CI runs each after the main suite.
TIERS = ("conformance", "sitl")


# The files that take longest on one worker, in seconds (measured on the 2-core host beside a PX4
# SITL fleet; refresh with --durations=0 when they change a lot). pytest-xdist's
# --dist loadfile hands each worker a whole file at a time, in the order of the collection
# (pyproject.toml turns off its own reorder, which puts the files with most tests first: these,
# with 1-5 tests each, all came last, and one worker flew the last of them while the other had
# finished). Heaviest first, the many short files after them, fill both workers to the end.
FILE_SECONDS = {
    "tests/integration/test_formation_run.py": 73,
    "tests/integration/test_links.py": 70,       # 108 before its timeouts were shortened
    "tests/integration/test_fly_safety.py": 69,
    "tests/integration/test_link_faults.py": 62,
    "tests/integration/test_mission_protocol.py": 47,
    "tests/integration/test_coordinator_loss.py": 33,
    "tests/integration/test_fleet.py": 33,
    "tests/integration/test_resume.py": 32,
    "tests/integration/test_security.py": 31,
    "tests/integration/test_geofence.py": 30,
    "tests/integration/test_vehicle_faults.py": 27,
    "tests/integration/test_vehicle_loss.py": 24,
    "tests/mission/app/test_sweep.py": 22,
    "tests/sim_vehicle/test_autopilot.py": 21,
    "tests/integration/test_bad_input.py": 12,
    "tests/integration/test_disturbances.py": 12,
    "tests/integration/test_client_flows.py": 11,
    "tests/mission/test_config_fuzz.py": 11,
}


def _order_files_heaviest_first(items) -> None:
    """Keep each file's tests together and in order; files by FILE_SECONDS, then by test count
    (what xdist's own reorder does), then as collected."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    files: dict[str, list] = {}
    for it in items:
        files.setdefault(os.path.relpath(str(it.path), root).replace(os.sep, "/"), []).append(it)
    order = sorted(files, key=lambda f: (-FILE_SECONDS.get(f, 0), -len(files[f])))
    items[:] = [it for f in order for it in files[f]]


def pytest_collection_modifyitems(config, items):
    asked = config.getoption("markexpr") or ""
    for tier in TIERS:
        if tier in asked:
            continue
        out = [it for it in items if it.get_closest_marker(tier)]
        if out:
            config.hook.pytest_deselected(items=out)
            items[:] = [it for it in items if not it.get_closest_marker(tier)]
    _order_files_heaviest_first(items)


@pytest.fixture
def sim_vehicle():
    """Factory: sim_vehicle(count=1, persona='px4', speedup=5.0, extra=(), gcs_link=False) -> SimProcess.

    Every process started is killed when the test ends, pass or fail."""
    with contextlib.ExitStack() as stack:
        def start(count=1, persona="px4", speedup=5.0, extra=(), gcs_link=False):
            return stack.enter_context(start_sim(count=count, persona=persona, speedup=speedup, extra=extra,
                                                 gcs_link=gcs_link))
        yield start


def compile_simulator() -> None:
    """Compile (or load from numba's cache) the simulator's kernels (sim_vehicle/kernels.py)."""
    import numpy as np
    from sim_vehicle.controller import CascadedController, SetpointBatch
    from sim_vehicle.physics import QuadFleet
    fleet = QuadFleet(1)
    fleet.step(CascadedController(1).update(0.0, fleet, SetpointBatch.hold(np.zeros(3), np.zeros(1))))


def compile_coordinator() -> None:
    """Compile (or load from numba's cache) the coordinator's kernels (mission/method/kernels.py):
    mission.method.registry.warm_up of every controller on a scenario with an obstacle reaches each
    kernel (the baselines call the per-function entry points, the coordinator the fused ones)."""
    import dataclasses

    from mission.config.load import load_scenario
    from mission.config.types import ObstacleSpec
    from mission.method.registry import METHODS, warm_up
    configs = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    sc = load_scenario(os.path.join(configs, "triangle.yaml"))
    sc = dataclasses.replace(sc, obstacles=(ObstacleSpec(kind="cylinder", center=(5.0, 0.0, 0.0), radii=(1.0, 1.0, 5.0)),))
    for method in METHODS:
        warm_up(dataclasses.replace(sc, method=method))


def pytest_sessionstart(session):
    """Fill numba's cache once, before any worker starts: a fresh checkout compiles the
    coordinator's kernels for ~30 s and the simulator's for ~8 s (measured on the 2-core host), in
    two processes at once here; each pytest-xdist worker compiling both itself took 57 s of the
    suite's first minute. A compile must never land inside a flight's timeout either (the
    sim-vehicle processes and `formation` load the same cache)."""
    if hasattr(session.config, "workerinput"):
        return      # a worker: the controller has done it
    here = os.path.dirname(os.path.abspath(__file__))
    # from the repository root, as pytest runs: from tests/ itself `mission` would be the
    # namespace package tests/mission
    procs = [subprocess.Popen([sys.executable, "-c", f"import sys; sys.path.insert(0, {here!r}); "
                               f"import conftest; conftest.{name}()"], cwd=os.path.dirname(here))
             for name in ("compile_coordinator", "compile_simulator")]
    failed = [p.args[-1] for p in procs if p.wait() != 0]
    if failed:
        raise pytest.UsageError(f"compiling the kernels failed: {failed}")


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Load the kernels numba's cache holds (pytest_sessionstart compiled them) before any test."""
    compile_simulator()
    compile_coordinator()
