"""The reference's limits against closed-form results: the tilt cone pays for the vehicles' drag at
speed, a pull that leads back into the cone is taken when the offset alone lies outside it, and an
"auto" vehicle drag comes from the fleet."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mission.config.types import LimitParams
from mission.method.reference import (G, VEHICLE_DRAG_PER_S, feasible_scale, kernel_limits, limit_acceleration,
                                      with_fleet_drag)

SIH = LimitParams(tilt_max_rad=0.25, vehicle_drag_per_s=1.0)   # PX4 SIH: 1 N/(m/s) on 1 kg


def test_the_tilt_cone_pays_for_the_drag_at_speed():
    """Level flight at v along x: the thrust may give a_x + c v <= tan(tilt) g, so a forward pull
    is cut to tan(tilt) g - c v, and at v = tan(tilt) g / c (2.55 m/s here) nothing is left."""
    cap = math.tan(SIH.tilt_max_rad) * G
    for v in (0.0, 1.0, 2.0):
        a = limit_acceleration(np.array([[10.0, 0.0, 0.0]]), np.array([[v, 0.0, 0.0]]), SIH)
        assert a[0, 0] == pytest.approx(cap - 1.0 * v, rel=1e-12)
        assert a[0, 2] == 0.0
    a = limit_acceleration(np.array([[10.0, 0.0, 0.0]]), np.array([[cap, 0.0, 0.0]]), SIH)
    assert a[0, 0] == pytest.approx(0.0, abs=1e-12)
    # the default airframe's drag when neither the scenario nor the vehicles say
    assert kernel_limits(LimitParams())[3] == VEHICLE_DRAG_PER_S
    assert kernel_limits(SIH)[3] == 1.0


def test_a_pull_back_into_the_cone_is_taken_when_the_offset_alone_is_outside():
    """At 3 m/s the drag (3 m/s^2) alone lies outside the cone (radius tan(0.25) g = 2.50 m/s^2):
    a decelerating pull A = (-4, 0) is taken as far as |s A + B| <= R allows, the largest such s
    (here all of it: s = 1 gives |3 - 4| = 1 <= R); a pull of -1 that cannot reach the cone is taken
    whole (nearer); a pull further out is refused."""
    r = math.tan(SIH.tilt_max_rad) * G
    vel = np.array([[3.0, 0.0, 0.0]])
    s = feasible_scale(np.array([[-4.0, 0.0, 0.0]]), vel, SIH)
    assert s[0, 0] == 1.0
    s = feasible_scale(np.array([[-10.0, 0.0, 0.0]]), vel, SIH)
    assert s[0, 0] == pytest.approx((3.0 + r) / 10.0, rel=1e-12)   # the far edge: |3 - 10 s| = R
    s = feasible_scale(np.array([[-0.2, 0.0, 0.0]]), vel, SIH)
    assert s[0, 0] == 1.0                                            # short of the cone, but nearer
    s = feasible_scale(np.array([[1.0, 0.0, 0.0]]), vel, SIH)
    assert s[0, 0] == 0.0                                            # leads further out
    # sideways pull whose line misses the cone: the nearest point, s = 0 (perpendicular)
    s = feasible_scale(np.array([[0.0, 5.0, 0.0]]), vel, SIH)
    assert s[0, 0] == 0.0
    # inside the cone nothing changed: the largest s with |s A + B| = R
    slow = np.array([[1.0, 0.0, 0.0]])
    s = feasible_scale(np.array([[4.0, 0.0, 0.0]]), slow, SIH)
    assert s[0, 0] == pytest.approx((r - 1.0) / 4.0, rel=1e-12)


def test_auto_vehicle_drag_is_the_fleets_largest_and_never_below_the_default():
    auto = LimitParams()
    assert with_fleet_drag(auto, np.array([0.0, 1.0, 0.0])).vehicle_drag_per_s == 1.0
    assert with_fleet_drag(auto, np.array([0.0, 0.0])) is auto           # nothing published: the default
    assert with_fleet_drag(auto, None) is auto
    assert with_fleet_drag(auto, np.array([np.nan, 0.5])).vehicle_drag_per_s == 0.5
    given = dataclasses.replace(auto, vehicle_drag_per_s=0.3)
    assert with_fleet_drag(given, np.array([1.0])) is given               # the scenario's own wins
