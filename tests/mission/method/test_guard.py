"""The separation guard acts on measured positions, independent of the reference."""
import numpy as np
import pytest

from contracts.fleet import FleetSetpoint, FleetState
from mission.method.guard import RELEASE_FACTOR, SeparationGuard


def _state(pos):
    pos = np.asarray(pos, dtype=float)
    n = len(pos)
    return FleetState(t=0.0, pos=pos, vel=np.zeros((n, 3)), tilt=np.zeros(n), healthy=np.ones(n, dtype=bool))


def _sp(pos, vel=1.0):
    pos = np.asarray(pos, dtype=float)
    return FleetSetpoint(pos=pos, vel=np.full(pos.shape, vel), acc=np.full(pos.shape, 0.5))


def test_a_close_pair_is_braked_and_pushed_apart_along_its_axis_others_untouched():
    meas = [[0.0, 0.0, 5.0], [0.6, 0.0, 5.0], [10.0, 0.0, 5.0]]
    ref = [[2.0, 0.0, 5.0], [-2.0, 0.0, 5.0], [11.0, 0.0, 5.0]]    # the references cross
    events = []
    out = SeparationGuard(1.0).apply(_state(meas), _sp(ref), np.ones(3, bool), 3.0, events)
    push = 0.5 * (RELEASE_FACTOR * 1.0 - 0.6)
    assert np.allclose(out.pos[0], [-push, 0.0, 5.0]) and np.allclose(out.pos[1], [0.6 + push, 0.0, 5.0])
    assert np.all(out.vel[:2] == 0.0) and np.all(out.acc[:2] == 0.0)
    assert np.array_equal(out.pos[2], ref[2]) and np.all(out.vel[2] == 1.0)
    assert [(e["event"], e["t"], e["vehicle"]) for e in events] == [("separation_guard", 3.0, 0)]
    assert "0.60 m apart" in events[0]["detail"]


def test_the_pair_stays_guarded_until_it_is_release_distance_apart():
    guard, events, fly = SeparationGuard(1.0), [], np.ones(2, bool)
    ref = [[0.0, 0.0, 5.0], [0.0, 0.0, 5.0]]
    guard.apply(_state([[0, 0, 5], [0.8, 0, 5]]), _sp(ref), fly, 0.0, events)
    held = guard.apply(_state([[0, 0, 5], [1.2, 0, 5]]), _sp(ref), fly, 0.1, events)   # > 1 m, < 1.5 m
    assert np.all(held.vel == 0.0)
    free = guard.apply(_state([[0, 0, 5], [1.6, 0, 5]]), _sp(ref), fly, 0.2, events)
    assert np.array_equal(free.pos, ref) and np.all(free.vel == 1.0)
    guard.apply(_state([[0, 0, 5], [0.5, 0, 5]]), _sp(ref), fly, 0.3, events)
    assert [e["t"] for e in events] == [0.0, 0.3]     # one event per engagement


@pytest.mark.parametrize("distance,flying", [(0.0, [True, True]), (1.0, [True, False])])
def test_no_guard_when_disabled_or_for_a_vehicle_not_flying(distance, flying):
    ref = [[3.0, 0.0, 5.0], [-3.0, 0.0, 5.0]]
    out = SeparationGuard(distance).apply(_state([[0, 0, 5], [0.2, 0, 5]]), _sp(ref), np.array(flying), 0.0, [])
    assert np.array_equal(out.pos, ref)


def test_a_vehicle_in_two_close_pairs_gets_both_pushes():
    meas = [[0.0, 0.0, 5.0], [0.5, 0.0, 5.0], [0.0, 0.5, 5.0]]
    out = SeparationGuard(1.0).apply(_state(meas), _sp(meas), np.ones(3, bool), 0.0, [])
    moved = out.pos - np.asarray(meas)
    assert moved[0, 0] < 0 and moved[0, 1] < 0            # away from both neighbours
    assert np.allclose(moved.sum(axis=0), 0.0)            # pushes are equal and opposite
