"""Coordinator-side geofence: closed-form clamps of (N, 3) setpoints (mission/method/geofence.py)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from contracts.fleet import FleetSetpoint
from mission.config.types import GeofenceSpec
from mission.method.geofence import Geofence, SetpointFence, points_in_polygon

SQUARE = ((-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0))
# an L: the square minus its upper right quarter (concave corner at the origin)
ELL = ((-10.0, -10.0), (10.0, -10.0), (10.0, 0.0), (0.0, 0.0), (0.0, 10.0), (-10.0, 10.0))


def fence(**kw):
    spec = dict(enabled=True, max_altitude_m=20.0, max_distance_m=50.0, polygon=(), action="hold")
    spec.update(kw)
    return Geofence.from_spec(GeofenceSpec(**spec), margin_m=1.0)


def test_disabled_fence_is_none():
    assert Geofence.from_spec(GeofenceSpec(enabled=False)) is None


def test_ceiling_clamps_z_only_and_keeps_inside_rows():
    f = fence()
    pos = np.array([[1.0, 2.0, 30.0], [3.0, 4.0, 5.0], [0.0, 0.0, 19.5], [0.0, 0.0, 19.0]])
    out, moved = f.clamp_positions(pos)
    np.testing.assert_allclose(out, [[1, 2, 19], [3, 4, 5], [0, 0, 19], [0, 0, 19]])
    assert moved.tolist() == [True, False, True, False]


def test_disc_projects_radially_to_radius_minus_margin():
    f = fence(max_distance_m=10.0)
    out, moved = f.clamp_positions(np.array([[30.0, 40.0, 5.0], [-20.0, 0.0, 1.0], [6.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out, [[5.4, 7.2, 5.0], [-9.0, 0.0, 1.0], [6.0, 0.0, 0.0]])   # 9 * (3, 4) / 5
    assert moved.tolist() == [True, True, False]


def test_nan_rows_pass_through():
    f = fence()
    pos = np.array([[np.nan] * 3, [0.0, 0.0, 100.0]])
    out, moved = f.clamp_positions(pos)
    assert np.all(np.isnan(out[0])) and out[1, 2] == 19.0 and moved.tolist() == [False, True]


def test_square_polygon_edges_and_corner():
    f = fence(polygon=SQUARE)
    pos = np.array([[15.0, 0.0, 1.0],      # beyond the east edge -> x = 10 - 1
                    [0.0, -9.5, 1.0],      # inside but within the margin of the south edge
                    [20.0, 20.0, 1.0],     # outside the corner -> corner pushed in along the diagonal
                    [0.0, 0.0, 1.0]])
    out, moved = f.clamp_positions(pos)
    np.testing.assert_allclose(out[0], [9.0, 0.0, 1.0])
    np.testing.assert_allclose(out[1], [0.0, -9.0, 1.0])
    assert out[2, 0] == pytest.approx(out[2, 1]) and f.contains(out[2:3], margin_m=1.0).all()
    np.testing.assert_allclose(out[3], pos[3])
    assert moved.tolist() == [True, True, True, False]


def test_concave_polygon_point_in_the_notch():
    f = fence(polygon=ELL, max_distance_m=100.0)
    out, moved = f.clamp_positions(np.array([[5.0, 3.0, 2.0], [5.0, 8.0, 2.0]]))
    # (5, 3) is nearest the notch's lower edge y = 0 -> (5, -1); (5, 8) the notch's left edge -> (-1, 8)
    np.testing.assert_allclose(out, [[5.0, -1.0, 2.0], [-1.0, 8.0, 2.0]], atol=1e-9)
    assert moved.all() and f.contains(out, margin_m=1.0).all()


def test_disc_and_polygon_together_and_contains():
    f = fence(polygon=SQUARE, max_distance_m=11.0)   # the disc cuts the square's corners
    out, _ = f.clamp_positions(np.array([[10.0, 10.0, 0.0], [-30.0, 2.0, 0.0]]))
    assert f.contains(out, margin_m=1.0 - 1e-6).all()
    assert np.all(np.hypot(out[:, 0], out[:, 1]) <= 10.0 + 1e-6)
    assert not f.contains(np.array([[10.5, 0.0, 0.0]])).any()
    assert f.contains(np.array([[9.5, 0.0, 0.0]])).all()


def test_point_in_polygon_both_orientations():
    pts = np.array([[-5.0, -5.0], [5.0, 5.0], [11.0, 0.0], [-5.0, 5.0], [5.0, -5.0]])
    for poly in (np.array(ELL), np.array(ELL)[::-1]):
        assert points_in_polygon(pts, poly).tolist() == [True, False, False, True, True]


def test_feed_forward_loses_its_outward_part_only():
    f = fence(max_distance_m=10.0)
    pos = np.array([[20.0, 0.0, 30.0], [0.0, 0.0, 5.0]])
    vel = np.array([[2.0, 1.0, 1.5], [2.0, 1.0, 1.5]])
    acc = np.array([[-1.0, 0.5, -0.5], [1.0, 0.0, 0.0]])
    p, v, a, moved = f.clamp(pos, vel, acc)
    np.testing.assert_allclose(p[0], [9.0, 0.0, 19.0])
    np.testing.assert_allclose(v, [[0.0, 1.0, 0.0], [2.0, 1.0, 1.5]])    # outward x and up removed
    np.testing.assert_allclose(a, [[-1.0, 0.5, -0.5], [1.0, 0.0, 0.0]])  # inward parts kept
    assert moved.tolist() == [True, False]


def test_onboard_limits_contain_the_fence():
    f = fence(max_altitude_m=20.0, max_distance_m=50.0)
    alt, dist = f.onboard_limits(np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(alt, [20.0, 18.0])
    np.testing.assert_allclose(dist, [55.0, 50.0])


def test_setpoint_fence_warns_once_per_vehicle():
    sf = SetpointFence(fence())
    events = []
    zero = np.zeros((3, 3))
    for k in range(5):
        sp = FleetSetpoint(pos=np.array([[0, 0, 25.0], [0, 0, 5.0], [0, 0, 21.0 + k]]), vel=zero, acc=zero)
        out = sf.apply(sp, t=0.1 * k, events=events)
        assert np.all(out.pos[:, 2] <= 19.0)
    assert [(e["vehicle"], e["event"]) for e in events] == [(0, "geofence_clamp"), (2, "geofence_clamp")]
    assert sf.clamps == 10


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-50, 200)), min_size=1, max_size=20),
       st.sampled_from([(), SQUARE, ELL]), st.floats(5.0, 100.0), st.floats(-6.0, 6.0), st.floats(-6.0, 6.0))
def test_clamped_setpoints_are_always_inside(points, poly, radius, vx, vz):
    f = fence(polygon=poly, max_distance_m=radius)
    out, _ = f.clamp_positions(np.array(points))
    assert f.contains(out).all(), out[~f.contains(out)]
    # with measured velocities (a wider margin) too
    braked, _ = f.clamp_positions(np.array(points), np.tile([vx, -vx, vz], (len(points), 1)))
    assert f.contains(braked).all(), braked[~f.contains(braked)]
    # and idempotent: a clamped setpoint is not moved again (beyond rounding)
    again, _ = f.clamp_positions(out)
    np.testing.assert_allclose(again, out, atol=1e-6)


def test_stopping_distance_of_the_measured_velocity_widens_the_margin():
    f = fence(max_altitude_m=20.0, max_distance_m=10.0)
    pos = np.array([[0.0, 0.0, 30.0], [0.0, 0.0, 30.0], [20.0, 0.0, 5.0], [20.0, 0.0, 5.0], [0.0, 0.0, 18.5]])
    meas = np.array([[0.0, 0.0, 4.0],      # climbing at 4 m/s: + 4 * 0.3 + 16 / (2 * 2) = 5.2 m
                     [0.0, 0.0, -1.0],     # descending: margin only
                     [2.0, 0.0, 0.0],      # outwards at 2 m/s: + 0.6 + 1 m
                     [0.0, 2.0, 0.0],      # along the boundary: margin only
                     [0.0, 0.0, 2.0]])     # inside, 1.5 m below the ceiling climbing at 2 m/s: + 1.6 m
    out, moved = f.clamp_positions(pos, meas)
    np.testing.assert_allclose(out, [[0, 0, 13.8], [0, 0, 19], [7.4, 0, 5], [9, 0, 5], [0, 0, 17.4]])
    assert moved.all()
    # at most half the room under the ceiling: 10 m/s up under 20 m -> ceiling 19 - 9.5
    out, _ = f.clamp_positions(pos[:1], np.array([[0.0, 0.0, 10.0]]))
    np.testing.assert_allclose(out, [[0, 0, 9.5]])
    # NaN velocity (an unhealthy vehicle): the plain margin
    out, _ = f.clamp_positions(pos[:1], np.full((1, 3), np.nan))
    np.testing.assert_allclose(out, [[0, 0, 19]])
