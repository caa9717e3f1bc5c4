"""The coordinator flying sim_vehicle's 6-DOF quadrotors in-process (issue 3 targets), its
reconfiguration API and the mission loop (the in-process fleet itself: test_inproc.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from contracts.fleet import FleetState
from mission.app.inproc import InProcessFleet
from mission.app.runner import LOST_AFTER_S, fly_mission
from mission.method.coordinator import Coordinator
from mission.method.formation import rigidity_report
from mission.method.registry import make_controller

from fastflights import SilentAfter, flight, fly, scenario


def test_triangle_tuned_meets_the_targets():
    _, m, _ = flight("triangle")
    assert m["reached"] and m["settle_time_s"] <= 21.0
    assert m["formation_error_max_m"] <= 0.08
    assert m["min_clearance_m"] >= 0.5
    assert m["max_tilt_rad"] <= 0.22
    assert m["max_speed_mps"] <= 5.2


def test_triangle_without_constraints_loses_the_shape():
    _, m, ctrl = flight("triangle", (("constraints.enabled", False),))
    assert ctrl.dynamics.edges.shape[0] == 0 and ctrl.edges.shape[0] == 3   # graph kept for metrics
    assert m["formation_error_max_m"] > 1.0


def test_paper_gains_run_to_completion_without_nan():
    traj, m, _ = flight("paper_triangle")
    assert np.all(np.isfinite(traj.pos)) and np.all(np.isfinite(traj.ref_pos))
    assert traj.t[-1] >= scenario("paper_triangle").duration_s - 0.05 or m["reached"]


def test_pentagon_meets_the_targets():
    _, m, ctrl = flight("pentagon")
    assert ctrl.edges.shape[0] == 9                                           # 3n - 6
    assert m["reached"] and m["settle_time_s"] <= 25.0
    assert m["min_clearance_m"] >= 0.5
    assert m["formation_error_max_m"] <= 0.15


def test_tall_cylinder_on_the_line_is_passed():
    traj, m, _ = flight("cylinders")
    assert m["reached"] and m["min_clearance_m"] >= 0.5
    assert traj.pos[-1, :, 0].min() > 30.0                                   # beyond the cylinder at x = 20
    assert traj.pos[:, :, 2].max() < 40.0                                    # around it, not over it


def test_moving_obstacle_no_clearance_violation():
    _, m, _ = flight("moving_obstacle")
    assert m["min_clearance_m"] >= 0.5


def test_deterministic_for_a_config_and_seed():
    a, _, _ = flight("triangle", (("duration", 6.0),))
    sc = scenario("triangle", duration=6.0)
    fleet = InProcessFleet(sc)
    b = fly_mission(sc, fleet, make_controller(sc, fleet.state().pos))
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.ref_pos, b.ref_pos)


def test_remove_vehicle_rebuilds_a_rigid_graph_and_closes_ranks():
    sc = scenario("pentagon")
    c = Coordinator(sc, np.asarray(sc.vehicles.spawn))
    c.remove_vehicle(2)
    assert not c.active[2] and 2 not in c.edges
    keep = np.flatnonzero(c.active)
    assert c.edges.shape == (6, 2)                                           # 3 * 4 - 6
    assert rigidity_report(c.offsets[keep], np.searchsorted(keep, c.edges))["rigid"]
    sides = np.linalg.norm(c.offsets[c.edges[:, 0]] - c.offsets[c.edges[:, 1]], axis=1)
    np.testing.assert_allclose(c.desired, sides)
    np.testing.assert_allclose(c.goals[keep].mean(axis=0), sc.target, atol=1e-9)
    st = FleetState(t=0.0, pos=c.ref_pos.copy(), vel=np.zeros((5, 3)), tilt=np.zeros(5), healthy=np.ones(5, bool))
    sp = c.step(0.0, st)
    assert np.all(np.isnan(sp.pos[2])) and np.all(np.isfinite(sp.pos[keep]))
    with pytest.raises(ValueError, match="out of range"):
        c.remove_vehicle(9)


def test_lost_vehicle_is_dropped_and_the_rest_fly_on():
    # vehicle 1's telemetry turns to NaN after 2 s (a dead link)
    _, ctrl, traj = fly(scenario("triangle", duration=5.0), SilentAfter, vehicle=1, t_from=2.0)
    assert [e["vehicle"] for e in traj.events] == [1] and traj.events[0]["event"] == "dropped"
    assert abs(traj.events[0]["t"] - (2.0 + LOST_AFTER_S)) < 0.03            # NaN from t = 2 s
    assert not traj.active[-1, 1] and traj.active[-1, [0, 2]].all()
    assert ctrl.edges.tolist() == [[0, 2]]
    assert np.all(np.isfinite(traj.pos[-1, [0, 2]]))
    assert traj.pos[-1, [0, 2], 2].min() > 3.0                               # still climbing


def test_telemetry_glitch_is_not_a_loss():
    # vehicle 1 reports NaN for 0.2 s (a telemetry glitch, not a loss)
    _, ctrl, traj = fly(scenario("triangle", duration=4.0), SilentAfter, vehicle=1, t_from=2.0, t_to=2.2)
    assert traj.events == () and ctrl.active.all() and ctrl.edges.shape == (3, 2)
    assert np.all(np.isfinite(traj.pos[-1]))


def test_pentagon_loses_a_vehicle_survivors_close_ranks_and_arrive():
    sc = scenario("pentagon")
    _, ctrl, traj = fly(sc, SilentAfter, vehicle=2, t_from=8.0)      # vehicle 2 goes silent at 8 s
    keep = np.flatnonzero(ctrl.active)
    assert keep.tolist() == [0, 1, 3, 4]
    assert np.linalg.norm(traj.pos[-1, keep] - ctrl.goals[keep], axis=1).max() < 0.5
    final = traj.pos[-1, ctrl.edges[:, 0]] - traj.pos[-1, ctrl.edges[:, 1]]
    np.testing.assert_allclose(np.linalg.norm(final, axis=1), ctrl.desired, atol=0.05)
    after = traj.t >= 8.0
    p = traj.pos[after][:, keep]
    gaps = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)[:, *np.triu_indices(4, 1)]
    assert gaps.min() >= sc.limits.min_separation_m


def test_progress_callback_each_second():
    sc = scenario("triangle", duration=3.0)
    fleet = InProcessFleet(sc)
    seen = []
    fly_mission(sc, fleet, make_controller(sc, fleet.state().pos), progress=lambda t, msg: seen.append(t))
    assert len(seen) == 3 and np.all(np.diff(seen) > 0.9)


def test_bad_start_positions_are_rejected():
    sc = scenario("triangle")
    with pytest.raises(ValueError, match="start_pos"):
        Coordinator(sc, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="start_pos"):
        Coordinator(sc, np.full((3, 3), np.nan))


def test_make_controller_unknown_method():
    sc = dataclasses.replace(scenario("triangle"), method="telepathy")
    with pytest.raises(ValueError, match="telepathy"):
        make_controller(sc, np.asarray(sc.vehicles.spawn))
