"""Shipped scenarios flown --fast in-process (sim_vehicle's 6-DOF physics), each flown once per
test session and shared by the tests that check it (targets, separation, ...)."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from bridge.inproc import InProcessFleet
from mission.config import load_scenario
from mission.coordinator import make_controller
from mission.metrics import compute_metrics
from mission.runner import fly_mission

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def scenario(name: str, **extra):
    """A shipped config as is (its parameter set), plus test overrides."""
    return load_scenario(CONFIGS / f"{name}.yaml", extra or None)


@lru_cache(maxsize=None)
def flight(name: str, extra: tuple = ()):
    """(trajectory, metrics, controller) of a shipped scenario with overrides ((path, value), ...)."""
    sc = scenario(name, **dict(extra))
    fleet = InProcessFleet(sc)
    ctrl = make_controller(sc, fleet.state().pos)
    traj = fly_mission(sc, fleet, ctrl)
    return traj, compute_metrics(traj, sc, ctrl.edges, ctrl.desired), ctrl
