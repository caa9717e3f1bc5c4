"""The paper's baselines on an obstacle-free scene, flown by a point-mass stand-in fleet through
the real mission loop: each reaches its goal and keeps the formation (numbers asserted)."""
from __future__ import annotations

import numpy as np
import pytest

from contracts.fleet import FleetSetpoint, FleetState
from mission.app.runner import fly_mission
from mission.config.validate import parse_scenario
from mission.method.baselines import LeaderFollower, VirtualStructure
from mission.method.registry import METHODS, make_controller

TRACK_KP, TRACK_KD = 16.0, 8.0      # stand-in autopilot: critically damped position loop, 1/s^2, 1/s
PHYS_DT = 0.005
BASELINES = {name: cls for name, cls in METHODS.items() if name != "apf-cd"}   # every method but the coordinator


class PointMassFleet:
    """Point masses tracking position + velocity + acceleration setpoints (the autopilot stand-in).

    lose=(i, t): vehicle i reports unhealthy from time t on (the mission loop then drops it).
    """

    def __init__(self, start: np.ndarray, lose: tuple[int, float] | None = None):
        self.n = start.shape[0]
        self.t = 0.0
        self.pos = np.array(start, dtype=float)
        self.vel = np.zeros_like(self.pos)
        self.sp = FleetSetpoint(pos=self.pos.copy(), vel=np.zeros_like(self.pos), acc=np.zeros_like(self.pos))
        self.lose = lose

    def state(self) -> FleetState:
        healthy = np.ones(self.n, bool)
        if self.lose is not None and self.t >= self.lose[1]:
            healthy[self.lose[0]] = False
        return FleetState(t=self.t, pos=self.pos.copy(), vel=self.vel.copy(), tilt=np.zeros(self.n),
                          healthy=healthy)

    def send(self, sp: FleetSetpoint) -> None:
        self.sp = sp

    def advance_to(self, t: float) -> FleetState:
        # a NaN setpoint row (vehicle dropped) holds position
        sp_pos = np.where(np.isnan(self.sp.pos), self.pos, self.sp.pos)
        sp_vel = np.nan_to_num(self.sp.vel)
        sp_acc = np.nan_to_num(self.sp.acc)
        while self.t < t - 1e-9:
            acc = sp_acc + TRACK_KP * (sp_pos - self.pos) + TRACK_KD * (sp_vel - self.vel)
            self.vel += acc * PHYS_DT
            self.pos += self.vel * PHYS_DT
            self.t += PHYS_DT
        return self.state()


def scene(method: str, **extra):
    tree = {"name": "free", "method": method, "param_set": "tuned",
            "vehicles": {"count": 3, "anchor": [0, 0, 0]},
            "formation": {"shape": "triangle", "spacing": 4.0, "edges": "all-pairs"},
            "target": [25, 12, 8], "duration": 30, **extra}
    return parse_scenario(tree, source="free-scene")


def run(sc, lose=None):
    fleet = PointMassFleet(np.asarray(sc.vehicles.spawn), lose)
    ctl = make_controller(sc, fleet.state().pos)
    return fly_mission(sc, fleet, ctl), ctl


def formation_error(traj, ctl) -> np.ndarray:
    """(T,) mean |d_ij - d*_ij| over the controller's edges, on measured positions."""
    e = ctl.edges
    d = np.linalg.norm(traj.pos[:, e[:, 0]] - traj.pos[:, e[:, 1]], axis=-1)
    return np.abs(d - ctl.desired).mean(axis=1)


# measured maxima on this scene: leader-follower 0.019 m, virtual structure and behaviour < 1e-3 m
FORMATION_ERROR_MAX = {"leader-follower": 0.05, "virtual-structure": 0.01, "behavior": 0.01}


def test_registry_names_the_three_baselines():
    assert set(BASELINES) == {"leader-follower", "virtual-structure", "behavior"}


@pytest.mark.parametrize("method", sorted(BASELINES))
def test_baseline_reaches_goal_and_keeps_formation(method):
    sc = scene(method)
    traj, ctl = run(sc)
    assert type(ctl) is BASELINES[method]
    assert ctl.edges.shape == (3, 2)
    np.testing.assert_allclose(np.sort(ctl.desired), [4.0, 4.0, np.hypot(4, 4)])
    final = np.linalg.norm(traj.pos[-1] - sc.goals, axis=1)
    assert final.max() <= sc.goal_tolerance_m
    assert traj.t[-1] < sc.duration_s        # stopped because it settled, not by timeout
    fe = formation_error(traj, ctl)
    assert fe.max() <= FORMATION_ERROR_MAX[method]
    assert np.all(np.isfinite(traj.pos))
    speed = np.linalg.norm(traj.vel, axis=2)
    assert speed.max() <= sc.limits.max_speed_mps * 1.1


@pytest.mark.parametrize("method", sorted(BASELINES))
def test_baseline_pulls_an_off_formation_start_into_shape(method):
    # a 5-drone pentagon starting as a loose line: the shape must form on the way
    sc = parse_scenario({
        "name": "form-up", "method": method, "vehicles": {"count": 5, "spawn": [[0, 0, 0], [3, 1, 0], [6, -1, 0],
                                                                                [9, 1, 0], [12, 0, 0]]},
        "formation": {"shape": "polygon", "spacing": 5.0}, "target": [30, 20, 10], "duration": 40},
        source="form-up")
    traj, ctl = run(sc)
    fe = formation_error(traj, ctl)
    assert fe[0] > 1.0
    assert np.linalg.norm(traj.pos[-1] - sc.goals, axis=1).max() <= sc.goal_tolerance_m
    assert fe[-1] <= 0.1
    # the reference keeps the separation exactly; the tracking stand-in lags it a little
    assert min_separation(traj.ref_pos) >= sc.limits.min_separation_m - 1e-6
    assert min_separation(traj.pos) >= 0.75 * sc.limits.min_separation_m


def min_separation(pos: np.ndarray) -> float:
    d = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    d[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    return float(d.min())


@pytest.mark.parametrize("method", sorted(BASELINES))
def test_baseline_survives_losing_vehicle_0(method):
    sc = scene(method, vehicles={"count": 4, "anchor": [0, 0, 0]},
               formation={"shape": "polygon", "spacing": 4.0})
    traj, ctl = run(sc, lose=(0, 3.0))
    assert [e["vehicle"] for e in traj.events] == [0]
    assert not np.any(ctl.edges == 0) and ctl.edges.shape == (3, 2)     # a triangle of survivors
    final = np.linalg.norm(traj.pos[-1, 1:] - ctl.goals[1:], axis=1)
    assert final.max() <= sc.goal_tolerance_m
    if isinstance(ctl, LeaderFollower):
        assert ctl.leader == 1
    survivors = traj.pos[-1, 1:]
    d = np.linalg.norm(survivors[:, None] - survivors[None], axis=-1)[np.triu_indices(3, 1)]
    np.testing.assert_allclose(np.sort(d), np.sort(ctl.desired), atol=0.1)


def test_virtual_structure_moves_slots_rigidly():
    sc = scene("virtual-structure")
    ctl = VirtualStructure(sc, np.asarray(sc.vehicles.spawn))
    fleet = PointMassFleet(np.asarray(sc.vehicles.spawn))
    for k in range(100):
        sp = ctl.step(k / sc.rate_hz, fleet.state())
        np.testing.assert_allclose(sp.pos - sp.pos.mean(axis=0), sc.formation.offsets, atol=1e-9)
        np.testing.assert_allclose(sp.vel, np.broadcast_to(sp.vel[0], sp.vel.shape), atol=1e-9)
    assert np.linalg.norm(ctl.body_vel) > 1.0
