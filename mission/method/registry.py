"""The formation-keeping methods by name: the one list of them (`METHODS`), which the scenario
loader validates `method` against, `formation --method` and `compare` offer, a sweep varies, and
`make_controller` builds a controller from."""
from __future__ import annotations

import dataclasses

import numpy as np

from contracts.controller import Controller
from contracts.fleet import FleetState
from mission.config.types import Scenario
from mission.method.baselines import BehaviorBased, LeaderFollower, VirtualStructure
from mission.method.coordinator import Coordinator
from mission.method.reference import with_fleet_drag

# method name -> controller class: __init__(scenario, start_pos), the contracts.controller.Controller
# protocol, ref_pos / ref_vel and remove_vehicle
METHODS = {
    "apf-cd": Coordinator,
    "leader-follower": LeaderFollower,
    "virtual-structure": VirtualStructure,
    "behavior": BehaviorBased,
}


def make_controller(scenario: Scenario, start_pos: np.ndarray, drag_per_s: np.ndarray | None = None) -> Controller:
    """The controller for scenario.method (METHODS). drag_per_s: (N,) the fleet's uncompensated
    drag (Fleet.drag_per_s), which an "auto" limits.vehicle_drag takes (reference.with_fleet_drag)."""
    if scenario.method not in METHODS:
        raise ValueError(f"method {scenario.method!r}: no controller (known: {', '.join(METHODS)})")
    scenario = dataclasses.replace(scenario, limits=with_fleet_drag(scenario.limits, drag_per_s))
    return METHODS[scenario.method](scenario, start_pos)


def warm_up(scenario: Scenario) -> None:
    """Compile, or load from numba's cache, every kernel scenario.method's controller calls, on a
    throw-away controller: one step, a vehicle lost (the reconfiguration), another step. A kernel's
    first call takes 0.5-3 s from the cache (a loaded 2-core host) and ~70 s on a fresh install;
    inside the first coordinator cycle of a flight that stall made PX4 vehicles fail safe on the
    ground (offboard lost) before they ever took off."""
    ctl = make_controller(scenario, scenario.vehicles.spawn)
    n = scenario.vehicles.count
    healthy = np.ones(n, dtype=bool)
    for k in range(2):
        t = 0.1 * (k + 1)
        ctl.step(t, FleetState(t=t, pos=ctl.ref_pos.copy(), vel=ctl.ref_vel.copy(), tilt=np.zeros(n), healthy=healthy))
        if k == 0 and n >= 3:
            ctl.remove_vehicle(n - 1)
            healthy = healthy.copy()
            healthy[n - 1] = False

