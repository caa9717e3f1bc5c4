"""The mission loop's failsafes on vehicles that still talk but cannot stay in the formation:
low battery, lost control (the failure detector), a failing sensor, a position estimate that ran
off; and noisy positions, which must change nothing. In-process physics, pentagon scene."""
from itertools import combinations
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mission.app.runner import fly_mission
from mission.config.load import load_scenario
from mission.method.formation import rigidity_rank
from mission.method.registry import make_controller

from fastflights import FaultyFleet, NoisyFleet

PENTAGON = Path(__file__).resolve().parents[3] / "configs" / "pentagon.yaml"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(PENTAGON, {"duration": 45.0, "sim.airframe": "ideal"})   # the failsafes on exact vehicles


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
    scenario = dataclasses.replace(scenario, duration_s=12.0)   # past the avoidance manoeuvre
    fleet = NoisyFleet(scenario, noise_m=0.1)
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


def test_gusts_and_gps_noise_flown_in_process():
    """configs/triangle.yaml in gusts (std 1.5 m/s, the same seeded physics sim-vehicle flies) with
    0.1 m of white noise on the reported positions (sim-vehicle --gps-noise): the goal is reached,
    nobody is dropped or comes too close, and the formation error measured on the noisy positions
    is the noise's (clean ~0.01 m), not the flight's. The UDP flight with the same disturbances is
    tests/integration/test_disturbances.py."""
    from fastflights import flight
    traj, m, _ = flight("triangle", (("sim.gust_std", 1.5),), noise_m=0.1)
    assert m["reached"] and not [e for e in traj.events if e["event"] == "dropped"]
    assert m["min_separation_m"] >= 1.0 and m["min_clearance_m"] >= 0.5
    assert m["formation_error_max_m"] <= 4 * 0.1


def test_a_failing_sensor_retires_the_vehicle_after_the_failure_time(scenario):
    fleet, _, traj = _fly(scenario, duration_s=10.0, no_baro=1)
    dropped = [e for e in traj.events if e["event"] == "dropped"]
    assert [(e["vehicle"], e["detail"]) for e in dropped] == [(1, "sensors failing: barometer")]
    assert dropped[0]["t"] - 8.0 == pytest.approx(scenario.failsafe.failure_time_s, abs=1.01 / scenario.rate_hz)
    assert [i for _, i, _ in fleet.retired] == [1]


def test_a_position_beyond_the_geofence_bounds_retires_the_vehicle_at_once(scenario):
    fleet, _, traj = _fly(scenario, duration_s=10.0, astray=3)
    dropped = [e for e in traj.events if e["event"] == "dropped"]
    assert [e["vehicle"] for e in dropped] == [3]
    assert dropped[0]["detail"].endswith("m up: beyond the geofence bounds")
    # the first tick it is past max_distance (1000 m at 1 km/s: one second after the fault)
    assert 9.0 <= dropped[0]["t"] <= 9.0 + 1.01 / scenario.rate_hz
    assert [i for _, i, _ in fleet.retired] == [3]
