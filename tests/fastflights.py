"""Shipped scenarios flown --fast in-process (sim_vehicle's 6-DOF physics), each flown once per
test session and shared by the tests that check it (targets, separation, ...), and the in-process
fleets with injected faults the mission-loop tests fly (written once here)."""
from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path

import numpy as np

from contracts.fleet import FleetState
from mission.app.inproc import InProcessFleet
from mission.app.runner import fly_mission
from mission.config.load import load_scenario
from mission.method.metrics import compute_metrics
from mission.method.registry import make_controller
from simproc import IDEAL

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def scenario(name: str, **extra):
    """A shipped config as is (its parameter set), plus test overrides, flown on the ideal airframe
    (these tests check the coordinator, see simproc.IDEAL) unless an override names another."""
    return load_scenario(CONFIGS / f"{name}.yaml", {"sim.airframe": IDEAL, **extra})


class SilentAfter(InProcessFleet):
    """Vehicle `vehicle`'s telemetry is NaN (a dead link) from mission time `t_from` on, or only
    until `t_to` (a glitch)."""

    def __init__(self, scenario, vehicle: int, t_from: float, t_to: float = np.inf):
        super().__init__(scenario)
        self.vehicle, self.t_from, self.t_to = vehicle, t_from, t_to

    def state(self) -> FleetState:
        st = super().state()
        if self.t_from <= st.t < self.t_to:
            pos = st.pos.copy()
            pos[self.vehicle] = np.nan
            return dataclasses.replace(st, pos=pos)
        return st


class NoisyFleet(InProcessFleet):
    """White noise (std `noise_m`, seeded) on every reported position, as sim-vehicle --gps-noise
    adds to the telemetry only: the vehicles' own control is unaffected."""

    def __init__(self, scenario, noise_m: float, seed: int = 0):
        super().__init__(scenario)
        self.noise_m, self.rng = noise_m, np.random.default_rng(seed)

    def state(self) -> FleetState:
        st = super().state()
        return dataclasses.replace(st, pos=st.pos + self.rng.normal(0.0, self.noise_m, st.pos.shape))


class FaultyFleet(InProcessFleet):
    """In-process vehicles whose telemetry says, from `t_fault` on: vehicle `low` has 15 % battery
    left; vehicle `tumbling` is tilted 1.3 rad; vehicle `sinking` descends at 6 m/s; vehicle
    `no_baro` reports its barometer failing; vehicle `astray`'s position estimate runs off east at
    1 km/s (real PX4 SIH starved of CPU)."""

    def __init__(self, scenario, t_fault, low=None, tumbling=None, sinking=None, no_baro=None, astray=None):
        super().__init__(scenario)
        self.t_fault, self.low, self.tumbling, self.sinking = t_fault, low, tumbling, sinking
        self.no_baro, self.astray = no_baro, astray
        self.retired = []

    def state(self):
        st = super().state()
        battery = np.full(self.n, 0.9)
        tilt, vel = st.tilt.copy(), st.vel.copy()
        if st.t >= self.t_fault:
            if self.low is not None:
                battery[self.low] = 0.15
            if self.tumbling is not None:
                tilt[self.tumbling] = 1.3
            if self.sinking is not None:
                vel[self.sinking, 2] = -6.0
        faults = ["" for _ in range(self.n)]
        pos = st.pos.copy()
        if st.t >= self.t_fault:
            if self.no_baro is not None:
                faults[self.no_baro] = "barometer"
            if self.astray is not None:
                pos[self.astray, 0] += 1000.0 * (st.t - self.t_fault)
        return dataclasses.replace(st, battery=battery, tilt=tilt, vel=vel, pos=pos, faults=tuple(faults))

    def retire(self, i, reason):
        self.retired.append((round(self.quads.t, 3), i, reason))
        super().retire(i, reason)


def fly(sc, fleet_cls=InProcessFleet, **fleet_kw):
    """(fleet, controller, trajectory) of scenario `sc` flown in-process on fleet_cls(sc, **fleet_kw)."""
    fleet = fleet_cls(sc, **fleet_kw)
    ctrl = make_controller(sc, fleet.state().pos)
    return fleet, ctrl, fly_mission(sc, fleet, ctrl)


@lru_cache(maxsize=None)
def flight(name: str, extra: tuple = (), noise_m: float = 0.0):
    """(trajectory, metrics, controller) of a shipped scenario with overrides ((path, value), ...),
    on telemetry with `noise_m` of position noise if given."""
    sc = scenario(name, **dict(extra))
    _, ctrl, traj = fly(sc, NoisyFleet, noise_m=noise_m) if noise_m else fly(sc)
    return traj, compute_metrics(traj, sc, ctrl.edges, ctrl.desired), ctrl
