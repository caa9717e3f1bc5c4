"""The mission loop's failsafes on vehicles that still talk but cannot stay in the formation:
low battery and lost control (the failure detector); and noisy positions, which must change
nothing. In-process physics, pentagon scene."""
from itertools import combinations
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bridge.inproc import InProcessFleet
from mission.config import load_scenario
from mission.coordinator import make_controller
from mission.formation import rigidity_rank
from mission.runner import fly_mission

PENTAGON = Path(__file__).resolve().parents[2] / "configs" / "pentagon.yaml"


class FaultyFleet(InProcessFleet):
    """In-process vehicles whose telemetry says, from `t_fault` on: vehicle `low` has 15 % battery
    left; vehicle `tumbling` is tilted 1.3 rad; vehicle `sinking` descends at 6 m/s."""

    def __init__(self, scenario, t_fault, low=None, tumbling=None, sinking=None):
        super().__init__(scenario)
        self.t_fault, self.low, self.tumbling, self.sinking = t_fault, low, tumbling, sinking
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
        return dataclasses.replace(st, battery=battery, tilt=tilt, vel=vel)

    def retire(self, i, reason):
        self.retired.append((round(self.quads.t, 3), i, reason))
        super().retire(i, reason)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(PENTAGON, {"duration": 45.0})


def _fly(scenario, duration_s=None, **faults):
    if duration_s is not None:   # detection only: no need to fly the whole mission
        scenario = dataclasses.replace(scenario, duration_s=duration_s)
    fleet = FaultyFleet(scenario, t_fault=8.0, **faults)
    controller = make_controller(scenario, fleet.state().pos)
    return fleet, controller, fly_mission(scenario, fleet, controller)


def test_low_battery_vehicle_leaves_lands_and_the_rest_reconfigure(scenario):
    fleet, controller, traj = _fly(scenario, low=2)
    dropped = [e for e in traj.events if e["event"] == "dropped"]
    assert [(e["vehicle"], e["detail"]) for e in dropped] == [(2, "battery low: 15 %")]
    assert dropped[0]["t"] == pytest.approx(8.0, abs=0.05)          # the first tick it reported it
    assert [i for _, i, _ in fleet.retired] == [2]
    # it landed where it was (ground: its spawn altitude) and was never pulled back
    assert traj.pos[-1, 2, 2] == pytest.approx(scenario.vehicles.spawn[2, 2], abs=0.15)
    # the four others reconfigured onto a rigid formation without it and reached their slots
    edges = np.asarray(traj.segments[-1].edges)
    assert 2 not in edges and len(edges) >= 3 * 4 - 6
    survivors = [0, 1, 3, 4]
    assert rigidity_rank(traj.pos[-1, survivors], np.searchsorted(survivors, edges)) == 3 * 4 - 6
    goals = traj.segments[-1].goals
    assert np.all(np.linalg.norm(traj.pos[-1, survivors] - goals[survivors], axis=1) <= scenario.goal_tolerance_m)
    assert not traj.active[traj.t > 8.05, 2].any() and traj.active[:, survivors].all()


@pytest.mark.parametrize("fault, detail", [("tumbling", "failure: tilt 1.30 rad"),
                                           ("sinking", "failure: sinking at 6.0 m/s")])
def test_a_vehicle_out_of_control_is_detected_after_the_failure_time(scenario, fault, detail):
    fleet, _, traj = _fly(scenario, duration_s=10.0, **{fault: 4})
    dropped = [e for e in traj.events if e["event"] == "dropped"]
    assert [(e["vehicle"], e["detail"]) for e in dropped] == [(4, detail)]
    # from t = 8 s: detected failsafe.failure_time (0.3 s) later, within one tick
    assert dropped[0]["t"] - 8.0 == pytest.approx(scenario.failsafe.failure_time_s, abs=1.01 / scenario.rate_hz)
    assert [i for _, i, _ in fleet.retired] == [4]


def test_position_noise_does_not_reach_the_reference(scenario):
    """0.1 m of white noise on every reported position: the reference formation (what is sent)
    keeps its shape once it has pulled together from the noisy start positions, since the
    measured positions enter only through the leash's 1 m deadband."""
    rng = np.random.default_rng(0)

    class Noisy(InProcessFleet):
        def state(self):
            st = super().state()
            return dataclasses.replace(st, pos=st.pos + rng.normal(0.0, 0.1, st.pos.shape))

    scenario = dataclasses.replace(scenario, duration_s=12.0)   # past the avoidance manoeuvre
    fleet = Noisy(scenario)
    controller = make_controller(scenario, fleet.state().pos)
    sent = []
    step = controller.step

    def recording_step(t, st):
        sp = step(t, st)
        sent.append(sp.pos)
        return sp
    controller.step = recording_step
    traj = fly_mission(scenario, fleet, controller)
    ref, off = np.asarray(sent), scenario.formation.offsets
    shape = np.max([np.abs(np.linalg.norm(ref[:, a] - ref[:, b], axis=1) - np.linalg.norm(off[a] - off[b]))
                    for a, b in combinations(range(scenario.vehicles.count), 2)], axis=0)
    # 1.3 mm measured after 2 s (the avoidance manoeuvre's own deformation), 20x below the noise
    assert shape[traj.t >= 2.0].max() < 5e-3
    assert not [e for e in traj.events if e["event"] == "dropped"]
