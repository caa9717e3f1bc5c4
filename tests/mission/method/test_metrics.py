"""Metrics against closed-form values on synthetic trajectories."""
import dataclasses

import numpy as np
import pytest

from mission.config.load import load_scenario
from mission.config.types import ObstacleSpec
from mission.method.metrics import compute_metrics, settle_time
from mission.method.trajectory import FormationSegment, Trajectory

BASE = load_scenario("configs/triangle.yaml")


def _scenario(obstacles=()):
    return dataclasses.replace(BASE, obstacles=tuple(obstacles))


def _traj(pos, dt=0.1, tilt=None, segments=()):
    pos = np.asarray(pos, dtype=float)
    t = np.arange(pos.shape[0]) * dt
    vel = np.gradient(pos, dt, axis=0)
    tilt = np.zeros(pos.shape[:2]) if tilt is None else tilt
    return Trajectory(t=t, pos=pos, vel=vel, tilt=tilt, active=np.ones(pos.shape[:2], bool),
                      segments=tuple(segments))


def _edges():
    e = np.array([[0, 1], [1, 2], [0, 2]])
    goals = BASE.goals
    return e, np.linalg.norm(goals[e[:, 0]] - goals[e[:, 1]], axis=1)


def test_scaled_formation_error_and_settle():
    sc = _scenario()
    goals = sc.goals
    centroid = goals.mean(axis=0)
    # the formation arrives at t = 1 s, scaled by 1.1 until t = 2 s, exact afterwards
    frames = []
    for k in range(40):
        scale = 1.3 if 10 <= k < 20 else 1.0
        offset = np.array([max(0.0, 10 - k), 0.0, 0.0])
        frames.append(centroid + scale * (goals - centroid) + offset)
    edges, desired = _edges()
    m = compute_metrics(_traj(frames), sc, edges, desired)
    assert m["formation_error_max_m"] == pytest.approx(0.3 * desired.mean())
    assert m["edge_error_max_m"] == pytest.approx(0.3 * desired.max())
    # within 0.5 m of the goals from sample 20 on (scaled rows put every vehicle ~0.9 m out)
    assert m["reached"] and m["settle_time_s"] == pytest.approx(2.0)
    assert m["min_separation_m"] == pytest.approx(desired.min())


def test_speed_and_tilt_maxima():
    sc = _scenario()
    t = np.arange(30) * 0.1
    pos = sc.goals[None] + np.array([3.0, 4.0, 0.0]) * (t[:, None, None] - t[-1])   # 5 m/s, arriving
    tilt = np.zeros((30, 3))
    tilt[7, 2] = 0.21
    edges, desired = _edges()
    m = compute_metrics(_traj(pos, tilt=tilt), sc, edges, desired)
    assert m["max_speed_mps"] == pytest.approx(5.0)
    assert m["max_tilt_rad"] == pytest.approx(0.21)
    assert m["formation_error_max_m"] == pytest.approx(0.0, abs=1e-9)


def test_settle_none_when_not_inside_at_the_end():
    assert settle_time(np.arange(3.0), np.array([[0.1], [0.2], [0.9]]), 0.5) is None
    assert settle_time(np.arange(3.0), np.array([[0.9], [0.2], [0.1]]), 0.5) == 1.0


def test_clearance_to_a_cylinder_surface():
    cyl = ObstacleSpec(kind="cylinder", center=(50.0, 0.0, 0.0), radii=(2.0, 2.0, 10.0))
    sc = _scenario([cyl])
    pos = np.tile(sc.goals, (5, 1, 1))
    pos[2, 0] = [53.0, 0.0, 5.0]            # 1 m outside the curved wall
    pos[3, 1] = [50.0, 0.0, 12.5]           # 2.5 m above the top
    edges, desired = _edges()
    m = compute_metrics(_traj(pos), sc, edges, desired)
    assert m["min_clearance_m"] == pytest.approx(1.0)


def test_segments_judge_each_time_against_its_own_formation():
    sc = _scenario()
    edges, desired = _edges()
    goals = sc.goals
    # after t = 1 s vehicle 2 is dropped: only edge (0, 1) remains, with a new length of 3 m
    new_goals = goals.copy()
    new_goals[1] = goals[0] + 3.0 * (goals[1] - goals[0]) / np.linalg.norm(goals[1] - goals[0])
    pos = np.tile(goals, (20, 1, 1))
    pos[10:] = new_goals
    traj = _traj(pos, segments=(FormationSegment(0.0, goals, edges, desired),
                                FormationSegment(1.0, new_goals, edges[:1], np.array([3.0]))))
    traj = dataclasses.replace(traj, active=np.where(np.arange(20)[:, None] >= 10, [True, True, False], True))
    m = compute_metrics(traj, sc, edges, desired)
    assert m["formation_error_max_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["reached"] and m["settle_time_s"] == pytest.approx(0.0)
