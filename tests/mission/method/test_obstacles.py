"""Obstacle shapes: distances against closed forms, cross-sections, poses, bad specs."""
from __future__ import annotations

import numpy as np
import pytest

from mission.config.types import ObstacleSpec
from mission.method.obstacles import Obstacles

PAPER_ELLIPSOID = ObstacleSpec("ellipsoid", (15.0, 15.0, 0.0), (5.0, 5.0, 30.0))


def one(kind, center, radii, **kw) -> Obstacles:
    return Obstacles.from_specs((ObstacleSpec(kind, center, radii, **kw),))


def test_sphere_shaped_ellipsoid_distance_is_exact():
    obs = one("ellipsoid", (1.0, 2.0, 3.0), (4.0, 4.0, 4.0))
    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 10, (200, 3))
    exact = np.linalg.norm(p - [1.0, 2.0, 3.0], axis=1) - 4.0
    np.testing.assert_allclose(obs.distance(p, 0.0)[:, 0], exact, atol=1e-9)


def test_hemisphere_distance_exact_above_below_inside():
    obs = one("hemisphere", (0.0, 0.0, 0.0), (3.0, 3.0, 3.0))
    p = np.array([[0, 0, 5.0], [5, 0, 0.0], [0, 0, 1.0], [0, 0, -2.0], [4, 0, -3.0], [0, 2.5, 0.2]])
    expect = [2.0, 2.0, -1.0, 2.0, np.hypot(1.0, 3.0), -0.2]
    np.testing.assert_allclose(obs.distance(p, 0.0)[:, 0], expect, atol=1e-12)


def test_cylinder_distance_exact_side_top_inside_corner():
    obs = one("cylinder", (0.0, 0.0, 0.0), (2.0, 2.0, 10.0))
    p = np.array([[5, 0, 5.0], [0, 0, 12.0], [1, 0, 5.0], [0, 0, 9.5], [5, 0, 14.0]])
    expect = [3.0, 2.0, -1.0, -0.5, 5.0]
    np.testing.assert_allclose(obs.distance(p, 0.0)[:, 0], expect, atol=1e-12)


def test_ellipsoid_distance_approximation_near_surface():
    """At 0.2-3 m from the paper's (5, 5, 30) ellipsoid the first-order estimate is conservative
    (never above the true distance, from a dense surface sampling) and within 30 % of it (the
    worst case is near the pointed top; on the sides it is within a few %)."""
    obs = Obstacles.from_specs((PAPER_ELLIPSOID,))
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 720), np.linspace(0, np.pi / 2, 720))
    surf = np.stack([15 + 5 * np.cos(u) * np.sin(w), 15 + 5 * np.sin(u) * np.sin(w), 30 * np.cos(w)], -1).reshape(-1, 3)
    rng = np.random.default_rng(1)
    idx = rng.integers(0, surf.shape[0], 40)
    base = surf[idx]
    normal = (base - [15, 15, 0]) / np.array([25.0, 25.0, 900.0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    p = base + normal * rng.uniform(0.2, 3.0, (40, 1))
    true = np.array([np.min(np.linalg.norm(surf - x, axis=1)) for x in p])
    est = obs.distance(p, 0.0)[:, 0]
    assert np.all(est <= true + 0.01)
    assert np.all(est >= 0.7 * true)


def test_cross_section_and_planar_distance_to_surface():
    obs = Obstacles.from_specs((PAPER_ELLIPSOID,))
    z = 15.0
    r = 5.0 * np.sqrt(1 - (z / 30.0) ** 2)
    axes, exists = obs.cross_section(np.array([z]), 0.0)
    np.testing.assert_allclose(axes[0, 0], [r, r])
    assert exists[0, 0]
    p = np.array([[15 + r + 1.0, 15, z], [15, 15 - r - 2.5, z]])
    q = obs.planar(p, 0.0)
    np.testing.assert_allclose(q.rho[:, 0], [1.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(q.normal[:, 0], [[1, 0], [0, -1]], atol=1e-12)


def test_elliptic_cross_section_outline_and_normals():
    obs = one("ellipsoid", (0.0, 0.0, 0.0), (6.0, 2.0, 10.0))
    ang = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    on = np.stack([6 * np.cos(ang), 2 * np.sin(ang), np.zeros(50)], 1)
    q = obs.planar(on, 0.0)
    np.testing.assert_allclose(q.rho[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(q.normal[:, 0], axis=1), 1.0)
    assert np.all((q.normal[:, 0] * on[:, :2]).sum(axis=1) > 0)   # outward
    out = obs.planar(on * [1.5, 1.5, 1.0], 0.0)
    assert np.all(out.rho[:, 0] > 0)


def test_above_top_no_cross_section_distance_to_apex_continuous():
    obs = Obstacles.from_specs((PAPER_ELLIPSOID,))
    below = obs.planar(np.array([[22.0, 15.0, 30.0 - 1e-9]]), 0.0)
    above = obs.planar(np.array([[22.0, 15.0, 32.0]]), 0.0)
    assert not above.exists[0, 0]
    np.testing.assert_allclose(below.rho[0, 0], 7.0, atol=1e-3)
    np.testing.assert_allclose(above.rho[0, 0], np.hypot(7.0, 2.0))
    assert obs.top(0.0)[0] == 30.0
    under = one("cylinder", (0.0, 0.0, 5.0), (1.0, 1.0, 3.0)).planar(np.array([[3.0, 0, 1.0]]), 0.0)
    assert np.isinf(under.rho[0, 0])


def test_moving_poses_velocity_and_waypoints():
    obs = Obstacles.from_specs((
        ObstacleSpec("hemisphere", (0.0, 0.0, 0.0), (2.0, 2.0, 2.0), velocity=(1.0, -0.5, 0.0)),
        ObstacleSpec("cylinder", (0.0, 0.0, 0.0), (1.0, 1.0, 5.0), waypoints=((0, 0, 0, 0), (10, 10, 0, 0), (20, 10, 10, 0))),
    ))
    np.testing.assert_allclose(obs.centers(4.0), [[4.0, -2.0, 0.0], [4.0, 0.0, 0.0]])
    np.testing.assert_allclose(obs.centers(15.0)[1], [10.0, 5.0, 0.0])
    np.testing.assert_allclose(obs.centers(99.0)[1], [10.0, 10.0, 0.0])
    d = obs.distance(np.array([[4.0, -2.0, 5.0]]), 4.0)
    np.testing.assert_allclose(d[0], [3.0, 1.0])


def test_footprint():
    obs = Obstacles.from_specs((PAPER_ELLIPSOID,))
    c, a = obs.footprint(0.0)
    np.testing.assert_allclose(c, [[15.0, 15.0]])
    np.testing.assert_allclose(a, [[5.0, 5.0]])
    rho, n = obs.footprint_planar(np.array([[15.0, 25.0, 40.0]]), 0.0)
    np.testing.assert_allclose(rho, [[5.0]])
    np.testing.assert_allclose(n[0, 0], [0.0, 1.0])


def test_surface_distance_shapes_and_empty():
    p = np.zeros((7, 3))
    assert np.all(np.isinf(Obstacles.from_specs(()).surface_distance(p, 0.0)))
    obs = Obstacles.from_specs((PAPER_ELLIPSOID, ObstacleSpec("cylinder", (0, 0, 0), (1, 1, 1))))
    assert obs.surface_distance(p, 0.0).shape == (7,)
    assert obs.distance(p, 0.0).shape == (7, 2)


@pytest.mark.parametrize("spec, msg", [
    (ObstacleSpec("cube", (0, 0, 0), (1, 1, 1)), "obstacles[0].kind"),
    (ObstacleSpec("ellipsoid", (0, 0, 0), (1, -1, 1)), "obstacles[0].radii"),
    (ObstacleSpec("ellipsoid", (0, np.nan, 0), (1, 1, 1)), "obstacles[0].center"),
    (ObstacleSpec("hemisphere", (0, 0, 0), (1, 2, 1)), "obstacles[0].radii"),
    (ObstacleSpec("cylinder", (0, 0, 0), (1, 1, 1), waypoints=((0, 0, 0, 0), (0, 1, 1, 0))), "waypoints"),
])
def test_bad_specs_name_the_field(spec, msg):
    with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        Obstacles.from_specs((spec,))


def test_contains_strictly_inside_and_on_the_base_plane():
    # the loader's spawn / goal check: a point on a dome's or cylinder's base inside its rim is in
    obs = Obstacles.from_specs((ObstacleSpec("ellipsoid", (0.0, 0.0, 0.0), (2.0, 2.0, 4.0)),
                                ObstacleSpec("hemisphere", (10.0, 0.0, 0.0), (3.0, 3.0, 3.0)),
                                ObstacleSpec("cylinder", (20.0, 0.0, 0.0), (1.0, 1.0, 5.0), velocity=(1.0, 0.0, 0.0))))
    p = np.array([[0, 0, 3.9], [0, 0, 4.0], [10, 0, 0], [10, 0, -0.1], [12.9, 0, 0], [13, 0, 0],
                  [20, 0, 5.0], [20, 0, 5.1], [22, 0, 1.0]])
    inside = obs.contains(p, 0.0)
    assert inside.shape == (9, 3)
    assert inside.any(axis=1).tolist() == [True, False, True, False, True, False, True, False, False]
    assert obs.contains(p[8:], 2.0)[0].tolist() == [False, False, True]    # the cylinder moved there
